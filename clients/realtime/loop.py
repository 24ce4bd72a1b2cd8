"""One episode on a simulated clock (``xil eval --realtime``), and its report.

The environment advances one control period (1 / ``control_rate_hz`` of GetPolicyInfo) per
executed action and never waits for the server. The calls themselves are blocking, and the
simulation is still exact: a request made with the observation of step k takes latency L (the
measured round trip plus the injected latency, or the injected one alone), so its chunk
becomes available at step k + ceil(L / period); until then the robot executes its queue, or
holds its pose when the queue is dry (an idle step). Because the environment does not move
during the blocking call, issuing it at step k and delivering it later is the same as a call
that ran concurrently with the robot. Several requests can be in flight (ensembling asks every
step); each is delivered at its own step.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from clients.client import PolicyClient, Session
from clients.realtime.base import (
    LatencyModel,
    Now,
    RealtimeOptions,
    Strategy,
    delay_steps,
    hold_action,
)
from clients.realtime.rtc import BEYOND
from clients.realtime.strategies import make_strategy

if TYPE_CHECKING:  # the runner imports this module: no cycle at run time
    from clients.sim.runner import Episode, RunOptions, Simulator


class EpisodeServer:
    """The ``Server`` a strategy requests through: the episode's session, and for sampled
    candidates stateless Predict calls over the observation window the session would see (the
    last ``obs_history`` frames, the first repeated before there are enough, as the server
    pads)."""

    def __init__(
        self, client: PolicyClient, session: Session, episode: Episode, options: RunOptions
    ) -> None:
        self.client, self.session, self.episode, self.options = client, session, episode, options
        self.chunk_length = int(client.info.chunk_length)
        self.history = max(1, int(client.info.obs_history))
        self.frames: deque[dict[str, np.ndarray]] = deque(maxlen=self.history)
        self.sent = False  # whether this step's frame went to the session
        self.sample_requests = 0

    def observe(self, obs: dict[str, np.ndarray]) -> None:
        """The frame of a new control step."""
        self.frames.append(obs)
        self.sent = False

    def chunk(self, obs: dict[str, np.ndarray], prefix: Any = None) -> np.ndarray:
        self.sent = True
        chunk = self.session.step(obs, prefix=prefix)
        assert chunk is not None
        return chunk.actions

    def window(self) -> dict[str, np.ndarray]:
        """Each declared key as (obs_history, *frame), or *frame with a history of 1."""
        frames = list(self.frames)
        frames = [frames[0]] * (self.history - len(frames)) + frames
        names = [spec.name for spec in self.client.info.observations]
        if self.history == 1:
            return {k: frames[0][k] for k in names}
        return {k: np.stack([np.asarray(f[k]) for f in frames]) for k in names}

    def samples(self, n: int) -> list[np.ndarray]:
        """``n`` chunks, concurrently (the server may batch them); the seeds are a function
        of the episode's seed and the request's number, so an episode reproduces."""
        seeds = np.random.SeedSequence([self.episode.seed, self.sample_requests])
        self.sample_requests += 1
        window = self.window()

        def one(seed: int) -> np.ndarray:
            return self.client.predict(
                window,
                steps=self.options.denoising_steps,
                seed=seed,
                instruction=self.episode.instruction,
                deadline_ms=self.options.deadline_ms,
            ).actions

        with ThreadPoolExecutor(max_workers=n) as pool:
            return list(pool.map(one, (int(s) for s in seeds.generate_state(n, np.uint64))))

    def finish_step(self) -> None:
        """With an observation history, every frame reaches the session (as in the
        synchronous runner): the ones no request carried, without a chunk."""
        if self.history > 1 and not self.sent:
            self.session.step(self.frames[-1], predict=False)


@dataclass
class _InFlight:
    arrival: int  # the step whose action can use it
    motion: int  # motion actions executed when it was requested
    chunks: list[np.ndarray]


# The expected delay is the largest of the last DELAY_WINDOW requests' delays.
DELAY_WINDOW = 5


class Clock:
    """Latency accounting of one episode: the injected draws (seeded by the episode), the
    delay in control periods of each request, and the delay a strategy can expect of the next
    one, estimated from the past ones (``expected_delay``)."""

    def __init__(self, options: RealtimeOptions, period_s: float, seed: int) -> None:
        self.options, self.period_s = options, period_s
        self.model = LatencyModel.parse(options.inject_latency_ms)
        self.rng = np.random.default_rng([options.latency_seed, seed])
        self.measured_ms: list[float] = []
        self.effective_ms: list[float] = []
        self.delays: list[int] = []

    def expected_delay(self) -> int:
        """The delay the next request is expected to take: the largest delay of the last
        ``DELAY_WINDOW`` requests (conservative: with a d too short, actions that still
        execute from the old chunk are not frozen and the splice lands where the new chunk
        was only guided; one too long freezes more of the prefix); before the
        first request, the delay of the injected latency's mean (the configured latency, no
        round trip measured yet). Never the next request's own draw, which no robot knows."""
        if self.delays:
            return max(self.delays[-DELAY_WINDOW:])
        return delay_steps(self.model.mean(), self.period_s)

    def record(self, measured_ms: float) -> int:
        """A request took ``measured_ms``: its delay in control periods, with its injected
        draw (drawn now, one per request in order, so an episode reproduces)."""
        counted = measured_ms if self.options.latency == "measured" else 0.0
        latency = self.model.draw(self.rng) + counted
        delay = delay_steps(latency, self.period_s)
        self.measured_ms.append(measured_ms)
        self.effective_ms.append(latency)
        self.delays.append(delay)
        return delay


class Timeline:
    """What the robot did on the clock: requests in flight, executed actions, holds."""

    def __init__(self, strategy: Strategy, action_dim: int) -> None:
        self.strategy, self.action_dim = strategy, action_dim
        self.in_flight: list[_InFlight] = []
        self.executed: list[np.ndarray] = []
        self.last: np.ndarray | None = None  # the last motion action
        self.first_motion: int | None = None  # the step of the first one
        self.motion = self.idle = 0

    def deliver_arrived(self, step: int) -> None:
        for request in [r for r in self.in_flight if r.arrival <= step]:
            self.strategy.deliver(request.chunks, self.motion - request.motion)
            self.in_flight.remove(request)

    def sent(self, chunks: list[np.ndarray], step: int, delay: int) -> None:
        """A request of ``step`` answered with ``chunks``, usable ``delay`` steps later."""
        if delay == 0:  # no latency: usable on the step that asked for it
            self.strategy.deliver(chunks, 0)
        else:
            self.in_flight.append(_InFlight(step + delay, self.motion, chunks))

    def act(self, step: int) -> np.ndarray:
        """The action of ``step``: the strategy's, or a hold when it has none."""
        action = self.strategy.next_action()
        if action is None:
            action = hold_action(self.last, self.action_dim)
            self.idle += 1
        else:
            self.motion, self.last = self.motion + 1, action
            self.first_motion = step if self.first_motion is None else self.first_motion
        self.executed.append(action)
        return action

    def smoothness(self, period_s: float) -> dict[str, float]:
        # From the first motion on: the holds while the first chunk is on its way and the
        # start from rest are the same at every latency and strategy, not a chunk boundary.
        start = self.first_motion
        return smoothness(self.executed[start:] if start is not None else [], period_s)


def run_realtime_episode(
    client: PolicyClient,
    sim: Simulator,
    env: Any,
    episode: Episode,
    options: RunOptions,
) -> dict[str, Any]:
    """One episode under ``options.realtime`` (see the module docstring)."""
    rt = options.realtime
    assert rt is not None
    info = client.info
    period = 1.0 / float(info.control_rate_hz)
    strategy = make_strategy(rt, options.execute or int(info.chunk_length), int(info.action_dim))
    clock, timeline = Clock(rt, period, episode.seed), Timeline(strategy, int(info.action_dim))
    steps, success = 0, False
    obs = sim.reset(env, episode)
    with client.session(
        episode.instruction,
        steps=options.denoising_steps,
        seed=episode.seed,
        deadline_ms=options.deadline_ms,
    ) as session:
        server = EpisodeServer(client, session, episode, options)
        while steps < episode.horizon and not success:
            server.observe(obs)
            timeline.deliver_arrived(steps)
            now = Now(steps, len(timeline.in_flight), clock.expected_delay())
            if len(timeline.in_flight) < strategy.max_in_flight and strategy.wants_request(now):
                start = time.perf_counter()
                chunks = strategy.request(obs, now, server)
                delay = clock.record((time.perf_counter() - start) * 1e3)
                timeline.sent([c[: options.execute or len(c)] for c in chunks], steps, delay)
            server.finish_step()
            obs = sim.step(env, np.asarray(timeline.act(steps), dtype=np.float64))
            steps += 1
            success = sim.success(env)
    return {
        **episode.label(),
        "success": success,
        "length": steps,
        "latencies_ms": clock.measured_ms,
        "effective_latencies_ms": clock.effective_ms,
        "time_s": steps * period,
        "idle_steps": timeline.idle,
        "requests": len(clock.delays),
        "mean_delay_steps": float(np.mean(clock.delays)) if clock.delays else 0.0,
        **strategy.counters(),
        **timeline.smoothness(period),
    }


def smoothness(actions: Sequence[np.ndarray], period_s: float) -> dict[str, float]:
    """Jumps between consecutive executed actions, holds included (a hold after motion is a
    jump too), over the arm dims: the last dim is the gripper's binary open/close command,
    whose flips are the task, not a chunk boundary. ``jump_max`` / ``jump_mean``: the L2 norm
    of a_t - a_{t-1} (action units); ``jerk_rms``: the RMS of the L2 norm of the second
    difference over period^2 (the actions are per-step pose deltas, i.e. velocities, so this
    is their jerk, in action units / s^2)."""
    arm = np.asarray(actions, dtype=np.float64)[:, :-1] if len(actions) else np.zeros((0, 1))
    jumps = np.linalg.norm(np.diff(arm, axis=0), axis=1)
    second = np.linalg.norm(np.diff(arm, n=2, axis=0), axis=1)
    return {
        "jump_max": float(jumps.max()) if len(jumps) else 0.0,
        "jump_mean": float(jumps.mean()) if len(jumps) else 0.0,
        "jerk_rms": float(np.sqrt((second**2).mean())) / period_s**2 if len(second) else 0.0,
    }


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else math.nan


def realtime_summary(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """The real-time figures over episodes: completion time (simulated seconds; of the
    successful episodes, and of all), idle steps, delays and smoothness."""
    lengths = sum(e["length"] for e in episodes)
    effective = [v for e in episodes for v in e["effective_latencies_ms"]]
    return {
        "mean_completion_s": _mean([e["time_s"] for e in episodes if e["success"]]),
        "mean_time_s": _mean([e["time_s"] for e in episodes]),
        "mean_idle_steps": _mean([e["idle_steps"] for e in episodes]),
        "idle_fraction": sum(e["idle_steps"] for e in episodes) / max(1, lengths),
        "mean_delay_steps": _mean([e["mean_delay_steps"] for e in episodes]),
        "effective_latency_ms_mean": _mean(effective),
        "jump_max": max((e["jump_max"] for e in episodes), default=math.nan),
        "jump_mean": _mean([e["jump_mean"] for e in episodes]),
        "jerk_rms": _mean([e["jerk_rms"] for e in episodes]),
        # rtc: requests made once the queue was dry, the expected delay beyond the chunk
        **(
            {BEYOND: sum(e.get(BEYOND, 0) for e in episodes)}
            if any(BEYOND in e for e in episodes)
            else {}
        ),
    }


def realtime_rows(report: dict[str, Any]) -> list[tuple[str, str]]:
    """The summary lines ``xil eval --realtime`` adds."""
    rt, cfg = report["realtime"], report["config"]["realtime"]
    return [
        ("strategy", f"{cfg['strategy']} (latency: {cfg['latency']}, "
         f"injected {cfg['inject_latency_ms']} ms)"),
        ("mean completion time", f"{rt['mean_completion_s']:.2f} s (successful episodes)"),
        ("idle steps", f"{rt['mean_idle_steps']:.1f} per episode "
         f"({100 * rt['idle_fraction']:.1f} % of steps)"),
        ("delay", f"{rt['mean_delay_steps']:.2f} control periods per request"),
        ("jump max / mean", f"{rt['jump_max']:.3f} / {rt['jump_mean']:.3f}"),
        ("jerk rms", f"{rt['jerk_rms']:.1f} / s^2"),
        *([("delay beyond chunk", f"{rt[BEYOND]} requests made once the queue was dry "
            "(docs/realtime.md)")] if rt.get(BEYOND) else []),
    ]  # fmt: skip


__all__ = ["Strategy", "realtime_rows", "realtime_summary", "run_realtime_episode"]
