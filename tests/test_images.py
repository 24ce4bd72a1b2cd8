"""Camera frames as JPEG / PNG files on every door (``xil.images``): real servers on loopback.

Each encoding goes through ``xil.v1`` (Predict and StreamActions), the openpi websocket door
and the Open Inference Protocol door; the seeded actions equal raw ``Predict``'s on the very
pixels the file decodes to (PNG: the original pixels, exactly; JPEG: pixels within a bound of
the original). Every refusal (unknown encoding, a dtype other than uint8, a header unlike the
declared shape, truncated and corrupt files, decompression bombs, shapes beyond the limit) is
checked with its code and message on each door that can carry it, and the server answers a
good request afterwards. A bomb is refused before anything of its declared size is allocated.
The real openpi-client and tritonclient carry encoded frames in tests/test_images_peers.py.
"""

from __future__ import annotations

import argparse
import struct
import tracemalloc
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from clients import recording
from clients.client import PolicyClient, PolicyError
from clients.sim.rendering import gl_unavailable_reason
from tests.conftest import tiny_config, write_model
from tests.test_sim_eval import CAMERA_SPEC
from xil import images, msgpack_arrays, tensors
from xil.images import EncodedImage, ImageEncoding
from xil.inference import open_inference_grpc_pb2 as oip
from xil.inference import open_inference_grpc_pb2_grpc as oip_grpc
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_cli.main import build_parser, main
from xil_server.config import ResNetEncoderConfig, StateEncoderConfig
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import OpenpiConfig, ServerConfig
from xil_server.serving.server import PolicyServer

MODEL = "cameras"
CAMERA = "agentview_image"  # (32, 32, 3)
WRIST = "robot0_eye_in_hand_image"  # (24, 32, 3): height and width differ
STATE = ("robot0_eef_pos", "cube_pos")
SEED = 3
ATOL = 1e-6
# Mean and largest absolute pixel error of JPEG q90 on the test frames (4:4:4 chroma): at most
# 2.0 and 25 measured (the flat blocks' sharp edges ring), bounded with some room.
JPEG_MEAN_ERROR, JPEG_MAX_ERROR = 2.5, 32


def frame(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A camera-like uint8 RGB frame: smooth gradients and a few flat blocks (JPEG's case;
    uniform noise is no camera's)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width]
    out = np.stack([x * 255 / width, y * 255 / height, (x + y) * 127 / (height + width)], -1)
    for _ in range(3):
        r, c = rng.integers(0, height - 4), rng.integers(0, width - 4)
        out[r : r + 6, c : c + 6] = rng.integers(0, 256, 3)
    return out.astype(np.uint8)


def observation(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {k: rng.normal(size=3).astype(np.float32) for k in STATE}
    return {**obs, CAMERA: frame(32, 32, seed), WRIST: frame(24, 32, seed + 1)}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PolicyServer]:
    """A tiny two-camera model (ResNet-18 trunks, random weights) on gRPC and openpi."""
    config = tiny_config(
        obs_history=1,
        encoders=[
            StateEncoderConfig(keys=STATE, hidden_dim=32),
            ResNetEncoderConfig(keys=(CAMERA, WRIST)),
        ],
    )
    path = write_model(tmp_path_factory.mktemp("models") / MODEL, config, CAMERA_SPEC)
    engines = {MODEL: load_engine(path, threads=1)}
    srv = PolicyServer(engines, ServerConfig(port=0, openpi=OpenpiConfig(port=0))).start()
    yield srv
    srv.stop()


# --------------------------------------------------------------------------- one frame, four ways


@dataclass(frozen=True)
class Wire:
    """An encoded frame exactly as a client may declare it (right or wrong)."""

    encoding: str
    dtype: str
    shape: tuple[int, ...]
    data: bytes

    @classmethod
    def of(cls, image: EncodedImage) -> Wire:
        return cls(image.encoding, image.dtype, image.shape, image.data)


class Refused(Exception):
    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


def _rpc(call: Callable[[], Any]) -> Any:
    try:
        return call()
    except grpc.RpcError as err:
        raise Refused(err.code().name, err.details() or "") from None


def fill(observations: Any, obs: dict[str, Any]) -> None:
    """``obs`` into a request's observation map: arrays raw, a Wire as declared."""
    for key, value in obs.items():
        msg = observations[key]
        if isinstance(value, Wire):
            msg.dtype, msg.data, msg.encoding = value.dtype, value.data, value.encoding
            msg.shape.extend(value.shape)
        else:
            tensors.fill(msg, value)


def via_predict(srv: PolicyServer, obs: dict[str, Any]) -> np.ndarray:
    request = pb.PredictRequest(options=pb.RequestOptions(seed=SEED, model=MODEL))
    fill(request.observations, obs)
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(srv.target))
    reply = _rpc(lambda: stub.Predict(request, timeout=30))
    return tensors.decode(reply.chunk.actions)


def via_stream(srv: PolicyServer, obs: dict[str, Any]) -> np.ndarray:
    frame_msg = pb.Frame(predict=True)
    fill(frame_msg.observations, obs)
    reset = pb.Reset(options=pb.RequestOptions(seed=SEED, model=MODEL))
    stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(srv.target))
    requests = [pb.StreamRequest(reset=reset), pb.StreamRequest(frame=frame_msg)]
    responses = _rpc(lambda: list(stub.StreamActions(iter(requests), timeout=30)))
    last = responses[-1]
    if last.HasField("error"):
        raise Refused(grpc.StatusCode(_code(last.error.code)).name, last.error.message)
    return tensors.decode(last.chunk.actions)


def _code(value: int) -> tuple[int, str]:
    return next(c.value for c in grpc.StatusCode if c.value[0] == value)


def via_openpi(srv: PolicyServer, obs: dict[str, Any]) -> np.ndarray:
    message: dict[Any, Any] = {"seed": SEED}
    for key, value in obs.items():
        if isinstance(value, Wire):
            value = {
                images.IMAGE: True,
                b"encoding": value.encoding,
                b"data": value.data,
                b"dtype": value.dtype,
                b"shape": list(value.shape),
            }
        message[key] = value
    assert srv.openpi is not None
    with connect(srv.openpi.url, compression=None, max_size=None, open_timeout=10) as ws:
        ws.recv(timeout=10)  # the metadata frame
        ws.send(msgpack_arrays.packb(message))
        reply = ws.recv(timeout=30)
        if isinstance(reply, str):  # a refusal: "CODE: message", then close 1011
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1011
            code, _, text = reply.partition(": ")
            raise Refused(code, text)
    return np.asarray(msgpack_arrays.unpackb(reply)["actions"])


def length_prefixed(*files: bytes) -> bytes:
    """BYTES elements in raw_input_contents, as tritonclient serializes them."""
    return b"".join(struct.pack("<I", len(f)) + f for f in files)


def via_oip(srv: PolicyServer, obs: dict[str, Any]) -> np.ndarray:
    inputs, raw = [], []
    for key, value in obs.items():
        if isinstance(value, Wire):
            inputs.append(
                oip.ModelInferRequest.InferInputTensor(name=key, datatype="BYTES", shape=[1])
            )
            raw.append(length_prefixed(value.data))
        else:
            datatype = "UINT8" if value.dtype == np.uint8 else "FP32"
            inputs.append(
                oip.ModelInferRequest.InferInputTensor(
                    name=key, datatype=datatype, shape=[1, *value.shape]
                )
            )
            raw.append(value.tobytes())
    request = oip.ModelInferRequest(
        model_name=MODEL,
        inputs=inputs,
        raw_input_contents=raw,
        parameters={"seed": oip.InferParameter(int64_param=SEED)},
    )
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(srv.target))
    reply = _rpc(lambda: stub.ModelInfer(request, timeout=30))
    (out,) = reply.outputs
    return np.frombuffer(reply.raw_output_contents[0], "<f4").reshape(tuple(out.shape))[0]  # fmt: skip


DOORS: dict[str, Callable[[PolicyServer, dict[str, Any]], np.ndarray]] = {
    "predict": via_predict,
    "stream": via_stream,
    "openpi": via_openpi,
    "oip": via_oip,
}


def encoded(obs: dict[str, np.ndarray], encoding: ImageEncoding) -> dict[str, Any]:
    """``obs`` with both camera frames encoded."""
    return {k: Wire.of(encoding.encode(v)) if k in (CAMERA, WRIST) else v for k, v in obs.items()}


# --------------------------------------------------------------------------- round trips


def test_png_is_exact_and_jpeg_is_bounded() -> None:
    for shape in ((32, 32, 3), (24, 32, 3), (24, 32, 1)):
        pixels = frame(*shape[:2])[..., : shape[2]].copy()
        png = images.encode(pixels, images.PNG)
        assert png.shape == shape and png.dtype == "uint8"
        assert np.array_equal(png.decode(), pixels)
        jpeg = images.encode(pixels, images.JPEG, quality=90)
        error = np.abs(jpeg.decode().astype(int) - pixels)
        assert jpeg.decode().shape == shape
        assert error.mean() <= JPEG_MEAN_ERROR and error.max() <= JPEG_MAX_ERROR, shape
        low = images.encode(pixels, images.JPEG, quality=20)
        assert len(low.data) < len(jpeg.data)  # the quality reaches the encoder


@pytest.mark.parametrize("door", list(DOORS))
@pytest.mark.parametrize("spec", ["png", "jpeg:90", "jpeg:75"])
def test_each_encoding_through_each_door(server: PolicyServer, door: str, spec: str) -> None:
    """The door's seeded actions equal raw Predict's on the pixels the files decode to; for
    PNG those are the original pixels, so also raw Predict's on the original frames."""
    obs = observation(1)
    sent = encoded(obs, ImageEncoding.parse(spec))
    decoded = dict(obs)
    for key in (CAMERA, WRIST):
        wire = sent[key]
        decoded[key] = EncodedImage(wire.encoding, wire.shape, wire.data, wire.dtype).decode()
    got = DOORS[door](server, sent)
    expected = via_predict(server, decoded)
    assert got.shape == (4, 7)
    assert np.abs(got - expected).max() <= ATOL
    if spec == "png":
        assert all(np.array_equal(decoded[k], obs[k]) for k in (CAMERA, WRIST))
        assert np.abs(got - via_predict(server, obs)).max() <= ATOL
    else:
        raw = via_predict(server, obs)
        assert np.abs(got - raw).max() > 0  # the lossy pixels reached the model


# --------------------------------------------------------------------------- refusals


def jpeg(shape: tuple[int, ...] = (32, 32, 3), quality: int = 90) -> bytes:
    return images.encode(frame(*shape[:2])[..., : shape[2]].copy(), images.JPEG, quality).data


def png(shape: tuple[int, ...] = (32, 32, 3)) -> bytes:
    return images.encode(frame(*shape[:2])[..., : shape[2]].copy(), images.PNG).data


def jpeg_bomb(height: int = 60000, width: int = 60000) -> bytes:
    """An 8x8 JPEG whose frame header (SOF0) says ``height`` x ``width``: a few hundred bytes."""
    data = images.encode(np.zeros((8, 8, 3), np.uint8), images.JPEG).data
    at = data.index(b"\xff\xc0") + 5  # marker, length (2), precision (1), then height, width
    return data[:at] + struct.pack(">HH", height, width) + data[at + 4 :]


def png_bomb(height: int = 60000, width: int = 60000, depth: int = 8, colour: int = 2) -> bytes:
    """A PNG of a few dozen bytes whose IHDR says ``height`` x ``width`` (valid CRC)."""
    data = png((8, 8, 3))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return data[:12] + chunk + struct.pack(">I", zlib.crc32(chunk)) + data[33:]


RGB = (32, 32, 3)
KEY = f"observation {CAMERA!r}"
# id: (what is sent as the camera frame, code, message, doors that can carry it)
XIL_AND_OPENPI = ("predict", "stream", "openpi")
ALL = (*XIL_AND_OPENPI, "oip")
REFUSALS: dict[str, tuple[Wire, str, str, tuple[str, ...]]] = {
    "unknown encoding": (
        Wire("webp", "uint8", RGB, jpeg()),
        "INVALID_ARGUMENT",
        f"{KEY}: unknown encoding 'webp'; supported: jpeg, png",
        XIL_AND_OPENPI,
    ),
    "float dtype": (
        Wire("jpeg", "float32", RGB, jpeg()),
        "INVALID_ARGUMENT",
        f"{KEY}: a jpeg image decodes to uint8, but dtype 'float32' is declared",
        XIL_AND_OPENPI,
    ),
    "rank": (
        Wire("png", "uint8", (32, 96), png()),
        "INVALID_ARGUMENT",
        f"{KEY}: a png image is (height, width, channels) with 1 or 3 channels and at least "
        "one pixel; shape [32, 96] is declared",
        XIL_AND_OPENPI,
    ),
    "smaller file": (
        Wire("jpeg", "uint8", RGB, jpeg((16, 16, 3))),
        "INVALID_ARGUMENT",
        "the jpeg header says 16x16x3 (height x width x channels), but shape [32, 32, 3] is "
        "declared",
        ALL,
    ),
    "width and height swapped": (
        Wire("png", "uint8", RGB, png((32, 24, 3))),
        "INVALID_ARGUMENT",
        "the png header says 32x24x3 (height x width x channels), but shape [32, 32, 3]",
        ALL,
    ),
    "grey file for RGB": (
        Wire("jpeg", "uint8", RGB, jpeg((32, 32, 1))),
        "INVALID_ARGUMENT",
        "the jpeg header says 32x32x1 (height x width x channels), but shape [32, 32, 3]",
        ALL,
    ),
    "jpeg bomb": (
        Wire("jpeg", "uint8", RGB, jpeg_bomb()),
        "INVALID_ARGUMENT",
        "the jpeg header says 60000x60000x3 (height x width x channels), but shape [32, 32, 3]",
        ALL,
    ),
    "png bomb": (
        Wire("png", "uint8", RGB, png_bomb()),
        "INVALID_ARGUMENT",
        "the png header says 60000x60000x3 (height x width x channels), but shape [32, 32, 3]",
        ALL,
    ),
    "bomb declared as it is": (
        Wire("jpeg", "uint8", (60000, 60000, 3), jpeg_bomb()),
        "RESOURCE_EXHAUSTED",
        "10800000000 elements exceed the limit of 16777216",
        XIL_AND_OPENPI,
    ),
    "truncated jpeg": (
        Wire("jpeg", "uint8", RGB, jpeg()[:-200]),
        "INVALID_ARGUMENT",
        "the jpeg data does not decode (ValueError: ",
        ALL,
    ),
    "truncated png": (
        Wire("png", "uint8", RGB, png()[:-40]),
        "INVALID_ARGUMENT",
        "the png data does not decode (",
        ALL,
    ),
    "jpeg header only": (
        Wire("jpeg", "uint8", RGB, jpeg()[:100]),
        "INVALID_ARGUMENT",
        "not a readable JPEG header (",
        ALL,
    ),
    "png bytes declared jpeg": (
        Wire("jpeg", "uint8", RGB, png()),
        "INVALID_ARGUMENT",
        f"{KEY}: not a readable JPEG header (",
        XIL_AND_OPENPI,
    ),
    "jpeg bytes declared png": (
        Wire("png", "uint8", RGB, jpeg()),
        "INVALID_ARGUMENT",
        f"{KEY}: not a PNG file (no PNG signature and IHDR header)",
        XIL_AND_OPENPI,
    ),
    "16-bit png": (
        Wire("png", "uint8", RGB, png_bomb(32, 32, depth=16)),
        "INVALID_ARGUMENT",
        "the PNG header says 16-bit samples; send 8-bit (uint8)",
        ALL,
    ),
    "rgba png": (
        Wire("png", "uint8", RGB, png_bomb(32, 32, colour=6)),
        "INVALID_ARGUMENT",
        "the PNG header says RGBA pixels; send greyscale or RGB",
        ALL,
    ),
    "neither jpeg nor png": (
        Wire("", "uint8", RGB, b"RIFF\x00\x00\x00\x00WEBPVP8 "),
        "INVALID_ARGUMENT",
        f"input {CAMERA!r} element 0: neither a JPEG nor a PNG file (it begins b'RIFF",
        ("oip",),
    ),
}
CASES = [
    pytest.param(door, case, id=f"{door}-{case}")
    for case, (*_, doors) in REFUSALS.items()
    for door in doors
]


@pytest.mark.parametrize(("door", "case"), CASES)
def test_refusals_are_precise_and_the_server_keeps_serving(
    server: PolicyServer, door: str, case: str
) -> None:
    wire, code, message, _ = REFUSALS[case]
    obs = observation(2)
    with pytest.raises(Refused) as refused:
        DOORS[door](server, {**obs, CAMERA: wire})
    assert refused.value.code == code, refused.value
    assert message in refused.value.message, refused.value
    assert DOORS[door](server, encoded(obs, ImageEncoding("jpeg"))).shape == (4, 7)


def _oip_request(inputs: list[Any], raw: list[bytes]) -> oip.ModelInferRequest:
    return oip.ModelInferRequest(model_name=MODEL, inputs=inputs, raw_input_contents=raw)


def test_oip_bytes_layouts_are_refused_precisely(server: PolicyServer) -> None:
    """What only the BYTES input has: element counts, length prefixes, its datatype on a
    non-image input, its shape."""
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(server.target))
    obs = observation(4)
    Input = oip.ModelInferRequest.InferInputTensor

    def send(camera: Any, data: bytes, state: Any = None) -> Refused:
        inputs = [camera, Input(name=WRIST, datatype="UINT8", shape=[1, 24, 32, 3])]
        raw = [data, obs[WRIST].tobytes()]
        for key in STATE:
            inputs.append(
                state
                if state is not None and key == STATE[0]
                else Input(name=key, datatype="FP32", shape=[1, 3])
            )
            raw.append(
                length_prefixed(jpeg())
                if state is not None and key == STATE[0]
                else obs[key].tobytes()
            )
        with pytest.raises(Refused) as err:
            _rpc(lambda: stub.ModelInfer(_oip_request(inputs, raw), timeout=30))
        assert err.value.code == "INVALID_ARGUMENT", err.value
        return err.value  # fmt: skip

    one = Input(name=CAMERA, datatype="BYTES", shape=[1])
    extra = f"holds 1 length-prefixed element(s) and {4 + len(jpeg())} bytes more; its shape needs 1 elements"
    assert extra in send(one, length_prefixed(jpeg(), jpeg())).message
    assert (
        "element 0: its length prefix says" in send(one, struct.pack("<I", 10**6) + jpeg()).message
    )
    two_d = Input(name=CAMERA, datatype="BYTES", shape=[1, 2])
    assert (
        f"input {CAMERA!r} is BYTES (one JPEG / PNG file per frame): shape [1, 2], expected [-1] or [-1, 1]; each file decodes to UINT8 [32, 32, 3]"
        in send(two_d, length_prefixed(jpeg(), jpeg())).message
    )
    state = Input(name=STATE[0], datatype="BYTES", shape=[1])
    assert (
        f"input {STATE[0]!r} has datatype 'BYTES', expected FP32 (shape [-1, 3])"
        in send(one, length_prefixed(jpeg()), state).message
    )
    wrong = Input(name=CAMERA, datatype="FP32", shape=[1, 32, 32, 3])
    assert "expected UINT8 (shape [-1, 32, 32, 3], or BYTES [-1] for JPEG / PNG files)" in send(wrong, obs[CAMERA].astype(np.float32).tobytes()).message  # fmt: skip
    # The typed field works too: one file per bytes_contents entry.
    typed = Input(name=CAMERA, datatype="BYTES", shape=[1])
    typed.contents.bytes_contents.append(jpeg())
    inputs = [typed, Input(name=WRIST, datatype="UINT8", shape=[1, 24, 32, 3])]
    inputs += [Input(name=k, datatype="FP32", shape=[1, 3]) for k in STATE]
    for tensor, value in zip(inputs[1:], (obs[WRIST], *(obs[k] for k in STATE)), strict=True):
        field = (
            tensor.contents.uint_contents
            if value.dtype == np.uint8
            else tensor.contents.fp32_contents
        )
        field.extend(value.ravel().tolist())
    reply = stub.ModelInfer(oip.ModelInferRequest(model_name=MODEL, inputs=inputs), timeout=30)
    assert list(reply.outputs[0].shape) == [1, 4, 7]  # fmt: skip


def test_model_metadata_names_the_inputs_that_take_files(server: PolicyServer) -> None:
    stub = oip_grpc.GRPCInferenceServiceStub(grpc.insecure_channel(server.target))
    meta = stub.ModelMetadata(oip.ModelMetadataRequest(name=MODEL), timeout=30)
    assert meta.properties["encoded_inputs"] == (
        f"{CAMERA}, {WRIST}: also BYTES, one JPEG or PNG file per frame"
    )
    assert [(i.name, i.datatype) for i in meta.inputs if i.name == CAMERA] == [(CAMERA, "UINT8")]


def test_a_bomb_is_refused_before_allocation() -> None:
    """60000 x 60000 x 3 would be 10.8 GB: refused at the header, within a few kB traced."""
    for data, encoding in ((jpeg_bomb(), images.JPEG), (png_bomb(), images.PNG)):
        tracemalloc.start()
        with pytest.raises(tensors.TensorError, match="header says 60000x60000x3"):
            EncodedImage(encoding, RGB, data).decode("frame")
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 1 << 20, (encoding, peak)
        with pytest.raises(tensors.TensorTooLarge, match="10800000000 elements exceed"):
            EncodedImage(encoding, (60000, 60000, 3), data).decode("frame", 1 << 24)


# --------------------------------------------------------------------------- clients


def test_policy_client_sends_camera_frames_encoded(server: PolicyServer) -> None:
    obs = observation(5)
    with PolicyClient(server.target, model=MODEL, image_encoding="jpeg:75") as client:
        request = client.request(obs, pb.RequestOptions(seed=SEED, model=MODEL))
        sent = request.observations
        assert (sent[CAMERA].encoding, sent[WRIST].encoding) == ("jpeg", "jpeg")
        assert list(sent[WRIST].shape) == [24, 32, 3] and sent[WRIST].dtype == "uint8"
        assert all(sent[k].encoding == "" for k in STATE)  # only camera frames
        assert len(sent[CAMERA].data) < obs[CAMERA].nbytes
        decoded = {k: tensors.decode(t, k) for k, t in sent.items()}
        got = client.send(request).actions
        with client.session(seed=SEED) as session:  # StreamActions, frames encoded too
            streamed = session.step(obs)
        assert streamed is not None
        client.with_images("")
        assert client.prepare(obs)[CAMERA].encoding == ""
        expected = client.predict(decoded, seed=SEED).actions
    assert np.abs(got - expected).max() <= ATOL
    assert np.abs(streamed.actions - expected).max() <= ATOL
    with PolicyClient(server.target, model=MODEL, image_encoding="png") as client:
        assert np.abs(client.predict(obs, seed=SEED).actions - via_predict(server, obs)).max() <= ATOL  # fmt: skip


def test_a_refused_frame_reaches_the_client_as_invalid_argument(server: PolicyServer) -> None:
    obs = observation(6)
    bad = EncodedImage("jpeg", (32, 32, 3), jpeg((16, 16, 3)))
    with PolicyClient(server.target, model=MODEL) as client:
        with pytest.raises(PolicyError) as err:
            client.predict({**obs, CAMERA: bad}, seed=SEED)
        assert err.value.code == grpc.StatusCode.INVALID_ARGUMENT
        assert "the jpeg header says 16x16x3" in str(err.value)
        with pytest.raises(ValueError, match="an encoded uint8 \\[24, 32, 3\\] image, frame"):
            client.prepare({**obs, CAMERA: EncodedImage("jpeg", (24, 32, 3), jpeg((24, 32, 3)))})
        assert client.predict(obs, seed=SEED).actions.shape == (4, 7)


def test_image_encoding_texts() -> None:
    assert ImageEncoding.parse("jpeg:75") == ImageEncoding("jpeg", 75)
    assert ImageEncoding.parse("JPEG").spec == "jpeg:90"
    assert ImageEncoding.parse("raw") == ImageEncoding.parse("") == ImageEncoding()
    assert not ImageEncoding() and ImageEncoding("png")
    for bad, message in (
        ("jpeg:0", "JPEG quality 0 is outside 1..100"),
        ("png:9", "only jpeg takes a quality"),
        ("webp", "expected raw, jpeg, png"),
    ):
        with pytest.raises(ValueError, match=message):
            ImageEncoding.parse(bad)


def _eval_args(*flags: str) -> argparse.Namespace:
    return build_parser().parse_args(["eval", *flags])


def test_eval_flags_choose_the_encoding_for_robosuite_and_libero() -> None:
    from clients.libero.evaluate import SuiteConfig
    from clients.sim.evaluate import EvalConfig
    from xil_cli.main import _image_encoding

    assert _image_encoding(_eval_args("--jpeg-quality", "75")) == "jpeg:75"
    assert _image_encoding(_eval_args("--png")) == "png"
    assert _image_encoding(_eval_args()) == ""
    with pytest.raises(ValueError, match=r"JPEG quality 101 is outside 1\.\.100"):
        _image_encoding(_eval_args("--jpeg-quality", "101"))
    with pytest.raises(SystemExit):
        _eval_args("--png", "--jpeg-quality", "90")
    for config in (EvalConfig, SuiteConfig):
        with config(image_encoding="jpeg:75").client() as client:
            assert client.image_encoding == ImageEncoding("jpeg", 75)


_GL_REASON = gl_unavailable_reason()


@pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")
def test_xil_eval_sends_and_records_jpeg_frames(server: PolicyServer, tmp_path: Path) -> None:
    """A robosuite episode of ``xil eval --jpeg-quality 80 --record``: the report says the
    encoding; the recording holds the JPEG files sent, read back as the server decoded them,
    and the recorded chunks are the ones Predict gives for those pixels."""
    out, report = tmp_path / "rec", tmp_path / "report.json"
    argv = ["eval", "--server", server.target, "--model-name", MODEL, "--episodes", "1"]
    argv += ["--horizon", "8", "--jpeg-quality", "80", "--record", str(out)]
    assert main([*argv, "--report", str(report), "--quiet"]) == 0
    assert '"image_encoding": "jpeg:80"' in report.read_text()
    path = out / "Lift-seed100000.xilrec"
    with path.open("rb") as file:
        messages = list(msgpack_arrays.unpack_stream(file))
    stored = messages[1]["observations"][CAMERA]
    assert isinstance(stored, EncodedImage) and stored.encoding == "jpeg"
    assert stored.shape == (32, 32, 3) and stored.data[:3] == b"\xff\xd8\xff"
    rec = recording.read(path)
    first = rec.frames[0]
    assert np.array_equal(first.observations[CAMERA], stored.decode())
    assert first.chunk is not None
    with (
        PolicyClient(server.target, model=MODEL) as client,
        client.session(seed=100_000) as session,
    ):
        again = session.step(first.observations)
    assert again is not None and np.abs(again.actions - first.chunk).max() <= ATOL
