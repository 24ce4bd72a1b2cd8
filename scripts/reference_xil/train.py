"""Tiny reference X-IL runs and their parity fixtures, made by the reference code itself.

Runs inside .venv-xil-ref only (scripts/reference_xil.sh): it imports the reference
repository (``--reference``, unpacked by the script), composes its Hydra config
(``configs/libero_config.yaml`` with the agent/model/encoder groups of each combination),
builds the agent with ``hydra.utils.instantiate`` and trains it with the reference's own
``BaseTrainer.main`` (its data loader over the LIBERO HDF5 files, its scaler, EMA and
optimizer) for about ``--steps`` steps. Each run directory then holds what a reference run
leaves: ``.hydra/config.yaml`` (and ``overrides.yaml``), ``model_state_dict.pth`` (the agent's
``store_model_weights``), ``model_scaler.pkl`` (its ``store_model_scaler``), plus
``task_embeddings/<suite>.pkl`` copied from the repository (the reference reads it from there).

Then, per run, ``parity.npz``: two observations from the demos, and for several step counts
the agent's own ``predict`` (its ``pred_action_seq``, the whole chunk) with every Gaussian draw
it made recorded (``torch.randn``/``randn_like`` wrapped, values unchanged), so the importer's
model can be fed the same initial (and per-step) noise.

``--fixtures DIR`` copies the point-cloud runs' small files (FIXTURE_FILES, the config's
absolute dataset path written as ``DIR/...``) to ``DIR/<run>/`` and the suite's task-embedding
pickle once to ``DIR/task_embeddings/``: the committed test fixtures
(tests/fixtures/xil_reference/). The point-cloud runs read their clouds through
``pc_dataset.PointCloudLiberoDataset``; the ``*_resnet`` runs are the optional ResNet path.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

# agent, model config, sampling step counts to record (the first is the trained one). The
# point-cloud runs are the committed test fixtures (tests/fixtures/xil_reference/): the
# reference's PointMLPEncoder_Pool is 50 k parameters where its ResNet-18 is 11 M per camera.
# The "_resnet" runs (two ResNet-18s, 90 MB of weights each) are the optional, uncommitted path.
MODELS: dict[str, tuple[str, str, tuple[int, ...]]] = {
    "beso_dec_transformer": ("beso_agent", "beso/beso_dec_transformer", (4, 2, 8)),
    "fm_dec_transformer": ("fm_agent", "fm/fm_dec_transformer", (4, 2, 8)),
    "ddpm_dec_transformer": ("ddpm_agent", "ddpm/ddpm_dec_transformer", (4,)),
    "bc_dec_transformer": ("bc_agent", "bc/bc_dec_transformer", (1,)),
    "beso_encdec_transformer": ("beso_agent", "beso/beso_encdec_transformer", (4, 2, 8)),
    # xLSTM: the reference's own mLSTM stack on its native parallel kernel (CPU)
    "beso_dec_xlstm": ("beso_agent", "beso/beso_dec_xlstm", (4, 2, 8)),
    # the encoder-decoders with a cross-attention decoder (forward_type cross_attn)
    "fm_encdec_transformer": ("fm_agent", "fm/fm_encdec_transformer", (4, 2, 8)),
    "bc_encdec_transformer": ("bc_agent", "bc/bc_encdec_transformer", (1,)),
}
COMBINATIONS: dict[str, tuple[str, str, tuple[int, ...], str]] = {
    **{f"{k}_pointmlp": (*v, "point_mlp_pooling") for k, v in MODELS.items()},
    # the robot states beside the point cloud (if_robot_states: the agent's state_emb token)
    "beso_dec_transformer_pointmlp_states": (*MODELS["beso_dec_transformer"], "point_mlp_pooling"),
    **{f"{k}_resnet": (*v, "resnet") for k, v in MODELS.items()},
}
FIXTURES = [k for k in COMBINATIONS if "_pointmlp" in k]
# The reference LiberoDataset's robot_states: these demo keys, concatenated.
ROBOT_STATES = ("joint_states", "gripper_states")
STATE_OVERRIDES = ["agents.if_robot_states=true", "obs_tokens=2", "+agents.state_dim=${obs_dim}"]
IMAGE = 32  # px, the demos' camera size
SUITE = "libero_object"
# Fixture files: what a reference run leaves that the importer reads, and the parity record.
FIXTURE_FILES = (".hydra/config.yaml", ".hydra/overrides.yaml", "model_state_dict.pth",
                 "model_scaler.pkl", "parity.npz", "run.json")  # fmt: skip


def declare_torchvision_ops() -> None:
    """torchvision's C ops (built against CUDA torch) do not load beside the CPU torch; its
    Python models and transforms (all the reference uses) do, once the two op schemas its
    import registers fake kernels for exist."""
    lib = torch.library.Library("torchvision", "DEF")
    for name in ("nms", "qnms"):
        lib.define(f"{name}(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    _KEEP.append(lib)


_KEEP: list[Any] = []


def overrides(name: str, demos: Path) -> list[str]:
    agent, model, _, encoder = COMBINATIONS[name]
    if encoder == "resnet":
        obs = [
            f"shape_meta.obs.{c}_image.shape=[3,{IMAGE},{IMAGE}]"
            for c in ("agentview", "eye_in_hand")
        ]
        dims = ["n_embd=64", "latent_dim=64"]
    else:
        # one pooled point-cloud token (the reference's point_mlp_pooling), xyz only; the
        # demos' clouds reach the agent through pc_dataset.PointCloudLiberoDataset
        obs = ["+use_pc_color=false", "obs_tokens=1",
               "trainset._target_=pc_dataset.PointCloudLiberoDataset"]  # fmt: skip
        dims = ["n_embd=32", "latent_dim=32"]
    return [
        f"agents={agent}",
        f"agents/model={model}",
        f"agents/obs_encoders={encoder}",
        # BaseAgent always builds language_encoders; the default LangClip downloads CLIP at
        # construction. The runs use the suite's precomputed embeddings (lang_emb), as the
        # reference's dataset does, so the language encoder is never called.
        "agents.language_encoders._target_=torch.nn.Identity",
        "~agents.language_encoders.model_name",
        "device=cpu",
        f"task_suite={SUITE}",
        f"dataset_path={demos / SUITE}",
        "traj_per_task=5",
        *dims,
        "encoder_n_layer=2",
        "decoder_n_layer=2",
        "n_heads=4",
        "train_batch_size=16",
        "num_workers=0",
        "num_sampling_steps=4",
        *obs,
        *(["xlstm_encoder_blocks=2"] if "_xlstm" in name else []),
        # one more obs token: the agent's state_emb of robot_states, after the cloud's. Its
        # width: BesoAgent's state_dim defaults to 7 and beso_agent.yaml sets none, where
        # LiberoDataset's robot_states are 9 (joint 7 + gripper 2): the run sets it.
        *(STATE_OVERRIDES if name.endswith("_states") else []),
    ]


def compose(reference: Path, name: str, demos: Path) -> Any:
    import hydra
    from omegaconf import OmegaConf

    if not OmegaConf.has_resolver("add"):  # as the reference's run.py registers it
        OmegaConf.register_new_resolver("add", lambda *numbers: sum(numbers))
    with hydra.initialize_config_dir(str(reference / "configs"), version_base="1.3"):
        return hydra.compose("libero_config", overrides=overrides(name, demos))


def train(reference: Path, name: str, demos: Path, run: Path, steps: int) -> dict[str, Any]:
    import hydra
    import wandb
    from omegaconf import OmegaConf

    cfg = compose(reference, name, demos)
    (run / ".hydra").mkdir(parents=True, exist_ok=True)
    # What Hydra writes in a run directory: the composed config, unresolved, and the overrides.
    (run / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    overrides_yaml = "".join(f"- {o}\n" for o in overrides(name, demos))
    (run / ".hydra" / "overrides.yaml").write_text(overrides_yaml)
    os.chdir(run)  # the agent's working_dir, where it stores its weights and scaler
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    wandb.init(mode="disabled")  # run.py's wandb.init, offline: the trainer calls wandb.log
    agent = hydra.utils.instantiate(cfg.agents)
    trainer = hydra.utils.instantiate(cfg.trainers)
    per_epoch = len(trainer.train_dataloader)
    trainer.epoch = max(1, math.ceil(steps / per_epoch))
    start = time.perf_counter()
    trainer.main(agent)  # EMA weights copied into the agent at the end, as the reference does
    seconds = time.perf_counter() - start
    agent.store_model_weights(str(run))
    agent.store_model_scaler(str(run))
    emb = run / "task_embeddings"
    emb.mkdir(exist_ok=True)
    shutil.copy(reference / "task_embeddings" / f"{SUITE}.pkl", emb / f"{SUITE}.pkl")
    return {
        "steps": trainer.epoch * per_epoch,
        "train_seconds": round(seconds, 1),
        "parameters": sum(p.numel() for p in agent.parameters()),
    }


@contextmanager
def recorded_noise(draws: list[np.ndarray]) -> Iterator[None]:
    """Record every tensor torch.randn / torch.randn_like return (values unchanged)."""
    originals: dict[str, Callable[..., torch.Tensor]] = {
        "randn": torch.randn, "randn_like": torch.randn_like,
    }  # fmt: skip

    def wrap(fn: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
        def draw(*args: Any, **kwargs: Any) -> torch.Tensor:
            out = fn(*args, **kwargs)
            draws.append(out.detach().cpu().numpy().copy())
            return out

        return draw

    try:
        for attr, fn in originals.items():
            setattr(torch, attr, wrap(fn))
        yield
    finally:
        for attr, fn in originals.items():
            setattr(torch, attr, fn)


def observations(
    demos: Path, rows: tuple[int, ...], encoder: str, states: bool = False
) -> dict[str, np.ndarray]:
    """Frames ``rows`` of the first demo: images (B, H, W, 3) uint8, or the point clouds
    (B, N, 3) float32; with ``states`` the robot states' keys too (B, d) float32."""
    file = next((demos / SUITE).glob("*_demo.hdf5"))
    with h5py.File(file, "r") as f:
        obs = f["data/demo_0/obs"]
        if encoder != "resnet":
            out = {"point_cloud": obs["point_cloud"][list(rows)].astype(np.float32)}
            if states:
                out.update({k: obs[k][list(rows)].astype(np.float32) for k in ROBOT_STATES})
            return out
        return {
            "agentview_image": obs["agentview_rgb"][list(rows)],
            "eye_in_hand_image": obs["eye_in_hand_rgb"][list(rows)],
        }


def agent_input(images: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The agent's (B, 1, ...) inputs: images as its LiberoDataset gives them (C, H, W in
    [0, 1]), point clouds as they are, the robot states' keys concatenated as its
    ``robot_states`` (B, 1, 9)."""
    out = {
        k: torch.from_numpy(v)[:, None]
        if k == "point_cloud"
        else torch.from_numpy(v).float().permute(0, 3, 1, 2)[:, None] / 255.0
        for k, v in images.items()
        if k not in ROBOT_STATES
    }
    if ROBOT_STATES[0] in images:
        parts = [torch.from_numpy(images[k]) for k in ROBOT_STATES]
        out["robot_states"] = torch.cat(parts, dim=-1)[:, None]
    return out


def fixture(reference: Path, name: str, demos: Path, run: Path) -> dict[str, Any]:
    """The trained agent, rebuilt from the run directory as the reference loads one, through
    its own predict; every draw recorded."""
    import hydra
    from agents.utils.sim_path import sim_framework_path  # noqa: F401 (the reference is on the path)
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run / ".hydra" / "config.yaml")
    agent = hydra.utils.instantiate(cfg.agents)
    agent.load_pretrained_model(str(run))
    agent.load_model_scaler(str(run))
    agent.eval()
    # The suite file through this project's allowlisting unpickler, as `xil import-xil` reads
    # it (appended to the path, so nothing of the reference is shadowed); it builds the same
    # torch tensors, and no pickle runs code.
    sys.path.append(str(Path(__file__).resolve().parents[2]))
    from xil_server.importers import safe_pickle

    tasks = safe_pickle.load(run / "task_embeddings" / f"{SUITE}.pkl")
    task = next((demos / SUITE).glob("*_demo.hdf5")).name[: -len("_demo.hdf5")]
    lang = tasks[task].float()  # (1, 512)
    images = observations(demos, (0, 20), COMBINATIONS[name][3], name.endswith("_states"))
    batch = len(next(iter(images.values())))
    out: dict[str, np.ndarray] = {f"obs.{k}": v for k, v in images.items()}
    out["lang_emb"] = lang.numpy()
    step_counts = COMBINATIONS[name][2]
    for steps in step_counts:
        for attr in ("num_sampling_steps", "sampling_steps"):
            if hasattr(agent, attr):
                setattr(agent, attr, steps)
        obs = agent_input(images)
        obs["lang_emb"] = lang[None].expand(batch, -1, -1)
        draws: list[np.ndarray] = []
        torch.manual_seed(1000 + steps)
        agent.reset()
        with recorded_noise(draws):
            agent.predict(obs)
        out[f"actions.{steps}"] = agent.pred_action_seq.detach().cpu().numpy()
        chunk_shape = out[f"actions.{steps}"].shape
        out[f"noise.{steps}"] = (
            np.stack([d for d in draws if d.shape == chunk_shape])
            if draws
            else np.zeros((0, *chunk_shape), np.float32)
        )
    np.savez(run / "parity.npz", **out)
    return {"task": task, "step_counts": list(step_counts)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reference", type=Path, required=True)
    parser.add_argument("--demos", type=Path, required=True)
    parser.add_argument("--runs", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--only", nargs="*", default=FIXTURES, choices=list(COMBINATIONS))
    parser.add_argument(
        "--fixtures",
        type=Path,
        default=None,
        help="copy each point-cloud run's small files here (the test fixtures)",
    )
    parser.add_argument("--command", default="", help="the command line, for the fixture record")
    args = parser.parse_args()
    reference, demos, runs = (p.resolve() for p in (args.reference, args.demos, args.runs))
    if args.fixtures is not None:
        args.fixtures = args.fixtures.resolve()  # train() changes the working directory
    sys.path.insert(0, str(reference))
    sys.path.insert(1, str(Path(__file__).resolve().parent))  # pc_dataset
    declare_torchvision_ops()
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    commit = (reference.parent / "x_il.commit").read_text().strip()
    for name in args.only:
        run = runs / name
        record: dict[str, Any] = {"combination": name, "reference_commit": commit}
        record.update(train(reference, name, demos, run, args.steps))
        record.update(fixture(reference, name, demos, run))
        settings = demos / "observation_settings.json"
        if COMBINATIONS[name][3] != "resnet" and settings.is_file():
            # how the demos' clouds were made, so an imported model's clients make the same
            record["observation_settings"] = json.loads(settings.read_text())
        record["command"] = args.command
        (run / "run.json").write_text(json.dumps(record, indent=2) + "\n")
        print(json.dumps(record), flush=True)
        if args.fixtures is not None and name in FIXTURES:
            export_fixture(run, args.fixtures / name, demos)
    if args.fixtures is not None:
        table = args.fixtures / "task_embeddings" / f"{SUITE}.pkl"
        table.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(reference / "task_embeddings" / f"{SUITE}.pkl", table)
    return 0


def export_fixture(run: Path, target: Path, demos: Path) -> None:
    """The run's small files -> the committed fixture directory. The suite's task-embedding
    pickle is shared by the fixtures (one copy, ``FIXTURES/task_embeddings/``); the config's
    absolute ``dataset_path`` (this machine's demos, never read by the importer) is written as
    ``DIR/...``."""
    if target.exists():
        shutil.rmtree(target)
    for name in FIXTURE_FILES:
        (target / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(run / name, target / name)
    for name in (".hydra/config.yaml", ".hydra/overrides.yaml"):
        file = target / name
        file.write_text(file.read_text().replace(str(demos.parent), "DIR"))


if __name__ == "__main__":
    raise SystemExit(main())
