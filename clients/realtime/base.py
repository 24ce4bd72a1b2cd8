"""The real-time execution interface: options, the injected-latency model, the action queue
and the ``Strategy`` every execution strategy implements (one module each: ``sync``,
``async_``, ``ensemble``, ``bid``, ``rtc``). Needs numpy only (the LIBERO client's venv has no
torch); the episode loop that drives a strategy on a simulated clock is ``clients.realtime.loop``.

Alignment of a chunk with execution: a chunk is planned from the observation at its request,
so its index i is the i-th *motion* action the robot executes after that request. A step on
which the robot holds its pose (its queue ran dry) moves nothing, so it does not advance the
index: a chunk arriving ``d`` steps after its request, of which ``e`` executed actions and
``d - e`` were holds, continues at index ``e``. That gives the synchronous case (the robot
idles while waiting: the chunk starts at index 0) and the asynchronous one (the robot kept
executing its queue: index ``d``, LeRobot's and RTC's time alignment) from one rule.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np

STRATEGIES = ("sync", "async", "ensemble", "bid", "rtc")
LATENCY_MODES = ("measured", "injected")


@dataclass(frozen=True)
class RealtimeOptions:
    """How ``xil eval --realtime`` runs: picklable, worker processes get a copy."""

    strategy: str = "sync"
    # Injected latency per request: a fixed value in ms ("150") or a distribution,
    # "uniform:LOW:HIGH" or "normal:MEAN:STD" (ms; a normal draw below 0 is 0).
    inject_latency_ms: str = "0"
    # measured: latency = the measured round trip + the injected one; injected: the injected
    # one alone (deterministic: what the tests and the study use).
    latency: str = "measured"
    latency_seed: int = 0  # with the episode's seed, seeds the injected draws
    async_threshold: float = 0.5  # async/bid: request when queue <= threshold * chunk length
    aggregator: str = "weighted"  # async: latest | weighted | average | conservative
    ensemble_m: float = 0.01  # ensemble: weight exp(-m i) of the i-th oldest prediction
    bid_samples: int = 4  # bid: chunks sampled per request
    rtc_horizon: int = 0  # rtc: least actions executed per chunk (s); 0 = half the chunk
    rtc_method: str = "guided"  # rtc: "guided" | "hard" inpainting in the server

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(
                f"strategy {self.strategy!r} unknown; expected one of {', '.join(STRATEGIES)}"
            )
        if self.latency not in LATENCY_MODES:
            raise ValueError(
                f"latency {self.latency!r} unknown; expected one of {', '.join(LATENCY_MODES)}"
            )
        LatencyModel.parse(self.inject_latency_ms)  # refuse a bad spec before any episode
        if not 0.0 <= self.async_threshold <= 1.0:
            raise ValueError(f"async threshold {self.async_threshold} is outside [0, 1]")
        aggregator(self.aggregator)
        if self.ensemble_m < 0:
            raise ValueError(f"ensemble m {self.ensemble_m} is negative; expected >= 0")
        if self.bid_samples < 1:
            raise ValueError(f"bid samples {self.bid_samples}: at least 1 expected")
        if self.rtc_horizon < 0:
            raise ValueError(f"rtc horizon {self.rtc_horizon} is negative")
        if self.rtc_method not in ("guided", "hard"):
            raise ValueError(f"rtc method {self.rtc_method!r}: expected guided or hard")


@dataclass(frozen=True)
class LatencyModel:
    """Injected latency in ms: ``kind`` fixed (``a``), uniform (``a``..``b``) or normal (mean
    ``a``, std ``b``, clipped at 0)."""

    kind: str
    a: float
    b: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> LatencyModel:
        parts = str(spec).strip().split(":")
        expected = "expected MS, uniform:LOW:HIGH or normal:MEAN:STD (milliseconds)"
        try:
            values = [float(p) for p in parts[1:]] if len(parts) > 1 else [float(parts[0])]
        except ValueError:
            raise ValueError(f"injected latency {spec!r}: {expected}") from None
        kind = parts[0] if len(parts) > 1 else "fixed"
        arity = {"fixed": 1, "uniform": 2, "normal": 2}
        if kind not in arity or len(values) != arity[kind]:
            raise ValueError(f"injected latency {spec!r}: {expected}")
        if any(not math.isfinite(v) or v < 0 for v in values):
            raise ValueError(f"injected latency {spec!r}: values must be finite and >= 0")
        if kind == "uniform" and values[1] < values[0]:
            raise ValueError(f"injected latency {spec!r}: HIGH is below LOW")
        return cls(kind, *values)

    def mean(self) -> float:
        """The configured latency: fixed, the middle of uniform's range, normal's mean."""
        return (self.a + self.b) / 2 if self.kind == "uniform" else self.a

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "fixed":
            return self.a
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        return max(0.0, float(rng.normal(self.a, self.b)))


def delay_steps(latency_ms: float, period_s: float) -> int:
    """Control periods until a chunk requested now can be executed: ceil(L / p) (0 only for
    no latency at all: the chunk is there on the step that asked for it)."""
    # A tiny tolerance so that 150 ms at 20 Hz is 3 periods, not 4 from 150/50 = 3.0000000004.
    return max(0, math.ceil(latency_ms / (1e3 * period_s) - 1e-9))


# LeRobot's async-inference aggregators (its names latest_only and weighted_average), merging
# the queued (old) and newly arrived (new) action for the same step.
AGGREGATORS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "latest": lambda old, new: new,
    "weighted": lambda old, new: 0.3 * old + 0.7 * new,
    "average": lambda old, new: 0.5 * old + 0.5 * new,
    "conservative": lambda old, new: 0.7 * old + 0.3 * new,
}


def aggregator(name: str) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    if name not in AGGREGATORS:
        raise ValueError(f"aggregator {name!r} unknown; expected one of {', '.join(AGGREGATORS)}")
    return AGGREGATORS[name]


def hold_action(last: np.ndarray | None, action_dim: int) -> np.ndarray:
    """What the robot executes while its queue is dry. Both simulators' arms take OSC_POSE
    *delta* actions (6 arm dims, then the gripper): robosuite 1.5 sets the goal to the
    achieved pose plus the delta (its default goal_update_mode "achieved"); 1.4 (LIBERO's) to
    the current position plus the delta and keeps its orientation goal on a zero rotation. So
    a zero arm delta holds the pose in both. The Panda gripper steps towards the sign of its
    command (-1 open, +1 close, 0 stays), so it keeps its last command (a grasp keeps
    squeezing), 0 before any."""
    hold = np.zeros(action_dim, dtype=np.float32)
    if last is not None:
        hold[-1] = last[-1]
    return hold


@dataclass(frozen=True)
class Now:
    """What a strategy knows when it decides to request: the clock's step, the requests in
    flight and the delay (control periods) the next request is expected to take, estimated
    from the past requests' delays (``clients.realtime.loop.Clock.expected_delay``)."""

    step: int
    in_flight: int
    expected_delay: int


class Server(Protocol):
    """How a strategy asks for chunks (``clients.realtime.loop`` implements it)."""

    chunk_length: int

    def chunk(self, obs: dict[str, np.ndarray], prefix: Any = None) -> np.ndarray:
        """One chunk (H, action_dim) for the observation, over the episode's session;
        ``prefix``: a ``clients.client.RtcPrefix``."""
        ...

    def samples(self, n: int) -> list[np.ndarray]:
        """``n`` chunks for the current observation window, each with its own seed."""
        ...


class Strategy(ABC):
    """One way to execute chunks in real time. The loop calls, every control step:
    ``wants_request`` (then ``request`` with the step's observation, and ``deliver`` once the
    chunk has arrived, with how many motion actions executed since the request), and
    ``next_action`` (None: hold the pose)."""

    name: ClassVar[str]
    max_in_flight: ClassVar[int] = 1

    def __init__(self, options: RealtimeOptions, chunk_length: int, action_dim: int) -> None:
        self.options = options
        self.chunk_length = chunk_length
        self.action_dim = action_dim

    @abstractmethod
    def wants_request(self, now: Now) -> bool: ...

    def request(self, obs: dict[str, np.ndarray], now: Now, server: Server) -> list[np.ndarray]:
        """The chunks answering one request (one, except for bid's samples)."""
        return [server.chunk(obs)]

    @abstractmethod
    def deliver(self, chunks: Sequence[np.ndarray], executed: int) -> None:
        """Chunks of a request arrived; ``executed`` motion actions ran since it was made."""

    @abstractmethod
    def next_action(self) -> np.ndarray | None:
        """The action of this step (consumed), or None when there is none: hold."""

    def counters(self) -> dict[str, int]:
        """Counts of this strategy's own events in the episode, added to its report row."""
        return {}


class QueueStrategy(Strategy):
    """A strategy with one queue of upcoming actions (every one except ensembling)."""

    def __init__(self, options: RealtimeOptions, chunk_length: int, action_dim: int) -> None:
        super().__init__(options, chunk_length, action_dim)
        self.queue: deque[np.ndarray] = deque()

    def next_action(self) -> np.ndarray | None:
        return self.queue.popleft() if self.queue else None

    def replace(self, chunk: np.ndarray, executed: int) -> None:
        """The queue becomes the chunk's actions from index ``executed`` on."""
        self.queue = deque(chunk[executed:])

    def merge(
        self,
        chunk: np.ndarray,
        executed: int,
        combine: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> None:
        """Queued actions and the chunk's (from index ``executed``) for the same step are
        combined as ``combine(old, new)``; the chunk's later actions are appended."""
        new = chunk[executed:]
        old = list(self.queue)
        merged = [combine(o, n) for o, n in zip(old, new, strict=False)]
        self.queue = deque(merged + list(new[len(merged) :]) + old[len(merged) :])
