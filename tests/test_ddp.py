"""Data-parallel training (``xil train --nproc N``, torchrun + DDP over gloo): 2 processes with
batch_size 2B (B rows each) train the model 1 process trains with batch_size 2B, write the
same outputs once (rank 0), and resume exactly, in either number of processes.

Tolerance: the ranks draw the same rows and noise as one process (each its block of the global
batch), so the runs differ only in float summation order: the mean of two B-row means (DDP's
all-reduce averages the gradients) against one 2B-row mean, ~1e-7 relative, which Adam carries
over a few steps. Losses agree to rtol 1e-5 and weights to 1e-5; a run that draws other rows or
other noise is off by ~1e-2 (the half-batch control below shows the tolerance can fail). Two
runs of 2 processes sum in the same order, so their resume comparison is exact.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from tests.conftest import ROOT, SPEC, VISION_SPEC, instructions, observation, write_state_demos
from tests.test_policy_contract import COMBOS, ENCODER_CASE_NAMES, combo, encoder_config
from training.config import TrainConfig
from training.distributed import Distributed, ShardedNoise, check_distributed, dropout_fields
from training.trainer import STATE_JSON, STATE_TENSORS, Trainer
from xil_cli.main import main
from xil_server.checkpoint import CONFIG_FILE, NORMALIZER_FILE, WEIGHTS_FILE, load_checkpoint
from xil_server.config import PolicyConfig, PolicySpec
from xil_server.policy import Policy
from xil_server.runtime.engine import load_engine

HALF = 8  # B: each rank's rows; the global batch is 2B
STEPS = 8
RTOL = 1e-5
ATOL = 1e-5


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread() -> Iterator[None]:
    """The in-process runs use one thread, as each of the 2 processes does on 2 cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------- sharded noise

DRAWS: dict[str, Callable[[int], torch.Tensor]] = {
    "rand(n)": lambda n: torch.rand(n),
    "rand(n, 3)": lambda n: torch.rand(n, 3),
    "randn((n, 2, 3))": lambda n: torch.randn((n, 2, 3)),
    "randn(size=)": lambda n: torch.randn(size=(n, 2)),
    "randint(lo, hi, (n,1,1))": lambda n: torch.randint(0, 9, (n, 1, 1)),
    "randint(hi, (n,))": lambda n: torch.randint(9, (n,)),
    "randn_like": lambda n: torch.randn_like(torch.zeros(n, 4, 7)),
    "rand_like": lambda n: torch.rand_like(torch.zeros(n, 3)),
    "randint_like": lambda n: torch.randint_like(torch.zeros(n, 2), 0, 5),
    "rand(2n): batch-major B*T": lambda n: torch.rand(2 * n),
}


@pytest.mark.parametrize("draw", list(DRAWS.values()), ids=list(DRAWS))
@pytest.mark.parametrize("rank", [0, 1, 2])
def test_each_rank_draws_its_block_of_the_global_batch_noise(
    draw: Callable[[int], torch.Tensor], rank: int
) -> None:
    """What a head draws for its B rows on rank r == rows r*B.. of one process's 3B draw, and
    the generator ends where one process's does (the ranks stay in step)."""
    world, rows = 3, 4
    torch.manual_seed(0)
    whole = draw(rows * world)
    after_whole = torch.get_rng_state()
    torch.manual_seed(0)
    with ShardedNoise(rank, world, rows):
        block = draw(rows)
    per = whole.shape[0] // world
    assert block.shape == (per, *whole.shape[1:])
    assert torch.equal(block, whole[rank * per : (rank + 1) * per])
    assert torch.equal(torch.get_rng_state(), after_whole)


def test_draws_not_shaped_by_the_batch_are_shared_as_in_one_process() -> None:
    torch.manual_seed(0)
    shared, seeded = torch.rand(3), torch.rand(4, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    with ShardedNoise(1, 2, 4):
        assert torch.equal(torch.rand(3), shared)  # 3 rows is no multiple of the batch's 4
        again = torch.rand(4, generator=torch.Generator().manual_seed(1))
        assert torch.equal(again, seeded)  # an explicit generator is the caller's own


def test_each_rank_keeps_its_block_of_the_global_rows() -> None:
    rows = np.arange(8)
    blocks = [Distributed(rank=r, world=4).shard(rows) for r in range(4)]
    np.testing.assert_array_equal(np.concatenate(blocks), rows)
    assert [len(b) for b in blocks] == [2, 2, 2, 2]
    assert Distributed().shard(rows) is rows


def test_configs_a_run_of_several_processes_refuses() -> None:
    policy = {"backbone": {"type": "transformer", "dropout": 0.1}, "encoders": [{"dropout": 0.2}]}
    assert dropout_fields(policy) == ["policy.backbone.dropout", "policy.encoders.0.dropout"]
    with pytest.raises(ValueError, match=r"batch_size 15 .* --set batch_size=14"):
        check_distributed(15, {}, 2)
    with pytest.raises(ValueError, match=r"policy\.backbone\.dropout=0, policy\.encoders"):
        check_distributed(16, policy, 2)
    check_distributed(15, policy, 1)  # one process: anything goes


CASES = [(combo(*c), SPEC) for c in COMBOS] + [
    (encoder_config(e), VISION_SPEC) for e in ENCODER_CASE_NAMES
]
CASE_IDS = ["-".join(c) for c in COMBOS] + ENCODER_CASE_NAMES


@pytest.mark.parametrize(("config", "spec"), CASES, ids=CASE_IDS)
def test_every_trainable_parameter_gets_a_gradient(config: PolicyConfig, spec: PolicySpec) -> None:
    """DDP (without find_unused_parameters) waits for a gradient of every trainable
    parameter: a member that leaves one out would hang or fail a run of several processes."""
    torch.manual_seed(0)
    policy = Policy(config, spec).train()
    obs = {k: torch.from_numpy(v) for k, v in observation(spec, (2, config.obs_history)).items()}
    actions = torch.rand(2, config.chunk, spec.action_dim)
    policy.loss(obs, actions, instructions(config, 2)).backward()
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing


# --------------------------------------------------------------------------- two processes


def write_demos(file: Path) -> Path:
    """Four demos of one 5-d state observation and 7-d actions."""
    return write_state_demos(file, demos=4, steps=30, obs_dim=5)


def raw_config(data: Path, **overrides: Any) -> dict[str, Any]:
    """A tiny BESO policy; a constant learning rate (no warmup, flat cosine), so a run of 4
    steps resumed to 8 follows the schedule of a run of 8."""
    raw: dict[str, Any] = {
        "name": "tiny-ddp",
        "data": str(data),
        "steps": STEPS,
        "batch_size": 2 * HALF,
        "lr": 1e-3,
        "warmup_steps": 0,
        "min_lr_ratio": 1.0,
        "log_every": 1,
        "checkpoint_every": 4,
        "policy": {
            "dim": 32,
            "obs_history": 2,
            "chunk": 4,
            "encoders": [{"type": "state", "keys": ["x"], "hidden_dim": 32}],
            "backbone": {"type": "transformer", "n_heads": 2},
            "architecture": {"type": "decoder_only", "n_layers": 1},
            "head": {"type": "beso"},
        },
    }
    raw.update(overrides)
    return raw


def xil_train(config: Path, out: Path, *extra: str) -> None:
    command = [sys.executable, "-m", "xil_cli", "train", "--config", str(config)]
    result = subprocess.run(
        [*command, "--out", str(out), "--nproc", "2", "--quiet", *extra],
        cwd=ROOT,
        env={k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "OMP_NUM_THREADS")},
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    # Rank 0 alone reports.
    assert result.stdout.count("final EMA model") == 1, result.stdout
    assert "in 2 processes" in result.stdout, result.stdout


def losses(run: Path) -> list[float]:
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [m["loss"] for m in lines]


def weights(model: Path) -> dict[str, np.ndarray]:
    return load_file(str(model / WEIGHTS_FILE))


def assert_close_weights(a: Path, b: Path, atol: float = ATOL) -> None:
    wa, wb = weights(a), weights(b)
    assert set(wa) == set(wb) and wa
    for key in wa:
        np.testing.assert_allclose(wa[key], wb[key], rtol=0, atol=atol, err_msg=key)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """two: 2 processes, 8 steps straight; stopped: 2 processes, 4 steps, then resumed to 8
    in 2 processes; one: 1 process, batch 2B; half: 1 process, batch B (the control)."""
    root = tmp_path_factory.mktemp("ddp")
    data = write_demos(root / "demos.hdf5")
    config = root / "config.json"
    config.write_text(json.dumps(raw_config(data)))
    out = {name: root / name for name in ("two", "stopped", "one", "half")}
    xil_train(config, out["two"])
    xil_train(config, out["stopped"], "--set", "steps=4")
    xil_train(config, out["stopped"], "--resume", str(out["stopped"]))
    Trainer(TrainConfig.model_validate(raw_config(data)), out["one"]).fit(progress=False)
    half = TrainConfig.model_validate(raw_config(data, batch_size=HALF))
    Trainer(half, out["half"]).fit(progress=False)
    return out


def test_two_processes_follow_the_loss_curve_of_one_with_their_global_batch(
    runs: dict[str, Path],
) -> None:
    two, one = losses(runs["two"]), losses(runs["one"])
    assert len(two) == len(one) == STEPS  # one line per step: rank 0 alone logs
    np.testing.assert_allclose(two, one, rtol=RTOL, atol=0)
    assert_close_weights(runs["two"] / "model", runs["one"] / "model")
    # The control: one process on the first half of the rows and noise is no match.
    assert not np.allclose(losses(runs["half"]), one, rtol=RTOL, atol=0)
    with pytest.raises(AssertionError):
        assert_close_weights(runs["half"] / "model", runs["one"] / "model")


def test_two_processes_write_the_checkpoint_format_and_it_serves(runs: dict[str, Path]) -> None:
    two = runs["two"]
    for name in ("step_000004", "step_000008"):
        files = {p.name for p in (two / "checkpoints" / name).iterdir()}
        assert files == {CONFIG_FILE, WEIGHTS_FILE, NORMALIZER_FILE, STATE_TENSORS, STATE_JSON}
    ckpt = load_checkpoint(two / "model")
    assert ckpt.meta.version == f"step-{STEPS}"
    assert ckpt.meta.provenance["processes"] == 2
    assert "--nproc 2" in ckpt.meta.provenance["command"]
    engine = load_engine(two / "model")
    obs = observation(engine.spec, (1, 2))
    served = engine.predict(obs, rngs=[np.random.default_rng(0)]).actions
    expected = load_engine(runs["one"] / "model").predict(obs, rngs=[np.random.default_rng(0)])
    assert served.shape == (1, 4, 7) and np.isfinite(served).all()
    np.testing.assert_allclose(served, expected.actions, rtol=0, atol=1e-4)


def test_two_processes_resume_exactly(runs: dict[str, Path]) -> None:
    """Stopped at step 4 and resumed (a new torchrun): the same weights, bit for bit, and the
    same losses as the run that went straight through."""
    two, stopped = runs["two"], runs["stopped"]
    assert losses(stopped) == losses(two)
    for model in ("model", "checkpoints/step_000008"):
        wa, wb = weights(two / model), weights(stopped / model)
        assert set(wa) == set(wb)
        for key in wa:
            np.testing.assert_array_equal(wa[key], wb[key], err_msg=f"{model}: {key}")
    state_a = load_file(str(two / "checkpoints" / "step_000008" / STATE_TENSORS))
    state_b = load_file(str(stopped / "checkpoints" / "step_000008" / STATE_TENSORS))
    for key in state_a:  # online weights, optimizer moments and generator states too
        np.testing.assert_array_equal(state_a[key], state_b[key], err_msg=key)


def test_one_process_resumes_a_checkpoint_of_two(runs: dict[str, Path], tmp_path: Path) -> None:
    """Rank 0's state resumes any number of processes: one process from the 2-process step 4
    ends where one process trained from the start ends."""
    cfg = TrainConfig.model_validate_json((runs["two"] / "train_config.json").read_text())
    trainer = Trainer(cfg, tmp_path / "resumed")
    trainer.resume(runs["stopped"] / "checkpoints" / "step_000004")
    trainer.fit(progress=False)
    np.testing.assert_allclose(losses(tmp_path / "resumed"), losses(runs["one"])[4:], rtol=RTOL)
    assert_close_weights(tmp_path / "resumed" / "model", runs["one"] / "model")


def test_cli_refuses_a_batch_that_does_not_split_before_starting_processes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = write_demos(tmp_path / "demos.hdf5")
    config = tmp_path / "config.json"
    config.write_text(json.dumps(raw_config(data, batch_size=15)))
    out = tmp_path / "run"
    code = main(["train", "--config", str(config), "--out", str(out), "--nproc", "2"])
    assert code == 2
    err = capsys.readouterr().err
    assert "batch_size 15 (the global batch) does not split into 2" in err, err
    assert not out.exists()
