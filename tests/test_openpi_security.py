"""The openpi websocket door against what only a hostile client or a web page would send:
plaintext or certificate-less clients beside a TLS server, foreign ``Origin`` headers,
silent and everlasting connections, duplicate credentials, half-sent handshakes and
file-descriptor exhaustion. Real servers on loopback (in-process, and one ``xil serve``
process under a small open-files limit)."""

from __future__ import annotations

import http.client
import logging
import resource
import socket
import ssl
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import msgpack
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import connect

from tests.conftest import SPEC, observation
from tests.test_operations import pki  # noqa: F401  (the fixture: a CA, server and client certs)
from xil import msgpack_arrays
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.config import ServerConfig
from xil_server.serving.doors.openpi import announced_url
from xil_server.serving.process import spawn_server
from xil_server.serving.server import PolicyServer

ALLOWED = "https://lab.example.org"
TOKEN = "openpi-security-token"


def good() -> bytes:
    return msgpack_arrays.packb(observation(SPEC))


def served(engine: PolicyEngine, **config: Any) -> PolicyServer:
    openpi = {"port": 0, **config.pop("openpi", {})}
    return PolicyServer({"tiny": engine}, ServerConfig(port=0, openpi=openpi, **config)).start()


def infer(ws: Any) -> dict[str, Any]:
    ws.send(good())
    reply = msgpack_arrays.unpackb(ws.recv(timeout=30))
    assert reply["actions"].shape == (4, 7)
    return reply  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def door(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    server = served(
        tiny_engine,
        first_message_s=5.0,
        openpi={
            "origins": [ALLOWED],
            "max_lifetime_s": 2.0,
            "max_handshakes": 8,
            "first_observation_s": 1.0,
        },
    )
    yield server
    server.stop()


def url(server: PolicyServer) -> str:
    assert server.openpi is not None
    return server.openpi.url


# --------------------------------------------------------------------------- TLS


@pytest.fixture(scope="module")
def tls_door(tiny_engine: PolicyEngine, pki: Path) -> Iterator[PolicyServer]:  # noqa: F811
    tls = {"cert": pki / "server.pem", "key": pki / "server.key", "client_ca": pki / "ca.pem"}
    server = served(tiny_engine, tls=tls)
    yield server
    server.stop()


def client_context(pki: Path, certificate: bool) -> ssl.SSLContext:  # noqa: F811
    context = ssl.create_default_context(cafile=pki / "ca.pem")
    if certificate:
        context.load_cert_chain(pki / "client.pem", pki / "client.key")
    return context


def test_tls_server_serves_wss_with_the_client_ca_policy(
    tls_door: PolicyServer,
    pki: Path,  # noqa: F811
) -> None:
    secure = url(tls_door)
    assert secure.startswith("wss://")
    plain = secure.replace("wss://", "ws://")
    refused = (ssl.SSLError, ConnectionClosed, InvalidHandshake, OSError, EOFError)
    with pytest.raises(refused):  # plaintext against the TLS port
        connect(plain, open_timeout=5).recv(timeout=5)
    with pytest.raises(refused):  # no client certificate: the handshake fails
        connect(secure, ssl=client_context(pki, False), open_timeout=5).recv(timeout=5)
    with connect(secure, ssl=client_context(pki, True), open_timeout=5) as ws:
        msgpack_arrays.unpackb(ws.recv(timeout=10))  # the metadata frame
        infer(ws)


def test_the_start_up_line_announces_wss(tiny_model: Path, pki: Path) -> None:  # noqa: F811
    args = ["--model", str(tiny_model), "--port", "0", "--openpi-port", "0"]
    args += ["--tls-cert", str(pki / "server.pem"), "--tls-key", str(pki / "server.key")]
    proc, _ = spawn_server(args, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        assert announced_url(proc.stdout).startswith("wss://")
    finally:
        proc.kill()
        proc.communicate(timeout=30)


# --------------------------------------------------------------------------- Origin, time


def test_only_listed_origins_and_clients_without_one_connect(door: PolicyServer) -> None:
    with pytest.raises(InvalidStatus) as info:
        connect(url(door), origin="https://evil.example", open_timeout=5)  # type: ignore[arg-type]
    assert info.value.response.status_code == 403
    for origin in (None, ALLOWED):
        with connect(url(door), origin=origin, open_timeout=5) as ws:  # type: ignore[arg-type]
            msgpack_arrays.unpackb(ws.recv(timeout=10))
            infer(ws)


def test_the_first_observation_has_the_first_message_bound(door: PolicyServer) -> None:
    with connect(url(door), open_timeout=5) as ws:
        msgpack_arrays.unpackb(ws.recv(timeout=10))
        start = time.monotonic()
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert time.monotonic() - start < 3  # 1 s, not the 300 s idle timeout
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    assert "no observation within 1 s of connecting" in closed.value.rcvd.reason


def test_a_busy_connection_ends_at_its_lifetime(door: PolicyServer) -> None:
    start = time.monotonic()
    with connect(url(door), open_timeout=5) as ws:
        msgpack_arrays.unpackb(ws.recv(timeout=10))
        with pytest.raises(ConnectionClosed) as closed:
            while time.monotonic() - start < 10:
                infer(ws)
                time.sleep(0.2)
    assert 1.5 < time.monotonic() - start < 4
    assert closed.value.rcvd is not None
    assert "lifetime of 2 s" in closed.value.rcvd.reason


# --------------------------------------------------------------------------- credentials


def test_two_authorization_headers_are_a_bad_request(
    tiny_engine: PolicyEngine, caplog: pytest.LogCaptureFixture
) -> None:
    server = served(tiny_engine, auth_tokens=(TOKEN,))
    try:
        assert server.openpi is not None
        with caplog.at_level(logging.WARNING):
            statuses = []
            for _ in range(5):
                conn = http.client.HTTPConnection("127.0.0.1", server.openpi.port, timeout=5)
                conn.putrequest("GET", "/")
                for header, value in (
                    ("Upgrade", "websocket"),
                    ("Connection", "Upgrade"),
                    ("Sec-WebSocket-Key", "dGhlIHNhbXBsZSBub25jZQ=="),
                    ("Sec-WebSocket-Version", "13"),
                    ("Authorization", f"Api-Key {TOKEN}"),
                    ("Authorization", "Api-Key other"),
                ):
                    conn.putheader(header, value)
                conn.endheaders()
                response = conn.getresponse()
                statuses.append((response.status, response.read().decode()))
                conn.close()
        assert {status for status, _ in statuses} == {400}
        assert "2 Authorization headers: send exactly one" in statuses[0][1]
        lines = [r for r in caplog.records if "Authorization headers" in r.getMessage()]
        assert len(lines) == 1  # rate-limited: one line, not one traceback per request
        assert not [r for r in caplog.records if r.exc_info]
        with connect(url(server), additional_headers={"Authorization": f"Api-Key {TOKEN}"}) as ws:
            msgpack_arrays.unpackb(ws.recv(timeout=10))
            infer(ws)
    finally:
        server.stop()


# --------------------------------------------------------------------------- descriptors


def half_handshakes(port: int, count: int) -> list[socket.socket]:
    """TCP connections that send the first line of a handshake and then nothing."""
    out = []
    for _ in range(count):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET / HTTP/1.1\r\n")
        out.append(s)
    return out


def closed_by_server(s: socket.socket) -> bool:
    """Whether the server has closed ``s`` by now (without waiting)."""
    s.setblocking(False)
    try:
        return s.recv(1) == b""
    except BlockingIOError:
        return False
    except OSError:  # reset: closed too
        return True


def test_connections_in_their_handshake_are_capped(door: PolicyServer) -> None:
    assert door.openpi is not None
    held = half_handshakes(door.openpi.port, 40)
    try:
        time.sleep(0.5)  # far less than the handshake timeout (first_message_s, 5 s)
        closed = sum(closed_by_server(s) for s in held)
        assert closed >= 40 - 8  # beyond the cap of 8, the oldest are closed at once
        with connect(url(door), open_timeout=5) as ws:  # a finished handshake gets through
            msgpack_arrays.unpackb(ws.recv(timeout=10))
            infer(ws)
    finally:
        for s in held:
            s.close()


def test_half_sent_handshakes_do_not_exhaust_descriptors(tiny_model: Path) -> None:
    """Under a hard limit of 1024 open files (no room to raise it), 1100 half-sent websocket
    handshakes (an outside review's attack): the door closes those beyond its cap, so health
    checks and new clients are still served and the process never runs out of descriptors."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))

    args = ["--model", str(tiny_model), "--port", "0", "--openpi-port", "0"]
    proc, target = spawn_server(
        args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, preexec_fn=limit
    )
    held: list[socket.socket] = []
    try:
        assert proc.stdout is not None
        ws_url = announced_url(proc.stdout)
        port = int(ws_url.rsplit(":", 1)[1])
        held = half_handshakes(port, 1100)
        time.sleep(0.5)
        stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(target))
        reply = stub.Check(health_pb2.HealthCheckRequest(), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
        with connect(ws_url, open_timeout=5) as ws:
            msgpack_arrays.unpackb(ws.recv(timeout=10))
            infer(ws)
    finally:
        for s in held:
            s.close()
        proc.kill()
        out = proc.communicate(timeout=30)[0]
    assert "Too many open files" not in out, out[-2000:]


# --------------------------------------------------------------------------- message bounds


def refusal(ws: Any, raw: bytes) -> str:
    ws.send(raw)
    text = ws.recv(timeout=30)
    assert isinstance(text, str), "expected the refusal as a text frame"
    return text


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        (
            msgpack.packb(
                {"eef_pos": {b"__ndarray__": True, b"data": b"", b"dtype": "f4,(", b"shape": [0]}}
            ),
            "INVALID_ARGUMENT: ",
        ),
        (msgpack.packb([{}] * (1 << 20)), "RESOURCE_EXHAUSTED: "),
    ],
    ids=["dtype-string-numpy-would-evaluate", "a-million-empty-maps"],
)
def test_messages_numpy_or_msgpack_would_work_hard_on_are_refused_first(
    door: PolicyServer, raw: bytes, expected: str
) -> None:
    with connect(url(door), open_timeout=5, max_size=None) as ws:
        msgpack_arrays.unpackb(ws.recv(timeout=10))
        assert refusal(ws, raw).startswith(expected)
    with connect(url(door), open_timeout=5) as ws:  # the door serves on
        msgpack_arrays.unpackb(ws.recv(timeout=10))
        infer(ws)
