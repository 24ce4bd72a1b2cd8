"""A latency budget instead of a step count (``RequestOptions.deadline_ms``, docs/wire.md).

A request that gives ``deadline_ms`` gets the largest step count within the model's range
whose predicted time, at the load the model has when the request arrives, fits the budget.
The prediction is a model of the model's own calls, learned from the calls themselves:

    time(steps, rows) = queue wait + fixed(rows) + steps * per_step(rows)

``rows`` is the batch the request will share: under step-level batching the rows in
flight, plus the queued ones, plus its own; under per-request batching the queued rows of
one step count plus its own. ``fixed`` (encode, finish) and ``per_step`` are measured at
start for one row and for a full batch (:func:`calibrate`, linear in between), then kept
current by every call the batcher makes (an exponentially weighted mean per row count); the
queue wait is the weighted mean of the waits just seen. So as the batch grows, the requests
that join it are given fewer steps.

A step count is chosen once, when the request arrives: a sampler's schedule is fixed by its
step count, so a request in flight keeps its steps. The plan aims at ``margin`` of the
budget (0.8 by default) to absorb the calls' own spread; a chunk that still takes longer is
answered and counted in ``xil_deadline_misses_total``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass

import grpc
import numpy as np

from xil.v1 import policy_pb2 as pb
from xil_server.language import example_instructions
from xil_server.runtime.engine import PolicyEngine, example_observations
from xil_server.samplers import StepRange
from xil_server.serving.validation import RequestError

# Weight of the newest observation in each running mean: about the last 10 calls count.
ALPHA = 0.1
# How many budgeted answers the spread of (actual / predicted) latency is taken over, and
# how many are needed before it is used instead of the configured margin.
SPREAD_WINDOW = 256
SPREAD_MIN = 16
SPREAD_QUANTILE = 0.995


@dataclass(frozen=True)
class Budget:
    """A request's latency budget in milliseconds (finite, > 0: checked by the door)."""

    ms: float

    @property
    def seconds(self) -> float:
        return self.ms / 1e3


# What a request asks for: a step count, a latency budget, or neither (the model's default).
Steps = int | Budget | None


def budget_of(value: float, where: str) -> Budget:
    """``value`` milliseconds as a budget, or INVALID_ARGUMENT naming ``where`` it came from."""
    if not math.isfinite(value) or value <= 0:
        raise RequestError(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{where}={value!r} is no latency budget: give milliseconds, finite and > 0",
        )
    return Budget(float(value))


def either(steps: int | None, deadline_ms: float | None, where: str) -> Steps:
    """A request's step count or latency budget, as a door read them (None: not given);
    INVALID_ARGUMENT if both are, or the budget is no budget."""
    if steps is not None and deadline_ms is not None:
        raise RequestError(
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{where} sets both denoising_steps ({steps}) and deadline_ms ({deadline_ms}): "
            "give one, a step count or a latency budget",
        )
    if deadline_ms is not None:
        return budget_of(deadline_ms, f"{where}.deadline_ms" if where else "deadline_ms")
    return steps


def steps_of(options: pb.RequestOptions, where: str = "options") -> Steps:
    """``denoising_steps`` or ``deadline_ms`` of ``options`` (None: neither is set)."""
    return either(
        options.denoising_steps if options.HasField("denoising_steps") else None,
        options.deadline_ms if options.HasField("deadline_ms") else None,
        where,
    )


class StepLatency:
    """fixed(rows) and per_step(rows) in seconds, for rows 1..max_rows, and the queue wait;
    thread-safe (the batcher observes, RPC threads plan)."""

    def __init__(self, max_rows: int, fixed: tuple[float, float], per_step: tuple[float, float]):
        """``fixed`` and ``per_step``: (one row, ``max_rows`` rows), measured."""
        self.max_rows = max_rows
        rows = np.arange(1, max_rows + 1)
        share = (rows - 1) / max(max_rows - 1, 1)  # 0 at one row, 1 at a full batch
        self._fixed = fixed[0] + share * (fixed[1] - fixed[0])
        self._step = per_step[0] + share * (per_step[1] - per_step[0])
        self._wait = 0.0
        self._spread: deque[float] = deque(maxlen=SPREAD_WINDOW)  # actual / predicted
        self._lock = threading.Lock()

    def _row(self, rows: int) -> int:
        return min(max(rows, 1), self.max_rows) - 1

    def observe_step(self, rows: int, seconds: float) -> None:
        """One denoising step of ``rows`` rows took ``seconds`` (step-level batching)."""
        with self._lock:
            i = self._row(rows)
            self._step[i] += ALPHA * (seconds - self._step[i])

    def observe_fixed(self, rows: int, seconds: float) -> None:
        """Encoding ``rows`` new rows took ``seconds`` (step-level batching)."""
        with self._lock:
            i = self._row(rows)
            self._fixed[i] += ALPHA * (seconds - self._fixed[i])

    def observe_call(self, rows: int, steps: int, seconds: float) -> None:
        """A whole request-mode call of ``rows`` rows and ``steps`` steps: its time beyond
        the current fixed cost, shared over its steps."""
        with self._lock:
            i = self._row(rows)
            per_step = max(seconds - self._fixed[i], 0.0) / steps
            self._step[i] += ALPHA * (per_step - self._step[i])

    def observe_wait(self, seconds: float) -> None:
        with self._lock:
            self._wait += ALPHA * (seconds - self._wait)

    def record(self, predicted_s: float, actual_s: float) -> None:
        """A budgeted request predicted to take ``predicted_s`` took ``actual_s``."""
        if predicted_s > 0:
            with self._lock:
                self._spread.append(actual_s / predicted_s)

    def headroom(self, margin: float) -> float:
        """What a prediction is multiplied by before it is held against a budget: the 99.5th
        percentile of the recent answers' actual / predicted time (so that 99 % of the
        answers fit, whatever the machine's noise and the model's errors are now, with a
        little to spare for the estimate's own error), never less than 1 / ``margin``;
        1 / ``margin`` until enough answers are in."""
        with self._lock:
            spread = list(self._spread)
        if len(spread) < SPREAD_MIN:
            return 1 / margin
        return max(1 / margin, float(np.quantile(spread, SPREAD_QUANTILE)))

    def predict(self, steps: int, rows: int) -> float:
        """Seconds from arrival to answer for a request of ``steps`` steps in ``rows`` rows."""
        with self._lock:
            i = self._row(rows)
            # Beyond a full batch the batcher runs several: each row waits for its turn.
            turns = math.ceil(max(rows, 1) / self.max_rows)
            return self._wait + turns * (self._fixed[i] + steps * self._step[i])

    def choose(self, budget: Budget, rows: int, steps: StepRange, margin: float) -> int:
        """The largest step count in ``steps`` whose predicted time at ``rows`` rows, times
        the :meth:`headroom`, fits ``budget``; the model's minimum if none does."""
        room = budget.seconds / self.headroom(margin)
        for n in range(steps.max, steps.min - 1, -1):
            if self.predict(n, rows) <= room:
                return n
        return steps.min


def calibrate(engine: PolicyEngine, max_rows: int, probe_steps: int = 8) -> StepLatency:
    """Time the engine at its minimum step count and at ``probe_steps`` (within its range),
    for one row and for ``max_rows`` rows, and fit fixed + steps * per_step at each. Four
    short calls (about 0.1 s for the shipped model on an idle core) at every start; the
    calls that serve requests then keep the fit current."""
    steps = engine.steps
    lo, hi = steps.min, min(steps.max, max(steps.min + 1, probe_steps))
    language = engine.config.language()
    fixed, per_step = [], []
    for rows in (1, max_rows):
        obs = example_observations(engine.meta, engine.normalizer, rows)
        instructions = None if language is None else example_instructions(language, rows)
        times = []
        for n in (lo, hi):
            rngs = [np.random.default_rng(r) for r in range(rows)]
            start = time.perf_counter()
            engine.predict(obs, n, rngs, instructions)
            times.append(time.perf_counter() - start)
        slope = (times[1] - times[0]) / (hi - lo) if hi > lo else times[0] / lo
        per_step.append(max(slope, 0.0))
        fixed.append(max(times[0] - slope * lo, 0.0))
    return StepLatency(max_rows, (fixed[0], fixed[1]), (per_step[0], per_step[1]))
