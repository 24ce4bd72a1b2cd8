"""benchmarks.gpu, run on CPU (the same code a CUDA machine runs, scripts/gpu_check.sh): the
table it prints and writes holds, row by row, what its timings say."""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from benchmarks import gpu, runtimes
from tests.conftest import ROOT
from xil_server.runtime.engine import load_engine

# The paper's table (xLSTM decoder, batch 1, an NVIDIA GPU): ms per prediction by step count.
PAPER = {1: 4.9, 4: 14.6, 8: 27.4, 12: 40.4, 16: 53.4}
SLOWER_MS = 2.0  # what the stand-in for the compiled engine adds to every prediction


class Stand:
    """A real engine under a candidate's name, logging the step count of every prediction
    (and ``delay_ms`` slower), so that a row's ratio and its inverse differ."""

    def __init__(self, engine: Any, name: str, log: list[tuple[str, int]], delay_ms: float):
        self.engine, self.name, self.log, self.delay_ms = engine, name, log, delay_ms

    def __getattr__(self, attr: str) -> Any:
        return getattr(self.engine, attr)

    def predict(self, obs: Any, steps: Any, rngs: Any) -> Any:
        out = self.engine.predict(obs, steps, rngs)
        self.log.append((self.name, out.steps))
        time.sleep(self.delay_ms / 1e3)
        return out


def test_the_steps_table_holds_what_its_timings_say(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--compile`` on CPU: the candidates are eager and compiled (no CUDA graphs off CUDA);
    the compiled one is the eager engine made SLOWER_MS slower (compiling is
    tests/test_compile.py's; the table's arithmetic is this test's). Every timing
    ``time_pair`` hands back is kept, and the table is worked out again from them."""
    log: list[tuple[str, int]] = []
    modes: dict[str, str] = {}

    def stand_in(path: Path, device: str, threads: int, compile: str) -> Any:
        name = {"off": "eager", "default": "compiled"}[compile]
        modes[name] = compile
        engine = load_engine(path, device, threads=threads)
        return Stand(engine, name, log, SLOWER_MS if compile != "off" else 0.0)

    timed: list[tuple[int | None, dict[str, list[float]]]] = []

    def kept_time_pair(*args: Any) -> dict[str, list[float]]:
        times = runtimes.time_pair(*args)
        timed.append((args[-1], {name: list(t) for name, t in times.items()}))
        return times

    monkeypatch.setattr(gpu, "load_engine", stand_in)
    monkeypatch.setattr(gpu, "time_pair", kept_time_pair)
    steps = [1, 3, 4]  # 3: a count the paper's table has no figure for
    argv = ["--device", "cpu", "--compile", "--size", "tiny", "--seconds", "0"]
    before = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    result = gpu.main([*argv, "--min-runs", "3", "--steps", *map(str, steps), "--out-dir",
                       str(tmp_path)])  # fmt: skip
    after = datetime.datetime.now(datetime.timezone.utc)
    printed = capsys.readouterr().out.splitlines()

    assert modes == {"eager": "off", "compiled": "default"}
    assert [row_steps for row_steps, _ in timed] == steps  # one row per asked step count
    # every prediction of a row (warm-up included) ran the row's step count
    predictions = [s for s in steps for _ in range(2 * (1 + len(dict(timed)[s]["eager"])))]
    assert [s for _, s in log] == predictions

    written = json.loads((tmp_path / "gpu_cpu.json").read_text())
    expected: dict[str, Any] = {}
    for row_steps, times in timed:
        eager, compiled = (statistics.median(times[n]) for n in ("eager", "compiled"))
        assert min(times["compiled"]) >= SLOWER_MS  # the stand-in's column is its own
        runs = len(times["eager"])
        assert runs == len(times["compiled"]) and runs >= 3 and runs % 2 == 0
        expected[f"steps_{row_steps}_eager_p50_ms"] = round(eager, 3)
        expected[f"steps_{row_steps}_compiled_p50_ms"] = round(compiled, 3)
        expected[f"steps_{row_steps}_compiled_over_eager_ratio"] = round(compiled / eager, 3)
        expected[f"steps_{row_steps}_runs"] = runs
        if row_steps in PAPER:
            expected[f"steps_{row_steps}_paper_ms"] = PAPER[row_steps]
        # the printed row: step count, both p50s, the paper's figure or a dash
        paper = f"{PAPER[row_steps]:.1f}ms" if row_steps in PAPER else "-"
        assert [f"{row_steps}", f"{eager:.2f}ms", f"{compiled:.2f}ms", paper] in [
            line.split() for line in printed
        ]
    rows = {k: v for k, v in written.items() if k.startswith("steps_")}
    assert rows == expected  # nothing missing, nothing left from other step counts
    assert {k: v for k, v in result.items() if k.startswith("steps_")} == expected

    assert written["benchmark"] == "gpu_cpu" and written["candidates"] == ["eager", "compiled"]
    assert (written["device"], written["size"], written["batch"]) == ("cpu", "tiny", 1)
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    assert written["commit"] in (head, f"{head}-dirty")
    assert before <= datetime.datetime.fromisoformat(written["date"]) <= after
    assert written["machine"]["host"] == platform.node()
    assert written["machine"]["cpu_count"] == os.cpu_count()
    assert written["machine"]["python"] == platform.python_version()


def test_time_pair_runs_the_asked_step_count(tmp_path: Path) -> None:
    engine = load_engine(gpu.model(tmp_path / "m", "tiny"))
    used: list[Any] = []

    class Counted:
        def __getattr__(self, attr: str) -> Any:
            return getattr(engine, attr)

        def predict(self, obs: Any, steps: Any, rngs: Any) -> Any:
            used.append(engine.predict(obs, steps, rngs).steps)

    runtimes.time_pair({"a": Counted()}, 1, 0.0, min_runs=2, steps=12)  # type: ignore[dict-item]
    assert used == [12] * 3  # the warm-up and two rounds
