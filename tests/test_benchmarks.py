"""Benchmark method: candidates are measured interleaved, so a slow spell of the machine hits
them alike (benchmarks.runtimes alternates which runtime goes first; benchmarks.batching
alternates on/off windows with both servers up), and results land in results/benchmarks/."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import batching, runtimes
from benchmarks.common import write_result
from xil_server.export.onnx import export_model
from xil_server.runtime.engine import PolicyEngine, load_engine


class Logged:
    """A real engine whose predict calls are logged under ``name`` in ``log``."""

    def __init__(self, engine: PolicyEngine, name: str, log: list[str]) -> None:
        self.engine, self.name, self.log = engine, name, log

    def __getattr__(self, attr: str) -> Any:
        return getattr(self.engine, attr)

    def predict(self, *args: Any, **kwargs: Any) -> Any:
        self.log.append(self.name)
        return self.engine.predict(*args, **kwargs)


def test_runtimes_alternate_which_goes_first(tiny_model: Path, tmp_path: Path) -> None:
    onnx = load_engine(export_model(tiny_model, tmp_path / "onnx").out, threads=1)
    log: list[str] = []
    engines = {
        "torch": Logged(load_engine(tiny_model), "torch", log),
        "onnx": Logged(onnx, "onnx", log),
    }
    times = runtimes.time_pair(engines, batch=1, seconds=0.0, min_runs=4)  # type: ignore[arg-type]
    rounds = [tuple(log[i : i + 2]) for i in range(2, len(log), 2)]  # after the warm-up pair
    assert rounds == [("torch", "onnx"), ("onnx", "torch")] * 2
    assert len(times["torch"]) == len(times["onnx"]) == 4


def test_batching_interleaves_windows_with_both_servers_up(tiny_model: Path) -> None:
    r = batching.run(tiny_model, clients=3, windows=6, window_s=0.3, threads=1, steps=[1, 3])
    for mode in batching.MODES:
        assert r[mode]["requests"] > 0 and r[mode]["errors"] == 0, mode
        assert 0.6 <= r[mode]["seconds"] < 1.5, mode  # two windows of 0.3 s each, + drain
        assert {"steps1_p50", "steps3_p99"} <= set(r[mode]), mode  # per step count
        assert np.isclose(
            r[mode]["throughput_rps"], r[mode]["requests"] / r[mode]["seconds"], rtol=1e-2
        )


def test_write_result_records_machine_date_and_commit(tmp_path: Path) -> None:
    path = write_result("example", {"x_ratio": 1.5}, out_dir=tmp_path)
    record = json.loads(path.read_text())
    assert path == tmp_path / "example.json" and record["x_ratio"] == 1.5
    assert record["benchmark"] == "example" and len(record["commit"].split("-")[0]) == 40
    assert {"host", "cpu_count"} <= set(record["machine"]) and record["date"].startswith("20")


def test_peers_alternate_and_compare_with_the_peer() -> None:
    """benchmarks.peers: every candidate's actions are compared with the peer's for seed 0,
    then the calls alternate round by round, who goes first flipping."""
    from benchmarks import peers
    from benchmarks.doors import Call

    log: list[str] = []

    def call(name: str, offset: float) -> Call:
        def answer(seed: int) -> np.ndarray:
            log.append(name)
            return np.full((2, 3), seed + offset)

        return answer

    calls = {"openpi": call("openpi", 0.0), "xil": call("xil", 0.5)}
    result = peers.compare(calls, requests=2, warmup=1)
    assert result["xil_max_abs_diff_vs_openpi"] == 0.5
    # the comparison, then warm-up and 2 measured rounds, alternating
    assert log == ["openpi", "xil", "openpi", "xil", "xil", "openpi", "openpi", "xil"]
    assert result["xil_over_openpi_p50_ratio"] == round(
        float(result["xil_p50_ms"]) / float(result["openpi_p50_ms"]),  # type: ignore[arg-type]
        3,
    )
