"""benchmarks.fleet on tiny counts: a paced robot keeps its schedule and counts the steps whose
reply came after the next request was due, a saturated one sends back to back, and every
``*_ratio`` of the result equals its recomputation from the figures beside it (also on a real
run of the four targets, where openpi's packages are installed: the bench extra)."""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np
import pytest

from benchmarks import fleet
from tests.conftest import SHIPPED_MODEL

FRAMES = [{"x": np.zeros(3, np.float32)}]


def slow_step(delay_s: float, log: list[int] | None = None) -> fleet.Step:
    def step(frame: Mapping[str, np.ndarray], seed: int) -> object:
        if log is not None:
            log.append(seed)
        time.sleep(delay_s)
        return None

    return step


def plan(period_s: float | None, window_s: float = 0.4) -> fleet.Plan:
    return fleet.Plan(time.monotonic(), warmup_s=0.05, window_s=window_s, period_s=period_s)


def test_a_paced_robot_keeps_its_schedule_when_the_server_keeps_up() -> None:
    stats = fleet.drive(slow_step(0.002), FRAMES, plan(period_s=0.05))
    assert stats.late <= 1 and not stats.errors  # (1: a busy machine's one slow wake-up)
    assert 6 <= stats.chunks <= 9, stats.chunks  # 0.4 s at 20 Hz: 8
    assert len(stats.round_trips_ms) == stats.chunks


def test_a_paced_robot_counts_late_steps_and_sends_on_arrival() -> None:
    stats = fleet.drive(slow_step(0.04), FRAMES, plan(period_s=0.01))
    assert stats.chunks >= 5 and stats.late == stats.chunks  # every reply after the next due
    assert stats.chunks <= 11  # back to back at 40 ms, never faster: no catching up


def test_a_saturated_robot_sends_back_to_back_with_its_own_seeds() -> None:
    log: list[int] = []
    stats = fleet.drive(slow_step(0.01, log), FRAMES, plan(period_s=None), offset=3)
    assert stats.late == 0 and 10 <= stats.chunks <= 41, stats.chunks  # ~ 0.4 s / 10 ms
    assert log[:3] == [3_000_000, 3_000_001, 3_000_002]


def test_a_failed_request_ends_the_robot_and_is_counted() -> None:
    def fail(frame: Mapping[str, np.ndarray], seed: int) -> object:
        raise ConnectionError("gone")

    stats = fleet.drive(fail, FRAMES, plan(period_s=None))
    assert stats.errors == ["ConnectionError: gone"] and stats.chunks == 0


def check_result(result: Mapping[str, object], robots: tuple[int, ...]) -> None:
    """Every figure is there, and every ratio is its recomputation from them."""
    ratios = [k for k in result if "ratio" in k]
    for n in robots:
        for mode in fleet.MODES:
            for target in fleet.TARGETS:
                key = f"robots{n}_{mode}_{target}"
                for metric in ("actions_per_s", "p50_ms", "p99_ms"):
                    assert isinstance(result[f"{key}_{metric}"], float), f"{key}_{metric}"
                assert (f"{key}_late_fraction" in result) == (mode == "paced"), key
                assert (f"{key}_mean_batch" in result) == (target != fleet.BASELINE), key
                assert result[f"{key}_server_cores"] >= 0, key  # type: ignore[operator]
                if target == fleet.BASELINE:
                    continue
                for metric in ("actions_per_s", "p99_ms"):
                    name = f"{key}_over_openpi_{metric.removesuffix('_ms')}_ratio"
                    mine = result[f"{key}_{metric}"]
                    theirs = result[f"robots{n}_{mode}_openpi_{metric}"]
                    assert result[name] == round(mine / theirs, 3), name  # type: ignore[operator]
                    ratios.remove(name)
    assert not ratios, f"ratios without a recomputation here: {ratios}"


def test_summary_figures_and_ratios() -> None:
    tallies: dict[fleet.Key, fleet.Tally] = {}
    zero = [{"batch_sum": 0.0, "batch_count": 0.0, "stream_responses": 0.0}] * 2
    for t, target in enumerate(fleet.TARGETS):
        for n in (1, 2):
            for mode in fleet.MODES:
                tally = tallies[(target, n, mode)] = fleet.Tally()
                for _ in range(2):  # two rounds
                    runs = [
                        fleet.RobotStats([5.0 + t + r, 7.0 * (t + 1)], chunks=2 + t + r, late=r)
                        for r in range(n)
                    ]
                    counts = [
                        {"batch_sum": 3.0 * n, "batch_count": 2.0, "stream_responses": 3.0},
                        {"batch_sum": 0.0, "batch_count": 0.0, "stream_responses": 1.0},
                    ]
                    tally.add(fleet.Window(runs, 0.5, 0.4, 0.1 * n), zero, counts)
    result = fleet.summarize(tallies, execute=2)
    check_result(result, (1, 2))
    # openpi, 2 robots: chunks (2 + 3) per round, 2 rounds, 2 actions each, over 2 x 0.5 s
    assert result["robots2_saturated_openpi_actions_per_s"] == 20.0
    assert result["robots2_paced_openpi_late_fraction"] == round(2 / 10, 4)
    assert result["robots2_paced_xil_stream_mean_batch"] == 3.0  # (2 x 6) / (2 x 2)
    assert result["robots2_paced_xil_stream_server_cores"] == 0.8
    assert result["robots2_paced_xil_stream_client_cores"] == 0.4
    assert result["robots1_saturated_xil_replicas_busier_replica_share"] == 0.75
    assert result["errors"] == 0


def test_a_real_run_of_the_four_targets() -> None:
    pytest.importorskip("openpi_client", reason="the bench extra: pip install -e '.[bench]'")
    pytest.importorskip("openpi_server", reason="the bench extra: pip install -e '.[bench]'")
    result = fleet.run(
        SHIPPED_MODEL, robots=(2,), rounds=1, window_s=0.4, warmup_s=0.1, processes=2, record=False
    )
    assert result["errors"] == 0, result["first_errors"]
    assert result["observations"] == "example" and result["control_rate_hz"] == 20.0
    check_result(result, (2,))
    for target in fleet.TARGETS:  # paced at 20 Hz, 2 robots: at most 40 actions/s
        assert 0 < result[f"robots2_paced_{target}_actions_per_s"] <= 45.0, target  # type: ignore[operator]
    share = result["robots2_saturated_xil_replicas_busier_replica_share"]
    assert 0.5 <= share <= 1.0  # type: ignore[operator]
