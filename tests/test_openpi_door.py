"""openpi's websocket protocol (``xil serve --openpi-port``), against the real server.

One ``xil serve`` process serves the shipped Lift model on both doors (an API key, small
limits so each refusal is cheap to reach). openpi-client itself, from ``.venv-peers`` with
none of our code, drives a robosuite Lift episode through it; the other tests talk to the
door with plain ``websockets`` + openpi's msgpack layout. An in-process server with a tiny
model (observation history 2, a task-embedding instruction table, a custom key map) covers
the connection's history, the key map and instruction refusals.
"""

from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from clients.client import PolicyClient
from tests.conftest import ENCODER_EXAMPLES, SHIPPED_MODEL, observation, tiny_config, write_model
from tests.conftest import SPEC as TINY_SPEC
from xil import msgpack_arrays
from xil_server.checkpoint import read_json
from xil_server.config import PolicySpec
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ConfigError, OpenpiConfig, ServerConfig, load_server_config
from xil_server.serving.doors.openpi import announced_url
from xil_server.serving.process import spawn_server
from xil_server.serving.server import PolicyServer

ROOT = Path(__file__).resolve().parents[1]
PEERS_VENV = ROOT / ".venv-peers"
PEER_SCRIPT = ROOT / "tests" / "peers" / "openpi_lift.py"
TOKEN = "openpi-door-test-key"
MAX_ELEMENTS = 64  # the server's max_tensor_elements here: the Lift model's keys have <= 4
# Long enough that a loaded machine never idles the openpi-client episode out between two of
# its control steps (3 s did, in CI), short enough for the idle test to wait it out.
IDLE_S = 15.0
MAX_CONNECTIONS = 4
SPEC = PolicySpec.model_validate(read_json(SHIPPED_MODEL / "config.json")["spec"])


@dataclass
class Door:
    proc: subprocess.Popen[str]
    target: str  # gRPC
    url: str  # ws://


@pytest.fixture(scope="module")
def door(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Door]:
    tokens = tmp_path_factory.mktemp("openpi") / "tokens"
    tokens.write_text(TOKEN + "\n")
    args = ["--model", str(SHIPPED_MODEL), "--port", "0", "--openpi-port", "0"]
    args += ["--token-file", str(tokens), "--drain-s", "2"]
    for item in (
        f"max_tensor_elements={MAX_ELEMENTS}",
        f"openpi.idle_timeout_s={IDLE_S}",
        f"openpi.max_connections={MAX_CONNECTIONS}",
    ):
        args += ["--set", item]
    proc, target = spawn_server(args, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    yield Door(proc, target, announced_url(proc.stdout))
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=30)


@contextmanager
def client(url: str, key: str | None = TOKEN) -> Iterator[tuple[ClientConnection, dict[str, Any]]]:
    """A websocket connection as openpi-client opens one, and the metadata frame."""
    headers = {"Authorization": f"Api-Key {key}"} if key else None
    with connect(
        url, compression=None, max_size=None, additional_headers=headers, open_timeout=10
    ) as ws:
        metadata = msgpack_arrays.unpackb(ws.recv(timeout=10))
        yield ws, metadata


def lift_observation(seed: int = 0) -> dict[str, np.ndarray]:
    """Observations near the training data's scale (the normalizer refuses outliers)."""
    return {k: v * 0.1 for k, v in observation(SPEC, seed=seed).items()}


def infer(ws: ClientConnection, message: dict[str, Any]) -> dict[str, Any]:
    ws.send(msgpack_arrays.packb(message))
    reply = ws.recv(timeout=30)
    assert isinstance(reply, bytes), reply
    out: dict[str, Any] = msgpack_arrays.unpackb(reply)
    return out


def refused(ws: ClientConnection, frame: bytes | str) -> str:
    """Send ``frame``; the refusal is a text frame, then close 1011. Returns the text."""
    ws.send(frame)
    text = ws.recv(timeout=30)
    assert isinstance(text, str), "expected a text frame with the refusal"
    with pytest.raises(ConnectionClosed) as closed:
        ws.recv(timeout=10)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
    return text


# --------------------------------------------------------------------------- openpi-client


@pytest.mark.requires_env(PEERS_VENV, "peers")  # tests.conftest.require_env
def test_openpi_client_runs_a_lift_episode(door: Door) -> None:
    """openpi's WebsocketClientPolicy + ActionChunkBroker (no code of ours) solve a Lift
    episode; the first chunk they got equals xil.v1 Predict's for the same observation."""
    host, port = door.url.removeprefix("ws://").rsplit(":", 1)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    script = [str(PEERS_VENV / "bin" / "python"), str(PEER_SCRIPT), host, port]
    run = subprocess.run(
        [*script, "--api-key", TOKEN, "--seed", "1"],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        cwd=PEER_SCRIPT.parent,  # nothing of ours importable from there
    )
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["success"], f"the episode did not succeed in {result['steps']} steps"
    meta = result["metadata"]
    assert meta["chunk_length"] == 10 and meta["action_dim"] == 7
    assert [o["name"] for o in meta["observations"]] == [o.name for o in SPEC.observations]
    obs = {k: np.asarray(v, np.float32) for k, v in result["first_observation"].items()}
    with PolicyClient(door.target, token=TOKEN) as grpc_client:
        expected = grpc_client.predict(obs, seed=1).actions
    got = np.asarray(result["first_chunk"], np.float32)
    assert np.abs(got - expected).max() <= 1e-6


# --------------------------------------------------------------------------- same actions


def test_same_actions_as_predict(door: Door) -> None:
    obs = lift_observation(seed=5)
    with client(door.url) as (ws, meta):
        reply = infer(ws, {**obs, "seed": 7, "denoising_steps": 8})
    with PolicyClient(door.target, token=TOKEN) as grpc_client:
        chunk = grpc_client.predict(obs, steps=8, seed=7)
    assert meta["model"] == "lift-state-beso"
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (10, 7)
    assert np.abs(reply["actions"] - chunk.actions).max() <= 1e-6
    assert reply["denoising_steps"] == 8
    # ActionChunkBroker slices every array along axis 0: actions is the only one.
    arrays = [k for k, v in reply.items() if isinstance(v, np.ndarray)]
    assert arrays == ["actions"]
    assert reply["server_timing"]["infer_ms"] >= reply["policy_timing"]["infer_ms"] > 0


# --------------------------------------------------------------------------- refusals

GOOD = lift_observation()


def _with(**changes: Any) -> bytes:
    return msgpack_arrays.packb({**GOOD, **changes})


def _without(key: str) -> bytes:
    return msgpack_arrays.packb({k: v for k, v in GOOD.items() if k != key})


REFUSALS: dict[str, tuple[bytes | str, str]] = {
    "missing": (_without("cube_pos"), "INVALID_ARGUMENT: observation 'cube_pos' is missing"),
    "unknown": (_with(**{"observation/bogus": GOOD["cube_pos"]}), "1 unknown observation key"),
    "shape": (_with(cube_pos=np.zeros(4, np.float32)), "'cube_pos' has shape [4], expected"),
    "dtype": (_with(cube_pos=np.zeros(3)), "'cube_pos' has dtype float64, expected float32"),
    "nan": (_with(cube_pos=np.full(3, np.nan, np.float32)), "'cube_pos' contains NaN"),
    "outlier": (_with(cube_pos=np.full(3, 1e9, np.float32)), "training spreads"),
    "elements": (
        _with(cube_pos=np.zeros(MAX_ELEMENTS + 1, np.float32)),
        f"RESOURCE_EXHAUSTED: array: {MAX_ELEMENTS + 1} elements exceed the limit",
    ),
    "steps": (_with(denoising_steps=0), "OUT_OF_RANGE: denoising_steps=0 is out of range"),
    "steps type": (_with(denoising_steps="4"), "'denoising_steps' is a str, expected an integer"),
    "seed": (_with(seed=-1), "'seed' = -1 is outside 0..18446744073709551615"),
    "prompt": (_with(prompt=3), "'prompt' is a int, expected a string"),
    "list": (_with(cube_pos=[0.0, 0.0, 0.0]), "'cube_pos' is a list: send a numpy array"),
    "not a map": (msgpack_arrays.packb([1, 2]), "the message is a msgpack list, expected a map"),
    "garbage": (b"\xc1\x00\xff", "INVALID_ARGUMENT: not a valid msgpack message"),
    "text": ("hello", "text frame: send observations as binary msgpack"),
}


def test_refusals_name_the_problem_and_others_are_served(door: Door) -> None:
    """Each refusal: a text frame naming it, then close 1011; a client on another
    connection is served before and after each."""
    with client(door.url) as (steady, _):
        before = infer(steady, {**GOOD, "seed": 1})["actions"]
        for name, (frame, expected) in REFUSALS.items():
            with client(door.url) as (ws, _):
                text = refused(ws, frame)
            assert expected in text, f"{name}: {text}"
            again = infer(steady, {**GOOD, "seed": 1})["actions"]
            # The same seeded request: equal but for MKL's rounding, which may differ by an
            # ulp from one call to the next (docs/scaling.md, MKL_CBWR).
            np.testing.assert_allclose(again, before, rtol=0, atol=1e-6)


def test_a_message_over_the_request_limit_is_never_read(door: Door) -> None:
    """websockets closes with 1009 (message too big), naming the sizes."""
    with client(door.url) as (ws, _):
        ws.send(b"\x00" * (2 << 20))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=30)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    assert "exceeds limit" in closed.value.rcvd.reason
    with client(door.url) as (ws, _):
        assert infer(ws, GOOD)["actions"].shape == (10, 7)


def test_api_key(door: Door) -> None:
    for key, why in ((None, "missing API key"), ("wrong", "invalid API key")):
        with pytest.raises(InvalidStatus) as err, client(door.url, key):
            pass
        assert err.value.response.status_code == 401
        assert why in err.value.response.body.decode()
    with client(door.url, TOKEN) as (ws, meta):
        assert infer(ws, GOOD)["actions"].shape == (meta["chunk_length"], meta["action_dim"])


def _get(url: str, path: str) -> tuple[int, str]:
    host, port = url.removeprefix("ws://").rsplit(":", 1)
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    conn.request("GET", path)
    response = conn.getresponse()
    return response.status, response.read().decode()


def test_healthz_and_unknown_model(door: Door) -> None:
    assert _get(door.url, "/healthz") == (200, "OK\n")
    with pytest.raises(InvalidStatus) as err, client(door.url + "/nope"):
        pass
    assert err.value.response.status_code == 404
    assert "lift-state-beso" in err.value.response.body.decode()
    with client(door.url + "/lift-state-beso") as (_, meta):
        assert meta["model"] == "lift-state-beso"


def test_connection_limit(door: Door) -> None:
    with client(door.url) as (first, _):
        others = [client(door.url) for _ in range(MAX_CONNECTIONS - 1)]
        for c in others:
            c.__enter__()
        with pytest.raises(InvalidStatus) as err, client(door.url):
            pass
        assert err.value.response.status_code == 503
        assert "too many connections" in err.value.response.body.decode()
        assert infer(first, GOOD)["actions"].shape == (10, 7)  # the open ones are served
        for c in others:
            c.__exit__(None, None, None)
    deadline = time.monotonic() + 10
    while True:  # the server sees the closes shortly after
        try:
            with client(door.url) as (ws, _):
                assert infer(ws, GOOD)["actions"].shape == (10, 7)
            break
        except InvalidStatus:
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_idle_connection_is_closed(door: Door) -> None:
    with client(door.url) as (ws, _):
        infer(ws, GOOD)  # after the first observation, the idle timeout applies
        start = time.monotonic()
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=IDLE_S + 10)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    assert f"no observation for {IDLE_S:g} s" in closed.value.rcvd.reason
    assert time.monotonic() - start >= IDLE_S - 0.5


def test_sigterm_closes_connections_and_exits(door: Door) -> None:
    """Last in this file: it ends the module's server."""
    with client(door.url) as (ws, _):
        infer(ws, GOOD)
        door.proc.send_signal(signal.SIGTERM)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=20)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    assert door.proc.wait(timeout=20) == 0
    assert door.proc.stdout is not None
    assert "xil serve: stopped\n" in door.proc.stdout.read()


# --------------------------------------------------------------------------- tiny, in-process

INSTRUCTIONS = ENCODER_EXAMPLES["task_embedding"]["instructions"]
KEY_MAP = {"observation/eef": "eef_pos", "observation/image": "agentview_image"}


@pytest.fixture(scope="module")
def tiny_door(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyServer]:
    """History 2, an instruction table, openpi name observation/eef for eef_pos."""
    config = tiny_config(
        obs_history=2,
        encoders=[
            {"type": "state", "keys": ["eef_pos", "gripper", "hinge"], "hidden_dim": 32},
            ENCODER_EXAMPLES["task_embedding"],
        ],
    )
    path = write_model(tmp_path_factory.mktemp("models") / "tiny-lang", config)
    server_config = ServerConfig(port=0, openpi=OpenpiConfig(port=0, key_map=KEY_MAP))
    server = PolicyServer({"tiny": load_engine(path)}, server_config).start()
    yield server
    server.stop()


def _frame(seed: int) -> dict[str, np.ndarray]:
    return observation(TINY_SPEC, seed=seed)


def test_history_frames_and_windows_match_predict(tiny_door: PolicyServer) -> None:
    """Frames join the connection's last 2 (the first repeated); reset clears them; a whole
    window is taken as Predict takes it. Each equals Predict of the same window and seed."""
    f1, f2, f3 = _frame(1), _frame(2), _frame(3)
    prompt = INSTRUCTIONS[1]

    def stacked(*frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: np.stack([f[k] for f in frames]) for k in frames[0]}

    assert tiny_door.openpi is not None
    sent = [
        ({**f1}, stacked(f1, f1)),
        ({**f2}, stacked(f1, f2)),
        ({**f3, "reset": True}, stacked(f3, f3)),
        (stacked(f1, f3), stacked(f1, f3)),  # a window: the history is not used
    ]
    with client(tiny_door.openpi.url) as (ws, meta), PolicyClient(tiny_door.target) as grpc:
        assert meta["obs_history"] == 2 and meta["key_map"] == {"observation/eef": "eef_pos"}
        for seed, (message, window) in enumerate(sent):
            got = infer(ws, {**message, "prompt": prompt, "seed": seed})["actions"]
            expected = grpc.predict(window, seed=seed, instruction=prompt).actions
            assert np.abs(got - expected).max() <= 1e-6, seed
    with client(tiny_door.openpi.url) as (ws, _):  # a frame is checked before it is stacked
        infer(ws, {**f1, "prompt": prompt})
        half = {**f2, "eef_pos": f2["eef_pos"].astype(np.float16), "prompt": prompt}
        text = refused(ws, msgpack_arrays.packb(half))
    assert "'eef_pos' has dtype float16, expected float32" in text


def test_key_map_and_instruction(tiny_door: PolicyServer) -> None:
    assert tiny_door.openpi is not None
    url, frame = tiny_door.openpi.url, _frame(4)
    mapped = {"observation/eef": frame["eef_pos"], "gripper": frame["gripper"]}
    mapped["hinge"] = frame["hinge"]
    with client(url) as (ws, _), PolicyClient(tiny_door.target) as grpc:
        got = infer(ws, {**mapped, "prompt": INSTRUCTIONS[2], "seed": 9})["actions"]
        window = {k: np.stack([v, v]) for k, v in frame.items()}
        expected = grpc.predict(window, seed=9, instruction=INSTRUCTIONS[2]).actions
    assert np.abs(got - expected).max() <= 1e-6
    for message, expected_text in (
        ({**frame, "prompt": "dance"}, "INVALID_ARGUMENT: model 'tiny': "),
        ({**mapped, "eef_pos": frame["eef_pos"]}, "'eef_pos' is sent twice"),
        ({**frame, "prompt": INSTRUCTIONS[0], "wrist": frame["gripper"]}, "(or by openpi name"),
    ):
        with client(url) as (ws, _):
            text = refused(ws, msgpack_arrays.packb(message))
        assert expected_text in text, text


def test_openpi_config_is_checked() -> None:
    with pytest.raises(ConfigError, match="prompt are request keys"):
        load_server_config(None, {"openpi.key_map": {"prompt": "eef_pos"}})
    with pytest.raises(ConfigError, match="named by more than one"):
        load_server_config(None, {"openpi.key_map": {"a": "eef_pos", "b": "eef_pos"}})
    with pytest.raises(ConfigError, match="is the gRPC port"):
        load_server_config(None, {"port": 8000, "openpi.port": 8000})


def test_zero_d_arrays_keep_their_shape() -> None:
    """A 0-d observation (robosuite Door's hinge) packs as shape [] as openpi's packer does
    (np.ascontiguousarray used to make it [1])."""
    packed = msgpack_arrays._pack(np.asarray(np.float32(0.25)))
    assert packed[b"shape"] == []
    back = msgpack_arrays.unpackb(msgpack_arrays.packb({"hinge": np.asarray(np.float32(0.25))}))
    assert back["hinge"].shape == () and back["hinge"] == np.float32(0.25)


def test_requests_share_the_metrics_and_batcher(tiny_door: PolicyServer) -> None:
    """A door request is counted under method "openpi" and runs in the model's batcher
    (its batch-size histogram), like a Predict."""
    assert tiny_door.openpi is not None
    registry = tiny_door.metrics.registry

    def sample(name: str, labels: dict[str, str]) -> float:
        return registry.get_sample_value(name, labels) or 0.0

    ok, bad = {"method": "openpi", "code": "OK"}, {"method": "openpi", "code": "OUT_OF_RANGE"}
    batches = ("xil_request_phase_seconds_count", {"model": "tiny", "phase": "queue"})
    before = (sample("xil_responses_total", ok), sample("xil_responses_total", bad))
    batched = sample(*batches)
    message = {**_frame(5), "prompt": INSTRUCTIONS[0]}
    with client(tiny_door.openpi.url) as (ws, _):
        infer(ws, message)
    with client(tiny_door.openpi.url) as (ws, _):
        refused(ws, msgpack_arrays.packb({**message, "denoising_steps": 10_000}))
    after = (sample("xil_responses_total", ok), sample("xil_responses_total", bad))
    assert after == (before[0] + 1, before[1] + 1)
    assert sample(*batches) == batched + 1


def test_draining_refuses_new_connections_and_closes_open_ones(tiny_engine: Any) -> None:
    config = ServerConfig(port=0, openpi=OpenpiConfig(port=0))
    server = PolicyServer({"tiny": tiny_engine}, config).start()
    assert server.openpi is not None
    url = server.openpi.url
    try:
        with client(url) as (ws, _):
            assert _get(url, "/healthz") == (200, "OK\n")
            server.core.drain()  # what PolicyServer.drain() does first
            assert _get(url, "/healthz") == (503, "the server is draining: retry elsewhere\n")
            with pytest.raises(InvalidStatus) as err, client(url):
                pass
            assert err.value.response.status_code == 503
            server.drain(0.5)
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    finally:
        server.stop()


def test_a_taken_door_port_is_refused(tiny_engine: Any) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        config = ServerConfig(port=0, openpi=OpenpiConfig(port=port))
        with pytest.raises(ConfigError, match=f"127.0.0.1:{port}.*choose another --openpi-port"):
            PolicyServer({"tiny": tiny_engine}, config).start()
