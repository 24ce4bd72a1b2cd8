"""The gRPC port against clients that hold what is open to anyone or to any token holder:
reflection streams, message-less health probes, undecodable or missing first messages of a
session, half-open TCP connections, and a certificate that does not load. Real server on
loopback; each test reproduces an attack that used to starve or confuse the server."""

from __future__ import annotations

import queue
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from tests.conftest import ROOT, SPEC, observation
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.config import ConfigError, ServerConfig, load_server_config
from xil_server.serving.core import Answer
from xil_server.serving.doors.oip import SHUT_DOWN, _results
from xil_server.serving.server import PolicyServer
from xil_server.serving.validation import RequestError

TOKEN = "hardening-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
REFLECTION = "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo"
STREAM = "/xil.v1.PolicyService/StreamActions"
HEALTH = "/grpc.health.v1.Health/Check"
MAX_WORKERS = 40  # 30 threads for PolicyService calls (and reflection), 10 kept for health
IDLE_S = 1.0
LIFETIME_S = 2.5


class Open:
    """A stream-shaped call that sends ``first`` (or nothing) and then waits, until closed."""

    def __init__(
        self, channel: grpc.Channel, method: str, metadata: Any = (), first: bytes | None = None
    ) -> None:
        self.requests: queue.Queue[bytes | None] = queue.Queue()
        if first is not None:
            self.requests.put(first)
        self.call = channel.stream_stream(method)(
            iter(self.requests.get, None), metadata=metadata, timeout=30
        )

    def outcome(self) -> tuple[grpc.StatusCode, str]:
        try:
            for _ in self.call:
                pass
        except grpc.RpcError as err:
            return err.code(), err.details() or ""
        return grpc.StatusCode.OK, ""

    def close(self) -> None:
        self.requests.put(None)
        self.call.cancel()


def list_services() -> bytes:
    return reflection_pb2.ServerReflectionRequest(list_services="").SerializeToString()


def health_status(target: str) -> int:
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(target))
    return int(stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5).status)


@pytest.fixture(scope="module")
def guarded(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    config = ServerConfig(
        port=0,
        auth_tokens=(TOKEN,),
        max_workers=MAX_WORKERS,
        max_concurrent_rpcs=8,
        first_message_s=5.0,
        sessions={"max_sessions": 8, "idle_timeout_s": IDLE_S},
        reflection={"max_streams": 2, "idle_s": IDLE_S, "lifetime_s": LIFETIME_S},
    )
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    yield server
    server.stop()


# --------------------------------------------------------------------------- reflection


def test_reflection_needs_the_token_when_auth_is_on(guarded: PolicyServer) -> None:
    stub = reflection_pb2_grpc.ServerReflectionStub(grpc.insecure_channel(guarded.target))
    request = reflection_pb2.ServerReflectionRequest(list_services="")
    with pytest.raises(grpc.RpcError) as info:
        list(stub.ServerReflectionInfo(iter([request]), timeout=5))
    assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
    (reply,) = stub.ServerReflectionInfo(iter([request]), metadata=AUTH, timeout=5)
    assert "xil.v1.PolicyService" in {s.name for s in reply.list_services_response.service}


def test_idle_reflection_streams_cannot_starve_the_server(guarded: PolicyServer) -> None:
    """More idle reflection streams than the server has threads: beyond the cap they are
    refused at once, so PolicyService calls and health checks are answered meanwhile; the
    idle ones are closed at the idle bound, with a status naming it."""
    channel = grpc.insecure_channel(guarded.target)
    streams = [Open(channel, REFLECTION, AUTH) for _ in range(MAX_WORKERS + 10)]
    try:
        time.sleep(0.3)
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(guarded.target))
        assert stub.ListPolicies(pb.ListPoliciesRequest(), metadata=AUTH, timeout=3).policies
        assert health_status(guarded.target) == health_pb2.HealthCheckResponse.SERVING
        start = time.monotonic()
        outcomes = [s.outcome() for s in streams]
        codes = [code for code, _ in outcomes]
        assert codes.count(grpc.StatusCode.DEADLINE_EXCEEDED) == 2  # the cap's two
        assert codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED) == len(streams) - 2
        assert time.monotonic() - start < IDLE_S + 2
        idle = next(d for c, d in outcomes if c == grpc.StatusCode.DEADLINE_EXCEEDED)
        assert f"within {IDLE_S:g} s" in idle
        refused = next(d for c, d in outcomes if c == grpc.StatusCode.RESOURCE_EXHAUSTED)
        assert "2 open reflection streams" in refused
    finally:
        for s in streams:
            s.close()


def test_a_busy_reflection_stream_ends_at_its_lifetime(guarded: PolicyServer) -> None:
    channel = grpc.insecure_channel(guarded.target)
    stream = Open(channel, REFLECTION, AUTH, list_services())
    start = time.monotonic()
    try:
        for _ in stream.call:  # one request every half second: never idle
            time.sleep(IDLE_S / 2)
            stream.requests.put(list_services())
        raise AssertionError("the stream ended without a status")
    except grpc.RpcError as err:
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert f"at most {LIFETIME_S:g} s" in (err.details() or "")
    finally:
        stream.close()
    assert LIFETIME_S - 0.5 < time.monotonic() - start < LIFETIME_S + 2


def test_reflection_can_be_turned_off(tiny_engine: PolicyEngine) -> None:
    server = PolicyServer(
        {"tiny": tiny_engine}, ServerConfig(port=0, reflection={"enabled": False})
    ).start()
    try:
        stream = Open(grpc.insecure_channel(server.target), REFLECTION, (), list_services())
        assert stream.outcome()[0] == grpc.StatusCode.UNIMPLEMENTED
    finally:
        server.stop()
    config = load_server_config(None, {"reflection.enabled": False})
    assert not config.reflection.enabled


# --------------------------------------------------------------------------- health probes


def test_message_less_probes_cannot_starve_real_health_checks(guarded: PolicyServer) -> None:
    """Probes are open to anyone. Silent ones push each other out of the waiting room; a
    real probe (its empty message sent with its headers) is answered every time."""
    channel = grpc.insecure_channel(guarded.target)
    silent = [Open(channel, HEALTH) for _ in range(40)]
    try:
        time.sleep(0.3)
        statuses = [health_status(guarded.target) for _ in range(20)]
        assert statuses == [health_pb2.HealthCheckResponse.SERVING] * 20
    finally:
        for s in silent:
            s.close()


# --------------------------------------------------------------------------- sessions


def test_an_undecodable_first_message_is_refused_at_once_without_a_session(
    guarded: PolicyServer,
) -> None:
    channel = grpc.insecure_channel(guarded.target)
    streams = [Open(channel, STREAM, AUTH, b"\xff\xff\xff garbage") for _ in range(30)]
    try:
        start = time.monotonic()
        outcomes = [s.outcome() for s in streams]
        assert time.monotonic() - start < 3  # at once, not at the client's deadline
        assert {code for code, _ in outcomes} == {grpc.StatusCode.INVALID_ARGUMENT}
        assert "not a valid xil.v1.StreamRequest" in outcomes[0][1]
    finally:
        for s in streams:
            s.close()
    assert len(guarded.sessions) == 0
    sample = guarded.metrics.registry.get_sample_value("xil_active_sessions")
    assert sample == 0


def test_a_silent_stream_is_closed_at_the_smaller_bound_naming_it(
    guarded: PolicyServer,
) -> None:
    # first_message_s is 5 s, the session idle timeout 1 s: the stream goes after 1 s.
    stream = Open(grpc.insecure_channel(guarded.target), STREAM, AUTH)
    start = time.monotonic()
    try:
        code, details = stream.outcome()
    finally:
        stream.close()
    assert code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert f"within {IDLE_S:g} s" in details
    assert time.monotonic() - start < IDLE_S + 1.5


def test_a_session_still_works_after_the_attacks(guarded: PolicyServer) -> None:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(guarded.target))
    frame = pb.Frame(observations=tensors.encode_map(observation(SPEC)), predict=True)
    requests = [pb.StreamRequest(reset=pb.Reset()), pb.StreamRequest(frame=frame)]
    replies = list(stub.StreamActions(iter(requests), metadata=AUTH, timeout=10))
    assert [r.WhichOneof("result") for r in replies] == ["ack", "chunk"]


# --------------------------------------------------------------------------- transport


def test_receive_limit_is_the_largest_request_a_door_takes(guarded: PolicyServer) -> None:
    assert guarded.receive_limit == max(guarded.core.request_limit, guarded.oip.infer_limit)
    assert guarded.receive_limit < guarded.config.max_message_bytes


def test_half_open_connections_are_closed_at_the_handshake_bound(
    tiny_engine: PolicyEngine,
) -> None:
    """A TCP connection that never starts HTTP/2 holds a descriptor until grpc-core's
    handshake timeout: first_message_s here, not grpc's 120 s."""
    server = PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0, first_message_s=1.0))
    server.start()
    try:
        sockets = [socket.create_connection(("127.0.0.1", server.port)) for _ in range(20)]
        start = time.monotonic()
        for s in sockets:
            s.settimeout(10)
            while s.recv(4096):  # grpc's own SETTINGS frame, then the end: the server closed it
                pass
            s.close()
        assert time.monotonic() - start < 4
    finally:
        server.stop()


def test_a_certificate_that_does_not_load_is_named(tmp_path: Path) -> None:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert.write_text("not a certificate\n")
    key.write_text("not a key\n")
    with pytest.raises(ConfigError) as info:
        load_server_config(None, {"tls.cert": str(cert), "tls.key": str(key)})
    assert str(cert) in str(info.value) and "not a PEM certificate" in str(info.value)
    flags = ["--port", "0", "--tls-cert", str(cert), "--tls-key", str(key)]
    proc = subprocess.run(
        [sys.executable, "-m", "xil_cli", "serve", *flags],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert str(cert) in proc.stderr and "address in use" not in proc.stderr
    assert "Traceback" not in proc.stderr


def test_open_files_limit_is_raised_to_the_hard_limit() -> None:
    code = (
        "import resource; from xil_server.serving.run import raise_open_files_limit;"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (256, 2048));"
        "print(*raise_open_files_limit())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["2048", "2048"]


# --------------------------------------------------------------------------- OIP rows


def test_every_pooled_row_is_waited_for_even_when_one_was_cancelled() -> None:
    """A row the pool cancelled at shutdown is refused; the rows after it are still waited
    for, so none outlives the ModelInfer call."""
    answer = Answer(tensors.np.zeros((2, 2), "float32"), 1, 0.0)
    pool = futures.ThreadPoolExecutor(1)
    slow = pool.submit(lambda: (time.sleep(0.5), answer)[1])
    cancelled: futures.Future[Answer] = futures.Future()
    cancelled.cancel()
    broken = pool.submit(lambda: 1 / 0)

    def internal(err: Exception) -> RequestError:
        return RequestError(grpc.StatusCode.INTERNAL, type(err).__name__)

    outcomes = list(_results(lambda i: answer, [cancelled, slow, broken], internal))  # type: ignore[list-item]
    assert slow.done() and broken.done()
    assert outcomes[0] is answer and outcomes[2] is answer
    assert isinstance(outcomes[1], RequestError) and outcomes[1].message == SHUT_DOWN
    assert isinstance(outcomes[3], RequestError) and outcomes[3].message == "ZeroDivisionError"
    pool.shutdown()
