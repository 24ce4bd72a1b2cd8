"""``xil serve --runtime onnx --export-cache DIR``: a torch checkpoint served through an
ONNX export made at load, parity-checked, written only under DIR and reused from there."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clients.client import PolicyClient
from tests.conftest import SPEC, observation, tiny_config, write_model
from xil_server.checkpoint import CheckpointError
from xil_server.export.onnx import DEFAULT_TOLERANCE
from xil_server.runtime.engine import load_engine
from xil_server.runtime.onnx_runtime import ENCODE_FILE
from xil_server.serving import runtimes
from xil_server.serving.config import ServerConfig, load_server_config
from xil_server.serving.process import spawn_server
from xil_server.serving.run import load_models
from xil_server.serving.runtimes import ExportSettings, export_path


def tree(path: Path) -> dict[str, int]:
    """Every file under ``path`` with its modification time (ns)."""
    return {str(p.relative_to(path)): p.stat().st_mtime_ns for p in path.rglob("*") if p.is_file()}


def onnx_config(model: Path, cache: Path) -> ServerConfig:
    return ServerConfig(model=model, runtime="onnx", export_cache=cache)


def test_a_torch_checkpoint_is_served_through_an_export_in_the_cache(
    tmp_path: Path, tiny_model: Path
) -> None:
    model = tmp_path / "tiny"
    shutil.copytree(tiny_model, model)
    before = tree(model)
    cache = tmp_path / "cache"
    engine = next(iter(load_models(onnx_config(model, cache)).values()))
    assert engine.runtime.name == "onnxruntime"
    assert tree(model) == before  # nothing written beside the checkpoint
    out = export_path(model, cache)
    assert [p.name for p in cache.iterdir()] == [out.name]
    assert (out / ENCODE_FILE).is_file()
    # The same observation and seed through torch and through the export.
    torch_engine = load_engine(model)
    batch = {k: v[None] for k, v in observation(SPEC, (2,)).items()}
    a = torch_engine.predict(batch, 3, [np.random.default_rng(5)]).actions
    b = engine.predict(batch, 3, [np.random.default_rng(5)]).actions
    assert np.max(np.abs(a - b)) <= DEFAULT_TOLERANCE
    # Loaded again: the cached export is reused (parity re-checked), not written again.
    written = tree(cache)
    load_models(onnx_config(model, cache))
    assert tree(cache) == written


def test_a_cached_export_that_fails_parity_is_made_again(tmp_path: Path, tiny_model: Path) -> None:
    cache = tmp_path / "cache"
    out = export_path(tiny_model, cache)
    # An export of another model (other weights) where this checkpoint's should be.
    other = write_model(tmp_path / "other", tiny_config(), seed=3)
    load_models(onnx_config(other, tmp_path / "other-cache"))
    shutil.copytree(export_path(other, tmp_path / "other-cache"), out)
    stale = tree(out)
    engine = next(iter(load_models(onnx_config(tiny_model, cache)).values()))
    assert tree(out) != stale  # made again
    batch = {k: v[None] for k, v in observation(SPEC, (2,)).items()}
    a = load_engine(tiny_model).predict(batch, 2, [np.random.default_rng(1)]).actions
    b = engine.predict(batch, 2, [np.random.default_rng(1)]).actions
    assert np.max(np.abs(a - b)) <= DEFAULT_TOLERANCE


def test_runtime_onnx_needs_an_export_cache_and_torch_needs_weights(
    tmp_path: Path, tiny_model: Path
) -> None:
    with pytest.raises(CheckpointError, match="--export-cache DIR"):
        load_models(ServerConfig(model=tiny_model, runtime="onnx"))
    cache = tmp_path / "cache"
    load_models(onnx_config(tiny_model, cache))
    export = export_path(tiny_model, cache)
    with pytest.raises(CheckpointError, match="--runtime torch needs a torch checkpoint"):
        load_models(ServerConfig(model=export, runtime="torch"))
    # An ONNX export under --runtime onnx is served as it is, nothing more written.
    written = tree(cache)
    engine = next(iter(load_models(ServerConfig(model=export, runtime="onnx")).values()))
    assert engine.runtime.name == "onnxruntime" and tree(cache) == written
    with pytest.raises(ValueError, match="export_cache is only used with runtime onnx"):
        ServerConfig(model=tiny_model, export_cache=cache)


def test_xil_serve_runtime_onnx(tmp_path: Path, tiny_model: Path) -> None:
    cache = tmp_path / "cache"
    args = ["--model", str(tiny_model), "--port", "0", "--runtime", "onnx"]
    proc, target = spawn_server([*args, "--export-cache", str(cache)], stdout=subprocess.PIPE)
    try:
        with PolicyClient(target, timeout_s=30) as client:
            assert client.info.runtime == "onnxruntime"
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
        assert (export_path(tiny_model, cache) / ENCODE_FILE).is_file()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    config = load_server_config(None, {"runtime": "onnx", "export_cache": str(cache)})
    assert config.runtime == "onnx" and config.export_cache == cache


def test_the_export_cache_key_covers_settings_and_library_versions(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An export made with other settings or by other torch/onnx/onnxruntime versions is a
    cache miss (a new directory), not reused. The versions are patched: one install is here."""
    cache = tmp_path / "cache"
    base = export_path(tiny_model, cache)
    assert export_path(tiny_model, cache, ExportSettings(tolerance=1e-3)) != base
    assert export_path(tiny_model, cache, ExportSettings(opset=18)) != base
    installed = runtimes.library_versions()
    assert set(installed) == {"torch", "onnx", "onnxruntime"}
    monkeypatch.setattr(runtimes, "library_versions", lambda: {**installed, "torch": "0.0"})
    assert export_path(tiny_model, cache) != base


def test_a_cache_hit_skips_the_export_but_checks_parity_again(
    tmp_path: Path, tiny_model: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cache = tmp_path / "cache"
    config = ServerConfig(model=tiny_model, runtime="onnx", export_cache=cache, export_opset=18)
    load_models(config)
    out = export_path(tiny_model, cache, ExportSettings(opset=18))
    assert json.loads((out / "config.json").read_text())["export"]["opset"] == 18
    written = tree(cache)
    with caplog.at_level(logging.INFO, logger="xil.serve"):
        load_models(config)
    assert tree(cache) == written
    assert any(f"cached export {out}: parity" in r.getMessage() for r in caplog.records)


def test_a_failed_parity_check_refuses_to_serve(tmp_path: Path, tiny_model: Path) -> None:
    """The tolerance set below what onnxruntime reproduces: no export is written and the
    server does not start; the refusal names the difference and the tolerance."""
    cache = tmp_path / "cache"
    config = ServerConfig(
        model=tiny_model, runtime="onnx", export_cache=cache, export_tolerance=1e-12
    )
    with pytest.raises(
        CheckpointError, match=r"max abs difference \S+ exceeds the tolerance 1e-12"
    ):
        load_models(config)
    assert not export_path(tiny_model, cache, ExportSettings(tolerance=1e-12)).exists()
    proc = subprocess.run(
        [sys.executable, "-m", "xil_cli", "serve", "--model", str(tiny_model), "--port", "0",
         "--runtime", "onnx", "--export-cache", str(cache), "--set", "export_tolerance=1e-12"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "exceeds the tolerance 1e-12" in proc.stderr
