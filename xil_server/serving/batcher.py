"""Dynamic batching: one worker thread per model runs every request of that model, so the
model never runs in an RPC thread and never blocks other models, health or info calls.

Greedy by default (``max_wait_ms`` 0): a request that finds the model idle and nothing
queued runs at once, in its own RPC thread (no hand-off to the worker and back: two thread
wake-ups, each up to a GIL switch interval on a busy machine); requests that arrive while a
model call is running queue and form the next batch, up to ``max_batch_size``. One lock per
model (``_run_lock``), taken by the worker for each batch and by an inline request, keeps a
model to one call at a time; the worker takes its batch from the queue only once it holds
the lock, so the requests that queued behind an inline call still form one batch.
Two modes (``mode``, ``batching.mode``):

* ``step`` (the default), step-level batching: the worker keeps one flight of rows, each at
  its own step of its own plan, and makes one denoiser call per step for all of them
  (:mod:`xil_server.stepping`); queued requests of any step count board between two steps
  while the flight has room (max_batch_size rows), and each row leaves when its plan is
  done. A request waits for the next step, not for a whole batch, and a short request is
  not held for a long one's steps. An inline request is a flight of one, driven by its RPC
  thread: requests that arrive meanwhile queue and board it between two steps, and when its
  own row is done the thread parks the flight's other rows for the worker, which flies them
  on (or the next inline request does, boarding them). Requests with a real-time chunking
  prefix run their whole plan between two steps, batched with the other prefixed requests of
  their step count that boarded with them.
* ``request``: a batch holds one step count and runs start to end.

In both, step counts take turns (round robin: whole batches in request mode, one boarding
row at a time in step mode), so a request waits for at most one batch (row) of each other
step count queued before it, never for every queued request of a slower step count.

Guarantees (docs/operations.md):

* the queue is bounded (``max_queue`` requests; beyond: RESOURCE_EXHAUSTED);
* a request whose deadline passed or whose client cancelled is not run;
* each request keeps its own noise generator: a seeded request draws the same noise alone or
  batched, and its actions agree within ``BATCHED_ATOL`` x the action scale;
* a batch that fails is retried row by row, so one bad request fails alone; each row's
  generator is first rewound to where it was before the batch (the batch may have drawn from
  it: z_0, or in the device loop the whole plan's noise), so a seeded row gets its own noise;
* a row whose actions are not finite is refused (INTERNAL naming the model) and counted;
* the worker is supervised: an error outside a batch is logged, the model's health turns
  NOT_SERVING, the jobs in hand fail, and the worker restarts (health SERVING again);
* ``close`` fails every pending request (UNAVAILABLE).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import CancelledError, Future, InvalidStateError
from dataclasses import dataclass, field
from typing import TypeVar

import grpc
import numpy as np

from xil_server.rtc import Prefix
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.budget import StepLatency
from xil_server.serving.metrics import Metrics
from xil_server.serving.validation import RequestError
from xil_server.stepping import Flight

log = logging.getLogger("xil.serve")
RESTART_DELAY_S = 0.1
# How far a seeded request's actions may move when it is batched with others, per element,
# in units of the action normalizer's scale: matrix kernels sum in a batch-size-dependent
# order, so batched rows differ from the row alone by float32 rounding (bit-identity would
# mean running every row alone). Alone, a seed gives bit-identical actions run to run.
BATCHED_ATOL = 1e-4
# request: a batch is requests of one step count, run start to end; step: requests join and
# leave a running batch between denoising steps (step-level batching).
MODES = ("request", "step")
T = TypeVar("T")


@dataclass
class Result:
    actions: np.ndarray  # (Ta, Da)
    inference_ms: float
    batch_size: int


@dataclass
class Job:
    window: dict[str, np.ndarray]  # (1, T, *frame) per key
    steps: int
    rng: np.random.Generator
    deadline: float | None  # time.monotonic() after which the result is useless
    instruction: str = ""  # ignored by models without a language encoder
    prefix: Prefix | None = None  # real-time chunking: the previous chunk to continue
    alive: Callable[[], bool] = lambda: True  # whether its caller still waits (step mode)
    enqueued: float = field(default_factory=time.monotonic)
    started: float = 0.0  # time.perf_counter() when its model work began (step batching)
    future: Future[Result] = field(default_factory=Future)


def unavailable(message: str) -> RequestError:
    return RequestError(grpc.StatusCode.UNAVAILABLE, message)


class Batcher:
    def __init__(
        self,
        name: str,
        engine: PolicyEngine,
        metrics: Metrics,
        max_batch_size: int = 16,
        max_wait_ms: float = 0.0,
        max_queue: int = 1024,
        on_health: Callable[[bool], None] = lambda serving: None,
        mode: str = "step",
    ) -> None:
        self.name = name
        self.engine = engine
        self.metrics = metrics
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_ms / 1e3
        self.max_queue = max_queue
        self.on_health = on_health
        if mode not in MODES:
            raise ValueError(f"batching mode {mode!r}: expected one of {', '.join(MODES)}")
        self.mode = mode
        self._cond = threading.Condition()
        self._queues: dict[int, deque[Job]] = {}  # by step count
        self._turns: deque[int] = deque()  # step counts with queued work, in turn order
        self._queued = 0
        self._closed = False
        self._in_hand: list[Job] = []  # the batch being run (failed if the worker dies)
        # Step mode: the rows an inline request's thread left in flight when its own row was
        # done, for the worker (or the next inline request) to fly on; under _cond.
        self._parked: Flight | None = None
        self._run_lock = threading.Lock()  # held by whoever runs the model: one call at a time
        self._inline = metrics.child(metrics.inline, name)
        self._queue_time = metrics.child(metrics.latency, name, "queue")
        self._inference_time = metrics.child(metrics.latency, name, "inference")
        self._batch_size = metrics.child(metrics.batch_size, name)
        self._nonfinite = metrics.child(metrics.nonfinite, name)
        # What requests with a latency budget are planned with (budget.py): set by the
        # model's warm-up (ModelHandle.calibrate), then fed by every model call.
        self.latency: StepLatency | None = None
        self._flying = 0  # rows in the flight being stepped (step mode), for plan_rows
        self.restarts = 0
        self.thread = threading.Thread(target=self._supervise, name=f"batcher-{name}", daemon=True)
        self.thread.start()

    # ------------------------------------------------------------------ the RPC side

    def submit(self, job: Job) -> Future[Result]:
        """Queue ``job``; or, greedy batching with the model idle and nothing queued, run it
        now in the calling thread (step mode: as a flight that queued jobs board, its other
        rows left to the worker once its own is done). The future is done when an inline
        run returns."""
        with self._cond:
            if self._closed:
                raise self._shutting_down()
            if self._queued >= self.max_queue:
                raise RequestError(
                    grpc.StatusCode.RESOURCE_EXHAUSTED,
                    f"model {self.name!r} has {self._queued} requests queued (the limit): "
                    "retry later",
                )
            inline = (
                self.max_wait_s == 0
                and self._queued == 0
                and self._run_lock.acquire(blocking=False)
            )
            if inline and self.mode == "step" and self._parked_rows() >= self.max_batch_size:
                self._run_lock.release()  # no room in the parked flight: the worker boards it
                inline = False
            if not inline:
                queue = self._queues.setdefault(job.steps, deque())
                if not queue:
                    self._turns.append(job.steps)
                queue.append(job)
                self._queued += 1
                self._cond.notify_all()
                return job.future
        try:
            self._inline.inc()
            if self.latency is not None:
                self.latency.observe_wait(0.0)
            if self.mode == "step":
                self._fly(own=job)
            else:
                self._run(job.steps, [job])
        except Exception as err:  # outside the model calls (which answer their jobs themselves)
            self._fail_in_hand(self._internal(err), job)
        finally:
            self._run_lock.release()
        if job.deadline is not None and time.monotonic() > job.deadline:
            # A model call cannot be interrupted: its RPC ends when the call does (step mode:
            # its row left the flight at the first step after the deadline).
            raise RequestError(
                grpc.StatusCode.DEADLINE_EXCEEDED,
                f"deadline passed while model {self.name!r} ran the request",
            )
        return job.future

    def plan_rows(self) -> int:
        """The rows a request arriving now will share a model call with, itself included:
        under step-level batching the rows in flight and the queued ones; per request, the
        queued ones (a batch is one step count: an upper bound)."""
        with self._cond:
            flying = self._flying + self._parked_rows() if self.mode == "step" else 0
            return flying + self._queued + 1

    def busy(self) -> bool:
        """A model call is running (a batch of the worker's, or an inline request)."""
        return self._run_lock.locked()

    def __len__(self) -> int:
        with self._cond:
            return self._queued

    def close(self) -> None:
        """Stop the worker after its batch in progress (step mode: the rows in flight land,
        none board); every queued request fails, and so do rows parked by an inline request
        (the worker may be gone before it takes them)."""
        with self._cond:
            self._closed = True
            pending = [job for queue in self._queues.values() for job in queue]
            pending += self._flight_jobs(self._parked)
            self._parked = None
            self._queues.clear()
            self._turns.clear()
            self._queued = 0
            self._cond.notify_all()
        for job in pending:
            fail(job, self._shutting_down())
        self.thread.join(timeout=1.0)  # a batch in progress finishes on its own (daemon)

    # ------------------------------------------------------------------ the worker

    def _supervise(self) -> None:
        while not self._closed:
            try:
                self._loop()
            except BaseException:
                log.exception("model %s: batching worker failed; restarting", self.name)
                self.on_health(False)
                self.restarts += 1
                time.sleep(RESTART_DELAY_S)
                if not self._closed:
                    self.on_health(True)

    def _loop(self) -> None:
        while self._wait_for_work():
            # The batch is taken once the model is ours: what queued behind an inline call
            # (or the previous batch) is one batch.
            with self._run_lock:
                try:
                    if self.mode == "step":
                        self._fly()
                        continue
                    batch = self._next_batch()
                    if batch is None:
                        return
                    self._in_hand = batch
                    self._run(batch[0].steps, batch)
                    self._in_hand = []
                except BaseException as err:
                    # Failed while the model is still ours: an inline request that takes it
                    # next sets _in_hand to its own jobs, which must not fail with these.
                    self._fail_in_hand(RequestError(grpc.StatusCode.INTERNAL, f"model {self.name!r}: "
                                       f"the batching worker failed ({type(err).__name__})"))  # fmt: skip
                    raise

    def _wait_for_work(self) -> bool:
        """Until a job is queued or rows are parked (True), or the batcher is closed (False)."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._closed or self._queued > 0 or self._parked is not None
            )
            return not self._closed

    def _fail_in_hand(self, err: RequestError, *more: Job) -> None:
        """Fail the jobs in hand (and ``more``): run by whoever holds the model when an error
        outside a model call ends its run, so no job it took out of the queue is lost."""
        for job in [*self._in_hand, *more]:
            fail(job, err)
        self._in_hand = []

    def _fill(self, queued: Callable[[], int], oldest: float) -> bool:
        """Wait (holding ``_cond``) until ``queued()`` reaches max_batch_size or the oldest
        job has waited max_wait_ms; False once closed."""
        until = oldest + self.max_wait_s
        while queued() < self.max_batch_size and not self._closed:
            wait = until - time.monotonic()
            if wait <= 0:
                break
            self._cond.wait(timeout=wait)
        return not self._closed

    def _next_batch(self) -> list[Job] | None:
        """Up to max_batch_size jobs of the step count whose turn it is; None once closed.
        Only the worker takes jobs out of the queue, so after _wait_for_work one is there."""
        with self._cond:
            if self._closed or self._queued == 0:
                return None
            queue = self._queues[self._turns[0]]  # only the worker pops: still first after
            if not self._fill(lambda: len(queue), queue[0].enqueued):
                return None
            return self._take_turn(self.max_batch_size)

    def _take_turn(self, n: int) -> list[Job]:
        """Up to ``n`` jobs of the step count whose turn it is (holding ``_cond``, a job
        queued); its turn goes to the back if jobs of it are left, so the other step counts
        go first."""
        steps = self._turns.popleft()
        queue = self._queues[steps]
        jobs = [queue.popleft() for _ in range(min(len(queue), n))]
        self._queued -= len(jobs)
        if queue:
            self._turns.append(steps)
        else:
            del self._queues[steps]
        return jobs

    # ------------------------------------------------------------------ step-level batching

    def _fly(self, own: Job | None = None) -> None:
        """Step-level batching (``mode="step"``): whoever holds the model keeps one flight of
        rows, each at its own step of its own plan, and makes one denoiser call per step for
        all of them. Between two steps, queued requests board (any step count, step counts
        taking turns, up to max_batch_size rows in flight), rows whose deadline passed or
        whose caller is gone are failed and dropped, and rows whose plan is done are
        delivered. The worker (``own`` None) flies until nothing is in flight or queued; an
        inline request's thread boards ``own`` first and flies until its row is done, then
        parks the other rows (its caller waits for no one else's steps)."""
        flight = self._unpark()
        pending = [] if own is None else [own]
        first = own is None and flight is None  # a new flight from the queue may fill first
        while True:
            round_start = time.perf_counter()
            if own is not None and own.future.done() and self._park(flight):
                return
            room = self.max_batch_size - len(pending) - (len(flight) if flight else 0)
            jobs = self._board_jobs(room, wait=first)
            first = False
            # Out of the queue, so in hand: failed, not lost, if the worker dies before landing.
            jobs, pending = pending + jobs, []
            self._in_hand = self._flight_jobs(flight) + jobs
            live = self._live(jobs)
            # Real-time chunking prefixes (inpainting; guided needs the denoiser's
            # vector-Jacobian product) are not stepped: they run their whole plan, as one
            # batch per step count, between two steps of the flight.
            prefixed: dict[int, list[Job]] = {}
            for job in (j for j in live if j.prefix is not None):
                prefixed.setdefault(job.steps, []).append(job)
            for steps, group in prefixed.items():
                self._run_live(steps, group)
            boarding = self._board([j for j in live if j.prefix is None])
            flight = boarding if flight is None else flight.join(boarding)
            if flight is None or not len(flight):
                self._in_hand = []
                return
            self._in_hand = self._flight_jobs(flight)
            rows = len(flight)
            flight = self._land(self._step(self._expire(flight)))
            if self.latency is not None:
                # The whole round, boarding to landing: what a row waits per step of its plan.
                self.latency.observe_step(rows, time.perf_counter() - round_start)

    def _parked_rows(self) -> int:
        return len(self._parked) if self._parked is not None else 0

    def _park(self, flight: Flight | None) -> bool:
        """Leave ``flight`` (an inline request's, its own row done) for the worker; False
        once closed (the worker is gone: the inline thread lands the rows itself)."""
        with self._cond:
            if flight is not None and self._closed:
                return False
            self._parked = flight
            self._in_hand = []
            self._cond.notify_all()
            return True

    def _unpark(self) -> Flight | None:
        with self._cond:
            flight, self._parked = self._parked, None
            return flight

    def _board_jobs(self, room: int, wait: bool) -> list[Job]:
        """Up to ``room`` queued jobs, one at a time from the step count whose turn it is (as
        batches take turns in request mode: with a full flight a job waits for at most one
        job of each other step count queued before it); with ``wait`` (an empty flight),
        first wait max_wait_ms for the batch to fill. Once closed none are queued: the rows
        in flight land (as a batch in progress finishes in request mode), none board."""
        with self._cond:
            if wait and self._queued:
                oldest = min(q[0].enqueued for q in self._queues.values())
                self._fill(lambda: self._queued, oldest)
            jobs: list[Job] = []
            while len(jobs) < room and self._queued:
                jobs += self._take_turn(1)
            return jobs

    def _board(self, jobs: list[Job]) -> Flight | None:
        """Encode ``jobs`` into new rows (one encode call; alone, row by row, if it fails)."""
        if not jobs:
            return None
        return self._row_by_row(self._encode, jobs, jobs, lambda: [(j, [j]) for j in jobs])

    def _encode(self, jobs: list[Job]) -> Flight:
        obs = rows_of(jobs)
        now = time.perf_counter()
        for job in jobs:
            job.started = now
        flight = self.engine.board(
            obs, [j.steps for j in jobs], [j.rng for j in jobs], jobs,
            [j.instruction for j in jobs],
        )  # fmt: skip
        if self.latency is not None:
            self.latency.observe_fixed(len(jobs), time.perf_counter() - now)
        return flight

    def _step(self, flight: Flight | None) -> Flight | None:
        """One step of every row; if the call fails, each row again alone."""
        if flight is None:
            return None
        rows = lambda: [(r.tag, flight.take([i])) for i, r in enumerate(flight.rows)]  # noqa: E731
        return self._row_by_row(self._advance, flight, self._flight_jobs(flight), rows)

    def _advance(self, flight: Flight) -> Flight:
        self._flying = len(flight)
        stepped = self.engine.advance(flight)
        self._batch_size.observe(len(flight))
        return stepped

    def _row_by_row(
        self,
        run: Callable[[T], Flight],
        whole: T,
        jobs: list[Job],
        parts: Callable[[], list[tuple[Job, T]]],
    ) -> Flight | None:
        """``run(whole)`` (the rows of ``jobs``); if that fails, ``run`` on each job's part
        alone, its generator rewound first, so a job that fails alone fails (INTERNAL) and
        the others go on, joined (None if none is left)."""
        rewind = rewinder(jobs)
        try:
            return run(whole)
        except Exception as err:
            alone = parts()
            if len(alone) == 1:
                fail(alone[0][0], self._internal(err))
                return None
        out: Flight | None = None
        for job, part in alone:
            rewind(job)
            try:
                one = run(part)
            except Exception as row_err:
                fail(job, self._internal(row_err))
                continue
            out = one if out is None else out.join(one)
        return out

    def _expire(self, flight: Flight) -> Flight | None:
        """Fail and drop the rows nobody waits for any more: deadline passed, or the caller
        gone (a cancelled call, a closed connection); None if no row is left. Their steps
        are not run: a client that cancels costs the model one step at most."""
        now = time.monotonic()
        keep = []
        for i, row in enumerate(flight.rows):
            job: Job = row.tag
            if _past(job.deadline, now):
                fail(job, RequestError(
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"deadline passed while model {self.name!r} ran the request",
                ))  # fmt: skip
            elif not job.alive():
                fail(job, RequestError(grpc.StatusCode.CANCELLED, "the client cancelled"))
            else:
                keep.append(i)
        if len(keep) == len(flight):
            return flight
        return flight.take(keep) if keep else None

    def _land(self, flight: Flight | None) -> Flight | None:
        """Deliver every row whose plan is done (actions checked finite); the rest fly on."""
        if flight is None:
            return None
        landed, rest = flight.landed()
        if landed:
            jobs = [job for job, _ in landed]
            actions = self.engine.finish(np.stack([x for _, x in landed]))
            now = time.perf_counter()
            seconds = [now - job.started for job in jobs]
            for s in seconds:
                self._inference_time.observe(s)
            self._deliver_rows(jobs, actions, [s * 1e3 for s in seconds], len(flight))
        if not rest:
            self._flying = 0
        return rest

    @staticmethod
    def _flight_jobs(flight: Flight | None) -> list[Job]:
        return [] if flight is None else [r.tag for r in flight.rows]

    def _live(self, jobs: list[Job]) -> list[Job]:
        """Jobs still wanted: not cancelled by their client, deadline not passed."""
        now = time.monotonic()
        live = []
        for job in jobs:
            if not job.future.set_running_or_notify_cancel():
                continue  # the client cancelled or gave up
            if _past(job.deadline, now):
                fail(job, RequestError(grpc.StatusCode.DEADLINE_EXCEEDED,
                                       "deadline passed in the queue"))  # fmt: skip
                continue
            self._queue_time.observe(now - job.enqueued)
            if self.latency is not None:
                self.latency.observe_wait(now - job.enqueued)
            live.append(job)
        return live

    def _run(self, steps: int, jobs: list[Job]) -> None:
        live = self._live(jobs)
        if live:
            self._run_live(steps, live)

    def _run_live(self, steps: int, live: list[Job]) -> None:
        """Run jobs already checked by :meth:`_live` (running, not expired) start to end."""
        rewind = rewinder(live)
        try:
            pred = self._predict(steps, live)
        except Exception as err:  # a failed batch: each row again alone, so one bad row fails alone
            if len(live) == 1:
                fail(live[0], self._internal(err))
                return
            for job in live:
                rewind(job)
                try:
                    self._deliver([job], self._predict(steps, [job]))
                except Exception as row_err:
                    fail(job, self._internal(row_err))
            return
        self._deliver(live, pred)

    def _predict(self, steps: int, jobs: list[Job]) -> tuple[np.ndarray, float]:
        obs = rows_of(jobs)
        instructions = [j.instruction for j in jobs]
        # Rows with and without a prefix share the batch: a row without one gets exactly its
        # plain sample (its guidance weights are 0).
        prefixes = [j.prefix for j in jobs] if any(j.prefix is not None for j in jobs) else None
        pred = self.engine.predict(obs, steps, [j.rng for j in jobs], instructions, prefixes)
        if self.latency is not None:
            self.latency.observe_call(len(jobs), steps, pred.inference_ms / 1e3)
        self._inference_time.observe(pred.inference_ms / 1e3)
        self._batch_size.observe(len(jobs))
        return pred.actions, pred.inference_ms

    def _deliver(self, jobs: list[Job], pred: tuple[np.ndarray, float]) -> None:
        actions, inference_ms = pred
        self._deliver_rows(jobs, actions, [inference_ms] * len(jobs), len(jobs))

    def _deliver_rows(
        self, jobs: list[Job], actions: np.ndarray, inference_ms: list[float], batch: int
    ) -> None:
        """Each job its actions (B, Ta, Da) row, or INTERNAL if any of its values is not
        finite; ``batch``: how many rows shared the model call(s)."""
        finite = np.isfinite(actions.reshape(len(jobs), -1)).all(axis=1)
        for i, job in enumerate(jobs):
            if finite[i]:
                job.future.set_result(Result(actions[i], inference_ms[i], batch))
                continue
            self._nonfinite.inc()
            bad = int((~np.isfinite(actions[i])).sum())
            fail(job, RequestError(
                grpc.StatusCode.INTERNAL,
                f"model {self.name!r} produced {bad} non-finite action values for this request; "
                "refused (the server never returns a non-finite action)",
            ))  # fmt: skip

    def _shutting_down(self) -> RequestError:
        return unavailable(f"model {self.name!r} is shutting down: retry elsewhere")

    def _internal(self, err: Exception) -> RequestError:
        if isinstance(err, RequestError):
            return err
        log.error("model %s: inference failed: %s: %s", self.name, type(err).__name__, err)
        return RequestError(
            grpc.StatusCode.INTERNAL, f"model {self.name!r} failed on this request: {err}"
        )


def rows_of(jobs: list[Job]) -> dict[str, np.ndarray]:
    """The jobs' windows as one batch (B, T, *frame) per key (one job: its own arrays)."""
    if len(jobs) == 1:
        return jobs[0].window
    return {k: np.concatenate([j.window[k] for j in jobs]) for k in jobs[0].window}


def rewinder(jobs: list[Job]) -> Callable[[Job], None]:
    """Save the jobs' generator states now; the function returned sets a job's generator back
    to its saved state (before a retry: a failed call may have drawn from it, the noise of a
    row alone must be the noise of its seed)."""
    saved = {id(job): job.rng.bit_generator.state for job in jobs}

    def rewind(job: Job) -> None:
        job.rng.bit_generator.state = saved[id(job)]

    return rewind


def _past(deadline: float | None, now: float) -> bool:
    return deadline is not None and now > deadline


def fail(job: Job, err: Exception) -> None:
    """Fail a job's future unless it already has an outcome (cancelled, or delivered)."""
    with contextlib.suppress(InvalidStateError):  # the client cancelled it meanwhile
        job.future.set_exception(err)


def wait_result(
    future: Future[Result], deadline: float | None, alive: Callable[[], bool], model: str
) -> Result:
    """Wait for ``future`` until ``deadline`` (time.monotonic) while ``alive()`` holds (the
    client is still there); on either, the queued job is cancelled and the RPC gets its
    status. ``poll_s`` bounds how late a client's cancel is noticed."""
    poll_s = 0.1
    while True:
        timeout = poll_s if deadline is None else min(poll_s, max(0.0, deadline - time.monotonic()))
        try:
            return future.result(timeout=timeout)
        except TimeoutError:
            pass
        except CancelledError:
            raise RequestError(grpc.StatusCode.CANCELLED, "the request was cancelled") from None
        if not alive():
            future.cancel()
            raise RequestError(grpc.StatusCode.CANCELLED, "the client cancelled the request")
        if deadline is not None and time.monotonic() >= deadline:
            future.cancel()
            raise RequestError(
                grpc.StatusCode.DEADLINE_EXCEEDED, f"deadline passed waiting for model {model!r}"
            )
