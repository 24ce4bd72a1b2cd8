"""Hostile traffic and the good clients beside it, for ``benchmarks.load --hostile``.

Every attack is one that an outside review demonstrated against a running server (the
security items of docs/operations.md, "Security model"): idle reflection streams, message-less
health probes, dtype strings numpy would evaluate, msgpack declaring a million objects, web
pages' ``Origin``, silent and half-sent websocket handshakes, duplicate credentials, requests
with a million keys, sessions beyond the limit, messages near the receive limit. Each round
is bounded in count and time, and all of it goes to loopback.

Good clients of the openpi and Open Inference Protocol doors and a health prober run in
threads of the benchmark's own process beside the xil.v1 sessions (benchmarks.load).
"""

from __future__ import annotations

import contextlib
import queue
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import grpc
import msgpack
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from websockets.sync.client import connect
from websockets.typing import Origin

from benchmarks.common import percentiles
from xil import msgpack_arrays
from xil.inference import open_inference_grpc_pb2 as oip
from xil.inference import open_inference_grpc_pb2_grpc as oip_grpc
from xil.v1 import policy_pb2 as pb

PREDICT = "/xil.v1.PolicyService/Predict"
STREAM = "/xil.v1.PolicyService/StreamActions"
REFLECTION = "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"
HEALTH = "/grpc.health.v1.Health/Check"
# The dtype an outside review sent: numpy parses it as a structured dtype of nested tuples.
NESTED_DTYPE = "(" + "1," * 20_000 + ")f4"


@dataclass
class Tally:
    """What one good client (or the health prober) saw: latencies, errors, examples."""

    latencies_ms: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def time(self, call: Callable[[], Any]) -> None:
        start = time.perf_counter()
        try:
            call()
        except Exception as err:  # counted and reported, never hidden
            with self.lock:
                self.errors.append(repr(err)[:200])
            return
        with self.lock:
            self.latencies_ms.append((time.perf_counter() - start) * 1e3)

    def summary(self) -> dict[str, Any]:
        with self.lock:
            return {
                "requests": len(self.latencies_ms) + len(self.errors),
                "errors": len(self.errors),
                "error_examples": self.errors[:3],
                **{f"latency_{k}_ms": v for k, v in percentiles(self.latencies_ms).items()},
                "latency_max_ms": round(max(self.latencies_ms, default=float("nan")), 3),
            }


def until(stop_at: float, body: Callable[[], None], pause_s: float = 0.0) -> threading.Thread:
    """Run ``body`` repeatedly in a thread until ``stop_at`` (monotonic)."""

    def run() -> None:
        while time.monotonic() < stop_at:
            body()
            time.sleep(pause_s)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


# --------------------------------------------------------------------------- good clients


def health_check(target: str) -> None:
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(target))
    reply = stub.Check(health_pb2.HealthCheckRequest(), timeout=5)
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        raise RuntimeError(f"health says {reply.status}")


def openpi_client(url: str, token: str, observation: dict[str, np.ndarray], tally: Tally) -> Any:
    """One openpi connection's next request, reconnecting when the door closed it."""
    state: dict[str, Any] = {}
    message = msgpack_arrays.packb(observation)

    def step() -> None:
        if "ws" not in state:
            ws = connect(url, additional_headers={"Authorization": f"Api-Key {token}"})
            ws.recv(timeout=10)  # the metadata frame
            state["ws"] = ws
        try:
            state["ws"].send(message)
            reply = state["ws"].recv(timeout=30)
        except Exception:
            state.pop("ws").close()
            raise
        if not isinstance(reply, bytes):
            raise RuntimeError(f"refused: {reply[:200]}")

    return lambda: tally.time(step)


def oip_client(
    target: str, token: str, model: str, observation: dict[str, np.ndarray], tally: Tally
) -> Any:
    """One ModelInfer of a batch of one, as tritonclient sends it."""
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(target))
    tensor = oip.ModelInferRequest.InferInputTensor
    request = oip.ModelInferRequest(
        model_name=model,
        inputs=[tensor(name=k, datatype="FP32", shape=v[None].shape) for k, v in observation.items()],
        raw_input_contents=[v.astype(np.float32).tobytes() for v in observation.values()],
    )  # fmt: skip
    metadata = (("authorization", f"Bearer {token}"),)
    return lambda: tally.time(lambda: stub.ModelInfer(request, metadata=metadata, timeout=30))


# --------------------------------------------------------------------------- attacks


def held(channel: grpc.Channel, method: str, first: bytes | None = None, metadata: Any = ()) -> Any:
    """A stream-shaped call that sends ``first`` (or nothing) and then waits."""
    requests: queue.Queue[bytes | None] = queue.Queue()
    if first is not None:
        requests.put(first)
    return channel.stream_stream(method)(iter(requests.get, None), metadata=metadata, timeout=10)


def grpc_attacks(target: str, token: str, beyond: int) -> None:
    """One round on the gRPC port: idle reflection streams (with and without the token),
    message-less health probes, a million-key request, ``beyond`` sessions (with the good
    ones, 8 more than the limit), and garbage first messages of a session."""
    auth = (("authorization", f"Bearer {token}"),)
    channel = grpc.insecure_channel(target)
    try:
        calls = [held(channel, REFLECTION, None, auth) for _ in range(40)]  # idle streams
        calls += [held(channel, REFLECTION) for _ in range(40)]
        calls += [held(channel, HEALTH) for _ in range(40)]
        keys = pb.PredictRequest(observations={"k": pb.Tensor()}).SerializeToString()
        with contextlib.suppress(grpc.RpcError):
            channel.unary_unary(PREDICT)(keys * 1_000_000, metadata=auth, timeout=10)
        reset = pb.StreamRequest(reset=pb.Reset()).SerializeToString()
        calls += [held(channel, STREAM, reset, auth) for _ in range(beyond)]
        calls += [held(channel, STREAM, b"\xff\xfe garbage", auth) for _ in range(8)]
        time.sleep(0.5)
        for call in calls:
            call.cancel()
    finally:
        channel.close()


def door_attacks(port: int, url: str, token: str) -> None:
    """One round on the openpi door: a web page's Origin, half-sent and silent handshakes,
    duplicate credentials, a dtype string numpy would evaluate, a million empty maps."""
    with contextlib.suppress(Exception):
        connect(url, origin=Origin("https://evil.example"), open_timeout=5).close()
    half = []
    for _ in range(100):
        with contextlib.suppress(OSError):
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            s.sendall(b"GET / HTTP/1.1\r\n")
            half.append(s)
    duplicate = (
        b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        + f"Authorization: Api-Key {token}\r\nAuthorization: Api-Key x\r\n\r\n".encode()
    )
    for _ in range(8):
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), 5) as s:
            s.sendall(duplicate)
            s.recv(4096)
    array = {b"__ndarray__": True, b"data": b"", b"dtype": NESTED_DTYPE, b"shape": [0]}
    for raw in (msgpack.packb({"x": array}), msgpack.packb([{}] * (1 << 20))):
        for _ in range(4):
            with contextlib.suppress(Exception):
                ws = connect(url, additional_headers={"Authorization": f"Api-Key {token}"})
                ws.recv(timeout=10)
                ws.send(raw)
                ws.recv(timeout=10)
                ws.close()
    silent = []
    for _ in range(8):
        with contextlib.suppress(Exception):
            silent.append(connect(url, additional_headers={"Authorization": f"Api-Key {token}"}))
    time.sleep(0.3)
    for s in half:
        s.close()
    for ws in silent:
        ws.close()
