"""``xil realtime-study``: cells run real Lift episodes of the shipped model on the real
server, are stored per cell and resumed (a rerun with more episodes runs only the missing
seeds), and the table, JSON and PNG plots are written from the stored rows; a row's
statistics are pinned against hand-computed values (Wilson intervals from a table, means of
known numbers)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import SHIPPED_MODEL
from xil_cli.realtime_study import StudyConfig, cell_stats, notes, run_study
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer


@pytest.fixture(scope="module")
def target() -> Iterator[str]:
    srv = PolicyServer({"shipped": load_engine(SHIPPED_MODEL)}, ServerConfig(port=0)).start()
    yield srv.target
    srv.stop()


def test_study_writes_and_resumes(target: str, tmp_path: Path) -> None:
    out = tmp_path / "realtime"
    cfg = StudyConfig(
        out=out, strategies=("sync",), latencies_ms=(0, 100), episodes=1,
        horizon=12, server=target, command="xil realtime-study (test)",
    )  # fmt: skip
    run_study(cfg, progress=False)
    cell_file = cfg.cell_path("sync", 100)
    cell = json.loads(cell_file.read_text())
    assert [r["seed"] for r in cell["per_episode"]] == [100_000]
    cell["per_episode"][0]["marker"] = "kept"  # a rerun must not recompute stored episodes
    cell_file.write_text(json.dumps(cell))

    cfg.episodes = 2
    stats = run_study(cfg, progress=False)
    cell = json.loads(cell_file.read_text())
    assert [r["seed"] for r in cell["per_episode"]] == [100_000, 100_001]
    assert cell["per_episode"][0]["marker"] == "kept"
    # sync at 100 ms, 12 steps of chunks of 10: holds 0-1, chunk at 2-11: 2 idle steps
    assert [r["idle_steps"] for r in cell["per_episode"]] == [2, 2]
    row = next(s for s in stats if (s["strategy"], s["latency_ms"]) == ("sync", 100))
    # 0 of 2 (12 steps do not lift the cube): the Wilson 95 % interval of 0/2 is 0-65.76 %
    assert (row["episodes"], row["successes"], row["success_rate"]) == (2, 0, 0.0)
    assert row["success_ci95"] == pytest.approx([0.0, 0.6576280], abs=1e-6)
    assert math.isnan(row["mean_completion_s"]) and math.isnan(row["median_completion_s"])
    assert row["mean_idle_steps"] == 2 and row["requests"] == 2  # one chunk per episode

    md = out.with_suffix(".md").read_text()
    assert "| sync | 100 | 0 % (0/2) |" in md and "2 episodes per cell" in md
    assert len(json.loads(out.with_suffix(".json").read_text())["cells"]) == 2
    for name in ("success", "completion", "smoothness"):
        assert (tmp_path / f"realtime_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _row(
    success: bool, time_s: float, idle: int, jump_max: float, jump_mean: float
) -> dict[str, Any]:
    return {
        "success": success, "time_s": time_s, "idle_steps": idle, "requests": 3,
        "jump_max": jump_max, "jump_mean": jump_mean, "jerk_rms": 10.0 * idle,
    }  # fmt: skip


def test_cell_stats_against_hand_computed_values() -> None:
    """3 successes in 4: the Wilson 95 % interval of 3/4 is 30.06-95.44 % (z = 1.96, worked
    out by hand); completion time over the successes only (1.0, 2.0, 4.5 s: mean
    2.5, median 2.0); idle steps and smoothness over every episode; requests summed."""
    rows = [
        _row(True, 1.0, 1, 0.10, 0.02),
        _row(False, 10.0, 2, 0.50, 0.04),
        _row(True, 2.0, 3, 0.20, 0.06),
        _row(True, 4.5, 6, 0.30, 0.08),
    ]
    rows[1]["delay_beyond_chunk_requests"] = 2  # an rtc row; the others predate the counter
    stats = cell_stats({"strategy": "rtc", "latency_ms": 550, "per_episode": rows})
    assert {k: stats[k] for k in ("strategy", "latency_ms", "episodes", "successes")} == {
        "strategy": "rtc", "latency_ms": 550, "episodes": 4, "successes": 3,
    }  # fmt: skip
    assert stats["success_rate"] == 0.75
    assert stats["success_ci95"] == pytest.approx([0.3006361, 0.9544139], abs=1e-6)
    assert stats["mean_completion_s"] == pytest.approx(2.5)
    assert stats["median_completion_s"] == 2.0
    assert stats["mean_idle_steps"] == 3.0
    assert stats["jump_max"] == 0.5 and stats["jump_mean"] == pytest.approx(0.05)
    assert stats["jerk_rms"] == pytest.approx(30.0)
    assert (stats["requests"], stats["delay_beyond_chunk_requests"]) == (12, 2)
    assert notes([stats]) == [
        "Requests made with the expected delay beyond the chunk (no count of executed actions "
        "reaches it, so rtc requested once the queue was dry): rtc at 550 ms: 2 of 12."
    ]
    # All successes: the interval of 2/2 is 34.24-100 %; an even count's median is a midpoint.
    both = cell_stats({"strategy": "sync", "latency_ms": 0, "per_episode": [rows[0], rows[3]]})
    assert both["success_ci95"] == pytest.approx([0.3423720, 1.0], abs=1e-6)
    assert both["median_completion_s"] == pytest.approx(2.75)
    assert both["delay_beyond_chunk_requests"] == 0 and notes([both]) == []


def test_strategy_settings_reach_the_cells_and_a_changed_one_is_not_topped_up(
    target: str, tmp_path: Path
) -> None:
    out = tmp_path / "rtc"
    cfg = StudyConfig(
        out=out, strategies=("rtc", "sync"), latencies_ms=(100,), episodes=1, horizon=12,
        server=target, rtc_horizon=3, rtc_method="hard", command="xil realtime-study (test)",
    )  # fmt: skip
    run_study(cfg, progress=False)
    rtc = json.loads(cfg.cell_path("rtc", 100).read_text())["realtime"]
    assert (rtc["rtc_horizon"], rtc["rtc_method"]) == (3, "hard")
    # sync's cell does not depend on rtc's settings: stored with the defaults
    sync = json.loads(cfg.cell_path("sync", 100).read_text())["realtime"]
    assert (sync["rtc_horizon"], sync["rtc_method"]) == (0, "guided")
    assert "rtc s = 3 (never below the delay), hard" in out.with_suffix(".md").read_text()

    cfg.rtc_horizon, cfg.episodes = 0, 2
    with pytest.raises(
        ValueError, match=r"rtc_100ms.json was run with rtc_horizon 3, not rtc_horizon 0"
    ):
        run_study(cfg, progress=False)
    assert len(json.loads(cfg.cell_path("rtc", 100).read_text())["per_episode"]) == 1
