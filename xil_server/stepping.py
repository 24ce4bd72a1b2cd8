"""Step-level (continuous) batching: requests at different steps of their own sampling plans
share one denoiser call per step.

A :class:`Flight` holds the rows in flight: each row's plan (its own step count), the step it
is at, its generator, its current x and its encoded context. :meth:`Flight.step` makes one
denoiser call for every row, each at its own noise level and with its own step's
coefficients ((B, 1, 1) arrays), through the same step arithmetic as :func:`run_plan`
(:func:`estimate_x0`, :func:`next_x`). Rows join (:meth:`Flight.join`) between steps and leave
when their plan is done (:meth:`Flight.landed`), so a request waits for the next step of the
batch in progress, not for the whole batch.

Each row draws its noise from its own generator in :func:`run_plan`'s order (z_0 when it
joins, then one draw after each step whose noise coefficient is nonzero; a row at a step
without noise draws nothing), so a seeded request gets the same actions alone, batched with
whole requests or stepped beside rows at other steps, to float32 rounding.

The context stays whatever the runtime's ``encode`` returns (a torch tensor on the model's
device, or a numpy array) and is joined by the runtime. x lives where :class:`Arrays` says:
on the host (numpy, :data:`HOST`), or on the runtime's device (torch tensors on a GPU: only
the step's coefficients and noise go in, a few hundred bytes a row, and x comes out once, when
a row lands). Imports no torch. Real-time chunking prefixes are not stepped here: a request
with a prefix runs its whole plan (:func:`run_plan`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from xil_server.samplers import (
    COEFFICIENTS,
    Bounds,
    SamplingPlan,
    estimate_x0,
    next_x,
    x0_box,
)

# context (B, ...), x_in (B, Ta, Da) float32, level (B,) float32 -> prediction (B, Ta, Da),
# all but the context of the flight's array kind (Arrays)
ContextDenoise = Callable[[Any, Any, Any], Any]
Join = Callable[[Sequence[Any]], Any]  # arrays -> one array of all their rows, in order


@dataclass(frozen=True)
class Arrays:
    """Where a flight keeps x: ``to_device`` (numpy -> there), ``to_host`` (there -> numpy)
    and ``join`` (concatenate rows there). Arrays of either kind take ``+``, ``*``, numpy
    integer indexing and the samplers' clip."""

    to_device: Callable[[np.ndarray], Any]
    to_host: Callable[[Any], np.ndarray]
    join: Join


def _concatenate(arrays: Sequence[np.ndarray]) -> np.ndarray:
    return np.concatenate(list(arrays))


HOST = Arrays(lambda a: a, np.asarray, _concatenate)


@dataclass
class Row:
    plan: SamplingPlan
    rng: np.random.Generator
    tag: Any  # the caller's handle of the request (the batcher's job)
    step: int = 0

    @property
    def done(self) -> bool:
        return self.step == self.plan.steps


class Flight:
    """Rows in flight: ``x`` (B, Ta, Da) float32 (kept as ``arrays`` says), ``context``
    (B, ...), one :class:`Row` each. Immutable in use: every method returns a new Flight,
    so a step that fails leaves the flight as it was (and its rows can be retried one by
    one). Not so the rows' generators, which a step or a boarding draws from as it goes: a
    caller that retries rewinds them first (the batcher saves ``bit_generator.state``)."""

    def __init__(
        self,
        rows: list[Row],
        x: Any,
        context: Any,
        join: Join,
        arrays: Arrays = HOST,
        box: tuple[Any, Any] | None = None,
    ) -> None:
        if len(rows) != len(x):
            raise ValueError(f"{len(rows)} rows for x of batch {len(x)}")
        self.rows = rows
        self.x = x
        self.context = context
        self._join = join  # the runtime's, for contexts
        self.arrays = arrays
        self.box = box  # every row's x0 box (the rows are one model's), kept as arrays says

    @classmethod
    def board(
        cls,
        plans: Sequence[SamplingPlan],
        rngs: Sequence[np.random.Generator],
        tags: Sequence[Any],
        context: Any,
        shape: tuple[int, int],
        join: Join,
        bounds: Bounds | None = None,
        arrays: Arrays = HOST,
    ) -> Flight:
        """New rows at step 0: x = init_scale * z_0, z_0 from each row's generator.
        ``bounds``: the normalized action range, for plans that clip x0 (samplers.x0_box)."""
        clips = {p.clip for p in plans}
        if len(clips) != 1:
            raise ValueError(f"rows of different x0 clips {sorted(map(str, clips))} in one flight")
        z0 = np.stack([rng.standard_normal(shape, dtype=np.float32) for rng in rngs])
        init = np.array([p.init_scale for p in plans], np.float32)[:, None, None]
        rows = [Row(p, g, t) for p, g, t in zip(plans, rngs, tags, strict=True)]
        box = x0_box(plans[0], bounds)
        kept = None if box is None else (arrays.to_device(box[0]), arrays.to_device(box[1]))
        return cls(rows, arrays.to_device(init * z0), context, join, arrays, kept)

    def __len__(self) -> int:
        return len(self.rows)

    def _with(self, rows: list[Row], x: Any, context: Any) -> Flight:
        return Flight(rows, x, context, self._join, self.arrays, self.box)

    def join(self, other: Flight | None) -> Flight:
        if other is None or not other.rows:
            return self
        if not self.rows:
            return other
        x = self.arrays.join([self.x, other.x])
        return self._with(self.rows + other.rows, x, self._join([self.context, other.context]))

    def take(self, indices: Sequence[int]) -> Flight:
        """The rows at ``indices``, in that order (their x and context rows with them)."""
        idx = np.asarray(indices, dtype=np.int64)
        return self._with([self.rows[i] for i in idx], self.x[idx], self.context[idx])

    def step(self, denoise: ContextDenoise) -> Flight:
        """One denoiser call for every row, each at its own step; returns the flight after it
        (rows advanced by one step, their noise drawn)."""
        rows = [Row(r.plan, r.rng, r.tag, r.step) for r in self.rows]
        put = self.arrays.to_device
        c = {name: put(_per_row(rows, name)) for name in COEFFICIENTS}
        level = put(np.array([r.plan.noise_level[r.step] for r in rows], np.float32))
        pred = denoise(self.context, c["input_scale"] * self.x, level)
        x0 = estimate_x0(c, self.x, pred, self.box)
        x = next_x(c, self.x, x0)
        z = self._noise(rows, tuple(self.x.shape[1:]))
        if z is not None:  # the draws run_plan makes after this step, rows without: 0
            x = x + c["noise_coef"] * put(z)
        for row in rows:
            row.step += 1
        return self._with(rows, x, self.context)

    @staticmethod
    def _noise(rows: Sequence[Row], shape: tuple[int, ...]) -> np.ndarray | None:
        """Each row's fresh noise for its step (from its own generator, only where its step
        has a nonzero noise coefficient; zeros elsewhere), None if no row draws."""
        drawing = [b for b, r in enumerate(rows) if r.plan.noise_coef[r.step] > 0]
        if not drawing:
            return None
        z = np.zeros((len(rows), *shape), np.float32)
        for b in drawing:
            z[b] = rows[b].rng.standard_normal(shape, dtype=np.float32)
        return z

    def landed(self) -> tuple[list[tuple[Any, np.ndarray]], Flight | None]:
        """(tag, final x (Ta, Da), on the host) of every row whose plan is done, and the rows
        still in flight (None if none is left)."""
        done = [i for i, r in enumerate(self.rows) if r.done]
        if not done:
            return [], self
        xs = self.arrays.to_host(self.x[np.asarray(done, dtype=np.int64)])  # one copy out
        out = [(self.rows[i].tag, xs[k]) for k, i in enumerate(done)]
        left = [i for i, r in enumerate(self.rows) if not r.done]
        return out, self.take(left) if left else None


def _per_row(rows: Sequence[Row], name: str) -> np.ndarray:
    """Coefficient ``name`` of every row at its own step, (B, 1, 1) float32."""
    values = [r.plan.coefficients32[name][r.step] for r in rows]
    return np.array(values, np.float32).reshape(-1, 1, 1)
