"""The Open Inference Protocol door (KServe v2 / Triton gRPC) of the real server on loopback.

Triton's own client (``tritonclient.grpc``, from .venv-peers: ``make peers``) gets the actions
``Predict`` gives for the same observation and seed. The refusals, health agreement and
limits are checked in-process with this project's generated stubs (tritonclient refuses to
build some of the malformed requests a hostile client can send).
"""

from __future__ import annotations

import json
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from tests.conftest import ENCODER_EXAMPLES, ROOT, SHIPPED_MODEL, SPEC, tiny_config, write_model
from tests.test_hostile import Stalled
from xil import tensors
from xil.inference import open_inference_grpc_pb2 as oip
from xil.inference import open_inference_grpc_pb2_grpc as oip_grpc
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving.batcher import BATCHED_ATOL
from xil_server.serving.config import ServerConfig
from xil_server.serving.core import model_health_name
from xil_server.serving.server import PolicyServer

PEERS_VENV = ROOT / ".venv-peers"
TOKEN = "oip-test-token"
AUTH = (("authorization", f"Bearer {TOKEN}"),)
MAX_ROWS = 4
INFER = "/inference.GRPCInferenceService/ModelInfer"
Tensor = oip.ModelInferRequest.InferInputTensor


def window(seed: int = 0, rows: int | None = None) -> dict[str, np.ndarray]:
    """Observations for the tiny model (history 2): (2, *frame) each, or (rows, 2, *frame)."""
    rng = np.random.default_rng(seed)
    lead = (2,) if rows is None else (rows, 2)
    return {o.name: rng.normal(size=lead + o.shape).astype(np.float32) for o in SPEC.observations}


def infer_request(
    inputs: dict[str, np.ndarray], model: str = "tiny", **params: Any
) -> oip.ModelInferRequest:
    """Batch-first inputs in raw_input_contents, as tritonclient sends them."""
    parameters = {
        k: oip.InferParameter(string_param=v)
        if isinstance(v, str)
        else oip.InferParameter(int64_param=v)
        for k, v in params.items()
    }
    return oip.ModelInferRequest(
        model_name=model,
        inputs=[Tensor(name=k, datatype="FP32", shape=v.shape) for k, v in inputs.items()],
        raw_input_contents=[v.tobytes() for v in inputs.values()],
        parameters=parameters,
    )


def actions_of(reply: oip.ModelInferResponse) -> np.ndarray:
    (out,) = reply.outputs
    assert (out.name, out.datatype) == ("actions", "FP32")
    return np.frombuffer(reply.raw_output_contents[0], "<f4").reshape(tuple(out.shape))


def predict(target: str, obs: dict[str, np.ndarray], seed: int, **extra: Any) -> np.ndarray:
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(target))
    request = pb.PredictRequest(
        observations=tensors.encode_map(obs), options=pb.RequestOptions(seed=seed), **extra
    )
    return tensors.decode(stub.Predict(request, metadata=AUTH, timeout=30).chunk.actions)


@pytest.fixture(scope="module")
def door(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    config = ServerConfig(
        port=0,
        auth_tokens=(TOKEN,),
        max_tensor_elements=1000,
        first_message_s=1.0,
        batching={"max_batch_size": MAX_ROWS},
    )
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def stub(door: PolicyServer) -> oip_grpc.GRPCInferenceServiceStub:
    return oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(door.target))


def refused(call: Callable[[], Any]) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value


# --------------------------------------------------------------------------- tritonclient


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyServer]:
    engine = load_engine(SHIPPED_MODEL, threads=1)
    config = ServerConfig(port=0, auth_tokens=(TOKEN,))
    server = PolicyServer({"lift-state-beso": engine}, config).start()
    yield server
    server.stop()


@pytest.mark.requires_env(PEERS_VENV, "peers")  # tests.conftest.require_env
def test_tritonclient_gets_the_actions_predict_gives(shipped: PolicyServer) -> None:
    script = ROOT / "tests" / "peers" / "triton_client.py"
    command = [str(PEERS_VENV / "bin" / "python"), str(script), shipped.target]
    # No PYTHONPATH: nothing of this project is importable on tritonclient's side.
    run = subprocess.run(
        [*command, "lift-state-beso", "--token", TOKEN, "--seed", "7"],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout)
    assert (got["live"], got["ready"], got["model_ready"]) == (True, True, True)
    spec = shipped.models["lift-state-beso"].engine.spec
    assert got["metadata"]["inputs"] == [
        {"name": o.name, "datatype": "FP32", "shape": ["-1", *map(str, o.shape)]}
        for o in spec.observations
    ]
    assert got["metadata"]["outputs"] == [
        {"name": "actions", "datatype": "FP32", "shape": ["-1", "10", "7"]}
    ]
    sent = {k: np.asarray(v, np.float32)[0] for k, v in got["observations"].items()}
    expected = predict(shipped.target, sent, seed=7)
    actions = np.asarray(got["actions"], np.float32)
    assert got["actions_dtype"] == "float32" and actions.shape == (1, 10, 7)
    assert np.abs(actions[0] - expected).max() <= 1e-6
    assert got["without_token"]["status"] == "StatusCode.UNAUTHENTICATED"
    assert got["unknown_model"]["status"] == "StatusCode.NOT_FOUND"
    assert "lift-state-beso" in got["unknown_model"]["message"]


# --------------------------------------------------------------------------- inference


def test_rows_are_predict_with_seed_plus_row(
    door: PolicyServer, stub: oip_grpc.GRPCInferenceServiceStub
) -> None:
    obs = window(seed=1, rows=3)
    reply = stub.ModelInfer(infer_request(obs, seed=40, denoising_steps=6), metadata=AUTH)
    actions = actions_of(reply)
    assert actions.shape == (3, 4, 7)
    assert reply.parameters["denoising_steps"].int64_param == 6
    # Rows batch together in the model's batcher: within the batching bound of Predict alone.
    bound = BATCHED_ATOL * door.models["tiny"].engine.normalizer.actions.scale
    stub_v1 = pb_grpc.PolicyServiceStub(grpc.insecure_channel(door.target))
    for i in range(3):
        request = pb.PredictRequest(
            observations=tensors.encode_map({k: v[i] for k, v in obs.items()}),
            options=pb.RequestOptions(seed=40 + i, denoising_steps=6),
        )
        alone = tensors.decode(stub_v1.Predict(request, metadata=AUTH).chunk.actions)
        assert (np.abs(actions[i] - alone) <= bound).all()
    # One row alone is Predict exactly.
    one = actions_of(stub.ModelInfer(infer_request(window(seed=2, rows=1), seed=9), metadata=AUTH))
    assert np.abs(one[0] - predict(door.target, window(seed=2), seed=9)).max() <= 1e-6


def test_typed_contents_are_taken_like_raw_contents(
    stub: oip_grpc.GRPCInferenceServiceStub,
) -> None:
    obs = window(seed=3, rows=2)
    raw = actions_of(stub.ModelInfer(infer_request(obs, seed=5), metadata=AUTH))
    typed = infer_request(obs, seed=5)
    del typed.raw_input_contents[:]
    for tensor, values in zip(typed.inputs, obs.values(), strict=True):
        tensor.contents.fp32_contents.extend(values.ravel().tolist())
    # Not bit for bit: the two rows race for the model (one may run inline, the other in the
    # worker's flight, or both in one), which moves actions by float32 rounding (7e-7 seen);
    # a contents decoding error moves them by far more than the bound.
    got = actions_of(stub.ModelInfer(typed, metadata=AUTH))
    np.testing.assert_allclose(got, raw, rtol=0, atol=1e-5)


def test_instruction_parameter_reaches_the_model(tmp_path: Path) -> None:
    tasks = ENCODER_EXAMPLES["task_embedding"]
    config = tiny_config(encoders=[ENCODER_EXAMPLES["state"], tasks])
    engine = load_engine(write_model(tmp_path / "tasks", config))
    server = PolicyServer({"tiny": engine}, ServerConfig(port=0, auth_tokens=(TOKEN,))).start()
    try:
        target = server.target
        oip_stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(target))
        instruction = "open the door"
        got = oip_stub.ModelInfer(
            infer_request(window(rows=1), seed=3, instruction=instruction), metadata=AUTH
        )
        expected = predict(target, window(), seed=3, instruction=instruction)
        assert np.abs(actions_of(got)[0] - expected).max() <= 1e-6
        # An instruction the task table does not hold: Predict's refusal, word for word.
        bad = refused(lambda: predict(target, window(), seed=3, instruction="fly"))
        err = refused(
            lambda: oip_stub.ModelInfer(
                infer_request(window(rows=1), instruction="fly"), metadata=AUTH
            )
        )
        assert (err.code(), err.details()) == (bad.code(), bad.details())
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    finally:
        server.stop()


# --------------------------------------------------------------------------- metadata, auth


def test_model_metadata_lists_inputs_output_and_parameters(
    stub: oip_grpc.GRPCInferenceServiceStub,
) -> None:
    meta = stub.ModelMetadata(oip.ModelMetadataRequest(name="tiny"), metadata=AUTH)
    assert [(t.name, t.datatype, list(t.shape)) for t in meta.inputs] == [
        ("eef_pos", "FP32", [-1, 2, 3]),
        ("gripper", "FP32", [-1, 2, 2]),
        ("hinge", "FP32", [-1, 2]),  # a 0-d observation, history 2
    ]
    assert [(t.name, t.datatype, list(t.shape)) for t in meta.outputs] == [
        ("actions", "FP32", [-1, 4, 7])
    ]
    assert meta.properties["parameter.denoising_steps"] == "int64_param: 1 to 16 (default 4)"
    assert {"parameter.seed", "parameter.instruction"} <= set(meta.properties)
    assert meta.properties["max_batch_rows"] == str(MAX_ROWS)
    server = stub.ServerMetadata(oip.ServerMetadataRequest(), metadata=AUTH)
    assert server.name == "xil-server"


def test_probes_are_open_and_the_rest_needs_the_token(door: PolicyServer) -> None:
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(door.target))
    assert stub.ServerLive(oip.ServerLiveRequest()).live
    assert stub.ServerReady(oip.ServerReadyRequest()).ready
    for call in (
        lambda: stub.ModelReady(oip.ModelReadyRequest(name="tiny")),
        lambda: stub.ServerMetadata(oip.ServerMetadataRequest()),
        lambda: stub.ModelMetadata(oip.ModelMetadataRequest(name="tiny")),
        lambda: stub.ModelInfer(infer_request(window(rows=1))),
        lambda: stub.ModelInfer(infer_request(window(rows=1)), metadata=(("authorization", "x"),)),
    ):
        assert refused(call).code() == grpc.StatusCode.UNAUTHENTICATED
    assert stub.ModelReady(oip.ModelReadyRequest(name="tiny"), metadata=AUTH).ready


def test_reflection_lists_both_services(door: PolicyServer) -> None:
    stub = reflection_pb2_grpc.ServerReflectionStub(grpc.insecure_channel(door.target))
    request = reflection_pb2.ServerReflectionRequest(list_services="")
    (reply,) = stub.ServerReflectionInfo(iter([request]), metadata=AUTH)  # auth is on
    names = {s.name for s in reply.list_services_response.service}
    assert {"xil.v1.PolicyService", "inference.GRPCInferenceService"} <= names


# --------------------------------------------------------------------------- refusals


def _set(field: str, value: Any) -> Callable[[oip.ModelInferRequest], None]:
    def change(request: oip.ModelInferRequest) -> None:
        setattr(request, field, value)

    return change


def _input(index: int, **fields: Any) -> Callable[[oip.ModelInferRequest], None]:
    def change(request: oip.ModelInferRequest) -> None:
        tensor = request.inputs[index]
        for name, value in fields.items():
            if name == "shape":
                del tensor.shape[:]
                tensor.shape.extend(value)
            else:
                setattr(tensor, name, value)

    return change


def _param(name: str, **value: Any) -> Callable[[oip.ModelInferRequest], None]:
    def change(request: oip.ModelInferRequest) -> None:
        request.parameters[name].CopyFrom(oip.InferParameter(**value))

    return change


def _raw(index: int, data: bytes) -> Callable[[oip.ModelInferRequest], None]:
    def change(request: oip.ModelInferRequest) -> None:
        request.raw_input_contents[index] = data

    return change


def _duplicate(request: oip.ModelInferRequest) -> None:
    request.inputs.append(request.inputs[0])
    request.raw_input_contents.append(request.raw_input_contents[0])


def _drop_last(request: oip.ModelInferRequest) -> None:
    del request.inputs[-1]
    del request.raw_input_contents[-1]


def _no_inputs(request: oip.ModelInferRequest) -> None:
    del request.inputs[:]
    del request.raw_input_contents[:]


def _rows(rows: int) -> Callable[[oip.ModelInferRequest], None]:
    def change(request: oip.ModelInferRequest) -> None:
        request.CopyFrom(infer_request(window(rows=rows), seed=1))

    return change


def _disagree(request: oip.ModelInferRequest) -> None:
    request.inputs[2].shape[0] = 2
    request.raw_input_contents[2] = np.zeros((2, 2), np.float32).tobytes()


def _one_raw_too_few(request: oip.ModelInferRequest) -> None:
    del request.raw_input_contents[-1]


def _raw_and_typed(request: oip.ModelInferRequest) -> None:
    request.inputs[0].contents.fp32_contents.extend([0.0] * 6)


def _nan(request: oip.ModelInferRequest) -> None:
    values = np.full((1, 2, 3), np.nan, np.float32)
    request.raw_input_contents[0] = values.tobytes()


def _typed_count(request: oip.ModelInferRequest) -> None:
    del request.raw_input_contents[:]
    for tensor in request.inputs:
        count = int(np.prod(tensor.shape))
        tensor.contents.fp32_contents.extend([0.0] * count)
    request.inputs[1].contents.fp32_contents.append(1.0)


def _typed_wrong_field(request: oip.ModelInferRequest) -> None:
    _typed_count(request)
    request.inputs[1].contents.ClearField("fp32_contents")
    request.inputs[1].contents.fp64_contents.extend([0.0] * 4)


def _unknown_output(request: oip.ModelInferRequest) -> None:
    request.outputs.add(name="logits")


def _input_parameter(request: oip.ModelInferRequest) -> None:
    request.inputs[0].parameters["shared_memory_region"].string_param = "shm0"


REFUSALS = {
    "empty model name": (_set("model_name", ""), "NOT_FOUND", "served: tiny"),
    "unknown model": (_set("model_name", "nope"), "NOT_FOUND", "'nope' is not served; available: tiny"),
    "unknown version": (_set("model_version", "9"), "NOT_FOUND", "no version '9'"),
    "unknown datatype": (_input(0, datatype="FLOAT32"), "INVALID_ARGUMENT", "input 'eef_pos' has datatype 'FLOAT32', expected FP32 (shape [-1, 2, 3]; 'FLOAT32' is no datatype of the protocol"),
    "wrong datatype": (_input(1, datatype="FP64"), "INVALID_ARGUMENT", "input 'gripper' has datatype 'FP64', expected FP32 (shape [-1, 2, 2])"),
    "byte count vs shape": (_raw(0, b"\0" * 20), "INVALID_ARGUMENT", "input 'eef_pos': 20 data bytes do not match shape [1, 2, 3] of float32 (24 bytes expected)"),
    "frame shape": (_input(0, shape=[1, 3, 2]), "INVALID_ARGUMENT", "input 'eef_pos' has shape [1, 3, 2], expected [-1, 2, 3]"),
    "no batch dimension": (_input(2, shape=[]), "INVALID_ARGUMENT", "input 'hinge' has shape [], expected batch-first [-1, 2]"),
    "zero rows": (_rows(0), "INVALID_ARGUMENT", "holds 0 rows: send at least one"),
    "huge batch": (_input(0, shape=[1 << 40, 2, 3]), "RESOURCE_EXHAUSTED", f"holds {1 << 40} rows; a ModelInfer request takes at most {MAX_ROWS}"),
    "one over the batch bound": (_rows(MAX_ROWS + 1), "RESOURCE_EXHAUSTED", f"takes at most {MAX_ROWS}"),
    "rows disagree": (_disagree, "INVALID_ARGUMENT", "the inputs disagree on the batch size (rows: eef_pos 1, gripper 1, hinge 2)"),
    "duplicate input": (_duplicate, "INVALID_ARGUMENT", "input 'eef_pos' appears 2 times; send each input once"),
    "missing input": (_drop_last, "INVALID_ARGUMENT", "input 'hinge' is missing (expected FP32 [-1, 2]); model 'tiny' takes: eef_pos FP32 [-1, 2, 3], gripper FP32 [-1, 2, 2], hinge FP32 [-1, 2]"),
    "no inputs": (_no_inputs, "INVALID_ARGUMENT", "the request has no inputs; model 'tiny' takes: eef_pos FP32 [-1, 2, 3]"),
    "unknown input": (_input(0, name="eef"), "INVALID_ARGUMENT", "1 unknown input(s) 'eef'"),
    "raw contents per input": (_one_raw_too_few, "INVALID_ARGUMENT", "2 raw_input_contents for 3 inputs"),
    "raw and typed contents": (_raw_and_typed, "INVALID_ARGUMENT", "input 'eef_pos' has contents beside raw_input_contents"),
    "typed count": (_typed_count, "INVALID_ARGUMENT", "input 'gripper': 5 fp32_contents values do not match shape [1, 2, 2] (4 expected)"),
    "typed field": (_typed_wrong_field, "INVALID_ARGUMENT", "input 'gripper' is FP32: its values go in fp32_contents, not fp64_contents"),
    "NaN": (_nan, "INVALID_ARGUMENT", "observation 'eef_pos' contains NaN or infinite values"),
    "steps out of range": (_param("denoising_steps", int64_param=99), "OUT_OF_RANGE", "denoising_steps=99 is out of range: this model accepts 1 to 16 (default 4)"),
    "steps as a string": (_param("denoising_steps", string_param="4"), "INVALID_ARGUMENT", "parameter 'denoising_steps' must be int64_param or uint64_param, got string_param"),
    "negative seed": (_param("seed", int64_param=-1), "INVALID_ARGUMENT", "parameter 'seed' is -1"),
    "instruction as an int": (_param("instruction", int64_param=1), "INVALID_ARGUMENT", "parameter 'instruction' must be string_param"),
    "unknown parameter": (_param("seeds", int64_param=1), "INVALID_ARGUMENT", "unknown parameter 'seeds'; ModelInfer takes denoising_steps, deadline_ms, seed, instruction"),
    "sequence": (_param("sequence_id", int64_param=3), "INVALID_ARGUMENT", "sequences are not supported"),
    "unknown output": (_unknown_output, "INVALID_ARGUMENT", "unknown output 'logits': the model's one output is 'actions'"),
    "input parameters": (_input_parameter, "INVALID_ARGUMENT", "input parameters are not supported ('shared_memory_region'"),
    "too many elements": (_input(0, shape=[1, 2, 3000]), "RESOURCE_EXHAUSTED", "6000 elements exceed the limit of 4000"),
}  # fmt: skip


@pytest.mark.parametrize("change, code, message", REFUSALS.values(), ids=REFUSALS.keys())
def test_refusals_are_precise_and_the_server_keeps_serving(
    stub: oip_grpc.GRPCInferenceServiceStub,
    change: Callable[[oip.ModelInferRequest], None],
    code: str,
    message: str,
) -> None:
    request = infer_request(window(rows=1), seed=1)
    change(request)
    err = refused(lambda: stub.ModelInfer(request, metadata=AUTH, timeout=10))
    assert err.code().name == code, err.details()
    assert message in (err.details() or ""), err.details()
    assert actions_of(stub.ModelInfer(infer_request(window(rows=1)), metadata=AUTH)).shape == (
        1,
        4,
        7,
    )


def test_a_refused_row_is_named(stub: oip_grpc.GRPCInferenceServiceStub) -> None:
    obs = window(rows=3)
    obs["gripper"][2, 0, 0] = np.inf
    err = refused(lambda: stub.ModelInfer(infer_request(obs), metadata=AUTH))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert err.details() == "row 2 of 3: observation 'gripper' contains NaN or infinite values"


def test_undecodable_and_stalled_requests(door: PolicyServer) -> None:
    channel = grpc.insecure_channel(door.target)
    err = refused(lambda: channel.unary_unary(INFER)(b"\x2a\xff\xff", metadata=AUTH))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid inference.ModelInferRequest message" in (err.details() or "")
    stalled = Stalled(channel, INFER, AUTH)  # headers, then nothing: dropped after 1 s
    try:
        assert stalled.outcome() == grpc.StatusCode.DEADLINE_EXCEEDED
    finally:
        stalled.close()


def test_outcomes_are_counted_under_model_infer(
    door: PolicyServer, stub: oip_grpc.GRPCInferenceServiceStub
) -> None:
    def count(code: str) -> float:
        value = door.metrics.registry.get_sample_value(
            "xil_responses_total", {"method": "ModelInfer", "code": code}
        )
        return value or 0.0

    ok, bad = count("OK"), count("INVALID_ARGUMENT")
    stub.ModelInfer(infer_request(window(rows=2)), metadata=AUTH)
    refused(lambda: stub.ModelInfer(infer_request(window(rows=1), seeds=1), metadata=AUTH))
    assert (count("OK"), count("INVALID_ARGUMENT")) == (ok + 1, bad + 1)


# --------------------------------------------------------------------------- health


def test_readiness_agrees_with_the_health_service_and_drain(tiny_engine: PolicyEngine) -> None:
    server = PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0, drain_s=10)).start()
    channel = grpc.insecure_channel(server.target)
    stub = oip_grpc.GRPCInferenceServiceStub(channel)
    checks = health_pb2_grpc.HealthStub(channel)
    serving = health_pb2.HealthCheckResponse.SERVING

    def agree() -> bool:
        ready = stub.ServerReady(oip.ServerReadyRequest()).ready
        model = stub.ModelReady(oip.ModelReadyRequest(name="tiny")).ready
        health = checks.Check(health_pb2.HealthCheckRequest(service=""))
        per_model = checks.Check(health_pb2.HealthCheckRequest(service=model_health_name("tiny")))
        assert ready == (health.status == serving)
        assert model == (per_model.status == serving)
        assert stub.ServerLive(oip.ServerLiveRequest()).live
        return bool(ready and model)

    assert agree()
    err = refused(lambda: stub.ModelReady(oip.ModelReadyRequest(name="other")))
    assert err.code() == grpc.StatusCode.NOT_FOUND and "available: tiny" in (err.details() or "")
    # An open StreamActions session holds the drain open while the probes are asked.
    requests: list[pb.StreamRequest] = [pb.StreamRequest(reset=pb.Reset())]
    gate = threading.Event()

    def stream() -> Iterator[pb.StreamRequest]:
        yield from requests
        gate.wait(10)

    session = pb_grpc.PolicyServiceStub(channel).StreamActions(stream())
    next(session)  # the reset's ack: the session is open
    drain = threading.Thread(target=server.drain, args=(10,))
    drain.start()
    try:
        deadline = 50
        while agree() and deadline:
            threading.Event().wait(0.05)
            deadline -= 1
        assert not agree()  # not ready, agreeing with health, still live
        err = refused(lambda: stub.ModelInfer(infer_request(window(rows=1))))
        assert err.code() == grpc.StatusCode.UNAVAILABLE and "draining" in (err.details() or "")
    finally:
        gate.set()
        drain.join(15)


# --------------------------------------------------------------------------- benchmark


def test_doors_benchmark_interleaves_each_door_with_predict(
    server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from benchmarks import doors

    log: list[str] = []

    def logged(door: doors.Door) -> doors.Door:
        def connect(target: str, model: str, frame: Any) -> doors.Call:
            call = door.connect(target, model, frame)
            return lambda seed: (log.append(door.name), call(seed))[1]

        return doors.Door(door.name, connect)

    monkeypatch.setattr(doors, "BASELINE", logged(doors.BASELINE))
    oip = [logged(d) for d in doors.doors() if d.name == "oip"]  # this server has no openpi door
    result = doors.measure(server, "tiny", window(seed=4), oip, 3, 1)
    # Predict's actions, then the door's for the same seed (equal), then the rounds: the
    # warm-up's and 3 measured, who goes first alternating.
    assert result["oip_max_abs_diff_vs_predict"] == 0.0
    assert log == ["predict", "oip"] + ["predict", "oip", "oip", "predict"] * 2
    assert result["oip_over_predict_p50_ratio"] == round(
        float(result["oip_p50_ms"]) / float(result["predict_p50_ms"]),
        3,  # type: ignore[arg-type]
    )
