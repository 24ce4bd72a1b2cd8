"""Runs of the reference X-IL code, trained here by that code (scripts/reference_xil.sh), are
imported and compute what they computed there: the same observation, the same initial (and
per-step) noise and the same step count through the reference agent's own ``predict`` and
through the imported model, torch and ONNX, agree within 1e-5 of the action range.

The runs are committed fixtures (tests/fixtures/xil_reference/: the point-cloud runs, 0.5 MB
each, with the reference's outputs in parity.npz), so these tests need neither the reference
code nor its venv. ``XIL_REF_FIXTURES=DIR`` runs the same tests over other runs (the optional
ResNet runs in runs/xil-reference/, or freshly regenerated ones: ``scripts/reference_xil.sh
check``)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT
from xil_cli.main import main as xil
from xil_server.checkpoint import read_json
from xil_server.export.onnx import export_model
from xil_server.importers.xil_reference import (
    POINT_CLOUD_KEY,
    ImportRefused,
    ReferenceRun,
    instruction,
    map_run,
    read_run,
)
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.samplers import make_plan, run_plan

COMMITTED = ROOT / "tests" / "fixtures" / "xil_reference"
RUNS = Path(os.environ.get("XIL_REF_FIXTURES", COMMITTED))
# The committed fixtures: every one must be there (a missing one fails, never skips).
FIXTURES = [
    "beso_dec_transformer_pointmlp",
    "fm_dec_transformer_pointmlp",
    "ddpm_dec_transformer_pointmlp",
    "bc_dec_transformer_pointmlp",
    "beso_encdec_transformer_pointmlp",
    "beso_dec_xlstm_pointmlp",
    "beso_dec_transformer_pointmlp_states",
    "fm_encdec_transformer_pointmlp",
    "bc_encdec_transformer_pointmlp",
]
COMBINATIONS = (
    FIXTURES
    if RUNS == COMMITTED
    else sorted(p.name for p in RUNS.iterdir() if (p / "parity.npz").is_file())
)
BESO = next(n for n in COMBINATIONS if n.startswith("beso_"))
TOLERANCE = 1e-5  # of each action dimension's training range
# The reference's DDPM samples epsilon-predicted x0 = (x - sqrt(1 - ab) eps) / sqrt(ab) over
# 4 timesteps, where 1/sqrt(ab_3) = 83: float32 differences of the network's output (this
# runtime's kernels against the reference's eager ones, ~4e-7) are multiplied by 83 on the
# actions; measured 3.6e-5 on the ResNet runs (docs/import.md), so its bound is 1e-4.
TOLERANCES = {n: 1e-4 for n in COMBINATIONS if n.startswith("ddpm_")}


def run_dir(name: str) -> Path:
    run = RUNS / name
    if not (run / "parity.npz").is_file():
        pytest.fail(
            f"{run}: no reference run; `scripts/reference_xil.sh runs` makes them", pytrace=False
        )
    return run


def import_args(run: Path) -> list[str]:
    """The committed fixtures share one copy of the suite's task-embedding pickle."""
    table = RUNS / "task_embeddings" / "libero_object.pkl"
    own = run / "task_embeddings"
    return [] if own.is_dir() or not table.is_file() else ["--task-embeddings", str(table)]


@pytest.fixture(scope="module")
def imported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("imported")
    models = {}
    for name in COMBINATIONS:
        run = run_dir(name)
        assert xil(["import-xil", str(run), "--out", str(out / name), *import_args(run)]) == 0
        models[name] = out / name
    return models


def test_the_committed_fixtures_are_all_there_and_small() -> None:
    for name in FIXTURES:
        run = COMMITTED / name
        for file in (".hydra/config.yaml", "model_state_dict.pth", "model_scaler.pkl",
                     "parity.npz", "run.json"):  # fmt: skip
            assert (run / file).is_file(), f"{run / file}: `scripts/reference_xil.sh` writes it"
        record = json.loads((run / "run.json").read_text())
        assert len(record["reference_commit"]) == 40 and record["command"]
    total = sum(f.stat().st_size for f in COMMITTED.rglob("*") if f.is_file())
    assert total < 6_000_000, f"the fixtures are {total} bytes"


def observations(data: np.lib.npyio.NpzFile) -> dict[str, np.ndarray]:
    """The reference's inputs (B, ...) as this project's observations (B, T=1, ...)."""
    rename = dict([POINT_CLOUD_KEY])
    return {
        rename.get(k[len("obs.") :], k[len("obs.") :]): v[:, None]
        for k, v in data.items()
        if k.startswith("obs.")
    }


def reference_parity(engine: PolicyEngine, run: Path) -> dict[int, float]:
    """Max abs difference / action range per recorded step count (unclipped actions)."""
    data = np.load(run / "parity.npz")
    task = json.loads((run / "run.json").read_text())["task"]
    obs = observations(data)
    batch = len(next(iter(obs.values())))
    context = engine.encode(obs, [instruction(task)] * batch)
    low, high = engine.normalizer.action_range  # type: ignore[misc]
    out = {}
    for steps in json.loads((run / "run.json").read_text())["step_counts"]:
        draws = iter(data[f"noise.{steps}"])
        zeros = np.zeros(data[f"actions.{steps}"].shape, np.float32)  # BC draws nothing
        plan = make_plan(engine.config.head, steps)
        x = run_plan(
            plan,
            lambda x_in, level: engine.runtime.denoise(context, x_in, level),
            lambda: next(draws, zeros),  # noqa: B023 (called inside this iteration only)
            batch,
            engine.action_bounds(),
        )
        actions = engine.normalizer.unnormalize_actions(x)
        out[steps] = float((np.abs(actions - data[f"actions.{steps}"]) / (high - low)).max())
    return out


@pytest.mark.parametrize("name", COMBINATIONS)
def test_torch_parity_with_the_reference_predict(name: str, imported: dict[str, Path]) -> None:
    worst = reference_parity(load_engine(imported[name]), run_dir(name))
    print(name, "torch", worst)
    assert worst and max(worst.values()) <= TOLERANCES.get(name, TOLERANCE), worst


@pytest.mark.parametrize("name", COMBINATIONS)
def test_onnx_parity_with_the_reference_predict(
    name: str, imported: dict[str, Path], tmp_path: Path
) -> None:
    export_model(imported[name], tmp_path / "onnx")
    engine = load_engine(tmp_path / "onnx")
    assert engine.runtime.name == "onnxruntime"
    worst = reference_parity(engine, run_dir(name))
    print(name, "onnx", worst)
    assert worst and max(worst.values()) <= TOLERANCES.get(name, TOLERANCE), worst


@pytest.mark.parametrize("name", COMBINATIONS)
def test_per_request_steps_on_imported_models(name: str, imported: dict[str, Path]) -> None:
    engine = load_engine(imported[name])
    obs = observations(np.load(run_dir(name) / "parity.npz"))
    texts = [engine.config.encoders[0].instructions[0]] * 2  # type: ignore[union-attr]
    results = {}
    for steps in sorted({engine.steps.min, engine.steps.default, engine.steps.max}):
        rngs = [np.random.default_rng(0), np.random.default_rng(1)]
        pred = engine.predict(obs, steps=steps, rngs=rngs, instructions=texts)
        assert pred.steps == steps and pred.actions.shape == (2, engine.config.chunk, 7)
        assert np.isfinite(pred.actions).all()
        results[steps] = pred.actions
    if len(results) > 1:  # a sampling head: the step count changes the sample
        first, *rest = results.values()
        assert any(np.abs(first - r).max() > 0 for r in rest)


def test_provenance_names_run_commit_and_every_tensor(imported: dict[str, Path]) -> None:
    meta = read_json(imported[BESO] / "config.json")
    prov = meta["provenance"]
    run = run_dir(BESO)
    record = json.loads((run / "run.json").read_text())
    assert prov["run"] == BESO and prov["reference_commit"] == record["reference_commit"]
    # the demos' point-cloud settings travel to the model, so xil eval's clients match them
    assert prov.get("observation_settings") == record.get("observation_settings")
    ref = read(run)
    assert set(prov["mapping"]) == set(ref.weights)  # every reference tensor accounted for
    assert prov["mapping"]["model.inner_model.goal_emb.weight"].startswith("folded")
    assert set(prov["files_sha256"]) >= {"config.yaml", "model_state_dict.pth", "model_scaler.pkl"}


def read(run: Path) -> ReferenceRun:
    """read_run as import-xil calls it: the shared task table, the demos' cloud size."""
    table = RUNS / "task_embeddings" / "libero_object.pkl"
    own = (run / "task_embeddings").is_dir()
    settings = json.loads((run / "run.json").read_text()).get("observation_settings", {})
    points = settings.get("pointcloud", {}).get("num_points")
    return read_run(run, task_embeddings=None if own else table, points=points)


def copy_run(name: str, tmp_path: Path) -> Path:
    target = tmp_path / name
    shutil.copytree(run_dir(name), target)
    return target


def edited(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """The run ``name`` with one text edit of its .hydra/config.yaml."""
    run = copy_run(name, tmp_path)
    config = run / ".hydra" / "config.yaml"
    text = config.read_text()
    assert old in text, f"{old!r} is not in {config}"
    config.write_text(text.replace(old, new))
    return run


# the run's observation encoder (the committed runs': the pooled point MLP)
ENCODER = (
    "agents.encoders.point_mlp_encoder.PointMLPEncoder_Pool"
    if BESO.endswith("_pointmlp")
    else "agents.encoders.resnets.BesoResNetEncoder"
)


ENCDEC = next((n for n in COMBINATIONS if n.startswith("beso_encdec_")), None)
CROSS = next((n for n in COMBINATIONS if n.startswith("fm_encdec_")), None)
XLSTM = next((n for n in COMBINATIONS if "_xlstm_" in n), None)
STATES = next((n for n in COMBINATIONS if n.endswith("_states")), None)


@pytest.mark.parametrize(
    ("run_name", "old", "new", "key"),
    [
        (BESO, "agents.beso_agent.BesoAgent", "agents.mystery.Agent", "agents._target_"),
        (
            BESO,
            "agents.backbones.transformer.blocks.TransformerEncoder",
            "agents.backbones.mamba.mamba.MambaEncoder",
            "encoder._target_",
        ),
        (
            BESO,
            "agents.backbones.decoder_only.Noise_Dec_only",
            "agents.backbones.encoder_decoder.EncDec",
            "inner_model._target_",
        ),
        (BESO, ENCODER, "agents.encoders.dino_img_encoder.DinoV2", "_target_"),
        (BESO, ENCODER, "agents.encoders.point_attn_encoder.PointAttnEncoder", "_target_"),
        (BESO, "sampler_type: ddim", "sampler_type: dpmpp_2m", "agents.sampler_type"),
        (STATES, "obs_dim: 9", "obs_dim: 12", "agents.state_dim"),
        (BESO, "if_film_condition: false", "if_film_condition: true", "agents.if_film_condition"),
        (ENCDEC, "forward_type: context_token", "forward_type: cross_attn", "decoder._target_"),
        (CROSS, "forward_type: cross_attn", "forward_type: context_token", "decoder._target_"),
        (CROSS, "use_cross_attention: true", "use_cross_attention: false", "use_cross_attention"),
        (ENCDEC, "blocks.TransformerFiLMEncoder", "blocks.TransformerDecoder", "decoder._target_"),
        (
            XLSTM,
            "xlstm_encoder_adaLN_zero: false",
            "xlstm_encoder_adaLN_zero: true",
            "encoder.adaLN_zero",
        ),
        (XLSTM, "xlstm_encoder_mode: train", "xlstm_encoder_mode: inference", "encoder.mode"),
        (
            XLSTM,
            "xlstm_encoder_chunkwise_kernel: parallel--native_autograd",
            "xlstm_encoder_chunkwise_kernel: chunkwise--triton_xl_chunk",
            "encoder.chunkwise_kernel",
        ),
    ],
    ids=[
        "agent",
        "backbone",
        "bc_encdec",
        "hub_encoder",
        "point_attention",
        "sampler",
        "states_dim",
        "film",
        "encdec_cross_attention_film_decoder",
        "encdec_context_token_plain_decoder",
        "encdec_no_cross_attention",
        "encdec_plain_decoder",
        "xlstm_adaln",
        "xlstm_inference_mode",
        "xlstm_triton_kernel",
    ],
)
def test_unmappable_runs_are_refused_naming_the_key(
    run_name: str | None, old: str, new: str, key: str, tmp_path: Path
) -> None:
    if run_name is None:
        pytest.skip(f"no such run in {RUNS}")  # only with XIL_REF_FIXTURES
    run = edited(tmp_path, run_name, old, new)
    with pytest.raises(ImportRefused, match=key.replace(".", r"\.")) as err:
        map_run(read(run))
    assert "supported" in str(err.value)


def test_a_point_cloud_run_without_its_cloud_size_is_refused(tmp_path: Path) -> None:
    if not BESO.endswith("_pointmlp"):
        pytest.skip(f"{BESO} is not a point-cloud run")
    run = copy_run(BESO, tmp_path)
    (run / "run.json").write_text("{}")
    with pytest.raises(ImportRefused, match="--points N"):
        map_run(read(run))


def test_an_unknown_tensor_is_refused(tmp_path: Path) -> None:
    import torch

    run = copy_run(BESO, tmp_path)
    state = torch.load(run / "model_state_dict.pth", weights_only=True)
    state["model.inner_model.extra.weight"] = torch.zeros(2)
    torch.save(state, run / "model_state_dict.pth")
    with pytest.raises(ImportRefused, match=r"model\.inner_model\.extra\.weight"):
        map_run(read(run))


def test_a_wrongly_shaped_tensor_is_refused(tmp_path: Path) -> None:
    """The CLI loads the mapped weights strictly: a tensor of the wrong shape stops it."""
    import torch

    run = copy_run(BESO, tmp_path)
    state = torch.load(run / "model_state_dict.pth", weights_only=True)
    state["model.inner_model.action_pred.weight"] = torch.zeros(7, 3)
    torch.save(state, run / "model_state_dict.pth")
    with pytest.raises(RuntimeError, match=r"action_pred\.weight"):
        xil(["import-xil", str(run), "--out", str(tmp_path / "m"), *import_args(run)])
