"""Encoded camera frames from the peers' own clients, in .venv-peers (``make peers``), where
none of this project's code is: openpi-client's ``WebsocketClientPolicy`` sends JPEG and PNG
files in ``__image__`` maps to the openpi door, and tritonclient sends them as ``BYTES``
inputs (its own length-prefixed serialization) to the Open Inference Protocol door. Both get
the actions raw ``Predict`` gives for the pixels the files decode to."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.test_images import CAMERA, MODEL, SEED, WRIST, observation, via_predict
from tests.test_images import server as server  # the fixture
from xil import msgpack_arrays
from xil.images import ImageEncoding
from xil_server.serving.server import PolicyServer

PEERS_VENV = ROOT / ".venv-peers"

# Runs in .venv-peers: openpi_client, tritonclient and numpy only. Reads the observation
# (openpi's msgpack layout; each camera frame an __image__ map, which openpi's own unpacker
# leaves a plain map) and sends it with the peer's client; prints the actions as JSON.
PEER = """
import json, sys
import numpy as np
from openpi_client import msgpack_numpy

door, where, model, path, seed = sys.argv[1:6]
with open(path, "rb") as f:
    obs = msgpack_numpy.unpackb(f.read())
kinds = {k: type(v).__name__ for k, v in obs.items()}
if door == "openpi":
    from openpi_client import websocket_client_policy

    host, port = where.rsplit(":", 1)
    policy = websocket_client_policy.WebsocketClientPolicy(host, int(port))
    actions = np.asarray(policy.infer({**obs, "seed": int(seed)})["actions"])
else:
    import tritonclient.grpc as triton

    client = triton.InferenceServerClient(where)
    inputs = []
    for key, value in obs.items():
        if isinstance(value, dict):  # one encoded file per row: BYTES [1]
            tensor = triton.InferInput(key, [1], "BYTES")
            tensor.set_data_from_numpy(np.array([value[b"data"]], dtype=np.object_))
        else:
            datatype = "UINT8" if value.dtype == np.uint8 else "FP32"
            tensor = triton.InferInput(key, [1, *value.shape], datatype)
            tensor.set_data_from_numpy(value[None])
        inputs.append(tensor)
    result = client.infer(model, inputs, parameters={"seed": int(seed)})
    actions = result.as_numpy("actions")[0]
print(json.dumps({"actions": actions.tolist(), "kinds": kinds}))
"""


def peer(door: str, where: str, obs: dict[str, object], tmp_path: Path) -> dict[str, object]:
    path = tmp_path / "observation.msgpack"
    path.write_bytes(msgpack_arrays.packb(obs))
    run = subprocess.run(
        [str(PEERS_VENV / "bin" / "python"), "-c", PEER, door, where, MODEL, str(path), str(SEED)],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin"},  # no PYTHONPATH: none of our code on the peer's side
    )
    assert run.returncode == 0, run.stderr
    return dict(json.loads(run.stdout))


@pytest.mark.requires_env(PEERS_VENV, "peers")  # tests.conftest.require_env
@pytest.mark.parametrize("door", ["openpi", "oip"])
@pytest.mark.parametrize("spec", ["png", "jpeg:90"])
def test_peer_clients_send_encoded_frames(
    server: PolicyServer, door: str, spec: str, tmp_path: Path
) -> None:
    obs = observation(7)
    encoding = ImageEncoding.parse(spec)
    sent = {**obs, CAMERA: encoding.encode(obs[CAMERA]), WRIST: encoding.encode(obs[WRIST])}
    assert server.openpi is not None
    where = server.openpi.url.removeprefix("ws://") if door == "openpi" else server.target
    got = peer(door, where, sent, tmp_path)
    assert got["kinds"] == {**{k: "ndarray" for k in obs}, CAMERA: "dict", WRIST: "dict"}
    decoded = {**obs, CAMERA: sent[CAMERA].decode(), WRIST: sent[WRIST].decode()}
    expected = via_predict(server, decoded)
    assert np.abs(np.asarray(got["actions"], np.float32) - expected).max() <= 1e-6
