"""Hostile clients and faults against the real server on loopback: each test reproduces one
kind of traffic (or fault) that used to lock clients out, leak, hang or answer wrongly with
OK, and checks the server's answer to it. Raw channels speak to the methods directly, so a
test can send what the project's client never would (no message, garbage bytes)."""

from __future__ import annotations

import gc
import logging
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.client import PolicyClient, PolicyError
from tests.conftest import ROOT, SPEC, observation, tiny_config, write_model
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.checkpoint import WEIGHTS_FILE, CheckpointError, load_checkpoint
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.serving.batcher import BATCHED_ATOL, MODES
from xil_server.serving.config import ConfigError, ServerConfig, load_server_config
from xil_server.serving.process import spawn_server
from xil_server.serving.run import SHIPPED_MODEL
from xil_server.serving.server import PolicyServer

TOKEN = "hostile-test-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
PREDICT = "/xil.v1.PolicyService/Predict"
STREAM = "/xil.v1.PolicyService/StreamActions"
FIRST_MESSAGE_S = 1.0
SLOW_STEPS = 1000  # a few tenths of a second of denoising for the tiny model


def good_window() -> dict[str, pb.Tensor]:
    return tensors.encode_map(observation(SPEC, (2,)))


def good_request(**options: Any) -> pb.PredictRequest:
    return pb.PredictRequest(observations=good_window(), options=pb.RequestOptions(**options))


def health_ok(target: str) -> bool:
    stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(target))
    reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
    return bool(reply.status == health_pb2.HealthCheckResponse.SERVING)


def wait_for(predicate: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.05)


class Stalled:
    """A call that sends its headers and then nothing (until ``close``)."""

    def __init__(self, channel: grpc.Channel, method: str, metadata: Any = ()) -> None:
        self.requests: queue.Queue[bytes | None] = queue.Queue()
        self.call = channel.stream_stream(method)(
            iter(self.requests.get, None), metadata=metadata, timeout=30
        )

    def outcome(self) -> grpc.StatusCode:
        try:
            list(self.call)
        except grpc.RpcError as err:
            return err.code()  # type: ignore[no-any-return]
        return grpc.StatusCode.OK

    def close(self) -> None:
        self.requests.put(None)
        self.call.cancel()


@pytest.fixture(scope="module")
def hostile(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    config = ServerConfig(
        port=0,
        auth_tokens=(TOKEN,),
        max_workers=40,
        max_concurrent_rpcs=8,
        first_message_s=FIRST_MESSAGE_S,
        sessions={"max_sessions": 8, "idle_timeout_s": 30},
    )
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def stub(hostile: PolicyServer) -> pb_grpc.PolicyServiceStub:
    return pb_grpc.PolicyServiceStub(grpc.insecure_channel(hostile.target))


# --------------------------------------------------------------------------- 1. stalled calls


@pytest.mark.parametrize("metadata", [AUTH, ()], ids=["authenticated", "no token"])
def test_stalled_calls_hold_no_slot_and_are_dropped(
    hostile: PolicyServer, stub: pb_grpc.PolicyServiceStub, metadata: Any
) -> None:
    channel = grpc.insecure_channel(hostile.target)
    # More than the 8 work slots (so they must not take one before their message), fewer
    # than the server's 30 threads for PolicyService calls.
    stalled = [Stalled(channel, PREDICT, metadata) for _ in range(24)]
    try:
        time.sleep(0.3)  # all of them have arrived
        assert health_ok(hostile.target)
        reply = stub.Predict(good_request(), timeout=10, metadata=AUTH)
        assert tensors.decode(reply.chunk.actions).shape == (4, 7)
        # Dropped within the bound, with a status naming it (authenticated), or refused at
        # once (no token).
        start = time.monotonic()
        codes = {s.outcome() for s in stalled}
        assert time.monotonic() - start < FIRST_MESSAGE_S + 5
        expected = (
            grpc.StatusCode.DEADLINE_EXCEEDED if metadata else grpc.StatusCode.UNAUTHENTICATED
        )
        assert codes == {expected}
    finally:
        for s in stalled:
            s.close()


def test_stalled_health_checks_are_bounded_too(
    hostile: PolicyServer, stub: pb_grpc.PolicyServiceStub
) -> None:
    # Health is open to anyone: stalled checks take only the threads kept for health, and
    # only for a second; PolicyService calls go on meanwhile.
    channel = grpc.insecure_channel(hostile.target)
    stalled = [Stalled(channel, "/grpc.health.v1.Health/Check") for _ in range(30)]
    try:
        time.sleep(0.3)
        reply = stub.Predict(good_request(), timeout=10, metadata=AUTH)
        assert tensors.decode(reply.chunk.actions).shape == (4, 7)
        codes = {s.outcome() for s in stalled}
        # Dropped at the bound, or pushed out of the waiting room by a newer probe.
        assert codes <= {
            grpc.StatusCode.DEADLINE_EXCEEDED,
            grpc.StatusCode.RESOURCE_EXHAUSTED,
        }, codes
        wait_for(lambda: health_ok(hostile.target))
    finally:
        for s in stalled:
            s.close()


# --------------------------------------------------------------------------- 2. empty token file


def test_blank_token_file_refuses_to_start(tmp_path: Path) -> None:
    blank = tmp_path / "tokens.txt"
    blank.write_text("\n   \n\n")
    with pytest.raises(ConfigError) as info:
        load_server_config(None, {"auth_token_file": str(blank)})
    assert str(blank) in str(info.value) and "no token" in str(info.value)


# --------------------------------------------------------------------------- 3. exclusive bind


def test_second_server_on_a_used_port_fails(hostile: PolicyServer, tiny_model: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "xil_cli", "serve", "--model", str(tiny_model),
         "--port", str(hostile.port)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert "address in use" in out.stderr and "Traceback" not in out.stderr


# --------------------------------------------------------------------------- 4. aborted streams


def garbage_streams(target: str, count: int, cancel: bool, wave: int | None = None) -> list[Any]:
    """Streams whose first message is not a StreamRequest; closed (or cancelled) after it.
    Each is refused with INVALID_ARGUMENT before a session opens. ``wave``: open at most that
    many at once; None opens all ``count`` at once."""
    channel = grpc.insecure_channel(target)
    calls: list[Any] = []
    wave = wave or count
    for first in range(0, count, wave):
        batch = []
        for _ in range(min(wave, count - first)):
            requests: queue.Queue[bytes | None] = queue.Queue()
            requests.put(b"\xff\xff\xff\xff garbage")
            if not cancel:
                requests.put(None)
            batch.append(channel.stream_stream(STREAM)(iter(requests.get, None), metadata=AUTH))
        for call in batch:
            if cancel:
                time.sleep(0.005)
                call.cancel()
            else:
                with pytest.raises(grpc.RpcError) as info:
                    list(call)
                assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        calls += batch
    return calls


def test_aborted_streams_leak_no_session(hostile: PolicyServer) -> None:
    garbage_streams(hostile.target, 50, cancel=True)
    wait_for(lambda: len(hostile.sessions) == 0)  # cancelled streams leave none behind
    # Closed streams, as many at once as the cap (8) admits: a session held past its
    # stream's end would refuse a later wave.
    garbage_streams(hostile.target, 48, cancel=False, wave=hostile.sessions.max_sessions)
    wait_for(lambda: len(hostile.sessions) == 0)
    # The limit (8) is free: real sessions open.
    with PolicyClient(hostile.target, token=TOKEN) as client:
        sessions = [client.session() for _ in range(8)]
        assert sessions[0].step(observation(SPEC)) is not None
        for s in sessions:
            s.close()


def test_garbage_frame_is_an_in_stream_error(hostile: PolicyServer) -> None:
    channel = grpc.insecure_channel(hostile.target)
    frame = pb.StreamRequest(
        frame=pb.Frame(observations=tensors.encode_map(observation(SPEC)), predict=True)
    )
    messages = [
        pb.StreamRequest(reset=pb.Reset()).SerializeToString(),
        b"\xff\xff\xff",
        b"\x0a\xff",
        frame.SerializeToString(),
    ]
    replies = [pb.StreamResponse.FromString(r) for r in channel.stream_stream(STREAM)(iter(messages), metadata=AUTH, timeout=10)]  # fmt: skip
    kinds = [r.WhichOneof("result") for r in replies]
    assert kinds == ["ack", "error", "error", "chunk"]
    assert replies[1].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "not a valid xil.v1.StreamRequest" in replies[1].error.message


def test_no_call_state_is_retained(hostile: PolicyServer) -> None:
    """What aborted, refused and stalled calls leave behind: nothing once they are gone."""
    garbage_streams(hostile.target, 30, cancel=True)
    channel = grpc.insecure_channel(hostile.target)
    stalled = [Stalled(channel, PREDICT, AUTH) for _ in range(10)]
    time.sleep(0.2)
    for s in stalled:
        s.close()
    wait_for(lambda: len(hostile.sessions) == 0 and len(hostile.core.threads) == 0)
    gc.collect()
    contexts = [o for o in gc.get_objects() if type(o).__name__ == "_Context"]
    live = [c for c in contexts if c.is_active()]
    assert not live, f"{len(live)} call contexts of finished calls are still referenced"


# --------------------------------------------------------------------------- 5. drain


def test_sigterm_ends_within_drain_s_whatever_is_open(tiny_model: Path) -> None:
    drain_s = 2.0
    proc, target = spawn_server(
        ["--model", str(tiny_model), "--port", "0", "--drain-s", str(drain_s)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        garbage_streams(target, 30, cancel=True)  # what used to leak
        channel = grpc.insecure_channel(target)
        stalled = [Stalled(channel, STREAM) for _ in range(5)]
        client = PolicyClient(target)
        open_sessions = [client.session() for _ in range(3)]  # open, idle
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=drain_s + 20) == 0
        took = time.monotonic() - sent
        assert took < drain_s + 5, f"exit {took:.1f} s after SIGTERM"
        print(f"exit {took:.2f} s after SIGTERM with drain_s {drain_s}")
        del stalled, open_sessions
    finally:
        proc.kill()
        proc.wait()


# --------------------------------------------------------------------------- 7. non-finite


@pytest.mark.parametrize("value", [1e21, 1e30, 3e38])
def test_finite_inputs_beyond_normalization_are_refused(
    stub: pb_grpc.PolicyServiceStub, value: float
) -> None:
    obs = {**good_window(), "eef_pos": tensors.encode(np.full((2, 3), value, np.float32))}
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(pb.PredictRequest(observations=obs), timeout=10, metadata=AUTH)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "'eef_pos'" in info.value.details() and "bound" in info.value.details()


def test_non_finite_actions_are_never_returned(tiny_model: Path) -> None:
    # A fault no real input reaches any more (inputs are bounded): a runtime that starts
    # returning NaN. Injected by wrapping the real runtime's denoise (the torch runtime's
    # device loop calls denoise_on_device).
    engine = load_engine(tiny_model)
    server = PolicyServer({"tiny": engine}, ServerConfig(port=0)).start()
    real = engine.runtime.denoise_on_device  # type: ignore[attr-defined]
    try:
        engine.runtime.denoise_on_device = lambda c, x, level: real(c, x, level) * np.nan  # type: ignore[attr-defined]
        with PolicyClient(server.target) as client:
            with pytest.raises(PolicyError) as info:
                client.predict(observation(SPEC, (2,)))
            assert info.value.code == grpc.StatusCode.INTERNAL
            assert "'tiny'" in info.value.message and "non-finite" in info.value.message
            assert server.metrics.nonfinite.labels("tiny")._value.get() == 1  # type: ignore[attr-defined]
            engine.runtime.denoise_on_device = real  # type: ignore[attr-defined]
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
    finally:
        server.stop()


# --------------------------------------------------------------------------- 8. NaN weights


def test_nan_weights_are_refused_at_load(tmp_path: Path) -> None:
    model = write_model(tmp_path / "nan", tiny_config())
    file = model / WEIGHTS_FILE
    raw = bytearray(file.read_bytes())
    header = 8 + int.from_bytes(raw[:8], "little")
    raw[header:] = b"\xff" * (len(raw) - header)  # every float is NaN
    file.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(model)
    assert str(file) in str(info.value) and "non-finite" in str(info.value)
    assert "tensor '" in str(info.value)


# --------------------------------------------------------------------------- 9. impossible shapes


IMPOSSIBLE = pb.Tensor(dtype="float32", shape=[0, 1 << 62, 1 << 62])


def test_impossible_shape_is_invalid_argument(
    hostile: PolicyServer, stub: pb_grpc.PolicyServiceStub
) -> None:
    obs = {**good_window(), "eef_pos": IMPOSSIBLE}
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(pb.PredictRequest(observations=obs), timeout=10, metadata=AUTH)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "'eef_pos'" in info.value.details()
    frame = tensors.encode_map(observation(SPEC))
    requests = [
        pb.StreamRequest(reset=pb.Reset()),
        pb.StreamRequest(frame=pb.Frame(observations={**frame, "eef_pos": IMPOSSIBLE}, predict=True)),
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True)),
    ]  # fmt: skip
    replies = list(stub.StreamActions(iter(requests), timeout=10, metadata=AUTH))
    assert [r.WhichOneof("result") for r in replies] == ["ack", "error", "chunk"]
    assert replies[1].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]


# --------------------------------------------------------------------------- 10. echoes, log flood


def test_refusals_echo_capped_client_strings(stub: pb_grpc.PolicyServiceStub) -> None:
    long_key = {**good_window(), "k" * 20_000: tensors.encode(np.zeros(1, np.float32))}
    many_keys = {**good_window(), **{f"key{i}": pb.Tensor() for i in range(40_000)}}
    for obs, fragment in ((long_key, "1 unknown"), (many_keys, "40000 unknown")):
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(pb.PredictRequest(observations=obs), timeout=30, metadata=AUTH)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
        assert fragment in info.value.details() and len(info.value.details()) < 2100
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(good_request(model="m" * 10_000), timeout=10, metadata=AUTH)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND
    assert len(info.value.details()) < 2100


def test_undecodable_messages_are_invalid_argument_without_a_log_flood(
    hostile: PolicyServer, caplog: pytest.LogCaptureFixture
) -> None:
    raw = grpc.insecure_channel(hostile.target).unary_unary(PREDICT)
    with caplog.at_level(logging.WARNING):
        for _ in range(40):
            with pytest.raises(grpc.RpcError) as info:
                raw(b"\xff\xff\xff\xff not a protobuf", timeout=10, metadata=AUTH)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert "not a valid xil.v1.PredictRequest" in info.value.details()
    lines = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(lines) <= 2, [r.getMessage() for r in lines]
    assert not any(r.exc_info for r in lines)


# --------------------------------------------------------------------------- 13. huge maps


def test_a_million_map_entries_are_refused_before_parsing(hostile: PolicyServer) -> None:
    entry = pb.PredictRequest(observations={"k": pb.Tensor()}).SerializeToString()
    raw = good_request().SerializeToString() + entry * 1_000_000  # 6 MB, a million entries
    channel = grpc.insecure_channel(hostile.target)
    with pytest.raises(grpc.RpcError) as info:
        channel.unary_unary(PREDICT)(raw, timeout=30, metadata=AUTH)
    # grpc-core refuses it before buffering it: the receive limit is the largest request
    # any served model takes, and its message names both sizes.
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert f"({len(raw)} vs. {hostile.receive_limit})" in info.value.details()


# --------------------------------------------------------------------------- 11. frame model


def test_frame_naming_another_model_is_refused(stub: pb_grpc.PolicyServiceStub) -> None:
    frame = tensors.encode_map(observation(SPEC))
    other = pb.RequestOptions(model="../../etc/passwd")
    requests = [
        pb.StreamRequest(reset=pb.Reset()),
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True, options=other)),
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True, options=pb.RequestOptions(model="tiny"))),
    ]  # fmt: skip
    replies = list(stub.StreamActions(iter(requests), timeout=10, metadata=AUTH))
    assert [r.WhichOneof("result") for r in replies] == ["ack", "error", "chunk"]
    assert replies[1].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "'tiny'" in replies[1].error.message


# --------------------------------------------------------------------------- 12. the batcher


@pytest.fixture(scope="module")
def slow_engine(tmp_path_factory: pytest.TempPathFactory) -> PolicyEngine:
    cfg = tiny_config(head={"type": "beso", "max_steps": SLOW_STEPS})
    return load_engine(write_model(tmp_path_factory.mktemp("slow") / "slow", cfg), threads=1)


def slow_server(engine: PolicyEngine, **batching: Any) -> PolicyServer:
    config = ServerConfig(port=0, batching={"max_batch_size": 1, **batching})
    return PolicyServer({"slow": engine}, config).start()


def running(server: PolicyServer) -> bool:
    """The slow model is running a request (the one the test sent): a batch of its worker,
    or a request run inline in its RPC thread."""
    return server.models["slow"].batcher.busy()


def test_queue_is_bounded_and_cancelled_work_is_not_run(slow_engine: PolicyEngine) -> None:
    server = slow_server(slow_engine, max_queue=2)
    try:
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))
        slow = stub.Predict.future(good_request(denoising_steps=SLOW_STEPS), timeout=60)
        wait_for(lambda: running(server))
        queued = [
            stub.Predict.future(good_request(denoising_steps=1), timeout=60) for _ in range(2)
        ]
        wait_for(lambda: len(server.models["slow"].batcher) == 2)
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(good_request(denoising_steps=1), timeout=10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "queued" in info.value.details()
        queued[0].cancel()  # the client gives up: its queued job must not run
        batcher = server.models["slow"].batcher
        wait_for(lambda: any(j.future.cancelled() for q in batcher._queues.values() for j in q))
        slow.result()
        queued[1].result()
        wait_for(lambda: len(server.models["slow"].batcher) == 0)
        labels = {"model": "slow", "phase": "queue"}  # observed once for each job that runs
        runs = server.metrics.registry.get_sample_value("xil_request_phase_seconds_count", labels)
        assert runs == 3  # warm-up, the slow request, the one not cancelled
    finally:
        server.stop()


def test_a_waiting_request_lets_go_at_its_deadline(slow_engine: PolicyEngine) -> None:
    server = slow_server(slow_engine)
    try:
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))
        slow = [stub.Predict.future(good_request(denoising_steps=SLOW_STEPS), timeout=60)]
        wait_for(lambda: running(server))
        slow.append(stub.Predict.future(good_request(denoising_steps=SLOW_STEPS), timeout=60))
        wait_for(lambda: len(server.models["slow"].batcher) == 1)
        with pytest.raises(grpc.RpcError) as info:
            stub.Predict(good_request(denoising_steps=1), timeout=0.2)
        assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        # Its RPC thread is free again while the worker is still busy with the slow ones.
        wait_for(lambda: len(server.core.threads) == 2)
        assert running(server)
        for call in slow:
            call.result()
    finally:
        server.stop()


def test_a_crashed_worker_restarts_and_health_says_so(tiny_model: Path) -> None:
    engine = load_engine(tiny_model)
    server = PolicyServer({"tiny": engine}, ServerConfig(port=0)).start()
    batcher = server.models["tiny"].batcher
    real_live = batcher._live
    crashes = [1]

    def faulty(jobs: Any) -> Any:  # a fault in the worker outside the model call
        if crashes:
            crashes.pop()
            raise RuntimeError("injected fault in the batching worker")
        return real_live(jobs)

    try:
        batcher._live = faulty  # type: ignore[method-assign]
        with PolicyClient(server.target, timeout_s=10) as client:
            outcome: list[Any] = []

            def call() -> None:
                try:
                    client.predict(observation(SPEC, (2,)))
                except PolicyError as err:
                    outcome.append(err)

            with batcher._run_lock:  # the model busy: the request queues for the worker
                caller = threading.Thread(target=call)
                caller.start()
                wait_for(lambda: len(batcher) == 1)
            caller.join()
            assert outcome and outcome[0].code == grpc.StatusCode.INTERNAL
            assert "batching worker failed" in outcome[0].message
            # Restarted: the next request is answered, and the model is SERVING again.
            assert client.predict(observation(SPEC, (2,))).actions.shape == (4, 7)
        assert batcher.restarts == 1
        assert server.metrics.worker_restarts.labels("tiny")._value.get() == 1  # type: ignore[attr-defined]
        stub = health_pb2_grpc.HealthStub(grpc.insecure_channel(server.target))
        check = health_pb2.HealthCheckRequest(service="xil.v1.PolicyService/tiny")
        serving = health_pb2.HealthCheckResponse.SERVING
        wait_for(lambda: stub.Check(check, timeout=5).status == serving)  # restarted
    finally:
        batcher._live = real_live  # type: ignore[method-assign]
        server.stop()


def test_close_fails_pending_work(slow_engine: PolicyEngine) -> None:
    server = slow_server(slow_engine)
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))
    slow = stub.Predict.future(good_request(denoising_steps=SLOW_STEPS), timeout=60)
    wait_for(lambda: running(server))
    pending = stub.Predict.future(good_request(denoising_steps=SLOW_STEPS), timeout=60)
    wait_for(lambda: len(server.models["slow"].batcher) == 1)
    server.models["slow"].batcher.close()
    with pytest.raises(grpc.RpcError) as info:
        pending.result(timeout=5)  # failed at once, not run
    assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    slow.result(timeout=60)
    server.stop()


@pytest.mark.parametrize("mode", MODES)
def test_short_requests_do_not_wait_behind_every_long_one(
    slow_engine: PolicyEngine, mode: str
) -> None:
    server = slow_server(slow_engine, mode=mode)  # one request per batch (one row in flight)
    done: list[str] = []
    try:
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))

        def call(name: str, steps: int) -> Any:
            future = stub.Predict.future(good_request(denoising_steps=steps), timeout=60)
            future.add_done_callback(lambda _: done.append(name))
            return future

        calls = [call("long0", SLOW_STEPS)]
        wait_for(lambda: running(server))
        calls += [call(f"long{i}", SLOW_STEPS) for i in (1, 2, 3)]
        wait_for(lambda: len(server.models["slow"].batcher) == 3)
        calls.append(call("short", 1))
        for c in calls:
            c.result()
        # Step counts take turns: the short request waits for one queued long batch at most.
        assert done.index("short") <= 2, done
    finally:
        server.stop()


# --------------------------------------------------------------------------- 15. stream deadline


def test_a_session_step_waits_at_most_the_client_timeout(slow_engine: PolicyEngine) -> None:
    server = slow_server(slow_engine)
    try:
        with PolicyClient(server.target, timeout_s=0.3) as client:
            _ = client.info
            session = client.session()
            start = time.monotonic()
            with pytest.raises(PolicyError) as info:
                session.step(observation(SPEC), steps=SLOW_STEPS)
            assert info.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
            assert time.monotonic() - start < 5
            client.timeout_s = 30
            assert session.step(observation(SPEC), steps=1) is not None  # a new stream
    finally:
        server.stop()


# --------------------------------------------------------------------------- 14. batching bound


@pytest.mark.parametrize("which", ["tiny", "shipped"])
def test_batched_actions_stay_within_the_documented_bound(
    which: str, tiny_engine: PolicyEngine
) -> None:
    engine = tiny_engine if which == "tiny" else load_engine(SHIPPED_MODEL, threads=1)
    bound = BATCHED_ATOL * engine.normalizer.actions.scale  # (Da,)
    for batch in (2, 16):
        obs = example_observations(engine.meta, engine.normalizer, batch, seed=batch)
        together = engine.predict(obs, None, [np.random.default_rng(i) for i in range(batch)])
        for i in range(batch):
            row = {k: v[i : i + 1] for k, v in obs.items()}
            alone = engine.predict(row, None, [np.random.default_rng(i)]).actions[0]
            assert (np.abs(alone - together.actions[i]) <= bound).all()
            again = engine.predict(row, None, [np.random.default_rng(i)]).actions[0]
            np.testing.assert_array_equal(alone, again)  # alone: bit-identical
    documented = (ROOT / "docs" / "operations.md").read_text()
    assert f"{BATCHED_ATOL:g}" in documented


# --------------------------------------------------------------------------- 15. threads


def test_torch_threads_are_process_wide_and_a_change_says_so(
    tiny_model: Path, caplog: pytest.LogCaptureFixture
) -> None:
    first = load_engine(tiny_model, threads=1)
    try:
        with caplog.at_level(logging.WARNING, logger="xil.serve"):
            load_engine(tiny_model, threads=2)
        assert torch.get_num_threads() == 2  # the first model's threads changed too
        assert any("process-wide" in r.getMessage() for r in caplog.records)
    finally:
        torch.set_num_threads(1)
    assert first.runtime.name == "torch"
