#!/usr/bin/env bash
# Reference X-IL runs, made by the reference code itself (ALRhub/X_IL, MIT), for the import and
# parity tests (tests/test_import_xil.py, docs/import.md).
#
#   XIL_REFERENCE=DIR scripts/reference_xil.sh [venv|runs|all|check|resnet]
#
# DIR is a checkout or a git directory of the reference repository: no package registry has
# it, so it is given, never downloaded. The script
#   venv: builds .venv-xil-ref from the reference's own requirements (only what its agents,
#         encoders, trainer and dataset import; CPU torch pinned first), with the reference
#         source unpacked inside it (.venv-xil-ref/x_il, its commit in .venv-xil-ref/x_il.commit);
#         stamp .venv-xil-ref/.installed;
#   runs: records this project's demonstrations (Lift, 5 episodes, 128-point clouds), converts
#         them to the reference's LIBERO HDF5 layout and trains one tiny point-cloud agent per
#         combination with the reference trainer (BaseTrainer.main, scripts/reference_xil/
#         train.py), then records each run's parity data (fixed observations and noise through
#         the agent's own predict). Runs land in runs/xil-reference/ (ignored by git); their
#         small files are written to tests/fixtures/xil_reference/ (committed: the fixtures
#         of `make test`, which then needs neither the reference code nor this venv);
#   all:  venv (if not built) and runs;
#   check: the same runs into a scratch directory, then the import and parity tests over
#         them (XIL_REF_FIXTURES), the committed fixtures untouched: the check that the
#         fixtures' path still works with the reference code (not part of `make test`);
#   resnet: the optional ResNet-18 runs (two cameras, 173 MB each, never committed) into
#         runs/xil-reference-resnet/, then the same tests over them.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${XIL_REF_VENV:-.venv-xil-ref}
RUNS=${XIL_REF_RUNS:-runs/xil-reference}
FIXTURES=${XIL_REF_FIXTURES_OUT:-tests/fixtures/xil_reference}
STEPS=${XIL_REF_STEPS:-200}
PYTHON=${PYTHON:-python3}
what=${1:-all}

build_venv() {
  local src=${XIL_REFERENCE:?set XIL_REFERENCE to a checkout or git directory of ALRhub/X_IL}
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV"
  local py="$VENV/bin/python"
  # torch first and pinned: unpinned, torch (or torchvision) pulls a multi-GB CUDA build.
  # torchvision in the same command, so pip picks the release made for this torch.
  # torchvision: the registry's build for torch 2.13 links CUDA libraries, so its C ops do not
  # load beside the CPU torch; its Python models and transforms (all the reference uses) do
  # (scripts/reference_xil/refenv.py declares the two op schemas its import registers).
  "$py" -m pip install -q torch==2.13.0 torchvision==0.28.0
  "$py" -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"
  # The reference's requirements.txt, less what its agents never import on this path:
  # robosuite 1.4.0, bddl, open3d and gym are its simulators (runs here are trained, not
  # rolled out); transformers/ftfy are CLIP's, which downloads weights at construction
  # (the runs use the suites' precomputed task embeddings, as the reference's dataset does).
  # hydra-core: the registry's 1.3.8 (the reference pins 1.3.2; same 1.3 config semantics).
  # mamba-ssm: CUDA kernels only (no CPU path), left out; its combinations are refused.
  "$py" -m pip install -q hydra-core==1.3.8 omegaconf einops h5py numpy scipy matplotlib \
    torchsde torchdiffeq tqdm wandb opencv-python-headless termcolor easydict
  # triton: the reference's vendored mlstm_kernels (agents/backbones/xlstm) import
  # triton.language at import time even for their native torch kernels; it installs and
  # imports without a GPU. The xLSTM runs use the native parallel kernel (CPU), never triton's.
  "$py" -m pip install -q --no-deps triton==3.9.0
  "$py" -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"
  mkdir -p "$VENV/x_il"
  if [ -d "$src/.git" ] || [ -f "$src/HEAD" ]; then
    local gd=$src; [ -d "$src/.git" ] && gd=$src/.git
    # Every blob the git directory has (a partial snapshot may lack some, e.g. the public
    # one's task_embeddings/libero_90.pkl): git archive of only those paths.
    git --git-dir="$gd" ls-tree -r HEAD | awk '$2 == "blob" {print $3 " " $4}' \
      | while read -r sha path; do
          git --git-dir="$gd" cat-file -e "$sha" 2>/dev/null && printf '%s\0' "$path"
        done | xargs -0 git --git-dir="$gd" archive HEAD -- | tar -x -C "$VENV/x_il"
    git --git-dir="$gd" rev-parse HEAD > "$VENV/x_il.commit"
  else
    cp -r "$src/." "$VENV/x_il/"
    echo unknown > "$VENV/x_il.commit"
  fi
  touch "$VENV/.installed"
}

# make_runs RUNS FIXTURES|- [train.py args...]: demos, then the runs (and their fixtures)
make_runs() {
  local runs=$1 fixtures=$2; shift 2
  [ -f "$VENV/.installed" ] || { echo "$VENV is not built: run '$0 venv' first" >&2; exit 1; }
  rm -rf "$runs"
  mkdir -p "$runs"
  # This project's demonstrations (robosuite Lift, scripted expert, two 32 px cameras and a
  # 128-point cloud of agentview + sideview depth), recorded by this project's recorder in the
  # main venv, then converted to the reference layout.
  .venv/bin/python -m scripts.reference_xil.demos --out "$runs/demos" --episodes 5 \
    --pointcloud 128
  local out=()
  if [ "$fixtures" != - ]; then rm -rf "$fixtures"; out=(--fixtures "$fixtures"); fi
  "$VENV/bin/python" scripts/reference_xil/train.py --demos "$runs/demos" --runs "$runs" \
    --steps "$STEPS" --reference "$VENV/x_il" "${out[@]}" \
    --command "scripts/reference_xil.sh $what (XIL_REF_STEPS=$STEPS)" "$@"
}

case "$what" in
  venv) build_venv ;;
  runs) make_runs "$RUNS" "$FIXTURES" ;;
  all) [ -f "$VENV/.installed" ] || build_venv; make_runs "$RUNS" "$FIXTURES" ;;
  check)
    scratch=$(mktemp -d)
    make_runs "$scratch/runs" "$scratch/fixtures"
    XIL_REF_FIXTURES="$scratch/fixtures" .venv/bin/python -m pytest -q tests/test_import_xil.py
    rm -rf "$scratch" ;;
  resnet)
    make_runs "${RUNS}-resnet" - --only beso_dec_transformer_resnet fm_dec_transformer_resnet \
      ddpm_dec_transformer_resnet bc_dec_transformer_resnet
    XIL_REF_FIXTURES="${RUNS}-resnet" .venv/bin/python -m pytest -q tests/test_import_xil.py ;;
  *) echo "usage: $0 [venv|runs|all|check|resnet]" >&2; exit 2 ;;
esac
