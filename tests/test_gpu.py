"""The GPU path on a CUDA machine (``pytest -m gpu``, scripts/gpu_check.sh); skipped here.

What runs on CUDA is the code the CPU tests cover (tests/test_device.py); these check what
only a GPU shows: actions on cuda match cpu's for the same seed, compiled and CUDA-graph
denoisers match eager, a step-level batching flight matches predict, onnxruntime's CUDA
provider matches, training runs on the device."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import SPEC, observation
from xil_server.runtime.engine import example_observations, load_engine

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(
        not torch.cuda.is_available(), reason="needs a CUDA GPU (run scripts/gpu_check.sh there)"
    ),
]
ATOL = 1e-4  # float32 kernels differ between devices; the export's parity tolerance


def predict(engine, seed: int = 3, steps: int = 4) -> np.ndarray:
    batch = {k: np.stack([v, v + 0.1]) for k, v in observation(SPEC, (2,)).items()}
    rngs = [np.random.default_rng(seed + b) for b in range(2)]
    return engine.predict(batch, steps, rngs).actions


def test_cuda_actions_match_cpu_for_the_same_seed(tiny_model: Path) -> None:
    engine = load_engine(tiny_model, device="cuda")
    assert next(engine.runtime.policy.parameters()).is_cuda  # type: ignore[attr-defined]
    np.testing.assert_allclose(predict(engine), predict(load_engine(tiny_model)), atol=ATOL)
    np.testing.assert_array_equal(predict(engine), predict(engine))  # seeded: repeatable


@pytest.mark.parametrize("mode", ["default", "reduce-overhead"])
def test_compiled_denoisers_match_eager(tiny_model: Path, mode: str) -> None:
    eager = predict(load_engine(tiny_model, device="cuda"))
    compiled = load_engine(tiny_model, device="cuda", compile=mode)
    for _ in range(3):  # CUDA graphs are recorded on a later call: check the replays too
        np.testing.assert_allclose(predict(compiled), eager, atol=ATOL)


def test_step_batching_flight_on_cuda_matches_predict(tiny_model: Path) -> None:
    """Step-level batching on CUDA: the context stays on the device (joined and sliced there),
    x is stepped on the host; rows boarding at different steps match predict alone."""
    engine = load_engine(tiny_model, device="cuda")
    windows = [{k: v[None] for k, v in observation(SPEC, (2,), seed=s).items()} for s in (0, 1)]
    flight = engine.advance(engine.board(windows[0], [5], [np.random.default_rng(0)], [0]))
    flight = flight.join(engine.board(windows[1], [2], [np.random.default_rng(1)], [1]))
    assert flight.context.is_cuda
    landed: dict[int, np.ndarray] = {}
    while flight is not None:
        out, flight = engine.advance(flight).landed()
        landed.update(out)
    for k, steps in ((0, 5), (1, 2)):
        alone = engine.predict(windows[k], steps, [np.random.default_rng(k)]).actions[0]
        np.testing.assert_allclose(engine.finish(landed[k][None])[0], alone, atol=ATOL)


def test_onnxruntime_cuda_provider_matches_torch(tiny_model: Path, tmp_path: Path) -> None:
    ort = pytest.importorskip("onnxruntime")
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        pytest.skip("onnxruntime without CUDAExecutionProvider (pip install onnxruntime-gpu)")
    from xil_server.export.onnx import export_model

    export = export_model(tiny_model, tmp_path / "onnx").out
    engine = load_engine(export, device="cuda")
    providers = engine.runtime.sessions["denoise.onnx"].get_providers()  # type: ignore[attr-defined]
    assert providers[0] == "CUDAExecutionProvider"
    np.testing.assert_allclose(predict(engine), predict(load_engine(tiny_model)), atol=ATOL)


def test_training_runs_on_cuda(tmp_path: Path) -> None:
    from tests.test_device import train_config, write_demos
    from training.trainer import Trainer

    trainer = Trainer(train_config(write_demos(tmp_path / "demos.hdf5")), tmp_path / "run",
                      device="cuda")  # fmt: skip
    assert next(trainer.policy.parameters()).is_cuda
    served = load_engine(trainer.fit(progress=False), device="cuda")
    obs = example_observations(served.meta, served.normalizer, 2)
    actions = served.predict(obs, 4, [np.random.default_rng(b) for b in range(2)]).actions
    assert np.isfinite(actions).all()
