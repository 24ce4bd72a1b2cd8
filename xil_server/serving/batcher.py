"""Dynamic batching: one worker thread per model runs every request of that model, so the
model never runs in an RPC thread and never blocks other models, health or info calls.

Greedy by default (``max_wait_ms`` 0): a request that finds the worker idle runs at once;
requests that arrive while a batch is running form the next batch, up to ``max_batch_size``,
grouped by step count. Each request keeps its own noise generator, so a seeded request gets
the same actions whatever it was batched with. A request whose deadline passed while queued
is not run.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import defaultdict
from concurrent.futures import Future
from dataclasses import dataclass, field

import grpc
import numpy as np

from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.metrics import Metrics
from xil_server.serving.validation import RequestError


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
    enqueued: float = field(default_factory=time.monotonic)
    future: Future[Result] = field(default_factory=Future)


class Batcher:
    def __init__(
        self,
        name: str,
        engine: PolicyEngine,
        metrics: Metrics,
        max_batch_size: int = 16,
        max_wait_ms: float = 0.0,
    ) -> None:
        self.name = name
        self.engine = engine
        self.metrics = metrics
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_ms / 1e3
        self.jobs: queue.Queue[Job | None] = queue.Queue()
        self.thread = threading.Thread(target=self._loop, name=f"batcher-{name}", daemon=True)
        self.thread.start()

    def submit(self, job: Job) -> Future[Result]:
        self.jobs.put(job)
        return job.future

    def close(self) -> None:
        self.jobs.put(None)
        self.thread.join(timeout=10)

    def _collect(self, first: Job) -> list[Job]:
        jobs = [first]
        until = time.monotonic() + self.max_wait_s
        while len(jobs) < self.max_batch_size:
            try:
                wait = until - time.monotonic()
                job = self.jobs.get(timeout=wait) if wait > 0 else self.jobs.get_nowait()
            except queue.Empty:
                break
            if job is None:
                self.jobs.put(None)  # let the loop see the stop signal after this batch
                break
            jobs.append(job)
        return jobs

    def _loop(self) -> None:
        while (first := self.jobs.get()) is not None:
            by_steps: dict[int, list[Job]] = defaultdict(list)
            for job in self._collect(first):
                by_steps[job.steps].append(job)
            for steps, jobs in by_steps.items():
                self._run(steps, jobs)

    def _run(self, steps: int, jobs: list[Job]) -> None:
        now = time.monotonic()
        live = []
        for job in jobs:
            if job.deadline is not None and now > job.deadline:
                job.future.set_exception(
                    RequestError(grpc.StatusCode.DEADLINE_EXCEEDED, "deadline passed in the queue")
                )
            else:
                self.metrics.latency.labels(self.name, "queue").observe(now - job.enqueued)
                live.append(job)
        if not live:
            return
        try:
            obs = {k: np.concatenate([j.window[k] for j in live]) for k in live[0].window}
            instructions = [j.instruction for j in live]
            pred = self.engine.predict(obs, steps, [j.rng for j in live], instructions)
        except Exception as err:  # a model failure fails this batch, not the server
            for job in live:
                job.future.set_exception(err)
            return
        self.metrics.latency.labels(self.name, "inference").observe(pred.inference_ms / 1e3)
        self.metrics.batch_size.labels(self.name).observe(len(live))
        for i, job in enumerate(live):
            job.future.set_result(Result(pred.actions[i], pred.inference_ms, len(live)))
