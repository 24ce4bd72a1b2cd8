"""Reliability suite against the real server: hostile requests each get their documented
status code and message while a well-behaved session keeps receiving correct actions."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from clients.client import PolicyClient
from tests.conftest import SPEC, observation
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import PolicyEngine
from xil_server.serving.batcher import BATCHED_ATOL
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer
from xil_server.serving.sessions import chunk_generator

TOKEN = "s3cret-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
MAX_BYTES = 256 << 10
MAX_ELEMENTS = 10_000
MAX_SESSIONS = 6


@pytest.fixture(scope="module")
def hardened(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    config = ServerConfig(
        port=0,
        auth_tokens=(TOKEN,),
        max_message_bytes=MAX_BYTES,
        max_tensor_elements=MAX_ELEMENTS,
        sessions={"max_sessions": MAX_SESSIONS, "idle_timeout_s": 30},
    )
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def stub(hardened: PolicyServer) -> pb_grpc.PolicyServiceStub:
    return pb_grpc.PolicyServiceStub(grpc.insecure_channel(hardened.target))


def good() -> dict[str, pb.Tensor]:
    return tensors.encode_map(observation(SPEC, (2,)))


def replace(key: str, value: pb.Tensor) -> dict[str, pb.Tensor]:
    return {**good(), key: value}


def f32(*shape: int) -> pb.Tensor:
    return tensors.encode(np.zeros(shape, np.float32))


def with_value(key: str, shape: tuple[int, ...], value: float) -> dict[str, pb.Tensor]:
    return replace(key, tensors.encode(np.full(shape, value, np.float32)))


def predict(obs: dict[str, pb.Tensor], **options: object) -> pb.PredictRequest:
    return pb.PredictRequest(observations=obs, options=pb.RequestOptions(**options))  # type: ignore[arg-type]


@dataclass
class Case:
    request: pb.PredictRequest
    code: grpc.StatusCode
    fragments: tuple[str, ...]
    metadata: tuple[tuple[str, str], ...] = AUTH


INV, OOR, RES = (
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.OUT_OF_RANGE,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
)
CASES: dict[str, Case] = {
    "dtype float64": Case(predict(replace("eef_pos", tensors.encode(np.zeros((2, 3))))), INV, ("'eef_pos'", "float64", "expected float32")),
    "dtype int32": Case(predict(replace("gripper", tensors.encode(np.zeros((2, 2), np.int32)))), INV, ("'gripper'", "int32")),
    "dtype bool": Case(predict(replace("hinge", tensors.encode(np.zeros(2, bool)))), INV, ("'hinge'", "bool")),
    "unknown dtype": Case(predict(replace("gripper", pb.Tensor(dtype="complex64", shape=[2, 2]))), INV, ("'gripper'", "unknown dtype")),
    "wrong shape": Case(predict(replace("eef_pos", f32(2, 4))), INV, ("'eef_pos'", "[2, 4]", "[2, 3]")),
    "too few frames": Case(predict(replace("eef_pos", f32(1, 3))), INV, ("'eef_pos'", "[1, 3]", "obs_history")),
    "extra rank": Case(predict(replace("eef_pos", f32(1, 2, 3))), INV, ("'eef_pos'", "[1, 2, 3]")),
    "0-d for a vector": Case(predict(replace("eef_pos", tensors.encode(np.float32(0)))), INV, ("'eef_pos'", "[]")),
    "rank above 8": Case(predict(replace("eef_pos", pb.Tensor(dtype="float32", shape=[1] * 9, data=b"\0" * 4))), INV, ("'eef_pos'", "rank 9")),
    "negative dimension": Case(predict(replace("eef_pos", pb.Tensor(dtype="float32", shape=[-2, 3]))), INV, ("'eef_pos'", "negative")),
    "empty tensor": Case(predict(replace("eef_pos", f32(0, 3))), INV, ("'eef_pos'", "[0, 3]")),
    "missing key": Case(predict({k: v for k, v in good().items() if k != "hinge"}), INV, ("'hinge'", "missing")),
    "no observations": Case(predict({}), INV, ("missing",)),
    "extra key": Case(predict(replace("joint_pos", f32(2, 7))), INV, ("'joint_pos'", "unknown")),
    "NaN": Case(predict(with_value("eef_pos", (2, 3), np.nan)), INV, ("'eef_pos'", "NaN")),
    "+inf": Case(predict(with_value("gripper", (2, 2), np.inf)), INV, ("'gripper'", "infinite")),
    "-inf": Case(predict(with_value("hinge", (2,), -np.inf)), INV, ("'hinge'", "infinite")),
    "garbage bytes": Case(predict(replace("gripper", pb.Tensor(dtype="float32", shape=[2, 2], data=b"\x13\x37\x00"))), INV, ("'gripper'", "3 data bytes")),
    "too many elements": Case(predict(replace("eef_pos", pb.Tensor(dtype="uint8", shape=[1 << 20, 1 << 20]))), RES, ("'eef_pos'", "exceed the limit")),
    "elements over the server limit": Case(predict(replace("eef_pos", f32(2, MAX_ELEMENTS))), RES, ("'eef_pos'", f"limit of {MAX_ELEMENTS}")),
    "message over the size limit": Case(predict(replace("eef_pos", pb.Tensor(dtype="uint8", shape=[MAX_BYTES + 10], data=b"\0" * (MAX_BYTES + 10)))), RES, ()),
    "zero steps": Case(predict(good(), denoising_steps=0), OOR, ("denoising_steps=0", "1 to 16")),
    "negative steps": Case(predict(good(), denoising_steps=-4), OOR, ("1 to 16",)),
    "too many steps": Case(predict(good(), denoising_steps=17), OOR, ("denoising_steps=17", "1 to 16")),
    "unknown model": Case(predict(good(), model="../../etc/passwd"), grpc.StatusCode.NOT_FOUND, ("not served", "tiny")),
    "missing token": Case(predict(good()), grpc.StatusCode.UNAUTHENTICATED, ("missing bearer token",), ()),
    "bad token": Case(predict(good()), grpc.StatusCode.UNAUTHENTICATED, ("invalid bearer token",), (("authorization", "Bearer nope"),)),
    "basic auth": Case(predict(good()), grpc.StatusCode.UNAUTHENTICATED, ("missing bearer token",), (("authorization", "Basic dXNlcjpwdw=="),)),
}  # fmt: skip


def test_suite_has_at_least_25_kinds() -> None:
    assert len(CASES) >= 25


@pytest.fixture(scope="module")
def well_behaved(hardened: PolicyServer, tiny_engine: PolicyEngine) -> Iterator[Callable[[], int]]:
    """A session stepping all through the suite, checked against the engine run directly."""
    frames = [observation(SPEC, seed=i) for i in range(6)]
    stop, failures, done = threading.Event(), [], [0]

    bound = BATCHED_ATOL * tiny_engine.normalizer.actions.scale

    def expected(i: int) -> np.ndarray:
        # A seeded episode's chunk at frame i draws its noise from (seed, i).
        window = {k: np.stack([frames[max(i - 1, 0)][k], frames[i][k]])[None] for k in frames[0]}
        return tiny_engine.predict(window, 4, [chunk_generator(77, i)]).actions[0]

    def run() -> None:
        with PolicyClient(hardened.target, token=TOKEN) as client:
            while not stop.is_set():
                with client.session(seed=77) as session:
                    for i, frame in enumerate(frames):
                        got = session.step(frame)
                        want = expected(i)
                        # Possibly batched with a hostile request: the documented bound.
                        if got is None or (np.abs(got.actions - want) > bound).any():
                            failures.append(i)
                        done[0] += 1

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    yield lambda: done[0]
    stop.set()
    thread.join(timeout=30)
    assert not failures, f"the well-behaved session got wrong actions at frames {failures}"
    assert done[0] > 0


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_request(
    name: str, stub: pb_grpc.PolicyServiceStub, well_behaved: Callable[[], int]
) -> None:
    case = CASES[name]
    before = well_behaved()
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(case.request, timeout=10, metadata=case.metadata)
    assert info.value.code() == case.code, info.value.details()
    for fragment in case.fragments:
        assert fragment in (info.value.details() or ""), (fragment, info.value.details())
    # The server keeps serving: a good request right after succeeds.
    ok = stub.Predict(predict(good()), timeout=10, metadata=AUTH)
    assert tensors.decode(ok.chunk.actions).shape == (4, 7)
    assert well_behaved() >= before


def test_undecodable_request_message(
    hardened: PolicyServer, well_behaved: Callable[[], int]
) -> None:
    channel = grpc.insecure_channel(hardened.target)
    raw = channel.unary_unary("/xil.v1.PolicyService/Predict")  # bytes in, bytes out
    with pytest.raises(grpc.RpcError) as info:
        raw(b"\xff\xff\xff\xff not a protobuf", timeout=10, metadata=AUTH)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid xil.v1.PredictRequest" in (info.value.details() or "")


def test_deadline_too_short(stub: pb_grpc.PolicyServiceStub) -> None:
    with pytest.raises(grpc.RpcError) as info:
        stub.Predict(predict(good()), timeout=1e-6, metadata=AUTH)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED


def test_stream_refusals_keep_the_session(hardened: PolicyServer) -> None:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(hardened.target))
    frame = tensors.encode_map(observation(SPEC))
    requests = [
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True)),  # before reset
        pb.StreamRequest(reset=pb.Reset()),
        pb.StreamRequest(),  # empty
        pb.StreamRequest(frame=pb.Frame(observations={**frame, "eef_pos": f32(4)}, predict=True)),
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True, options=pb.RequestOptions(denoising_steps=0))),
        pb.StreamRequest(frame=pb.Frame(observations={**frame, "x": f32(1)}, predict=True)),
        pb.StreamRequest(frame=pb.Frame(observations=frame, predict=True)),
    ]  # fmt: skip
    responses = list(stub.StreamActions(iter(requests), timeout=10, metadata=AUTH))
    codes = [r.error.code if r.HasField("error") else r.WhichOneof("result") for r in responses]
    assert codes == [
        grpc.StatusCode.FAILED_PRECONDITION.value[0],
        "ack",
        INV.value[0],
        INV.value[0],
        OOR.value[0],
        INV.value[0],
        "chunk",
    ]
    assert responses[-1].frame_index == 0


def test_stream_without_token_is_refused(hardened: PolicyServer) -> None:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(hardened.target))
    with pytest.raises(grpc.RpcError) as info:
        list(stub.StreamActions(iter([pb.StreamRequest(reset=pb.Reset())]), timeout=10))
    assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_session_limit(tiny_engine: PolicyEngine) -> None:
    # Its own server: the suite's well-behaved session reopens its stream in a loop, so
    # counting the shared server's open sessions would race with it.
    config = ServerConfig(port=0, sessions={"max_sessions": 3, "idle_timeout_s": 30})
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    try:
        with PolicyClient(server.target) as client:
            sessions = [client.session() for _ in range(3)]
            with pytest.raises(Exception) as info:
                client.session()
            assert "RESOURCE_EXHAUSTED" in str(info.value)
            assert "limit of 3" in str(info.value)
            for s in sessions:
                s.close()
            deadline = time.monotonic() + 10
            while len(server.sessions) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(server.sessions) == 0, "closed sessions were not freed"
            client.session().close()
    finally:
        server.stop()


def test_health_needs_no_token(hardened: PolicyServer) -> None:
    health = health_pb2_grpc.HealthStub(grpc.insecure_channel(hardened.target))
    for service in ("", "xil.v1.PolicyService", "xil.v1.PolicyService/tiny"):
        reply = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
