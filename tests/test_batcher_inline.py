"""Step mode's inline path: a request that finds its model idle runs in its RPC thread as a
flight of one that later requests board between two steps; when its own row is done the
thread returns and leaves the other rows to the worker. And closing a model lands the rows
in flight."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from tests.conftest import SPEC, observation
from tests.test_step_batching import SlowDenoise
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.batcher import BATCHED_ATOL, Batcher, Job
from xil_server.serving.metrics import Metrics
from xil_server.serving.validation import RequestError


def window() -> dict[str, np.ndarray]:
    return {k: v[None] for k, v in observation(SPEC, (2,)).items()}


def test_an_inline_flight_is_boarded_and_left_to_the_worker(tiny_engine: PolicyEngine) -> None:
    batcher = Batcher("tiny", tiny_engine, Metrics(), mode="step")
    obs = window()
    long: list[object] = []  # the long job's future, once submitted
    seen: dict[str, object] = {}
    try:
        with SlowDenoise(tiny_engine, 0.03) as slow:

            def short() -> None:  # the model idle, nothing queued: runs inline, here
                future = batcher.submit(Job(obs, 4, np.random.default_rng(0), None))
                seen["short"] = future.result(timeout=0).actions  # done when submit returns
                seen["long_done_then"] = long[0].done()  # type: ignore[attr-defined]

            thread = threading.Thread(target=short)
            thread.start()
            while not batcher.busy():
                time.sleep(0.002)
            long.append(batcher.submit(Job(obs, 12, np.random.default_rng(1), None)))
            thread.join()
            got = long[0].result(timeout=30).actions  # type: ignore[attr-defined]
        assert slow.most == 1  # never two model calls at once
        assert [len(lv) for lv in slow.levels].count(2) >= 1, "the long one never boarded"
        assert seen["long_done_then"] is False  # the inline caller did not wait for it
        assert batcher.restarts == 0
        bound = BATCHED_ATOL * tiny_engine.normalizer.actions.scale
        for steps, seed, actions in ((4, 0, seen["short"]), (12, 1, got)):
            alone = tiny_engine.predict(obs, steps, [np.random.default_rng(seed)]).actions[0]
            assert (np.abs(actions - alone) <= bound).all(), steps
    finally:
        batcher.close()


def test_closing_lands_the_rows_in_flight_and_refuses_new_ones(tiny_engine: PolicyEngine) -> None:
    batcher = Batcher("tiny", tiny_engine, Metrics(), mode="step")
    obs = window()
    with SlowDenoise(tiny_engine, 0.02):
        with batcher._run_lock:  # the model busy: the job queues, then the worker boards it
            flying = batcher.submit(Job(obs, 16, np.random.default_rng(0), None))
        time.sleep(0.1)  # a few steps in
        batcher.close()
        assert flying.result(timeout=30).actions.shape == (4, 7)
    with pytest.raises(RequestError) as err:
        batcher.submit(Job(obs, 2, np.random.default_rng(1), None))
    assert err.value.code == grpc.StatusCode.UNAVAILABLE
