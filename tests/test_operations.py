"""Operating the server: drain on SIGTERM, killed clients, idle sessions, start-up refusals,
TLS and mutual TLS, metrics, a model repository, batching, deadlines, and a client session
that survives a server restart."""

from __future__ import annotations

import functools
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.client import PolicyClient, PolicyError
from tests.conftest import ROOT, SPEC, observation, tiny_config, write_model
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.export.onnx import export_model
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving.batcher import BATCHED_ATOL
from xil_server.serving.config import ServerConfig
from xil_server.serving.process import spawn_server
from xil_server.serving.run import load_models
from xil_server.serving.server import PolicyServer

SLOW_STEPS = 3000  # about a second of denoising for the tiny model


def start(args: list[str]) -> tuple[subprocess.Popen[str], str]:
    """`xil serve ARGS` in a subprocess; returns it and its target once it is serving."""
    pipe = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    return spawn_server(args, timeout_s=60, cwd=ROOT, **pipe)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def health_status(target: str, service: str = "") -> int:
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(target))
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status


@pytest.fixture(scope="module")
def slow_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = tiny_config(head={"type": "beso", "max_steps": SLOW_STEPS})
    return write_model(tmp_path_factory.mktemp("slow") / "slow", cfg)


# --------------------------------------------------------------------------- drain


def test_sigterm_drains_without_losing_an_in_flight_request(
    slow_model: Path, tmp_path: Path
) -> None:
    # Generous limits: on a busy machine the slow request takes longer, never too little.
    metrics_port = free_port()
    args = ["--model", str(slow_model), "--port", "0", "--drain-s", "120"]
    proc, target = start([*args, "--metrics-port", str(metrics_port)])
    result: dict[str, object] = {}
    sending = threading.Event()

    def slow_request() -> None:
        with PolicyClient(target, timeout_s=120) as client:
            _ = client.info  # connected, contract fetched: the next call goes straight out
            sending.set()
            result["chunk"] = client.predict(observation(SPEC, (2,)), steps=SLOW_STEPS)

    thread = threading.Thread(target=slow_request)
    thread.start()
    assert sending.wait(timeout=60)
    # The model's worker has started the slow request (the warm-up was the first batch).
    queue_count = 'xil_request_phase_seconds_count{model="slow",phase="queue"}'
    wait_for(lambda: metric(scrape(metrics_port), queue_count) >= 2, timeout_s=60)
    proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 60  # generous: a loaded machine delays, never breaks it
    while health_status(target) != health_pb2.HealthCheckResponse.NOT_SERVING:
        assert time.monotonic() < deadline, "health never turned NOT_SERVING"
        time.sleep(0.02)
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(target))
    request = pb.PredictRequest(observations=tensors.encode_map(observation(SPEC, (2,))))
    with pytest.raises(grpc.RpcError) as refused:
        stub.Predict(request, timeout=5)  # new work is refused while draining
    assert refused.value.code() == grpc.StatusCode.UNAVAILABLE
    assert "draining" in (refused.value.details() or "")
    thread.join(timeout=120)
    assert proc.wait(timeout=120) == 0
    assert result["chunk"].actions.shape == (4, 7)  # type: ignore[attr-defined]
    assert "xil serve: stopped\n" in proc.communicate()[0]


# --------------------------------------------------------------------------- sessions


CLIENT_THEN_HANG = """
import sys, time
import numpy as np
from clients.client import PolicyClient
client = PolicyClient(sys.argv[1])
session = client.session()
obs = {o.name: np.zeros(tuple(o.shape), o.dtype) for o in client.info.observations}
session.step(obs)
print("stepped", flush=True)
time.sleep(600)
"""


@pytest.fixture()
def local_server(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    server = PolicyServer(
        {"tiny": tiny_engine}, ServerConfig(port=0, sessions={"idle_timeout_s": 1.0})
    ).start()
    yield server
    server.stop()


def wait_for(predicate, timeout_s: float = 10) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.05)


def test_killed_client_frees_its_session(local_server: PolicyServer) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", CLIENT_THEN_HANG, local_server.target],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().strip() == "stepped"
    assert len(local_server.sessions) == 1
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    wait_for(lambda: len(local_server.sessions) == 0)


def test_idle_session_is_closed(local_server: PolicyServer) -> None:
    with PolicyClient(local_server.target) as client:
        session = client.session()
        assert session.step(observation(SPEC)) is not None
        assert len(local_server.sessions) == 1
        wait_for(lambda: len(local_server.sessions) == 0, timeout_s=5)
        with pytest.raises(PolicyError) as info:
            session.reconnects = 0
            session.step(observation(SPEC))
        # The status names why: the idle timeout, not a bare CANCELLED.
        assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
        assert "idle timeout" in str(info.value)


def test_episode_reset_never_touches_another_session(local_server: PolicyServer) -> None:
    frames = [observation(SPEC, seed=i) for i in range(3)]
    with PolicyClient(local_server.target) as client:
        a, b = client.session(seed=1), client.session(seed=1)
        first = [a.step(frames[0]), b.step(frames[0])]
        b.reset(seed=1)  # b starts over; a's history and noise stream are untouched
        a_next = a.step(frames[1])
        with PolicyClient(local_server.target) as other:
            ref = other.session(seed=1)
            ref.step(frames[0])
            expected = ref.step(frames[1])
        assert first[0] is not None and first[1] is not None
        np.testing.assert_allclose(a_next.actions, expected.actions, atol=1e-5)  # type: ignore[union-attr]


# --------------------------------------------------------------------------- start-up refusals


def test_corrupt_model_directory_is_refused_at_startup(tmp_path: Path) -> None:
    model = write_model(tmp_path / "broken", tiny_config())
    (model / "model.safetensors").write_bytes(b"not safetensors at all")
    for args in (["--model", str(model)], ["--models", str(tmp_path)]):
        out = subprocess.run(
            [sys.executable, "-m", "xil_cli", "serve", "--port", "0", *args],
            cwd=ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert out.returncode == 2, out.stderr
        assert "model.safetensors" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("flag", "fragment"),
    [
        (["--max-batch-size", "0"], "batching.max_batch_size"),
        (["--set", "sessions.idle_timeout_s=-1"], "sessions.idle_timeout_s"),
        (["--set", "no_such_field=1"], "no_such_field"),
        (["--tls-cert", "/nonexistent.pem", "--tls-key", "/nonexistent.key"], "tls.cert"),
    ],
)
def test_invalid_server_config_is_refused_with_the_field(flag: list[str], fragment: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "xil_cli", "serve", "--port", "0", *flag],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert fragment in out.stderr, out.stderr


def documented_server_defaults() -> dict[str, float]:
    """README's server-config table, the rows whose defaults are plain numbers:
    ``| `a` / `b` (`--flag`) | 1 / 2 | ...`` -> {"a": 1.0, "b": 2.0}."""
    out: dict[str, float] = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("`"):
            continue
        names = re.findall(r"`([a-z_.]+)`", cells[0].split("(")[0])
        values = cells[1].split(" / ")
        if len(names) == len(values) and all(re.fullmatch(r"[0-9.]+", v) for v in values):
            out.update(zip(names, map(float, values), strict=True))
    return out


def test_readme_server_defaults_are_the_real_defaults() -> None:
    documented = documented_server_defaults()
    assert {"threads", "batching.max_wait_ms", "sessions.max_sessions"} <= set(documented)
    config = ServerConfig()
    for name, value in documented.items():
        real = functools.reduce(getattr, name.split("."), config)
        assert real == value, f"README says {name} defaults to {value}, ServerConfig has {real}"


# --------------------------------------------------------------------------- TLS


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
            "-days", "2", "-subj", "/CN=xil test CA", cwd=d)  # fmt: skip
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("server", "client"):
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
                f"{name}.csr", "-subj", f"/CN={name}", cwd=d)  # fmt: skip
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext",
                cwd=d)  # fmt: skip
    return d


def test_tls_and_mutual_tls(tiny_engine: PolicyEngine, pki: Path) -> None:
    tls = {"cert": pki / "server.pem", "key": pki / "server.key"}
    server = PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0, tls=tls)).start()
    try:
        with PolicyClient(server.target, tls_ca=pki / "ca.pem", timeout_s=10) as client:
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
        with PolicyClient(server.target, timeout_s=2) as plain, pytest.raises(PolicyError):
            _ = plain.info  # a plaintext client cannot talk to a TLS server
    finally:
        server.stop()
    mtls = {**tls, "client_ca": pki / "ca.pem"}
    server = PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0, tls=mtls)).start()
    try:
        with (
            PolicyClient(server.target, tls_ca=pki / "ca.pem", timeout_s=2) as anonymous,
            pytest.raises(PolicyError),
        ):
            _ = anonymous.info  # no client certificate
        with PolicyClient(
            server.target, tls_ca=pki / "ca.pem", tls_cert=pki / "client.pem",
            tls_key=pki / "client.key", timeout_s=10,
        ) as client:  # fmt: skip
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
    finally:
        server.stop()


# --------------------------------------------------------------------------- metrics, batching


def scrape(port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
        return reply.read().decode()


def metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " ") or (
            line.startswith(name + "{") and line.split(" ")[0] == name
        ):
            return float(line.rsplit(" ", 1)[1])
    for line in text.splitlines():
        if line.split(" ")[0] == name:
            return float(line.rsplit(" ", 1)[1])
    raise KeyError(name)


def test_metrics_and_batching(tiny_engine: PolicyEngine) -> None:
    config = ServerConfig(port=0, metrics_port=0, batching={"max_batch_size": 8, "max_wait_ms": 50})
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    try:
        window = observation(SPEC, (2,))
        with PolicyClient(server.target) as client:
            solo = client.predict(window, seed=5).actions
            results: dict[int, np.ndarray] = {}

            def call(seed: int) -> None:
                results[seed] = client.predict(window, seed=seed).actions

            threads = [threading.Thread(target=call, args=(s,)) for s in range(5, 13)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            with client.session() as session:
                session.step(observation(SPEC))
                assert server.metrics_port is not None
                text = scrape(server.metrics_port)
                assert metric(text, "xil_active_sessions") == 1
            with pytest.raises(PolicyError):
                client.predict(window, steps=0)
        # Batched == alone within the documented bound (docs/operations.md).
        bound = BATCHED_ATOL * tiny_engine.normalizer.actions.scale
        assert (np.abs(results[5] - solo) <= bound).all()
        text = scrape(server.metrics_port)
        assert metric(text, 'xil_batch_size_count{model="tiny"}') >= 3
        # 8 concurrent requests with a 50 ms window: some ran together.
        assert metric(text, 'xil_batch_size_sum{model="tiny"}') > metric(
            text, 'xil_batch_size_count{model="tiny"}'
        )
        for phase in ("queue", "inference", "codec"):
            assert (
                metric(text, f'xil_request_phase_seconds_count{{model="tiny",phase="{phase}"}}') > 0
            )
        assert metric(text, 'xil_responses_total{code="OK",method="Predict"}') >= 9
        assert metric(text, 'xil_responses_total{code="OUT_OF_RANGE",method="Predict"}') == 1
    finally:
        server.stop()


def test_expired_work_is_not_run(slow_model: Path) -> None:
    # Request mode: in step mode the hasty request would board the slow one's flight.
    server = PolicyServer(
        {"slow": load_engine(slow_model, threads=1)},
        ServerConfig(port=0, batching={"mode": "request"}),
    ).start()
    try:
        with PolicyClient(server.target, timeout_s=120) as client:
            window = observation(SPEC, (2,))
            slow = threading.Thread(target=lambda: client.predict(window, steps=SLOW_STEPS))
            slow.start()
            time.sleep(0.2)  # the worker is busy with the slow request
            hasty = PolicyClient(server.target, timeout_s=0.3)
            with pytest.raises(PolicyError) as info:
                hasty.predict(window, steps=1)
            assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            slow.join()
        batches = server.metrics.batch_size.labels("slow")._sum.get()  # type: ignore[attr-defined]
        assert batches == 2  # the warm-up and the slow request: the expired one never ran
    finally:
        server.stop()


# --------------------------------------------------------------------------- model repository


def test_model_repository(tmp_path: Path, tiny_model: Path) -> None:
    repo = tmp_path / "repo"
    write_model(repo / "beso-a", tiny_config(), seed=1)
    export_model(tiny_model, repo / "tiny-onnx")
    server = PolicyServer(
        load_models(ServerConfig(models=repo)), ServerConfig(port=0, default_model="beso-a")
    ).start()
    try:
        with PolicyClient(server.target) as client:
            listing = client.list_policies()
            assert [p.model for p in listing.policies] == ["beso-a", "tiny-onnx"]
            assert [p.runtime for p in listing.policies] == ["torch", "onnxruntime"]
            assert listing.default_model == "beso-a"
            assert client.info.model == "beso-a"
        with PolicyClient(server.target, model="tiny-onnx") as onnx:
            assert onnx.info.runtime == "onnxruntime"
            assert onnx.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
        for name in ("beso-a", "tiny-onnx"):
            assert health_status(server.target, f"xil.v1.PolicyService/{name}") == 1
    finally:
        server.stop()


# --------------------------------------------------------------------------- client resilience


def test_session_survives_a_server_restart(tiny_model: Path, tmp_path: Path) -> None:
    port = str(free_port())
    proc, target = start(["--model", str(tiny_model), "--port", port])
    frames = [observation(SPEC, seed=i) for i in range(4)]
    try:
        with PolicyClient(target, timeout_s=30) as client:
            session = client.session(seed=3)
            session.step(frames[0])
            session.step(frames[1])
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            proc, _ = start(["--model", str(tiny_model), "--port", port])
            chunk = session.step(frames[2])  # reconnects, replays frames[1], continues
            assert session.reconnected == 1
            after = session.step(frames[3])  # and goes on as usual
            # The same episode as one that never broke: same history, same noise stream.
            unbroken = client.session(seed=3)
            want = [unbroken.step(f) for f in frames]
            assert chunk is not None and after is not None
            np.testing.assert_array_equal(chunk.actions, want[2].actions)  # type: ignore[union-attr]
            np.testing.assert_array_equal(after.actions, want[3].actions)  # type: ignore[union-attr]
    finally:
        proc.kill()
        proc.wait()


def test_unary_calls_wait_out_a_short_outage(tiny_model: Path, tmp_path: Path) -> None:
    port = str(free_port())
    with PolicyClient(f"127.0.0.1:{port}", timeout_s=30) as client:
        starter = threading.Timer(
            1.0,
            lambda: holder.append(start(["--model", str(tiny_model), "--port", port])[0]),
        )
        holder: list[subprocess.Popen[str]] = []
        starter.start()
        try:
            # Sent while nothing listens: waits for the server instead of failing at once.
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
        finally:
            starter.join()
            for p in holder:
                p.kill()
                p.wait()


def test_concurrent_rpc_cap(slow_model: Path) -> None:
    config = ServerConfig(port=0, max_concurrent_rpcs=1, max_workers=8)
    server = PolicyServer({"slow": load_engine(slow_model, threads=1)}, config).start()
    try:
        window = observation(SPEC, (2,))
        with PolicyClient(server.target, timeout_s=120) as client:
            slow = threading.Thread(target=lambda: client.predict(window, steps=SLOW_STEPS))
            slow.start()
            wait_for(lambda: len(server.core.work) == 1)  # the one allowed request runs
            stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))
            request = pb.PredictRequest(observations=tensors.encode_map(window))
            with pytest.raises(grpc.RpcError) as info:
                stub.Predict(request, timeout=10)
            assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "limit of 1 requests in progress" in (info.value.details() or "")
            # Info and health are not work: never charged to the cap.
            assert stub.GetPolicyInfo(pb.GetPolicyInfoRequest(), timeout=10).model == "slow"
            assert health_status(server.target) == health_pb2.HealthCheckResponse.SERVING
            slow.join()
            assert client.predict(window).actions.shape == (4, 7)  # capacity is back
    finally:
        server.stop()
