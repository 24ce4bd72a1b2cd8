"""``xil realtime-study``: cells run real Lift episodes of the shipped model on the real
server, are stored per cell and resumed (a rerun with more episodes runs only the missing
seeds), and the table, JSON and PNG plots are written from the stored rows."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import SHIPPED_MODEL
from xil_cli.realtime_study import StudyConfig, cell_stats, run_study
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.service import PolicyServer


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
    recomputed = cell_stats(cell)  # the table's row is the stored rows' statistics (NaN-safe)
    assert json.dumps({k: row[k] for k in recomputed}) == json.dumps(recomputed)
    assert row["episodes"] == 2 and row["mean_idle_steps"] == 2

    md = out.with_suffix(".md").read_text()
    assert "| sync | 100 | 0 % (0/2) |" in md and "2 episodes per cell" in md
    assert len(json.loads(out.with_suffix(".json").read_text())["cells"]) == 2
    for name in ("success", "completion", "smoothness"):
        assert (tmp_path / f"realtime_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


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
