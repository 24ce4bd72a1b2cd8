"""``xil eval --realtime`` (clients.realtime): the simulated clock's arithmetic pinned against
hand-computed timelines on real robosuite Lift episodes served by the real server on loopback,
the aggregators and ensembling weights against their formulas, and every strategy running a
real episode of the shipped model.

The timeline tests use a BC head: deterministic, so the chunk a request got is the model's
chunk for the observation of the request's step, recomputed here with a stateless Predict from
the frames the environment returned. Latency is injected only (``latency="injected"``), so
every delay is exact."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.client import PolicyClient
from clients.realtime import RealtimeOptions
from clients.realtime.async_ import AsyncStrategy
from clients.realtime.base import (
    AGGREGATORS,
    STRATEGIES,
    LatencyModel,
    delay_steps,
    hold_action,
)
from clients.realtime.bid import closest
from clients.realtime.ensemble import ensemble_weights
from clients.realtime.loop import Clock, realtime_rows, realtime_summary, smoothness
from clients.realtime.rtc import RtcStrategy
from clients.realtime.strategies import STRATEGY_CLASSES
from clients.sim.env import EnvOptions, env_options_for
from clients.sim.evaluate import EvalConfig, RobosuiteSim, evaluate
from clients.sim.runner import Episode, RunOptions, run_episode
from tests.conftest import ROOT, SHIPPED_MODEL, tiny_config, write_model
from xil_server.config import ObservationSpec, PolicySpec, StateEncoderConfig
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

KEYS = ("robot0_eef_pos", "cube_pos")
SPEC = PolicySpec(
    observations=tuple(ObservationSpec(name=k, shape=(3,)) for k in KEYS),
    action_dim=7,
    task="Lift",
)  # control_rate_hz 20: a period of 50 ms
CHUNK = 4
PERIOD_MS = 50.0


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    root = tmp_path_factory.mktemp("models")
    encoders = [StateEncoderConfig(keys=KEYS, hidden_dim=32)]
    bc = write_model(
        root / "bc",
        tiny_config(obs_history=1, chunk=CHUNK, encoders=encoders, head={"type": "bc"}),
        SPEC,
    )
    beso = write_model(
        root / "beso", tiny_config(obs_history=1, chunk=CHUNK, encoders=encoders), SPEC
    )
    engines = {
        "bc": load_engine(Path(bc)),
        "beso": load_engine(Path(beso)),
        "shipped": load_engine(SHIPPED_MODEL),
    }
    srv = PolicyServer(engines, ServerConfig(port=0)).start()
    yield srv.target
    srv.stop()


class RecordingSim:
    """The real robosuite Lift simulator (``RobosuiteSim``), logging the frames it returns
    (the reset's, then one per step) and the actions it executes."""

    def __init__(self, horizon: int, options: EnvOptions) -> None:
        self.sim = RobosuiteSim("Lift", horizon, options)
        self.frames: list[dict[str, np.ndarray]] = []
        self.actions: list[np.ndarray] = []

    def make(self, task: str) -> Any:
        return self.sim.make(task)

    def reset(self, env: Any, episode: Episode) -> dict[str, np.ndarray]:
        self.frames.append(obs := self.sim.reset(env, episode))
        return obs

    def step(self, env: Any, action: np.ndarray) -> dict[str, np.ndarray]:
        self.actions.append(np.array(action))
        self.frames.append(obs := self.sim.step(env, action))
        return obs

    def success(self, env: Any) -> bool:
        return self.sim.success(env)

    def close(self, env: Any) -> None:
        self.sim.close(env)


def _episode(
    target: str,
    model: str,
    horizon: int,
    realtime: RealtimeOptions | None,
    execute: int | None = None,
) -> tuple[dict[str, Any], RecordingSim, PolicyClient]:
    client = PolicyClient(target, model=model)
    options = env_options_for(list(client.info.observations))
    sim = RecordingSim(horizon, options)
    env = sim.make("Lift")
    try:
        result = run_episode(
            client,
            sim,
            env,
            Episode(seed=100_000, horizon=horizon),
            RunOptions(server=target, model=model, realtime=realtime, execute=execute),
        )
    finally:
        sim.close(env)
    return result, sim, client


def _chunk(client: PolicyClient, sim: RecordingSim, step: int) -> np.ndarray:
    """The (CHUNK, 7) BC chunk for the observation of ``step``."""
    return client.predict({k: sim.frames[step][k] for k in KEYS}).actions.astype(np.float64)


def _injected(ms: float | str, strategy: str, **kw: Any) -> RealtimeOptions:
    return RealtimeOptions(strategy=strategy, inject_latency_ms=str(ms), latency="injected", **kw)


def _assert_rows(actual: list[np.ndarray], expected: list[np.ndarray]) -> None:
    np.testing.assert_allclose(np.stack(actual), np.stack(expected), rtol=0, atol=1e-6)


def test_delay_is_ceil_of_latency_over_period() -> None:
    assert [delay_steps(ms, 0.05) for ms in (0, 0.001, 50, 50.01, 120, 150, 200)] == [
        0, 1, 1, 2, 3, 3, 4,
    ]  # fmt: skip


def test_sync_idles_ceil_latency_steps_per_chunk(target: str) -> None:
    """120 ms at 50 ms a period: d = 3. Request at 0, holds at 0-2, chunk 0 at 3-6; the queue
    is dry at 7: request, holds 7-9, chunk 1 (from the observation of step 7) at 10-13."""
    result, sim, client = _episode(target, "bc", 14, _injected(120, "sync"))
    c0, c7 = _chunk(client, sim, 0), _chunk(client, sim, 7)
    assert (result["length"], result["idle_steps"], result["requests"]) == (14, 6, 2)
    assert result["mean_delay_steps"] == 3 and math.isclose(result["time_s"], 14 * 0.05)
    opening = hold_action(None, 7)  # nothing commanded yet: gripper 0, no motion
    after = hold_action(c0[-1].astype(np.float32), 7)  # the last gripper command kept
    assert after[-1] == np.float32(c0[-1, -1]) and not after[:-1].any()
    _assert_rows(sim.actions, [opening] * 3 + list(c0) + [after] * 3 + list(c7))
    # Smoothness from the first motion on: the holds between chunks count, the first three not.
    expected = smoothness(list(c0) + [after] * 3 + list(c7), 0.05)
    assert {k: result[k] for k in expected} == pytest.approx(expected, rel=1e-6)


def test_async_splices_at_the_delay_and_idles_when_dry(target: str) -> None:
    """Threshold 0.5 of 4 = 2, latest aggregator, d = 3 (hand-computed timeline):
    step 0: queue 0 -> request (arrives 3), holds 0-2; 3-4: chunk 0 [0, 1];
    step 5: queue 2 -> request with obs 5 (arrives 8, 2 motion actions later), 5-6: chunk 0
    [2, 3]; step 7: dry, hold; step 8: chunk 1 from index 2 (it was planned before chunk 0's
    last two actions), and queue 2 -> request with obs 8 (arrives 11); 8-9: chunk 1 [2, 3];
    10: hold; 11: chunk 2 [2]."""
    result, sim, client = _episode(target, "bc", 12, _injected(120, "async", aggregator="latest"))
    c0, c5, c8 = (_chunk(client, sim, s) for s in (0, 5, 8))
    assert (result["idle_steps"], result["requests"]) == (5, 4)  # the 4th at 11
    hold = [hold_action(None, 7)] * 3
    _assert_rows(
        sim.actions,
        hold
        + list(c0)
        + [hold_action(c0[-1].astype(np.float32), 7)]
        + list(c5[2:])
        + [hold_action(c5[-1].astype(np.float32), 7)]
        + [c8[2]],
    )


def test_ensemble_averages_arrived_predictions_with_act_weights(target: str) -> None:
    """A request every step, 100 ms (d = 2), m = 0.5: holds at 0-1; at step 2 only chunk 0
    has arrived (index 0); at step 3 chunk 0 (index 1) and chunk 1 (requested at 1, one
    motion action since: index 1), weighted 1 : e^-0.5, oldest first (ACT); at step 4 chunks
    0, 1 and 2 (requested at 2, before the motions of steps 2 and 3: index 2)."""
    result, sim, client = _episode(target, "bc", 5, _injected(100, "ensemble", ensemble_m=0.5))
    c0, c1, c2 = (_chunk(client, sim, s) for s in (0, 1, 2))
    w = np.exp(-0.5)
    assert (result["idle_steps"], result["requests"]) == (2, 5)
    _assert_rows(sim.actions[2:3], [c0[0]])
    _assert_rows(sim.actions[3:4], [(c0[1] + w * c1[1]) / (1 + w)])
    _assert_rows(sim.actions[4:5], [(c0[2] + w * c1[2] + w * w * c2[2]) / (1 + w + w * w)])


def test_sync_without_latency_is_the_synchronous_runner(target: str) -> None:
    """At 0 ms (injected only) every chunk is there on the step that asked for it: the
    realtime loop executes exactly the actions of today's runner, to success."""
    plain, plain_sim, _ = _episode(target, "shipped", 60, None)
    timed, timed_sim, _ = _episode(target, "shipped", 60, _injected(0, "sync"))
    assert plain["success"] and timed["success"]
    assert timed["length"] == plain["length"] and timed["idle_steps"] == 0
    _assert_rows(timed_sim.actions, plain_sim.actions)


def test_bid_keeps_the_sample_closest_to_the_queue(target: str) -> None:
    """bid, 3 samples, d = 1 (50 ms), threshold 2 of 4. Step 0: request 0 (empty queue),
    hold; step 1: its first sample (no queue to match) from index 0, at steps 1-3; step 3:
    queue 2 -> request 1 with obs 3; step 4: one motion action since, so the sample whose
    index 1 is nearest the queued action (chunk 0's index 3) replaces the queue from index 1
    (steps 4-5). Samples are the seeded Predict chunks of the request's observation, the
    seeds drawn from the episode's seed and the request's number."""
    result, sim, client = _episode(target, "beso", 6, _injected(50, "bid", bid_samples=3))

    def samples(step: int, k: int) -> list[np.ndarray]:
        obs = {key: sim.frames[step][key] for key in KEYS}
        seeds = np.random.SeedSequence([100_000, k]).generate_state(3, np.uint64)
        return [client.predict(obs, seed=int(s)).actions.astype(np.float64) for s in seeds]

    first, second = samples(0, 0), samples(3, 1)
    costs = [float(((c[1] - first[0][3]) ** 2).sum()) for c in second]
    best = int(np.argmin(costs))
    assert len(set(costs)) == 3  # the samples differ, so the choice means something
    assert closest(second, 1, [first[0][3]]) == best
    assert (result["idle_steps"], result["requests"]) == (1, 3)  # the third at step 5
    _assert_rows(sim.actions[1:], [*first[0][:3], *second[best][1:3]])


@pytest.mark.parametrize("strategy", sorted(STRATEGY_CLASSES))
def test_every_strategy_runs_a_real_lift_episode(target: str, strategy: str) -> None:
    """The shipped model over the real server, 100 ms injected (2 periods), 24 steps: every
    registered strategy, so a new one cannot be missed (``STRATEGIES``, what the options and
    the CLI accept, names the same ones)."""
    assert set(STRATEGY_CLASSES) == set(STRATEGIES)
    report = evaluate(
        EvalConfig(
            server=target,
            model="shipped",
            episodes=1,
            horizon=24,
            realtime=_injected(100, strategy, bid_samples=2),
        ),
        progress=False,
    )
    (episode,) = report["per_episode"]
    assert episode["length"] == 24 and math.isclose(episode["time_s"], 1.2)
    assert episode["idle_steps"] >= 2  # the first chunk takes two periods to come
    assert report["realtime"]["mean_delay_steps"] == 2
    assert report["config"]["realtime"]["strategy"] == strategy
    assert "effective_latencies_ms" not in episode  # per-request lists stay in the summary


def test_rtc_sends_the_queue_as_prefix_and_runs_a_real_episode(
    target: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """rtc with 100 ms (d = 2) on the shipped model (chunk 10, s = 5): each request after the
    first carries the queue (the previous chunk's 5 unexecuted actions), d = 2, s = 5, and the
    returned chunk's first d actions follow that prefix."""
    from clients.realtime.loop import EpisodeServer

    calls: list[tuple[Any, np.ndarray]] = []
    original = EpisodeServer.chunk

    def chunk(self: EpisodeServer, obs: dict[str, np.ndarray], prefix: Any = None) -> np.ndarray:
        actions = original(self, obs, prefix)
        calls.append((prefix, actions))
        return actions

    monkeypatch.setattr(EpisodeServer, "chunk", chunk)
    result, _, _ = _episode(target, "shipped", 30, _injected(100, "rtc", rtc_method="hard"))
    assert result["length"] == 30 and calls[0][0] is None
    for prefix, actions in calls[1:]:
        assert (prefix.delay, prefix.horizon, len(prefix.actions)) == (2, 5, 5)
        # hard inpainting pins the frozen rows up to float32 normalize/unnormalize
        np.testing.assert_allclose(actions[:2], prefix.actions[:2], atol=1e-5)
    assert result["idle_steps"] == 2  # only while the first chunk is on its way


def test_rtc_refuses_a_horizon_no_chunk_can_reach(
    target: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """s actions of a chunk must run before the next request: an s beyond the actions one
    chunk executes (the model's chunk, or --execute's) would never request."""
    from xil_cli.main import main

    argv = ["eval", "--server", target, "--model-name", "shipped", "--episodes", "1"]
    argv += ["--realtime", "--strategy", "rtc", "--rtc-horizon", "11", "--quiet"]
    assert main(argv) == 2  # the shipped model's chunk is 10
    assert "--rtc-horizon 11 exceeds the 10 actions each chunk executes" in capsys.readouterr().err
    RtcStrategy(_injected(0, "rtc", rtc_horizon=10), 10, 7)  # s = H: request once dry
    for horizon, chunk in ((11, 10), (5, 3)):
        with pytest.raises(
            ValueError, match=rf"--rtc-horizon {horizon} exceeds the {chunk} actions"
        ) as err:
            RtcStrategy(_injected(0, "rtc", rtc_horizon=horizon), chunk, 7)
        assert f"expected 0 (half the chunk) to {chunk}" in str(err.value)


@pytest.mark.parametrize(("ms", "execute"), [(250, None), (200, 3)])
def test_rtc_requests_once_dry_when_the_delay_exceeds_the_chunk(
    target: str, ms: float, execute: int | None
) -> None:
    """d = ceil(ms / 50) exceeds the E actions a chunk executes (the BC chunk of 4, or
    --execute 3): no count of executed actions reaches d, so rtc requests as soon as its
    queue is dry and nothing is in flight, and counts the request. Request at 0 (holds
    0..d-1), chunk 0 (E actions) at d..d+E-1; request at d+E with the queue dry and no prefix,
    holds for d more steps, then that chunk's E actions. Before, it never requested and the
    robot held its pose for the whole episode."""
    d, e = delay_steps(ms, 0.05), execute or CHUNK
    assert d > e
    result, sim, client = _episode(target, "bc", 2 * (d + e), _injected(ms, "rtc"), execute=execute)
    c0, c1 = _chunk(client, sim, 0)[:e], _chunk(client, sim, d + e)[:e]
    assert (result["requests"], result["idle_steps"]) == (2, 2 * d)
    assert result["delay_beyond_chunk_requests"] == 2
    summary = realtime_summary([result, result])
    assert summary["delay_beyond_chunk_requests"] == 4
    cfg = {"strategy": "rtc", "latency": "injected", "inject_latency_ms": str(ms)}
    rows = dict(realtime_rows({"realtime": summary, "config": {"realtime": cfg}}))
    assert rows["delay beyond chunk"].startswith("4 requests made once the queue was dry")
    after = hold_action(c0[-1].astype(np.float32), 7)
    _assert_rows(sim.actions, [hold_action(None, 7)] * d + list(c0) + [after] * d + list(c1))


def test_rtc_plans_with_past_delays_not_the_next_draw() -> None:
    """Under uniform latency the clock's expected delay is the largest delay of the last 5
    requests (before the first, the delay of the latency's mean, 250 ms: 5 periods), never
    the next request's own draw, which no strategy can know."""
    clock = Clock(_injected("uniform:0:500", "rtc"), 0.05, seed=3)
    rng = np.random.default_rng([0, 3])  # the clock's seeding: latency_seed, episode seed
    seen: list[float] = []
    differs = 0
    for _ in range(12):
        draw = float(rng.uniform(0, 500))
        estimate = delay_steps(max(seen[-5:]), 0.05) if seen else 5
        assert clock.expected_delay() == estimate
        differs += estimate != delay_steps(draw, 0.05)
        assert clock.record(0.0) == delay_steps(draw, 0.05)  # the request's own delay
        seen.append(draw)
    assert differs >= 3  # the future draw would have told rtc something else


def test_rtc_prefix_delay_is_the_estimate_of_past_delays(
    target: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Through the loop: each prefix's d is the estimate from the delays of the requests
    before it (capped by the prefix length), whatever the request's own draw turns out."""
    from clients.realtime.loop import EpisodeServer

    prefixes: list[Any] = []
    original = EpisodeServer.chunk

    def chunk(self: EpisodeServer, obs: dict[str, np.ndarray], prefix: Any = None) -> np.ndarray:
        prefixes.append(prefix)
        return original(self, obs, prefix)

    monkeypatch.setattr(EpisodeServer, "chunk", chunk)
    result, _, _ = _episode(target, "beso", 40, _injected("uniform:10:190", "rtc"))
    effective = result["effective_latencies_ms"]
    assert len(prefixes) == result["requests"] == len(effective)
    differs = 0
    for j, prefix in enumerate(prefixes):
        if prefix is None:  # a dry queue: nothing to continue
            continue
        estimate = delay_steps(max(effective[max(0, j - 5) : j]), 0.05) if j else 2
        rows = len(prefix.actions)
        assert prefix.delay == min(estimate, rows), j
        differs += min(delay_steps(effective[j], 0.05), rows) != prefix.delay
    assert differs > 0  # the request's own draw would have given another d


def test_aggregators_are_lerobots() -> None:
    old, new = np.array([1.0]), np.array([3.0])
    got = {name: float(f(old, new)[0]) for name, f in AGGREGATORS.items()}
    assert got == pytest.approx(
        {"latest": 3.0, "weighted": 2.4, "average": 2.0, "conservative": 1.6}
    )


def test_async_merge_aligns_the_chunk_with_the_queue() -> None:
    """Queue [q0, q1]; a chunk [n0..n3] with 2 motion actions since its request: n2, n3 are
    the steps of q0, q1 (merged 0.3 old + 0.7 new), nothing beyond."""
    strategy = AsyncStrategy(RealtimeOptions(strategy="async"), 4, 1)
    strategy.queue.extend([np.array([10.0]), np.array([20.0])])
    strategy.deliver([np.array([[0.0], [1.0], [2.0], [3.0]])], executed=2)
    assert [float(a[0]) for a in strategy.queue] == pytest.approx(
        [0.3 * 10 + 0.7 * 2, 0.3 * 20 + 0.7 * 3]
    )
    strategy.deliver([np.array([[0.0], [1.0], [2.0], [3.0]])], executed=0)
    assert [float(a[0]) for a in strategy.queue] == pytest.approx(
        [0.3 * 4.4 + 0.7 * 0, 0.3 * 8.1 + 0.7 * 1, 2, 3]
    )


def test_ensemble_weights_are_exponential_oldest_first() -> None:
    m = 0.3
    np.testing.assert_allclose(
        ensemble_weights(3, m), np.exp([0, -m, -2 * m]) / np.exp([0, -m, -2 * m]).sum()
    )
    np.testing.assert_allclose(ensemble_weights(4, 0.0), [0.25] * 4)


def test_latency_specs() -> None:
    assert LatencyModel.parse("150") == LatencyModel("fixed", 150.0)
    assert LatencyModel.parse("uniform:50:150") == LatencyModel("uniform", 50.0, 150.0)
    normal = LatencyModel.parse("normal:200:30")
    reference = np.random.default_rng([0, 7]).normal(200, 30, size=3)
    rng = np.random.default_rng([0, 7])
    np.testing.assert_allclose([normal.draw(rng) for _ in range(3)], reference)
    for bad in ("fast", "uniform:150:50", "normal:1", "-5", "gamma:1:2"):
        with pytest.raises(ValueError, match="injected latency"):
            LatencyModel.parse(bad)
    with pytest.raises(ValueError, match="strategy 'fastest' unknown; expected one of sync"):
        RealtimeOptions(strategy="fastest")


def test_smoothness_figures() -> None:
    """Arm dims only (the last, the gripper, is ignored): jumps |a_t - a_{t-1}| of 0, 5, 5
    (a 3-4-5 triangle); second differences (3, 4), (-6, -8) -> RMS sqrt(62.5) / p^2."""
    arm = [[0, 0], [0, 0], [3, 4], [0, 0]]
    actions = [np.array([*a, g]) for a, g in zip(arm, (1, -1, 1, -1), strict=True)]
    got = smoothness(actions, 0.05)
    assert got["jump_max"] == pytest.approx(5.0) and got["jump_mean"] == pytest.approx(10 / 3)
    assert got["jerk_rms"] == pytest.approx(math.sqrt((25 + 100) / 2) / 0.05**2)


def test_eval_cli_realtime_report(target: str, tmp_path: Path) -> None:
    from xil_cli.main import main

    report = tmp_path / "report.json"
    argv = ["eval", "--server", target, "--model-name", "shipped", "--episodes", "1"]
    argv += ["--horizon", "12", "--realtime", "--strategy", "async", "--latency", "injected"]
    argv += ["--inject-latency-ms", "uniform:60:140", "--report", str(report), "--quiet"]
    assert main(argv) == 0
    got = json.loads(report.read_text())
    assert got["config"]["realtime"]["inject_latency_ms"] == "uniform:60:140"
    assert got["per_episode"][0]["idle_steps"] >= 2  # at least 60 ms: 2 periods at the start
    assert main(["eval", "--server", target, "--strategy", "async"]) == 2  # needs --realtime


def test_realtime_package_imports_without_torch_or_robosuite() -> None:
    """The LIBERO venv has numpy + grpcio + the checkout only."""
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['robosuite'] = None\n"
        "import clients.realtime, clients.realtime.loop, clients.sim.runner\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
