"""The serving fast paths: a request that finds its model idle runs inline in its RPC thread
(counted), requests that arrive while the model runs still form one batch, a model never
runs two calls at once, and the per-request work that is now done once (plan coefficients,
metric label children, a tensor's bytes)."""

from __future__ import annotations

import ctypes.util
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.client import PolicyClient
from tests.conftest import SPEC, observation, tiny_config
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.normalization import Affine
from xil_server.runtime.engine import load_engine
from xil_server.samplers import make_plan, run_plan
from xil_server.serving.batcher import MODES
from xil_server.serving.config import ServerConfig
from xil_server.serving.metrics import Metrics
from xil_server.serving.server import PolicyServer
from xil_server.serving.validation import _bounds64, decode_window


def inline_count(server: PolicyServer, model: str) -> float:
    return float(server.metrics.inline.labels(model)._value.get())


class Recorder:
    """Wraps engine.encode, what every model call of both batching modes starts with (inline
    and request mode: inside predict; step mode: a boarding): the batch size of every call
    and the most calls at once."""

    def __init__(self, engine: Any, hold_s: float = 0.0) -> None:
        self.real = engine.encode
        self.hold_s = hold_s
        self.sizes: list[int] = []
        self.running = 0
        self.most = 0
        self.lock = threading.Lock()

    def __call__(self, obs: Any, *args: Any, **kwargs: Any) -> Any:
        with self.lock:
            self.running += 1
            self.most = max(self.most, self.running)
            self.sizes.append(len(obs["hinge"]))
        try:
            time.sleep(self.hold_s)  # a slow model: others arrive while it runs
            return self.real(obs, *args, **kwargs)
        finally:
            with self.lock:
                self.running -= 1


def test_a_lone_request_runs_inline(tiny_model: Path) -> None:
    engine = load_engine(tiny_model)
    server = PolicyServer({"tiny": engine}, ServerConfig(port=0)).start()
    try:
        before = inline_count(server, "tiny")  # the warm-up ran inline too
        window = observation(SPEC, (2,))
        with PolicyClient(server.target, timeout_s=30) as client:
            served = [client.predict(window, steps=3, seed=seed).actions for seed in range(3)]
            with client.session() as session:
                session.step(observation(SPEC))
        assert inline_count(server, "tiny") - before == 4
        assert len(server.models["tiny"].batcher) == 0
        batch = {k: v[None] for k, v in window.items()}
        local = engine.predict(batch, 3, [np.random.default_rng(2)]).actions[0]
        np.testing.assert_array_equal(served[2], local)  # alone: bit-identical
    finally:
        server.stop()


@pytest.mark.parametrize("mode", MODES)
def test_requests_behind_an_inline_call_form_one_batch(tiny_model: Path, mode: str) -> None:
    engine = load_engine(tiny_model)
    config = ServerConfig(port=0, batching={"mode": mode})
    server = PolicyServer({"tiny": engine}, config).start()
    recorder = Recorder(engine, hold_s=0.5)
    batcher = server.models["tiny"].batcher
    try:
        engine.encode = recorder  # type: ignore[method-assign]
        before = inline_count(server, "tiny")
        with PolicyClient(server.target, timeout_s=30) as client:
            window = observation(SPEC, (2,))
            first = threading.Thread(target=lambda: client.predict(window, seed=0))
            first.start()
            deadline = time.monotonic() + 10
            while not batcher.busy() and time.monotonic() < deadline:
                time.sleep(0.005)
            assert batcher.busy()
            rest = [
                threading.Thread(target=lambda i=i: client.predict(window, seed=i))
                for i in range(1, 5)
            ]
            for t in rest:
                t.start()
            for t in [first, *rest]:
                t.join()
        assert inline_count(server, "tiny") - before == 1  # only the first: the others queued
        assert recorder.sizes == [1, 4]  # the four that arrived meanwhile: one batch
        assert recorder.most == 1  # never two model calls at once
    finally:
        engine.encode = recorder.real  # type: ignore[method-assign]
        server.stop()


@pytest.mark.parametrize("mode", MODES)
def test_concurrent_requests_never_overlap_model_calls(tiny_model: Path, mode: str) -> None:
    engine = load_engine(tiny_model)
    config = ServerConfig(port=0, batching={"mode": mode})
    server = PolicyServer({"tiny": engine}, config).start()
    recorder = Recorder(engine, hold_s=0.01)
    try:
        engine.encode = recorder  # type: ignore[method-assign]
        before = inline_count(server, "tiny")
        with PolicyClient(server.target, timeout_s=30) as client:
            window = observation(SPEC, (2,))

            def calls(offset: int) -> None:
                for i in range(6):
                    client.predict(window, seed=offset + i)

            threads = [threading.Thread(target=calls, args=(10 * k,)) for k in range(6)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        assert recorder.most == 1
        assert sum(recorder.sizes) == 36  # every request answered once
        assert max(recorder.sizes) > 1  # under load, batches formed
        assert inline_count(server, "tiny") > before  # and idle moments ran inline
    finally:
        engine.encode = recorder.real  # type: ignore[method-assign]
        server.stop()


def test_plan_coefficients_are_converted_once() -> None:
    head = tiny_config().head
    plan = make_plan(head, 3)
    coefficients = plan.coefficients32
    assert make_plan(head, 3).coefficients32 is coefficients
    for name, values in coefficients.items():
        assert values.dtype == np.float32
        np.testing.assert_array_equal(values, getattr(plan, name).astype(np.float32))
    # The plan run with the cached coefficients: the reference loop written out in float32.
    rng = np.random.default_rng(0)
    noise = [rng.standard_normal((1, 4, 7), dtype=np.float32) for _ in range(plan.steps + 1)]
    draws = iter(noise)

    def denoise(x: np.ndarray, level: np.ndarray) -> np.ndarray:
        return np.tanh(x) * level[:, None, None]

    out = run_plan(plan, denoise, lambda: next(draws), 1)
    draws = iter(noise)
    x = np.float32(plan.init_scale) * next(draws)
    for i in range(plan.steps):
        f = {n: np.float32(getattr(plan, n)[i]) for n in coefficients}
        pred = denoise(f["input_scale"] * x, np.full((1,), plan.noise_level[i], np.float32))
        x0 = f["x0_from_x"] * x + f["x0_from_pred"] * pred
        if plan.clip is not None:
            x0 = np.clip(x0, -plan.clip, plan.clip)
        x = f["next_from_x"] * x + f["next_from_x0"] * x0
        if plan.noise_coef[i] > 0:
            x = x + f["noise_coef"] * next(draws)
    np.testing.assert_array_equal(out, x)


def test_metric_children_are_cached() -> None:
    metrics = Metrics()
    child = metrics.child(metrics.latency, "m", "codec")
    assert metrics.child(metrics.latency, "m", "codec") is child
    assert child is metrics.latency.labels("m", "codec")
    assert metrics.child(metrics.latency, "m", "queue") is not child


class CountingTensor:
    """A Tensor message whose ``data`` counts its reads (a real pb.Tensor returns a fresh
    bytes object per read, which cannot be counted)."""

    def __init__(self, message: pb.Tensor) -> None:
        self.message = message
        self.dtype = message.dtype
        self.shape = message.shape
        self.encoding = message.encoding
        self.reads = 0

    @property
    def data(self) -> bytes:
        self.reads += 1
        return self.message.data


def test_a_tensor_s_bytes_are_read_once() -> None:
    array = np.arange(12, dtype=np.float32).reshape(3, 4)
    msg = CountingTensor(tensors.encode(array))
    decoded = tensors.decode(msg)  # type: ignore[arg-type]
    np.testing.assert_array_equal(decoded, array)
    assert msg.reads == 1


MAPPED_PROBE = """
import ctypes, ctypes.util, numpy as np
from xil_server.serving.run import return_large_buffers

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]

libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
libc.mallinfo2.restype = MallInfo2
assert return_large_buffers()
for mib in (2, 16):
    before = libc.mallinfo2().hblkhd
    buffer = np.ones(mib << 20, np.uint8)
    print(mib, libc.mallinfo2().hblkhd - before >= mib << 20)
    del buffer
import threading
kept = []
thread = threading.Thread(target=lambda: kept.append(np.ones(1 << 18, np.uint8)))
thread.start()
thread.join()
libc.malloc_stats()  # to stderr: one "Arena N:" block per arena
"""


def test_model_sized_buffers_stay_in_the_heap_and_request_sized_ones_are_mapped() -> None:
    """The server's mmap threshold: a 2 MiB buffer (a camera model's activations at a small
    batch) comes from the heap, reused request after request without page faults; a 16 MiB
    one (a near-limit request) is mapped, and returned to the system when freed; every
    thread allocates from one arena. Its own process: these settings are process-wide.
    glibc only (mallinfo2, malloc_stats)."""
    if not sys.platform.startswith("linux") or ctypes.util.find_library("c") is None:
        pytest.skip("glibc's mallopt and mallinfo2 only")
    probe = subprocess.run(
        [sys.executable, "-c", MAPPED_PROBE], capture_output=True, text=True, check=True
    )
    assert probe.stdout.split("\n")[:2] == ["2 False", "16 True"]
    # A thread's buffers come from the main arena too (no thread arena that trims and
    # faults its memory in again on every request).
    assert [line for line in probe.stderr.splitlines() if line.startswith("Arena ")] == ["Arena 0:"]


def test_range_bounds_are_converted_once() -> None:
    affine = Affine(np.array([1.0, -2.0], np.float32), np.array([0.5, 3.0], np.float32))
    shift, scale = _bounds64(affine)
    assert _bounds64(affine)[0] is shift
    np.testing.assert_array_equal(scale, np.array([0.5, 3.0], np.float64))
    # Still the same refusal: 1 + 1e4 * 0.5 is at the bound, a little more is beyond it.
    spec = SPEC.model_copy(update={"observations": (SPEC.observations[0],)})
    key = spec.observations[0]
    bounds = {
        key.name: Affine(np.zeros(key.shape, np.float32), np.full(key.shape, 0.5, np.float32))
    }
    ok = tensors.encode(np.full(key.shape, 5000.0, np.float32))
    decode_window({key.name: ok}, spec, 1, 1 << 20, bounds)
    far = tensors.encode(np.full(key.shape, 5001.0, np.float32))
    with pytest.raises(Exception, match="beyond the bound"):
        decode_window({key.name: far}, spec, 1, 1 << 20, bounds)
