"""ONNX export: parity for every registered combination, and serving an export in a process
where importing torch fails, through the real gRPC server."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest

from clients.client import PolicyClient, PolicyError
from tests.conftest import (
    ROOT,
    SPEC,
    VISION_SPEC,
    fake_data,
    instructions,
    observation,
    write_model,
)
from tests.test_policy_contract import COMBOS, ENCODER_CASE_NAMES, combo, encoder_config
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.checkpoint import CONFIG_FILE, load_checkpoint, read_json, save_checkpoint
from xil_server.config import NormalizationConfig, PolicyConfig
from xil_server.export.onnx import ExportError, export_model, parity
from xil_server.normalization import Normalizer
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.runtime.onnx_runtime import OnnxRuntime
from xil_server.serving.config import ServerConfig
from xil_server.serving.process import spawn_server
from xil_server.serving.server import PolicyServer

# Run in the server subprocess: any import of torch fails, as on a torch-free machine.
BLOCK_TORCH = """
import importlib.abc, sys
class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is not available in this process (test)")
sys.meta_path.insert(0, _NoTorch())
from xil_cli.main import main
sys.exit(main(sys.argv[1:]))
"""


def write_unsaturated_model(path: Path, cfg: PolicyConfig) -> Path:
    """A model whose sample stays inside the clip box, so parity is measured where the clip
    hides nothing: random weights with the output projection scaled to a tenth, and
    gaussian-normalized actions from normal training data (normalized range about +-2.5,
    which holds even RF's nearly-unchanged noise)."""
    cfg = cfg.model_copy(update={"normalization": NormalizationConfig(actions="gaussian")})
    ckpt = load_checkpoint(write_model(path, cfg))
    weights = {
        k: v * 0.1 if k.startswith("architecture.out.proj.") else v for k, v in ckpt.weights.items()
    }
    obs, actions = fake_data(SPEC, n=256)
    actions = np.random.default_rng(0).normal(size=actions.shape).astype(np.float32)
    normalizer = Normalizer.fit(obs, actions, cfg.normalization)
    return save_checkpoint(path, ckpt.meta, weights, normalizer)


@pytest.mark.parametrize(("backbone", "architecture", "head"), COMBOS)
def test_export_parity_for_every_combination(
    tmp_path: Path, backbone: str, architecture: str, head: str
) -> None:
    cfg = combo(backbone, architecture, head)
    model = write_unsaturated_model(tmp_path / "m", cfg)
    report = export_model(model, tmp_path / "onnx")
    exported = load_engine(tmp_path / "onnx")
    assert exported.runtime.name == "onnxruntime"
    edges = sorted({exported.steps.min, exported.steps.default, exported.steps.max})
    keys = {f"steps_{n}" for n in edges}  # 1, default, max
    checked = report.parity
    assert set(checked.actions) == set(checked.samples) == set(checked.saturated) == keys
    # Raw network outputs and the sample before the clip agree, not only the clipped actions,
    # and the clip cuts little: the comparison is not hidden behind saturated values.
    assert checked.denoise <= 1e-4 and max(checked.samples.values()) <= 1e-4
    assert max(checked.saturated.values()) < 0.05, checked.saturated
    torch_engine = load_engine(model)
    obs = observation(SPEC, (5, cfg.obs_history), seed=3)  # a batch size never exported
    for steps in edges:
        rngs = lambda: [np.random.default_rng(i) for i in range(5)]  # noqa: E731
        a, b = torch_engine.sample(obs, steps, rngs()), exported.sample(obs, steps, rngs())
        np.testing.assert_allclose(a, b, atol=1e-4)
        a, b = torch_engine.predict(obs, steps, rngs()), exported.predict(obs, steps, rngs())
        np.testing.assert_allclose(a.actions, b.actions, atol=1e-4)
    record = read_json(tmp_path / "onnx" / CONFIG_FILE)["export"]
    assert record["opset"] == 17 and record["tolerance"] == 1e-4
    assert record["sample_max_abs_diff"] == checked.samples
    assert record["saturated"] == checked.saturated


class OffWhereClipped:
    """An onnxruntime runtime whose outputs are off by one wherever they lie beyond 1.5:
    a BC model's sample is its output, so the final clip to about [-1, 1] hides it."""

    def __init__(self, runtime: OnnxRuntime) -> None:
        self.runtime, self.name = runtime, "onnxruntime"

    def encode(self, obs):  # type: ignore[no-untyped-def]
        return self.runtime.encode(obs)

    def denoise(self, context, x: np.ndarray, level: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
        out = self.runtime.denoise(context, x, level)
        return out + np.sign(out) * (np.abs(out) > 1.5)

    def embed_language(self, ids: np.ndarray) -> np.ndarray:
        return self.runtime.embed_language(ids)


def test_parity_sees_differences_behind_the_clip(tmp_path: Path) -> None:
    model = write_model(tmp_path / "m", combo("transformer", "decoder_only", "bc"))
    export_model(model, tmp_path / "onnx")
    torch_engine, onnx_engine = load_engine(model), load_engine(tmp_path / "onnx")
    broken = PolicyEngine(
        OffWhereClipped(onnx_engine.runtime), onnx_engine.meta, onnx_engine.normalizer
    )
    checked = parity(torch_engine, broken)
    assert checked.actions["steps_1"] <= 1e-5  # the clipped actions cannot tell
    assert checked.samples["steps_1"] > 0.9 and checked.denoise > 0.9
    assert checked.saturated["steps_1"] > 0.1  # this model saturates, so the test means something


@pytest.mark.parametrize("encoder", ENCODER_CASE_NAMES)
def test_export_parity_for_every_encoder(tmp_path: Path, encoder: str) -> None:
    cfg = encoder_config(encoder)
    model = write_model(tmp_path / "m", cfg, VISION_SPEC)
    report = export_model(model, tmp_path / "onnx")
    assert max(report.max_abs_diff.values()) <= 1e-4, report.max_abs_diff
    obs = observation(VISION_SPEC, (4, 2), seed=5)
    texts = instructions(cfg, 4)
    rngs = lambda: [np.random.default_rng(i) for i in range(4)]  # noqa: E731
    a = load_engine(model).predict(obs, 4, rngs(), texts)
    b = load_engine(tmp_path / "onnx").predict(obs, 4, rngs(), texts)
    np.testing.assert_allclose(a.actions, b.actions, atol=1e-4)


def test_export_refuses_above_tolerance_and_writes_nothing(tmp_path: Path) -> None:
    model = write_model(tmp_path / "m", combo(*COMBOS[0]))
    with pytest.raises(ExportError, match="exceeds the tolerance"):
        export_model(model, tmp_path / "onnx", tolerance=0.0)
    assert not (tmp_path / "onnx").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["m"]  # no temporary leftovers


# --------------------------------------------------------------------------- torch-free serving


@pytest.fixture(scope="module")
def exported(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "tiny-onnx"
    export_model(tiny_model, out)
    return out


def spawn_torch_free_server(model: Path, name: str) -> tuple[subprocess.Popen[bytes], str]:
    """``xil serve --model MODEL`` in a subprocess where importing torch fails."""
    return spawn_server(
        ["--model", str(model), "--port", "0", "--name", name],
        launcher=("-c", BLOCK_TORCH),
        timeout_s=60,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


@pytest.fixture(scope="module")
def torch_free_server(exported: Path) -> Iterator[str]:
    proc, target = spawn_torch_free_server(exported, "tiny")
    yield target
    proc.terminate()
    assert proc.wait(timeout=30) == 0


def test_the_blocker_really_blocks_torch() -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            BLOCK_TORCH.replace("from xil_cli.main import main", "import torch"),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0 and "torch is not available" in out.stderr


@pytest.fixture(scope="module")
def torch_server(tiny_model: Path) -> Iterator[str]:
    srv = PolicyServer({"tiny": load_engine(tiny_model)}, ServerConfig(port=0)).start()
    yield srv.target
    srv.stop()


def test_torch_free_info(torch_free_server: str, torch_server: str) -> None:
    with PolicyClient(torch_free_server) as onnx, PolicyClient(torch_server) as ref:
        a, b = onnx.info, ref.info
    assert a.runtime == "onnxruntime" and b.runtime == "torch"
    for field in ("observations", "action_dim", "chunk_length", "obs_history", "components"):
        assert getattr(a, field) == getattr(b, field), field
    steps = ("min_denoising_steps", "max_denoising_steps", "default_denoising_steps")
    assert [getattr(a, f) for f in steps] == [getattr(b, f) for f in steps]


@pytest.mark.parametrize("steps", [1, 4, 16])
def test_torch_free_predict_and_stream_match_torch(
    torch_free_server: str, torch_server: str, steps: int
) -> None:
    window = observation(SPEC, (2,), seed=1)
    frames = [observation(SPEC, seed=i) for i in range(3)]
    results = []
    for target in (torch_free_server, torch_server):
        with PolicyClient(target) as client:
            chunk = client.predict(window, steps=steps, seed=9).actions
            with client.session(steps=steps, seed=4) as session:
                streamed = [session.step(f).actions for f in frames]  # type: ignore[union-attr]
        results.append((chunk, streamed))
    (onnx_chunk, onnx_stream), (torch_chunk, torch_stream) = results
    np.testing.assert_allclose(onnx_chunk, torch_chunk, atol=1e-4)
    for a, b in zip(onnx_stream, torch_stream, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-4)


def _refusals(target: str) -> list[tuple[grpc.StatusCode, str]]:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(target))
    good = tensors.encode_map(observation(SPEC, (2,)))
    bad_shape = dict(good, eef_pos=tensors.encode(np.zeros((2, 4), np.float32)))
    bad_bytes = dict(good, gripper=pb.Tensor(dtype="float32", shape=[2, 2], data=b"\0"))
    requests = [
        pb.PredictRequest(observations=bad_shape),
        pb.PredictRequest(observations=bad_bytes),
        pb.PredictRequest(observations=good, options=pb.RequestOptions(denoising_steps=0)),
        pb.PredictRequest(observations=good, options=pb.RequestOptions(denoising_steps=17)),
        pb.PredictRequest(observations=good, options=pb.RequestOptions(model="other")),
    ]
    out = []
    for request in requests:
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(request, timeout=10)
        out.append((info.value.code(), info.value.details()))
    return out


def test_torch_free_errors_are_the_same(torch_free_server: str, torch_server: str) -> None:
    assert _refusals(torch_free_server) == _refusals(torch_server)
    with PolicyClient(torch_free_server) as client, pytest.raises(PolicyError):
        client.predict(observation(SPEC, (2,)), steps=99)
