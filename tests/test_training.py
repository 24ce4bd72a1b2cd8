"""Training on real recorded demonstrations: dataset windows, the Trainer's outputs (metrics,
checkpoints, provenance, a servable final model), exact resume, and the ``xil train`` CLI."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from clients.sim.env import STATE_KEYS
from tests.conftest import ROOT, observation
from training.config import TrainConfig, load_train_config, match_note
from training.dataset import DatasetError, DemoDataset
from training.demos import record_demos
from training.trainer import STATE_JSON, STATE_TENSORS, Hook, Trainer, latest_checkpoint
from xil_server.checkpoint import CONFIG_FILE, NORMALIZER_FILE, WEIGHTS_FILE, load_checkpoint
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.runtime.torch_runtime import TorchRuntime

CHUNK = 4
HISTORY = 2


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """Tiny models gain nothing from threads, and on a shared 2-core machine an
    oversubscribed torch pool is ~10x slower. One thread also rules out any reduction-order
    nondeterminism in the exact-resume tests (they pass with the default thread count too)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("demos") / "demos.hdf5"
    summary = record_demos("Lift", 2, out, seed_start=0, progress=False)
    assert summary.kept == 2 and out.is_file()
    return out


def demo_lengths(path: Path) -> list[int]:
    with h5py.File(path, "r") as f:
        return [len(f["data"][f"demo_{i}"]["actions"]) for i in range(len(f["data"]))]


def train_config(data: Path, **overrides: Any) -> TrainConfig:
    raw: dict[str, Any] = {
        "name": "tiny-lift",
        "data": str(data),
        "task": "Lift",
        "policy": {
            "dim": 32,
            "obs_history": HISTORY,
            "chunk": CHUNK,
            "encoders": [{"type": "state", "keys": list(STATE_KEYS), "hidden_dim": 32}],
            "backbone": {"type": "transformer", "n_heads": 2},
            "architecture": {"type": "decoder_only", "n_layers": 1},
            "head": {"type": "beso", "max_steps": 16},
        },
        "steps": 30,
        "batch_size": 32,
        "checkpoint_every": 10,
        "log_every": 5,
        "seed": 0,
    }
    raw.update(overrides)
    return TrainConfig.model_validate(raw)


# --------------------------------------------------------------------------- dataset


def test_dataset_windows_and_chunks(demos: Path) -> None:
    keys = ("robot0_eef_pos", "cube_pos")
    ds = DemoDataset.load(demos, keys, obs_history=HISTORY, chunk=CHUNK)
    lengths = demo_lengths(demos)
    total = sum(lengths)
    with h5py.File(demos, "r") as f:
        assert int(f["data"].attrs["total"]) == total
        raw_obs = {
            k: np.concatenate([f["data"][f"demo_{i}"]["obs"][k][()] for i in range(2)])
            for k in keys
        }
        raw_act = np.concatenate([f["data"][f"demo_{i}"]["actions"][()] for i in range(2)])

    assert ds.n_demos == 2
    assert len(ds) == total  # one sample per frame
    assert ds.obs_index.shape == (total, HISTORY)
    assert ds.action_index.shape == (total, CHUNK)
    assert ds.actions.dtype == np.float32 and ds.actions.shape == (total, 7)
    for k in keys:
        assert ds.obs[k].dtype == np.float32  # float64 on disk, float32 in memory
        np.testing.assert_array_equal(ds.obs[k], raw_obs[k].astype(np.float32))

    first, second = 0, lengths[0]  # the first sample of each demo
    # The first sample's window repeats frame 0 (never the previous demo's last frame).
    np.testing.assert_array_equal(ds.obs_index[first], [0, 0])
    np.testing.assert_array_equal(ds.obs_index[first + 1], [0, 1])
    np.testing.assert_array_equal(ds.obs_index[second], [second, second])
    np.testing.assert_array_equal(ds.obs_index[second + 1], [second, second + 1])
    # An action chunk past a demo's end repeats its last action.
    last0 = lengths[0] - 1
    np.testing.assert_array_equal(ds.action_index[last0], [last0] * CHUNK)
    np.testing.assert_array_equal(ds.action_index[last0 - 1], [last0 - 1] + [last0] * 3)
    np.testing.assert_array_equal(ds.action_index[0], np.arange(CHUNK))
    np.testing.assert_array_equal(ds.action_index[total - 1], [total - 1] * CHUNK)
    assert ds.obs_index.min() >= 0 and ds.action_index.max() == total - 1

    obs, actions = ds.batch(np.array([0, last0, second]))
    assert obs["cube_pos"].shape == (3, HISTORY, 3)
    assert actions.shape == (3, CHUNK, 7)
    np.testing.assert_array_equal(obs["cube_pos"][0, 0], obs["cube_pos"][0, 1])
    np.testing.assert_array_equal(obs["cube_pos"][0, 0], raw_obs["cube_pos"][0].astype(np.float32))
    np.testing.assert_array_equal(
        obs["robot0_eef_pos"][2, 0], raw_obs["robot0_eef_pos"][second].astype(np.float32)
    )
    np.testing.assert_array_equal(actions[1], np.repeat(raw_act[last0][None], CHUNK, 0))
    np.testing.assert_array_equal(actions[0], raw_act[:CHUNK])


def test_dataset_spec(demos: Path) -> None:
    ds = DemoDataset.load(demos, STATE_KEYS, obs_history=1, chunk=1)
    spec = ds.spec("Lift", 20.0)
    assert [o.name for o in spec.observations] == list(STATE_KEYS)
    assert sum(int(np.prod(o.shape)) for o in spec.observations) == 21
    assert all(o.dtype == "float32" for o in spec.observations)
    assert spec.action_dim == 7
    assert spec.action_low <= -1.0 and spec.action_high >= 1.0


def test_dataset_missing_obs_key_names_key_and_demo(demos: Path) -> None:
    with pytest.raises(DatasetError) as info:
        DemoDataset.load(demos, ("cube_pos", "no_such_key"), obs_history=1, chunk=1)
    message = str(info.value)
    assert "'no_such_key'" in message and "data/demo_0/obs" in message, message
    assert str(demos) in message and "cube_pos" in message, message  # lists what it has


def test_dataset_missing_file_and_bad_schema(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such dataset file"):
        DemoDataset.load(tmp_path / "absent.hdf5", ("x",), 1, 1)
    no_data = tmp_path / "no_data.hdf5"
    with h5py.File(no_data, "w") as f:
        f.create_group("other")
    with pytest.raises(DatasetError, match="no 'data' group"):
        DemoDataset.load(no_data, ("x",), 1, 1)
    no_demos = tmp_path / "no_demos.hdf5"
    with h5py.File(no_demos, "w") as f:
        f.create_group("data").create_group("mask")
    with pytest.raises(DatasetError, match="no data/demo_<i> groups"):
        DemoDataset.load(no_demos, ("x",), 1, 1)


def test_dataset_row_count_mismatch(tmp_path: Path) -> None:
    file = tmp_path / "bad.hdf5"
    with h5py.File(file, "w") as f:
        demo = f.create_group("data").create_group("demo_0")
        demo.create_dataset("actions", data=np.zeros((5, 7), np.float32))
        demo.create_group("obs").create_dataset("x", data=np.zeros((4, 2)))
    with pytest.raises(DatasetError) as info:
        DemoDataset.load(file, ("x",), 1, 1)
    message = str(info.value)
    assert "data/demo_0/obs/x" in message and "4 rows" in message and "5" in message, message


def test_language_policy_trains_on_the_files_instructions(demos: Path, tmp_path: Path) -> None:
    """Demo attributes give each demo its instruction; a default fills the others; an
    instruction the task table lacks is refused before training, naming it."""
    data = tmp_path / "instructed.hdf5"
    data.write_bytes(demos.read_bytes())
    with h5py.File(data, "a") as f:
        f["data"]["demo_0"].attrs["language_instruction"] = "lift the cube"
    cfg = train_config(data, steps=3, checkpoint_every=3, instruction="raise the cube")
    encoders = [*cfg.policy.encoders, {"type": "task_embedding", "instructions": ["lift the cube"]}]
    raw = cfg.model_dump()
    raw["policy"]["encoders"] = encoders
    with pytest.raises(DatasetError, match="'raise the cube' is not in this model's task table"):
        Trainer(TrainConfig.model_validate(raw), tmp_path / "refused")
    raw["policy"]["encoders"][-1]["instructions"] = ["lift the cube", "raise the cube"]
    trainer = Trainer(TrainConfig.model_validate(raw), tmp_path / "run")
    assert set(trainer.data.instructions) == {"lift the cube", "raise the cube"}
    engine = load_engine(trainer.fit(progress=False))
    obs = {k: v[None] for k, v in observation(engine.spec, (HISTORY,)).items()}
    assert engine.predict(obs, 4, None, ["raise the cube"]).actions.shape == (1, CHUNK, 7)


def test_dataset_demo_order_is_numeric(tmp_path: Path) -> None:
    file = tmp_path / "order.hdf5"
    with h5py.File(file, "w") as f:
        data = f.create_group("data")
        for i in (10, 2, 1):  # lexicographic order would be 1, 10, 2
            demo = data.create_group(f"demo_{i}")
            demo.create_dataset("actions", data=np.full((2, 1), i, np.float32))
            demo.create_group("obs").create_dataset("x", data=np.full((2, 1), i, np.float32))
    ds = DemoDataset.load(file, ("x",), 1, 1)
    np.testing.assert_array_equal(ds.actions[:, 0], [1, 1, 2, 2, 10, 10])
    first_two = DemoDataset.load(file, ("x",), 1, 1, max_demos=2)  # a prefix in index order
    np.testing.assert_array_equal(first_two.actions[:, 0], [1, 1, 2, 2])
    assert first_two.n_demos == 2
    with pytest.raises(DatasetError, match="max_demos=4 but the file has 3 demos"):
        DemoDataset.load(file, ("x",), 1, 1, max_demos=4)


# --------------------------------------------------------------------------- trainer


@pytest.fixture(scope="module")
def trained(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Trainer]:
    out = tmp_path_factory.mktemp("run")
    trainer = Trainer(train_config(demos), out)
    model = trainer.fit(progress=False)
    assert model == out / "model"
    return out, trainer


def test_trainer_metrics(trained: tuple[Path, Trainer]) -> None:
    out, _ = trained
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [5, 10, 15, 20, 25, 30]
    for m in lines:
        assert {"step", "loss", "lr", "grad_norm", "elapsed_s"} <= set(m)
        assert np.isfinite(m["loss"]) and m["loss"] > 0
        assert 0 < m["lr"] <= 3e-4
    cfg = TrainConfig.model_validate_json((out / "train_config.json").read_text())
    assert cfg == train_config(Path(cfg.data))


def test_trainer_checkpoints(trained: tuple[Path, Trainer]) -> None:
    out, _ = trained
    steps = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert steps == ["step_000010", "step_000020", "step_000030"]
    for name in steps:
        ckpt = out / "checkpoints" / name
        assert {p.name for p in ckpt.iterdir()} == {
            CONFIG_FILE,
            WEIGHTS_FILE,
            NORMALIZER_FILE,
            STATE_TENSORS,
            STATE_JSON,
        }
        assert load_checkpoint(ckpt).meta.version == f"step-{int(name[5:])}"
        assert json.loads((ckpt / STATE_JSON).read_text())["step"] == int(name[5:])
    assert latest_checkpoint(out) == out / "checkpoints" / "step_000030"
    # The final model is servable only: no optimizer state, and holds the trainer's EMA
    # weights (not the raw ones) as they were when training ended.
    _, trainer = trained
    model = out / "model"
    assert {p.name for p in model.iterdir()} == {CONFIG_FILE, WEIGHTS_FILE, NORMALIZER_FILE}
    final = load_file(str(model / WEIGHTS_FILE))
    ema = trainer.ema.model.state_dict()
    assert set(final) == set(ema)
    for key, value in ema.items():
        np.testing.assert_array_equal(final[key], value.float().numpy(), err_msg=key)
    raw = trainer.policy.state_dict()
    assert any(not np.array_equal(final[k], v.float().numpy()) for k, v in raw.items())


def test_trained_model_serves(trained: tuple[Path, Trainer]) -> None:
    out, _ = trained
    engine = load_engine(out / "model")
    spec = engine.spec
    assert [o.name for o in spec.observations] == list(STATE_KEYS)
    obs = observation(spec, (1, HISTORY))
    pred = engine.predict(obs, rngs=[np.random.default_rng(0)])
    assert pred.actions.shape == (1, CHUNK, 7)
    assert pred.actions.dtype == np.float32
    # What is served is the trainer's EMA policy with the trainer's statistics.
    _, trainer = trained
    in_memory = PolicyEngine(TorchRuntime(trainer.ema.model), engine.meta, trainer.normalizer)
    expected = in_memory.predict(obs, rngs=[np.random.default_rng(0)])
    np.testing.assert_array_equal(pred.actions, expected.actions)


def test_provenance(trained: tuple[Path, Trainer], demos: Path) -> None:
    out, _ = trained
    raw = json.loads((out / "model" / CONFIG_FILE).read_text())
    prov = raw["provenance"]
    assert {"data", "data_sha256", "command", "seed", "git_commit"} <= set(prov)
    assert prov["data"] == str(demos)
    assert prov["data_sha256"] == hashlib.sha256(demos.read_bytes()).hexdigest()
    assert prov["seed"] == 0
    assert prov["steps"] == 30
    assert prov["demos"] == 2 and prov["samples"] == sum(demo_lengths(demos))
    assert prov["command"] == "training.trainer.Trainer (Python API)"  # the CLI passes its own
    if prov["git_commit"] is not None:  # None only outside a git checkout
        assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"]), prov["git_commit"]
    assert raw["name"] == "tiny-lift" and raw["version"] == "step-30"


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = load_file(str(a / WEIGHTS_FILE)), load_file(str(b / WEIGHTS_FILE))
    assert set(wa) == set(wb) and wa
    for key in wa:
        np.testing.assert_array_equal(wa[key], wb[key], err_msg=key)


class Interrupt(Exception):
    pass


def interrupt_at(step: int) -> Hook:
    def hook(trainer: Trainer, at: int, metrics: dict[str, float]) -> None:
        if at == step:
            raise Interrupt

    return hook


def test_exact_resume(demos: Path, tmp_path: Path) -> None:
    """20 steps straight == 10 steps, then a fresh Trainer resumed from step 10 to 20."""
    a, b = tmp_path / "a", tmp_path / "b"
    Trainer(train_config(demos, steps=20), a).fit(progress=False)
    Trainer(train_config(demos, steps=10), b).fit(progress=False)

    resumed = Trainer(train_config(demos, steps=20), b)
    resumed.resume(b / "checkpoints" / "step_000010")
    assert resumed.step == 10
    resumed.fit(progress=False)

    assert_same_weights(a / "model", b / "model")
    assert_same_weights(a / "checkpoints" / "step_000020", b / "checkpoints" / "step_000020")
    steps_b = [json.loads(x)["step"] for x in (b / "metrics.jsonl").read_text().splitlines()]
    assert steps_b == [5, 10, 15, 20]
    loss_a = [json.loads(x)["loss"] for x in (a / "metrics.jsonl").read_text().splitlines()]
    loss_b = [json.loads(x)["loss"] for x in (b / "metrics.jsonl").read_text().splitlines()]
    assert loss_a == loss_b


def test_exact_resume_after_interruption_with_cosine(demos: Path, tmp_path: Path) -> None:
    """Same total schedule, warmup shorter than the run (cosine active), killed at step 10."""
    a, b = tmp_path / "a", tmp_path / "b"
    cfg = train_config(demos, steps=20, warmup_steps=3)
    Trainer(cfg, a).fit(progress=False)
    with pytest.raises(Interrupt):
        Trainer(cfg, b, hooks=[interrupt_at(10)]).fit(progress=False)
    assert not (b / "model").exists()

    resumed = Trainer(cfg, b)
    resumed.resume(b / "checkpoints" / "step_000010")
    resumed.fit(progress=False)
    assert_same_weights(a / "model", b / "model")
    # The online (non-EMA) weights match too, not only their average.
    straight = Trainer(cfg, tmp_path / "c")
    straight.resume(a / "checkpoints" / "step_000020")
    for (ka, va), (kb, vb) in zip(
        straight.policy.state_dict().items(), resumed.policy.state_dict().items(), strict=True
    ):
        assert ka == kb
        assert torch.equal(va, vb), ka


def test_resume_from_non_resumable_checkpoint(trained: tuple[Path, Trainer], demos: Path) -> None:
    out, _ = trained
    trainer = Trainer(train_config(demos), out.parent / "other")
    with pytest.raises(FileNotFoundError, match="not a resumable checkpoint"):
        trainer.resume(out / "model")


# --------------------------------------------------------------------------- CLI


def xil(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "xil_cli", *args],
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=120,
    )


TINY = [
    "--set",
    "steps=5",
    "--set",
    "policy.dim=32",
    "--set",
    "policy.backbone.n_heads=2",
    "--set",
    "policy.architecture.n_layers=1",
    "--set",
    "batch_size=16",
]


def test_cli_train_end_to_end(demos: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli-run"
    result = xil(
        "train",
        "--config",
        "configs/lift_state_beso.json",
        "--data",
        str(demos),
        "--out",
        str(out),
        *TINY,
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    assert (out / "model" / CONFIG_FILE).is_file()
    ckpt = load_checkpoint(out / "model")
    assert ckpt.config.dim == 32 and ckpt.config.architecture.n_layers == 1
    assert ckpt.meta.provenance["data"] == str(demos)
    assert ckpt.meta.provenance["command"].startswith("xil train --config")
    assert ckpt.meta.provenance["steps"] == 5
    assert (out / "checkpoints" / "step_000005" / STATE_TENSORS).is_file()
    assert "final EMA model" in result.stdout


@pytest.mark.parametrize(
    ("override", "fragments"),
    [
        ("policy.head.type=nope", ("policy.head", "nope")),
        ("policy.dimm=32", ("policy.dimm",)),
        ("steps", ("'steps'", "KEY=VALUE")),
    ],
    ids=["head-type-nope", "unknown-field", "not-key-value"],
)
def test_cli_bad_override(
    demos: Path, tmp_path: Path, override: str, fragments: tuple[str, ...]
) -> None:
    out = tmp_path / "bad-run"
    result = xil(
        "train",
        "--config",
        "configs/lift_state_beso.json",
        "--data",
        str(demos),
        "--out",
        str(out),
        "--set",
        override,
        "--quiet",
    )
    assert result.returncode != 0
    assert result.stderr.startswith("xil train: error:"), result.stderr
    assert "Traceback" not in result.stderr, result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, result.stderr
    assert not (out / "model").exists()


def test_recording_settings_reach_the_served_policy_info(demos: Path, tmp_path: Path) -> None:
    """A point-cloud recipe recorded with the demos travels: dataset -> checkpoint provenance
    -> GetPolicyInfo metadata, so `xil eval` rebuilds the same clouds."""
    import shutil

    from xil_server.runtime.engine import load_engine
    from xil_server.serving.config import ServerConfig
    from xil_server.serving.server import PolicyServer

    data = tmp_path / "demos.hdf5"
    shutil.copy(demos, data)
    recipe = {"cameras": ["agentview", "sideview"], "n_points": 256, "rgb": False}
    with h5py.File(data, "a") as f:
        f["data"].attrs["pointcloud"] = json.dumps(recipe)
    keys = ("robot0_eef_pos",)
    assert DemoDataset.load(data, keys, 1, 4).settings["pointcloud"] == recipe
    cfg = TrainConfig.model_validate(
        {
            "data": str(data),
            "steps": 1,
            "batch_size": 4,
            "policy": {
                "dim": 16,
                "chunk": 4,
                "encoders": [{"type": "state", "keys": list(keys), "hidden_dim": 16}],
                "backbone": {"type": "transformer", "n_heads": 2},
                "architecture": {"type": "decoder_only", "n_layers": 1},
            },
        }
    )
    model = Trainer(cfg, tmp_path / "run").fit(progress=False)
    server = PolicyServer({"m": load_engine(model)}, ServerConfig(port=0))
    try:
        assert json.loads(server.models["m"].info.metadata["pointcloud"]) == recipe
    finally:
        server.close()


@pytest.mark.parametrize(
    ("backbone", "knob"),
    [("transformer", None), ("mamba", ("expand", 1.125)), ("xlstm", ("proj_factor", 1.25))],
)
def test_match_parameters_sizes_the_backbone_like_the_transformer(
    backbone: str, knob: tuple[str, float] | None
) -> None:
    """The shipped Lift config at dim 128: the knobs the sweep table was trained with."""
    raw = json.loads((ROOT / "configs" / "lift_state_beso.json").read_text())
    raw["policy"]["backbone"] = {"type": backbone}
    cfg = load_train_config(raw, ["match_parameters=transformer"])
    if knob is None:
        assert cfg.policy.backbone == TrainConfig.model_validate(raw).policy.backbone
        assert match_note(cfg) == ""
    else:
        assert getattr(cfg.policy.backbone, knob[0]) == knob[1]
        assert f"{knob[0]} {knob[1]}" in match_note(cfg)
    # What a run saves (train_config.json) loads back to the same config.
    again = load_train_config(json.loads(cfg.model_dump_json()), [])
    assert again == cfg


def test_point_cloud_statistics_are_per_channel_in_the_saved_model(
    demos: Path, tmp_path: Path
) -> None:
    """The trainer fits a point-cloud key per channel over its points (dp3 reads it), and
    the saved model serves those statistics, equal to the trainer's in memory."""
    import shutil

    data = tmp_path / "demos.hdf5"
    shutil.copy(demos, data)
    rng = np.random.default_rng(0)
    with h5py.File(data, "a") as f:
        for demo in f["data"].values():
            n = len(demo["actions"])
            cloud = rng.normal(size=(n, 16, 3)) * [0.1, 0.5, 2.0] + [1.0, -3.0, 0.5]
            demo["obs"].create_dataset("cloud", data=cloud.astype(np.float32))
        clouds = np.concatenate([d["obs"]["cloud"][:] for d in f["data"].values()])
    cfg = train_config(data, steps=1, checkpoint_every=1, log_every=1)
    encoders = [{"type": "dp3", "key": "cloud"}, {"type": "state", "keys": ["robot0_eef_pos"]}]
    cfg = cfg.model_copy(
        update={
            "policy": cfg.policy.model_validate({**cfg.policy.model_dump(), "encoders": encoders})
        }
    )
    trainer = Trainer(cfg, tmp_path / "run")
    served = load_engine(trainer.fit(progress=False)).normalizer.observations["cloud"]
    pooled = clouds.reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose(served.shift, np.broadcast_to(pooled.mean(0), (16, 3)), rtol=1e-5)
    np.testing.assert_allclose(served.scale, np.broadcast_to(pooled.std(0), (16, 3)), rtol=1e-4)
    np.testing.assert_array_equal(served.shift, trainer.normalizer.observations["cloud"].shift)
