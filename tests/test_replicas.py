"""Replicas (docs/scaling.md): a PolicyClient given several servers balances unary calls
round-robin over them; a replica killed with SIGKILL costs no episode (its session reconnects
to another replica, replays its history and gets the chunks the dead one would have sent; a
unary call in flight is retried elsewhere with the same seed); and a session outlives the
server's maximum connection age.

Every replica is a real ``xil serve`` process (``spawn_server``), so a kill is a kill."""

from __future__ import annotations

import os
import signal
import subprocess
import time
import urllib.request
from collections import defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from clients.client import PolicyClient, PolicyError, Session, resolve_target
from clients.sim.evaluate import EvalConfig, evaluate
from tests.conftest import SHIPPED_MODEL, SPEC, observation
from xil_cli.main import main
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.config import ConfigError, ServerConfig, TLSConfig, load_server_config
from xil_server.serving.process import spawn_server
from xil_server.serving.server import PolicyServer

LIST_POLICIES = "ListPolicies"
OPEN_SESSION = PolicyClient.session


@dataclass
class Replica:
    proc: subprocess.Popen[str]
    target: str
    metrics_url: str

    def metric(self, name: str, **labels: str) -> float:
        text = urllib.request.urlopen(self.metrics_url, timeout=5).read().decode()
        for family in text_string_to_metric_families(text):
            for sample in family.samples:
                if sample.name == name and all(
                    sample.labels.get(k) == v for k, v in labels.items()
                ):
                    return float(sample.value)
        return 0.0

    def calls(self, method: str) -> float:
        return self.metric("xil_responses_total", method=method, code="OK")

    def kill(self, how: signal.Signals = signal.SIGKILL) -> None:
        """SIGKILL: gone at once. SIGTERM: a drain, which cancels the open sessions once its
        grace period (``--drain-s``) is over; returns once the process has exited."""
        self.proc.send_signal(how)
        self.proc.wait(timeout=30)


# MKL's conditional numerical reproducibility: by default its matrix kernels may round a
# seeded request's actions differently (by one float32 ulp, about 2e-7 here) from one run to
# the next, on one server as on two; in its compatible mode they do not, so a chunk from
# another replica can be compared bit for bit with the one the dead replica sent.
REPRODUCIBLE = {**os.environ, "MKL_CBWR": "COMPATIBLE"}


def _spawn(args: list[str]) -> Replica:
    proc, target = spawn_server(
        [*args, "--port", "0", "--metrics-port", "0"],
        stdout=subprocess.PIPE,
        text=True,
        env=REPRODUCIBLE,
    )
    assert proc.stdout is not None
    for line in proc.stdout:  # printed before the ready file is written
        if "metrics on " in line:
            return Replica(proc, target, line.split("metrics on ")[1].strip())
    raise AssertionError("xil serve printed no metrics address")


@contextmanager
def replicas(*args_each: list[str]) -> Iterator[list[Replica]]:
    """One ``xil serve`` per argument list, started side by side; all stopped at the end."""
    with ThreadPoolExecutor(len(args_each)) as pool:
        started = list(pool.map(_spawn, args_each))
    try:
        yield started
    finally:
        for r in started:
            if r.proc.poll() is None:
                r.proc.kill()
            r.proc.wait(timeout=10)
            assert r.proc.stdout is not None
            r.proc.stdout.close()


def shipped(*more: str) -> list[str]:
    return ["--model", str(SHIPPED_MODEL), *more]


@pytest.fixture(scope="module")
def three() -> Iterator[list[Replica]]:
    """Three replicas of the shipped model that no test kills."""
    with replicas(shipped(), shipped(), shipped()) as started:
        yield started


def lift_obs(client: PolicyClient, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {name: rng.normal(size=shape).astype(dtype) for name, dtype, shape in client.declared}


def test_targets() -> None:
    """One server is left to gRPC as before; several are resolved to one balanced target;
    a resolver target passes through balanced; mistakes are named."""
    assert resolve_target("localhost:50051") == resolve_target(["localhost:50051"])
    assert not resolve_target("localhost:50051").balanced
    many = resolve_target(" localhost:5001, 127.0.0.1:5002 ,localhost:5001")
    assert many.target == "ipv4:127.0.0.1:5001,127.0.0.1:5002"
    assert many.balanced and many.authority == "localhost:5001"
    assert resolve_target(["[::1]:5001", "[::1]:5002"]).target == "ipv6:[::1]:5001,[::1]:5002"
    for target in ("dns:///policy.lab:50051", "ipv4:10.0.0.1:1,10.0.0.2:1"):
        assert resolve_target(target) == resolve_target([target])
        assert resolve_target(target).target == target and resolve_target(target).balanced
    with pytest.raises(ValueError, match="'localhost': expected HOST:PORT"):
        resolve_target("localhost,127.0.0.1:5002")
    with pytest.raises(ValueError, match="dns:/// or ipv4: target is balanced by itself"):
        resolve_target(["dns:///a:1", "b:2"])
    with pytest.raises(ValueError, match="no address family all of them"):
        resolve_target("127.0.0.1:5001,[::1]:5002")
    with pytest.raises(ValueError, match="does not resolve"):
        resolve_target("127.0.0.1:5001,no-such-host.invalid:5002")


def test_max_connection_age_config() -> None:
    assert load_server_config(None, {}).max_connection_age_s == 300
    assert ServerConfig(max_connection_age_s=None).max_connection_age_s is None
    with pytest.raises(ConfigError, match="max_connection_age_s"):
        load_server_config(None, {"max_connection_age_s": 0})


def test_unary_calls_round_robin_over_every_replica(
    three: list[Replica], capsys: pytest.CaptureFixture[str]
) -> None:
    before = [r.calls(LIST_POLICIES) for r in three]
    for server in (",".join(r.target for r in three), [r.target for r in three]):
        with PolicyClient(server, timeout_s=10) as client:
            client.wait_ready()
            time.sleep(0.2)  # every subchannel connected, not only the first
            for _ in range(9):
                client.list_policies()
    assert [r.calls(LIST_POLICIES) - b for r, b in zip(three, before, strict=True)] == [6] * 3
    # A dns:/// target is balanced by gRPC's round_robin too (one name, one address here).
    port = three[0].target.rsplit(":", 1)[1]
    with PolicyClient(f"dns:///localhost:{port}", timeout_s=10) as client:
        assert client.info.model == "lift-state-beso"
    # A replica down from the start (nothing listens on port 1) is passed over.
    with PolicyClient(["127.0.0.1:1", three[1].target], timeout_s=10) as client:
        for _ in range(4):
            assert client.list_policies().default_model == "lift-state-beso"
    # What `xil eval` / `xil info` do with --server.
    assert main(["info", "--server", ",".join(r.target for r in three)]) == 0
    assert '"model": "lift-state-beso"' in capsys.readouterr().out


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def test_tls_replicas_check_the_first_name(tiny_engine: PolicyEngine, tmp_path: Path) -> None:
    """Over TLS, a list's replicas are checked against its first entry's name: a certificate
    for DNS:localhost alone (no IP address) is accepted for localhost:P1,localhost:P2, though
    the channel connects to 127.0.0.1."""
    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
            "-days", "2", "-subj", "/CN=xil test CA", cwd=tmp_path)  # fmt: skip
    (tmp_path / "san.ext").write_text("subjectAltName=DNS:localhost\n")
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out",
            "server.csr", "-subj", "/CN=server", cwd=tmp_path)  # fmt: skip
    openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "san.ext",
            cwd=tmp_path)  # fmt: skip
    tls = TLSConfig(cert=tmp_path / "server.pem", key=tmp_path / "server.key")
    servers = [
        PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0, tls=tls)).start() for _ in range(2)
    ]
    try:
        ports = [s.target.rsplit(":", 1)[1] for s in servers]
        names = [f"localhost:{p}" for p in ports]
        with PolicyClient(names, tls_ca=tmp_path / "ca.pem", timeout_s=10) as client:
            for _ in range(4):
                assert client.predict(observation(SPEC, (2,)), seed=1).actions.shape == (4, 7)
        ok = {"method": "Predict", "code": "OK"}
        hits = [s.metrics.registry.get_sample_value("xil_responses_total", ok) for s in servers]
        assert hits == [2, 2]
        ips = ",".join(f"127.0.0.1:{p}" for p in ports)  # the certificate names no IP
        with (
            PolicyClient(ips, tls_ca=tmp_path / "ca.pem", timeout_s=2) as client,
            pytest.raises(PolicyError, match="DEADLINE_EXCEEDED"),  # never connects
        ):
            client.list_policies()
    finally:
        for s in servers:
            s.stop()


def test_seeded_predict_retried_on_another_replica_is_the_same() -> None:
    """A Predict in flight on a replica that is killed is retried on another one, which
    sends the actions the dead one would have sent (the same request, the same seed). The
    first replica holds each request 3 s (a batch waits to fill), so the kill lands mid-call."""
    with replicas(shipped("--max-wait-ms", "3000", "--max-batch-size", "8"), shipped()) as (
        slow,
        fast,
    ):
        with PolicyClient(fast.target, timeout_s=10) as one:
            obs = lift_obs(one)
            expected = one.predict(obs, seed=7).actions
        with (
            PolicyClient([slow.target, fast.target], timeout_s=20) as client,
            ThreadPoolExecutor(1) as pool,
        ):
            client.wait_ready()
            time.sleep(0.2)
            for _ in range(2):  # round-robin: one of two consecutive calls goes to `slow`
                start = time.monotonic()
                call = pool.submit(client.predict, obs, seed=7)
                try:
                    call.result(timeout=1.0)  # answered by `fast`
                except TimeoutError:
                    break  # held by `slow`
            assert call.running(), "no call reached the slow replica"
            slow.kill()
            actions = call.result(timeout=10).actions
            assert time.monotonic() - start < 3.0  # answered by `fast`, not after the wait
            np.testing.assert_array_equal(actions, expected)
            for _ in range(3):  # later calls go to the living replica
                np.testing.assert_array_equal(client.predict(obs, seed=7).actions, expected)


def record_sessions(
    monkeypatch: pytest.MonkeyPatch, after_chunk: Callable[[int | None, int], None]
) -> tuple[dict[int | None, list[np.ndarray]], list[Session]]:
    """Every chunk each session returns, keyed by its seed, and the sessions; after each chunk
    ``after_chunk(seed, chunks so far)`` runs."""
    chunks: dict[int | None, list[np.ndarray]] = defaultdict(list)
    sessions: list[Session] = []

    def session(
        self: PolicyClient,
        instruction: str = "",
        steps: Any = None,
        seed: Any = None,
        deadline_ms: Any = None,
    ):
        s = OPEN_SESSION(self, instruction, steps=steps, seed=seed, deadline_ms=deadline_ms)
        sessions.append(s)
        step = s.step

        def recorded(*args: Any, **kwargs: Any) -> Any:
            chunk = step(*args, **kwargs)
            if chunk is not None:
                chunks[seed].append(chunk.actions)
                after_chunk(seed, len(chunks[seed]))
            return chunk

        s.step = recorded  # type: ignore[method-assign]
        return s

    monkeypatch.setattr(PolicyClient, "session", session)
    return chunks, sessions


def hosting(group: list[Replica]) -> Replica:
    """The one replica with an open session (a session closed just before may take a moment
    to leave the gauge)."""
    deadline = time.monotonic() + 2.0
    while True:
        open_on = [r for r in group if r.proc.poll() is None and r.metric("xil_active_sessions")]
        if len(open_on) == 1 or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert len(open_on) == 1, f"{len(open_on)} replicas with an open session, 1 expected"
    return open_on[0]


def test_evaluation_survives_a_replica_killed_mid_episode(monkeypatch: pytest.MonkeyPatch) -> None:
    """`xil eval` against three replicas, one SIGKILLed in the middle of the second episode:
    every episode is in the report with the successes, lengths and actions of a run without
    the kill."""
    with replicas(shipped(), shipped(), shipped()) as group:
        cfg = EvalConfig(
            server=",".join(r.target for r in group), episodes=3, seed_start=100_000, horizon=120
        )
        ref_chunks, _ = record_sessions(monkeypatch, lambda seed, n: None)
        reference = evaluate(cfg, progress=False)
        killed: list[Replica] = []

        def kill_mid_episode(seed: int | None, n: int) -> None:
            if seed == cfg.seed_start + 1 and n == 2:
                killed.append(hosting(group))
                killed[0].kill()

        chunks, sessions = record_sessions(monkeypatch, kill_mid_episode)
        report = evaluate(cfg, progress=False)

    assert killed and killed[0].proc.returncode == -signal.SIGKILL
    assert sum(s.reconnected for s in sessions) == 1  # the second episode's session
    assert report["episodes"] == 3 and reference["successes"] == 3
    assert report["per_episode"] == reference["per_episode"]
    assert chunks.keys() == ref_chunks.keys()
    for seed, got in chunks.items():
        assert len(got) == len(ref_chunks[seed])
        for a, b in zip(got, ref_chunks[seed], strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"episode {seed}")


@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGTERM], ids=lambda h: h.name)
def test_session_failover_replays_the_observation_history(
    tiny_model: Path, how: signal.Signals
) -> None:
    """With an observation history of 2 (the tiny model), a session whose replica is killed,
    or drained past its grace period, reconnects to the other one and replays its last frames
    there, so the window and the seeded noise of every later chunk are those the lost replica
    would have used."""
    frames = [observation(SPEC, seed=i) for i in range(10)]
    predict = [i % 3 != 1 for i in range(10)]  # some frames only join the history

    def run(client: PolicyClient, at_frame: Callable[[int], None]) -> tuple[list[Any], int]:
        out = []
        with client.session(seed=11) as session:
            for i, (frame, want) in enumerate(zip(frames, predict, strict=True)):
                at_frame(i)
                chunk = session.step(frame, predict=want)
                assert (chunk is not None) == want
                if chunk is not None:
                    out.append(chunk.actions)
            return out, session.reconnected

    serve = ["--model", str(tiny_model), "--drain-s", "0.2"]
    with replicas(serve, serve) as group:
        with PolicyClient(group[1].target, timeout_s=10) as one:
            expected, _ = run(one, lambda i: None)
        with PolicyClient([r.target for r in group], timeout_s=10) as client:
            got, reconnected = run(client, lambda i: hosting(group).kill(how) if i == 5 else None)
    assert reconnected == 1
    assert len(got) == len(expected) == sum(predict)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)


def test_session_outlives_the_max_connection_age(three: list[Replica]) -> None:
    """A server with a 0.5 s maximum connection age (0.2 s grace) ends a session's
    connection several times; the session reconnects each time and its seeded chunks are
    those of a server without the limit. Unary calls go on meanwhile."""
    with replicas(shipped("--set", "max_connection_age_s=0.5", "--drain-s", "0.2")) as (aged,):

        def run(client: PolicyClient) -> tuple[list[np.ndarray], int]:
            obs = [lift_obs(client, seed=i) for i in range(20)]
            with client.session(seed=5) as session:
                out = []
                for frame in obs:
                    chunk = session.step(frame)
                    assert chunk is not None
                    out.append(chunk.actions)
                    client.predict(frame, seed=1)
                    time.sleep(0.1)
                return out, session.reconnected

        with PolicyClient(aged.target, timeout_s=10) as client:
            got, reconnected = run(client)
        with PolicyClient(three[0].target, timeout_s=10) as client:
            expected, unaged = run(client)
    assert reconnected >= 1 and unaged == 0
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)
