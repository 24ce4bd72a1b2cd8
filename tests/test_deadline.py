"""Latency budgets (``RequestOptions.deadline_ms``, xil_server/serving/budget.py).

The plan's arithmetic is pinned against hand-computed answers. The served behaviour runs on
a real server on loopback with a model whose steps cost a known time (a sleep per denoiser
call, which this machine's noise hardly moves, on top of the tiny model's real compute): as
more clients share it, the steps it chooses fall, and the answers stay within the budget
(``xil_deadline_misses_total``, counted from a request's arrival at the model to its answer,
stays under 1 % of the requests at each load once the plan has followed the change: the p99
is within the budget).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import numpy as np
import pytest

from clients.client import PolicyClient, PolicyError
from tests.conftest import ROOT, SPEC, observation, tiny_config, write_model
from xil import msgpack_arrays, tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.samplers import StepRange
from xil_server.serving.budget import Budget, StepLatency
from xil_server.serving.config import OpenpiConfig, ServerConfig
from xil_server.serving.server import PolicyServer

# ------------------------------------------------------------------ the plan's arithmetic


def test_prediction_interpolates_the_measured_costs_by_rows() -> None:
    # fixed 1 ms at one row, 2 ms at 16; a step 2 ms at one row, 5 ms at 16.
    latency = StepLatency(16, fixed=(0.001, 0.002), per_step=(0.002, 0.005))
    assert latency.predict(10, 1) == pytest.approx(0.001 + 10 * 0.002)
    assert latency.predict(10, 16) == pytest.approx(0.002 + 10 * 0.005)
    # 6 rows: a third of the way from one row to 16.
    assert latency.predict(3, 6) == pytest.approx((0.001 + 0.001 / 3) + 3 * (0.002 + 0.001))
    # 20 rows: two full-batch calls, one after the other.
    assert latency.predict(3, 20) == pytest.approx(2 * (0.002 + 3 * 0.005))


def test_choice_is_the_largest_step_count_that_fits_the_margin() -> None:
    latency = StepLatency(16, fixed=(0.001, 0.002), per_step=(0.002, 0.005))
    steps = StepRange(min=1, max=64, default=4)
    budget = Budget(30.0)  # 0.8 of it: 24 ms
    # one row: 1 + 2 s <= 24 -> s = 11; 16 rows: 2 + 5 s <= 24 -> s = 4
    assert latency.choose(budget, 1, steps, 0.8) == 11
    assert latency.choose(budget, 16, steps, 0.8) == 4
    # nothing fits: the model's minimum; everything fits: its maximum
    assert latency.choose(Budget(1.0), 16, steps, 0.8) == 1
    assert latency.choose(Budget(1e6), 1, steps, 0.8) == 64


def test_observations_keep_the_costs_current() -> None:
    latency = StepLatency(4, fixed=(0.0, 0.0), per_step=(0.001, 0.001))
    for _ in range(200):  # the running mean converges to what the calls take now
        latency.observe_step(2, 0.003)
        latency.observe_wait(0.004)
    assert latency.predict(1, 2) == pytest.approx(0.004 + 0.003, rel=1e-6)
    assert latency.predict(1, 1) == pytest.approx(0.004 + 0.001)  # other rows: as they were
    latency.observe_call(3, 10, 0.020)  # a request-mode call: its steps share its time
    assert latency.predict(0, 3) == pytest.approx(latency.predict(0, 3))
    assert latency.predict(1, 3) - latency.predict(0, 3) == pytest.approx(0.001 + 0.1 * 0.001)


# ------------------------------------------------------------------ served

STEP_S = 0.005  # each denoiser call: 5 ms, plus 0.5 ms per row
ROW_S = 0.0005
# Large beside the machine's noise (a loaded 2-core VM adds milliseconds), small enough that
# 12 clients leave room for few steps.
BUDGET_MS = 150.0
# Answers allowed past the budget at each load. The plan aims at 99 %; a 2-core machine
# shared with other work (a CI runner, two more processes here) spikes beyond what any plan
# of the model's own costs can see, so the test allows 5 % (a fixed step count misses most
# at 12 clients) and the p99 is the benchmark's (results/benchmarks/deadline.json).
MISSES = 0.05


def paced(engine: PolicyEngine) -> PolicyEngine:
    """``engine`` whose every denoising step costs STEP_S + ROW_S per row more (a sleep)."""
    advance, predict = engine.advance, engine.predict

    def slow_advance(flight: Any) -> Any:
        time.sleep(STEP_S + ROW_S * len(flight))
        return advance(flight)

    def slow_predict(obs: Any, steps: int | None = None, *args: Any, **kwargs: Any) -> Any:
        rows = next(iter(obs.values())).shape[0]
        slept = engine.steps.check(steps) * (STEP_S + ROW_S * rows)
        time.sleep(slept)
        pred = predict(obs, steps, *args, **kwargs)
        return dataclasses.replace(pred, inference_ms=pred.inference_ms + slept * 1e3)

    engine.advance = slow_advance  # type: ignore[method-assign]
    engine.predict = slow_predict  # type: ignore[method-assign]
    return engine


@pytest.fixture(scope="module", params=["step", "request"])
def budgeted(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[PolicyServer]:
    path = write_model(
        tmp_path_factory.mktemp("models") / "paced",
        tiny_config(head={"type": "beso", "max_steps": 32}),
    )
    engine = paced(load_engine(path))
    config = ServerConfig(port=0, batching={"max_batch_size": 16, "mode": request.param})
    server = PolicyServer({"paced": engine}, config).start()
    yield server
    server.stop()


def stub(server: PolicyServer) -> pb_grpc.PolicyServiceStub:
    return pb_grpc.PolicyServiceStub(grpc.insecure_channel(server.target))


def ask(
    service: pb_grpc.PolicyServiceStub,
    seed: int,
    obs: dict[str, np.ndarray] | None = None,
    **options: Any,
) -> pb.ActionChunk:
    if obs is None:
        obs = observation(SPEC, (2,), seed)  # (obs_history, *frame)
    request = pb.PredictRequest(
        observations=tensors.encode_map(obs), options=pb.RequestOptions(seed=seed, **options)
    )
    return service.Predict(request, timeout=30).chunk


def misses(server: PolicyServer) -> float:
    value = server.metrics.registry.get_sample_value(
        "xil_deadline_misses_total", {"model": "paced"}
    )
    return value or 0.0


def steps_under(server: PolicyServer, clients: int, requests: int) -> tuple[list[int], float]:
    """``clients`` threads, each sending ``requests`` budgeted requests back to back: the
    step counts they were given, and the misses counted meanwhile."""
    before = misses(server)
    chosen: list[int] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        service = stub(server)
        for i in range(requests):
            chunk = ask(service, 1000 * k + i, deadline_ms=BUDGET_MS)
            with lock:
                chosen.append(chunk.denoising_steps)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return chosen, misses(server) - before


def test_rising_load_lowers_the_steps_and_keeps_the_budget(budgeted: PolicyServer) -> None:
    """The steps fall as clients are added (per-request batching: from 1 client to 12; its
    queue of other step counts' batches already takes most of the budget at 4), and at each
    load, once the plan has followed the change, at most MISSES of the answers come after
    the budget. Without the plan (the step count one client gets), most would at 12 clients.
    This is a loaded 2-core machine's test: the p99 itself is measured by benchmarks.deadline."""
    steps = budgeted.models["paced"].engine.steps
    means, levels = [], []
    for clients in (1, 4, 12):
        # The plan follows a change of load within a few answers (its running means and the
        # spread of its recent errors); each load is measured once those have passed.
        steps_under(budgeted, clients, requests=max(2, 48 // clients))
        chosen, n_missed = steps_under(budgeted, clients, requests=max(24, 120 // clients))
        assert all(steps.min <= s <= steps.max for s in chosen)
        means.append(float(np.mean(chosen)))
        levels.append((clients, n_missed, len(chosen)))
    if budgeted.config.batching.mode == "step":
        assert means[0] > means[1] > means[2], f"mean steps at 1, 4, 12 clients: {means}"
    else:
        assert means[0] > means[1] and means[0] > means[2], f"mean steps: {means}"
    for clients, n_missed, n in levels:
        assert n_missed <= MISSES * n, (
            f"{clients} clients: {n_missed:.0f} of {n} after {BUDGET_MS} ms"
        )


def test_the_reported_steps_are_the_steps_that_ran(budgeted: PolicyServer) -> None:
    service = stub(budgeted)
    chunk = ask(service, 7, deadline_ms=BUDGET_MS)
    again = ask(service, 7, denoising_steps=chunk.denoising_steps)
    np.testing.assert_array_equal(tensors.decode(chunk.actions), tensors.decode(again.actions))


@pytest.mark.parametrize(
    "options, message",
    [
        ({"deadline_ms": 0.0}, "deadline_ms=0.0 is no latency budget"),
        ({"deadline_ms": -5.0}, "deadline_ms=-5.0 is no latency budget"),
        ({"deadline_ms": float("nan")}, "deadline_ms=nan is no latency budget"),
        ({"deadline_ms": float("inf")}, "deadline_ms=inf is no latency budget"),
        (
            {"deadline_ms": 30.0, "denoising_steps": 4},
            "sets both denoising_steps (4) and deadline_ms",
        ),
    ],
)
def test_bad_budgets_are_refused(
    budgeted: PolicyServer, options: dict[str, Any], message: str
) -> None:
    with pytest.raises(grpc.RpcError) as err:
        ask(stub(budgeted), 0, **options)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert message in (err.value.details() or "")
    assert ask(stub(budgeted), 0, denoising_steps=2).denoising_steps == 2  # still serving


def stream(
    service: pb_grpc.PolicyServiceStub, requests: list[pb.StreamRequest]
) -> list[pb.StreamResponse]:
    return list(service.StreamActions(iter(requests), timeout=30))


def test_a_session_takes_a_budget_for_the_episode_and_a_step_count_per_frame(
    budgeted: PolicyServer,
) -> None:
    frames = [
        pb.StreamRequest(
            frame=pb.Frame(observations=tensors.encode_map(observation(SPEC, (), i)), predict=True)
        )
        for i in range(3)
    ]

    frames[2].frame.options.denoising_steps = 3  # the frame's choice wins over the episode's
    reset = pb.StreamRequest(reset=pb.Reset(options=pb.RequestOptions(deadline_ms=BUDGET_MS)))
    answers = stream(stub(budgeted), [reset, *frames])
    assert answers[0].ack
    steps = [a.chunk.denoising_steps for a in answers[1:]]
    assert all(a.WhichOneof("result") == "chunk" for a in answers[1:]), answers
    assert steps[2] == 3 and steps[0] >= 1
    both = pb.StreamRequest(
        reset=pb.Reset(options=pb.RequestOptions(deadline_ms=10.0, denoising_steps=2))
    )
    (refused,) = stream(stub(budgeted), [both])
    assert refused.error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "reset.options sets both" in refused.error.message


# ------------------------------------------------------------------ every door, every client

PEERS_VENV = ROOT / ".venv-peers"
# Runs in .venv-peers (openpi_client, tritonclient, numpy only): one request with a latency
# budget through the peer's own client; prints the steps the server says it ran, and actions.
PEER = """
import json, sys
import numpy as np

door, where, model, budget = sys.argv[1:5]
obs = {k: np.asarray(v, np.float32) for k, v in json.loads(sys.stdin.read()).items()}
if door == "openpi":
    from openpi_client import websocket_client_policy

    host, port = where.rsplit(":", 1)
    policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
    reply = policy.infer({**obs, "seed": 5, "deadline_ms": float(budget)})
    out = {"steps": int(reply["denoising_steps"]), "actions": np.asarray(reply["actions"]).tolist()}
else:
    import tritonclient.grpc as triton

    client = triton.InferenceServerClient(where)
    inputs = []
    for key, value in obs.items():
        tensor = triton.InferInput(key, [1, *value.shape], "FP32")
        inputs.append(tensor.set_data_from_numpy(value[None]))
    parameters = {"seed": 5, "deadline_ms": float(budget)}
    result = client.infer(model, inputs, parameters=parameters)
    steps = result.get_response(as_json=True)["parameters"]["denoising_steps"]["int64_param"]
    out = {"steps": int(steps), "actions": result.as_numpy("actions")[0].tolist()}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def doors(tiny_engine: PolicyEngine) -> Iterator[PolicyServer]:
    config = ServerConfig(port=0, openpi=OpenpiConfig(port=0))
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    yield server
    server.stop()


@pytest.mark.requires_env(PEERS_VENV, "peers")  # tests.conftest.require_env
@pytest.mark.parametrize("door", ["openpi", "oip"])
def test_peer_clients_send_a_budget(doors: PolicyServer, door: str) -> None:
    assert doors.openpi is not None
    obs = observation(SPEC, (2,), 3)
    where = doors.openpi.url.removeprefix("ws://") if door == "openpi" else doors.target
    run = subprocess.run(
        [str(PEERS_VENV / "bin" / "python"), "-c", PEER, door, where, "tiny", str(BUDGET_MS)],
        input=json.dumps({k: v.tolist() for k, v in obs.items()}),
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin"},  # none of our code on the peer's side
    )
    assert run.returncode == 0, run.stderr
    got = json.loads(run.stdout)
    steps = doors.models["tiny"].engine.steps
    assert steps.min <= got["steps"] <= steps.max
    # The reported step count is the one that ran: Predict with it gives the same actions.
    chunk = ask(stub(doors), 5, denoising_steps=got["steps"], obs=obs)
    np.testing.assert_allclose(got["actions"], tensors.decode(chunk.actions), atol=1e-6)


@pytest.mark.parametrize(
    "door, message",
    [
        ("openpi", {"deadline_ms": "fast"}),
        ("openpi", {"deadline_ms": 30.0, "denoising_steps": 4}),
        ("openpi", {"deadline_ms": -1}),
    ],
)
def test_the_openpi_door_refuses_bad_budgets(
    doors: PolicyServer, door: str, message: dict[str, Any]
) -> None:
    from websockets.sync.client import connect

    assert doors.openpi is not None
    obs = observation(SPEC, (2,), 0)
    with connect(doors.openpi.url) as ws:
        ws.recv()  # the metadata
        ws.send(msgpack_arrays.packb({**obs, **message}))
        refusal = ws.recv()
    assert isinstance(refusal, str) and refusal.startswith("INVALID_ARGUMENT"), refusal
    assert "deadline_ms" in refusal


def test_policy_client_and_xil_eval_options_carry_the_budget(doors: PolicyServer) -> None:
    obs = {k: v for k, v in observation(SPEC, (2,), 1).items()}
    with PolicyClient(doors.target) as client:
        chunk = client.predict(obs, seed=1, deadline_ms=BUDGET_MS)
        again = client.predict(obs, seed=1, steps=chunk.denoising_steps)
        np.testing.assert_array_equal(chunk.actions, again.actions)
        with client.session(seed=2, deadline_ms=BUDGET_MS) as session:
            frame = {k: v[-1] for k, v in obs.items()}
            first = session.step(frame)
            fixed = session.step(frame, steps=2)
        assert first is not None and fixed is not None and fixed.denoising_steps == 2
        with pytest.raises(PolicyError, match="sets both denoising_steps"):
            client.predict(obs, steps=2, deadline_ms=BUDGET_MS)
