"""The device path (``--device``), covered on a machine without a GPU: the sampling loop runs
on whatever device its arrays live on (checked on torch's ``meta`` device, where any copy to
the host raises), the torch runtime runs whole plans there, the seeded actions do not change,
and a device this machine lacks is refused with a message saying what to do."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import tiny_config, write_model, write_state_demos
from training.config import TrainConfig
from training.trainer import Trainer
from xil_server.checkpoint import CheckpointError, load_checkpoint
from xil_server.config import BesoConfig, DDPMConfig, RFConfig
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.runtime.onnx_runtime import CUDA_PROVIDER, providers
from xil_server.runtime.torch_runtime import TorchRuntime
from xil_server.samplers import make_plan, request_noise, run_plan
from xil_server.serving.config import ServerConfig
from xil_server.serving.run import load_models

NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


@pytest.mark.parametrize(
    "head", [BesoConfig(sampler="euler_ancestral"), DDPMConfig(clip_sample=1.0), RFConfig()]
)
def test_the_sampling_loop_keeps_every_array_on_the_noise_device(head) -> None:
    """Noise levels, the x0 clip box and every step's input are created on the device of the
    noise (meta here): nothing in the loop goes through numpy."""
    plan = make_plan(head, 4)
    seen: list[tuple[str, str]] = []

    def denoise(x_in: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        seen.append((x_in.device.type, level.device.type))
        assert level.shape == (2,) and level.dtype == torch.float32
        return torch.empty_like(x_in)

    bounds = (-np.ones(3, np.float32), np.ones(3, np.float32))
    x = run_plan(plan, denoise, lambda: torch.empty(2, 4, 3, device="meta"), 2, bounds)
    assert x.device.type == "meta" and x.shape == (2, 4, 3)
    assert seen == [("meta", "meta")] * 4


def test_the_torch_runtime_runs_a_whole_plan_on_the_model_device(tiny_model: Path) -> None:
    """The tiny policy on the meta device: the engine's plan runs end to end there, so no step
    copies to the host (a meta tensor cannot be copied out); only the final result would be."""
    ckpt = load_checkpoint(tiny_model)
    runtime = TorchRuntime.from_checkpoint(ckpt, device="meta")
    runtime.to_host = lambda x: x  # type: ignore[method-assign,assignment]  # keep it on meta
    engine = PolicyEngine(runtime, ckpt.meta, ckpt.normalizer)
    obs = example_observations(ckpt.meta, ckpt.normalizer, 2)
    x = engine.sample(obs, 3, [np.random.default_rng(i) for i in range(2)])
    assert isinstance(x, torch.Tensor) and x.device.type == "meta"
    assert tuple(x.shape) == (2, ckpt.config.chunk, ckpt.spec.action_dim)


def test_a_step_batching_flight_kept_on_the_device_copies_nothing_out_per_step(
    tiny_model: Path,
) -> None:
    """A flight kept on the model's device (meta here: a meta tensor cannot be copied out)
    boards, joins, steps, drops and lands rows there; x leaves only when rows land."""
    ckpt = load_checkpoint(tiny_model)
    runtime = TorchRuntime.from_checkpoint(ckpt, device="meta")
    runtime.to_host = lambda x: x  # type: ignore[method-assign,assignment]  # keep it on meta
    engine = PolicyEngine(runtime, ckpt.meta, ckpt.normalizer)
    obs = example_observations(ckpt.meta, ckpt.normalizer, 1)
    flight = engine.board(obs, [3], [np.random.default_rng(0)], ["a"])  # automatic: off cpu
    assert flight.x.device.type == "meta"
    flight = engine.advance(flight).join(engine.board(obs, [1], [np.random.default_rng(1)], ["b"]))
    flight = engine.advance(flight)
    landed, flight = flight.landed()
    assert [tag for tag, _ in landed] == ["b"] and landed[0][1].device.type == "meta"
    assert flight is not None and flight.x.device.type == "meta" and len(flight) == 1


@pytest.mark.parametrize("head", ["beso", "ddpm"])
def test_the_device_loop_gives_the_host_loop_actions(tmp_path: Path, head: str) -> None:
    """On cpu the device loop is the path taken, and its samples equal (bit for bit) the
    numpy loop over the numpy denoiser with the same per-request generators."""
    model = write_model(tmp_path / head, tiny_config(head={"type": head}))
    engine = load_engine(model)
    calls = []
    on_device = engine.runtime.denoise_on_device  # type: ignore[attr-defined]
    engine.runtime.denoise_on_device = lambda *a: calls.append(1) or on_device(*a)  # type: ignore[attr-defined]
    obs = example_observations(engine.meta, engine.normalizer, 3)
    rngs = lambda: [np.random.default_rng(10 + b) for b in range(3)]  # noqa: E731
    got = engine.sample(obs, 5, rngs())
    assert len(calls) == 5
    context = engine.encode(obs)
    plan = make_plan(engine.config.head, 5)
    shape = (engine.config.chunk, engine.spec.action_dim)
    want = run_plan(
        plan,
        lambda x, level: engine.runtime.denoise(context, x, level),
        request_noise(rngs(), shape),
        3,
        engine.action_bounds(),
    )
    assert isinstance(got, np.ndarray)
    np.testing.assert_array_equal(got, want)


@NO_CUDA
def test_serving_on_cuda_without_one_is_refused_with_what_to_do(tiny_model: Path) -> None:
    with pytest.raises(CheckpointError, match=r"--device cuda: no CUDA device .*--device cpu"):
        load_models(ServerConfig(model=tiny_model, device="cuda"))
    with pytest.raises(ValueError, match="device"):
        ServerConfig(model=tiny_model, device="gpu")
    proc = subprocess.run(
        [sys.executable, "-m", "xil_cli", "serve", "--model", str(tiny_model), "--port", "0",
         "--device", "cuda:0"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "no CUDA device is available" in proc.stderr


def test_onnx_on_cuda_needs_the_cuda_provider(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="onnxruntime-gpu"):
        providers("cuda", ["CPUExecutionProvider"], tmp_path)
    chosen = providers("cuda:1", [CUDA_PROVIDER, "CPUExecutionProvider"], tmp_path)
    assert chosen == [(CUDA_PROVIDER, {"device_id": 1}), "CPUExecutionProvider"]
    assert providers("cpu", [CUDA_PROVIDER, "CPUExecutionProvider"], tmp_path) == [
        "CPUExecutionProvider"
    ]


def test_compile_is_for_the_torch_runtime(tmp_path: Path, tiny_model: Path) -> None:
    with pytest.raises(ValueError, match="compile applies to the torch runtime"):
        ServerConfig(model=tiny_model, runtime="onnx", compile="default")
    from xil_server.export.onnx import export_model

    export = export_model(tiny_model, tmp_path / "onnx").out
    with pytest.raises(CheckpointError, match="drop --compile"):
        load_engine(export, compile="reduce-overhead")


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    return write_demos(tmp_path / "demos.hdf5")


def write_demos(file: Path) -> Path:
    """Two demos of one 3-d state observation and 7-d actions (the HDF5 layout training reads)."""
    return write_state_demos(file, demos=2, steps=12, obs_dim=3)


def train_config(data: Path) -> TrainConfig:
    policy = {"dim": 32, "obs_history": 2, "chunk": 4,
              "encoders": [{"type": "state", "keys": ["x"], "hidden_dim": 32}],
              "backbone": {"type": "transformer", "n_heads": 2},
              "architecture": {"type": "decoder_only", "n_layers": 1}, "head": {"type": "beso"}}  # fmt: skip
    return TrainConfig.model_validate(
        {"name": "t", "data": str(data), "steps": 2, "batch_size": 4, "policy": policy}
    )


def test_the_trainer_computes_its_loss_on_its_device(tmp_path: Path, demo_file: Path) -> None:
    """Model, batch and every tensor the loss makes (noise levels, noise) on the trainer's
    device: on meta, a single tensor left on the host would fail the loss."""
    trainer = Trainer(train_config(demo_file), tmp_path / "run", device="meta")
    assert {p.device.type for p in trainer.policy.parameters()} == {"meta"}
    assert {p.device.type for p in trainer.ema.model.parameters()} == {"meta"}
    loss = trainer.loss(np.arange(4))
    assert loss.device.type == "meta" and loss.shape == ()


@NO_CUDA
def test_training_on_cuda_without_one_is_refused(tmp_path: Path, demo_file: Path) -> None:
    with pytest.raises(CheckpointError, match=r"run: --device cuda: no CUDA device"):
        Trainer(train_config(demo_file), tmp_path / "run", device="cuda")
