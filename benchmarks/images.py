"""What JPEG and PNG camera frames save on the wire, and what they cost, measured side by side.

Frames: two 128 px RGB cameras (``agentview``, ``robot0_eye_in_hand``) rendered by robosuite
Lift after reset, one pair per seed. For each way of sending them (``raw`` bytes, ``png``,
``jpeg`` at quality 90 and 75, ``xil.images``):

- ``bytes_per_frame``: the two cameras' data per observation frame (mean over the frames),
  and the uplink it takes at 20 Hz (``mbit_per_s_at_20hz``);
- ``pixel_error``: mean absolute error of the decoded pixels (0 for raw and PNG);
- ``encode_ms``: the client's encoding of both cameras (``PolicyClient.request``'s share);
- ``round_trip_ms``: one ``Predict`` over loopback to an ``xil serve`` subprocess, through a
  ``PolicyClient`` sending that way (encoding included), p50 / p95. The model declares the
  four Lift state keys and both cameras, but reads only the state, so the round trip is the
  wire and the codecs (the server decodes and checks both frames), not a ResNet;
- ``decode_ms``: one camera frame decoded per library (simplejpeg, PyTurboJPEG, Pillow,
  OpenCV for JPEG q90; Pillow and OpenCV for PNG), the mean over the frames.

Everything is measured in rounds, each round one of every candidate in turn
(``common.time_round``), so a noisy machine slows all alike. Prints a table and, last, one
JSON line (also written to results/benchmarks/images.json).

    python -m benchmarks.images [--rounds 300] [--seeds 8]
"""

from __future__ import annotations

import argparse
import importlib.metadata
import io
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import (
    STATE,
    percentiles,
    save_random_model,
    start_server,
    state_spec,
    stop_server,
    time_round,
    write_result,
)
from clients.client import PolicyClient, request_options
from xil import images
from xil_server.config import ObservationSpec, PolicyConfig

CAMERAS = ("agentview", "robot0_eye_in_hand")
KEYS = tuple(f"{c}_image" for c in CAMERAS)
SIZE = 128
RATE_HZ = 20
WAYS = {"raw": "", "png": "png", "jpeg90": "jpeg:90", "jpeg75": "jpeg:75"}


def render_frames(seeds: int) -> list[dict[str, np.ndarray]]:
    """Both cameras after ``reset`` with seeds 0..seeds-1 (Lift, 128 px, fast rendering)."""
    from clients.sim.env import make_env, reset

    env = make_env("Lift", cameras=CAMERAS, image_size=SIZE)
    try:
        return [{k: np.ascontiguousarray(reset(env, s)[k]) for k in KEYS} for s in range(seeds)]
    finally:
        env.close()


def camera_model(out: Path) -> Path:
    """Declares the state keys and both cameras; reads the state only (random weights)."""
    spec = state_spec(
        *(ObservationSpec(name=k, shape=(SIZE, SIZE, 3), dtype="uint8") for k in KEYS)
    )
    config = PolicyConfig.model_validate(
        {
            "dim": 64,
            "encoders": [{"type": "state", "keys": list(STATE)}],
            "backbone": {"type": "transformer", "n_heads": 2},
            "architecture": {"type": "decoder_only", "n_layers": 2},
        }
    )
    return save_random_model(out, config, spec)


def decoders(frame: np.ndarray) -> dict[str, Callable[[], np.ndarray]]:
    """Each installed library decoding ``frame`` as JPEG q90 (``jpeg_<library>``) and as PNG
    (``png_<library>``), returning RGB (H, W, 3) uint8 as the server needs it."""
    jpeg = images.encode(frame, images.JPEG, 90).data
    png = images.encode(frame, images.PNG).data
    out: dict[str, Callable[[], np.ndarray]] = {}
    import simplejpeg
    from PIL import Image

    out["jpeg_simplejpeg"] = lambda: simplejpeg.decode_jpeg(jpeg, colorspace="RGB")
    try:
        import turbojpeg

        codec = turbojpeg.TurboJPEG()  # needs the system's libturbojpeg (Debian libturbojpeg0)
        out["jpeg_pyturbojpeg"] = lambda: codec.decode(jpeg, pixel_format=turbojpeg.TJPF_RGB)
    except (ImportError, RuntimeError, OSError):
        pass
    out["jpeg_pillow"] = lambda: np.asarray(Image.open(io.BytesIO(jpeg)))
    out["png_pillow"] = lambda: np.asarray(Image.open(io.BytesIO(png)))
    try:
        import cv2

        def opencv(data: bytes) -> Callable[[], np.ndarray]:
            buffer = np.frombuffer(data, np.uint8)
            return lambda: cv2.cvtColor(cv2.imdecode(buffer, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

        out["jpeg_opencv"] = opencv(jpeg)
        out["png_opencv"] = opencv(png)
    except ImportError:
        pass
    out["jpeg_xil_images"] = images.EncodedImage(images.JPEG, frame.shape, jpeg).decode
    out["png_xil_images"] = images.EncodedImage(images.PNG, frame.shape, png).decode
    return out


def versions() -> dict[str, str]:
    out = {}
    for dist in ("simplejpeg", "pyturbojpeg", "pillow", "opencv-python", "opencv-python-headless"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def wire_sizes(frames: list[dict[str, np.ndarray]]) -> dict[str, dict[str, float]]:
    """Bytes of both cameras per frame, and the decoded pixels' mean absolute error."""
    out = {}
    for way, spec in WAYS.items():
        encoding = images.ImageEncoding.parse(spec)
        sizes, errors = [], []
        for frame in frames:
            total = 0
            for key in KEYS:
                if not encoding:
                    total += frame[key].nbytes
                    errors.append(0.0)
                    continue
                sent = encoding.encode(frame[key])
                total += len(sent.data)
                errors.append(float(np.abs(sent.decode().astype(int) - frame[key]).mean()))
            sizes.append(total)
        mean = float(np.mean(sizes))
        out[way] = {
            "bytes_per_frame": round(mean, 1),
            "mbit_per_s_at_20hz": round(mean * RATE_HZ * 8 / 1e6, 3),
            "pixel_error": round(float(np.mean(errors)), 3),
        }
    return out


def run(rounds: int, seeds: int) -> dict[str, Any]:
    load_before = os.getloadavg()[0]  # the machine's load: round trips move with it
    frames = render_frames(seeds)
    rng = np.random.default_rng(0)
    state = {k: rng.normal(size=d).astype(np.float32) for k, d in STATE.items()}
    sizes = wire_sizes(frames)

    with tempfile.TemporaryDirectory() as tmp:
        proc, target = start_server(["--model", str(camera_model(Path(tmp) / "cameras"))])
        try:
            clients = {way: PolicyClient(target, image_encoding=spec) for way, spec in WAYS.items()}
            options = request_options(None, 0, "")
            for client in clients.values():  # connect and warm up
                client.predict({**state, **frames[0]}, seed=0)

            def predict(client: PolicyClient, obs: dict[str, np.ndarray]) -> Callable[[], Any]:
                return lambda: client.predict(obs, seed=0)

            def encode(client: PolicyClient, obs: dict[str, np.ndarray]) -> Callable[[], Any]:
                return lambda: client.request(obs, options)

            trips: dict[str, list[float]] = {}
            encodes: dict[str, list[float]] = {}
            decodes: dict[str, list[float]] = {}
            table = [decoders(f[KEYS[0]]) for f in frames]
            for i in range(rounds):
                obs = {**state, **frames[i % seeds]}
                time_round({w: predict(c, obs) for w, c in clients.items()}, trips)
                time_round({w: encode(c, obs) for w, c in clients.items()}, encodes)
                time_round(table[i % seeds], decodes)
            for client in clients.values():
                client.close()
        finally:
            stop_server(proc)

    ways: dict[str, dict[str, Any]] = {
        way: {
            **sizes[way],
            "encode_ms": round(float(np.mean(encodes[way])), 4),
            "round_trip_ms": percentiles(trips[way]),
        }
        for way in WAYS
    }
    raw = ways["raw"]
    ratios: dict[str, float | None] = {}
    for way in ("png", "jpeg90", "jpeg75"):
        ratios[f"{way}_over_raw_bytes_ratio"] = round(
            ways[way]["bytes_per_frame"] / raw["bytes_per_frame"], 4
        )
        ratios[f"{way}_over_raw_round_trip_p50_ratio"] = round(
            ways[way]["round_trip_ms"]["p50"] / raw["round_trip_ms"]["p50"], 3
        )
    decode_ms = {name: round(float(np.mean(t)), 4) for name, t in decodes.items()}
    fastest = min(
        (n for n in decode_ms if n.startswith("jpeg_") and n != "jpeg_xil_images"),
        key=decode_ms.__getitem__,
    )
    ratios["simplejpeg_over_fastest_jpeg_decode_ratio"] = round(
        decode_ms["jpeg_simplejpeg"] / decode_ms[fastest], 3
    )
    ratios["pillow_over_opencv_png_decode_ratio"] = (
        round(decode_ms["png_pillow"] / decode_ms["png_opencv"], 3)
        if "png_opencv" in decode_ms
        else None
    )
    return {
        "cameras": [f"{c} {SIZE}x{SIZE}x3" for c in CAMERAS],
        "frames": seeds,
        "rounds": rounds,
        "rate_hz": RATE_HZ,
        "ways": ways,
        "decode_ms": decode_ms,
        "fastest_jpeg_decoder": fastest,
        **ratios,
        "libraries": versions(),
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--seeds", type=int, default=8, help="frames: Lift resets, one per seed")
    parser.add_argument("--out-dir", type=Path, default=None, help="default results/benchmarks")
    args = parser.parse_args()
    result = run(args.rounds, args.seeds)
    print(
        f"{'way':8} {'bytes/frame':>12} {'Mbit/s@20Hz':>12} {'error':>6} {'encode ms':>10} {'Predict p50':>12}"
    )
    for way, row in result["ways"].items():
        print(
            f"{way:8} {row['bytes_per_frame']:12.0f} {row['mbit_per_s_at_20hz']:12.2f} "
            f"{row['pixel_error']:6.2f} {row['encode_ms']:10.3f} {row['round_trip_ms']['p50']:12.3f}"
        )
    for name, ms in result["decode_ms"].items():
        print(f"decode {name:18} {ms:8.4f} ms")
    write_result("images", result, args.out_dir)  # fmt: skip


if __name__ == "__main__":
    main()
