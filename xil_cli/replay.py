"""``xil replay FILE``: what an episode recording (``xil eval --record``) holds, whether a
server still serves the recorded actions for it, and a video of its camera frames.

``--server``: resend the recorded frames (the same session options and seed, every frame in
order, ``predict=False`` ones included) over one ``StreamActions`` session, as the evaluation
sent them, and compare each served chunk with the recorded one. For a seeded recording and
the same model they must be identical: the exit code is 1 when any chunk differs by more than
``--atol`` (default 0), naming the first differing frame.

``--video``: the frames' uint8 (H, W, 3) observations side by side, each held for the control
steps executed after it, at the model's control rate: the video runs in the episode's time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients import recording
from clients.client import PolicyClient, PolicyError
from clients.recording import Recording, RecordingError


@dataclass(frozen=True)
class ChunkDiff:
    frame: int
    max_abs: float  # max |served - recorded|; inf when the shapes differ
    served_shape: tuple[int, ...]
    recorded_shape: tuple[int, ...]


def chunk_diff(frame: int, recorded: np.ndarray, served: np.ndarray) -> ChunkDiff:
    if recorded.shape != served.shape:
        return ChunkDiff(frame, float("inf"), served.shape, recorded.shape)
    diff = np.max(np.abs(served.astype(np.float64) - recorded.astype(np.float64)), initial=0.0)
    return ChunkDiff(frame, float(diff), served.shape, recorded.shape)


def replay(rec: Recording, client: PolicyClient) -> list[ChunkDiff]:
    """Send every recorded frame on one session; one ChunkDiff per frame that asked for a
    chunk. A session or frame the server refuses raises ValueError naming it."""
    reset = rec.header["session"]
    diffs = []
    try:
        session = client.session(reset["instruction"], reset["denoising_steps"], reset["seed"])
    except PolicyError as err:
        raise ValueError(f"the server refused the recorded session ({reset}): {err}") from None
    with session:
        for frame in rec.frames:
            try:
                chunk = session.step(frame.observations, predict=frame.predict)
            except (PolicyError, KeyError, ValueError) as err:
                raise ValueError(f"frame {frame.index} was refused: {err}") from None
            if frame.chunk is not None and chunk is not None:
                diffs.append(chunk_diff(frame.index, frame.chunk, chunk.actions))
    return diffs


def _model_text(model: dict[str, Any]) -> str:
    return f"{model.get('model', '?')} {model.get('version', '?')} ({model.get('runtime', '?')})"


def compare(rec: Recording, args: argparse.Namespace, connection: dict[str, Any]) -> int:
    """``xil replay --server``: 0 when every chunk matches within ``--atol``, else 1."""
    model = args.model_name if args.model_name is not None else rec.header["session"]["model"]
    client = PolicyClient(args.server, model=model, **_client_paths(connection))
    with client:
        client.wait_ready()
        served = _model_text(recording.model_info(client.info))
        print(f"replay of {args.file} ({_frames_text(rec)}) on {args.server}")
        print(f"model: recorded {_model_text(rec.header['model'])}, served {served}")
        diffs = replay(rec, client)
    print("frame  max |served - recorded|")
    for d in diffs:
        shapes = (
            ""
            if d.served_shape == d.recorded_shape
            else (f"  (served shape {d.served_shape}, recorded {d.recorded_shape})")
        )
        print(f"{d.frame:>5}  {d.max_abs:.3g}{shapes}")
    differ = [d for d in diffs if not d.max_abs <= args.atol]
    largest = max((d.max_abs for d in diffs), default=0.0)
    if not differ:
        print(
            f"identical: all {len(diffs)} chunks match the recording (max abs difference "
            f"{largest:.3g}, tolerance {args.atol:g})"
        )
        return 0
    first = differ[0]
    print(
        f"different: {len(differ)} of {len(diffs)} chunks differ by more than {args.atol:g}; "
        f"the first at frame {first.frame} (max abs difference {first.max_abs:.3g}), the "
        f"largest {largest:.3g}"
    )
    return 1


def _client_paths(connection: dict[str, Any]) -> dict[str, Any]:
    return {k: Path(v) if v and k.startswith("tls") else v for k, v in connection.items()}


def _frames_text(rec: Recording) -> str:
    chunks = sum(f.predict for f in rec.frames)
    return f"{len(rec.frames)} frames, {chunks} chunks"


def info(rec: Recording, path: Path) -> None:
    """``xil replay --info``: the header as JSON, then what the frames and footer hold."""
    print(json.dumps(rec.header, indent=2))
    executed = sum(len(f.executed) for f in rec.frames)
    print(f"{path}: {_frames_text(rec)}, {executed} actions executed")
    if rec.frames:
        shapes = ", ".join(
            f"{k} {'x'.join(map(str, v.shape)) or 'scalar'} {v.dtype}"
            for k, v in rec.frames[0].observations.items()
        )
        print(f"observations: {shapes}")
    if rec.footer is None:
        print("footer: none (the episode did not finish: its recording stops here)")
    else:
        print(f"footer: success {rec.footer['success']}, length {rec.footer['length']} steps")


def cameras(rec: Recording) -> list[str]:
    """The observations of the first frame that are images: uint8 (H, W, 3)."""
    first = rec.frames[0].observations if rec.frames else {}
    return [k for k, v in first.items() if v.dtype == np.uint8 and v.ndim == 3 and v.shape[2] == 3]


def tile(images: list[np.ndarray]) -> np.ndarray:
    """(H, W, 3) images side by side, top-aligned on black, the canvas rounded up to even
    sizes (H.264 in 4:2:0, what players expect, needs them): (H_max', sum W', 3) uint8."""
    height = max(i.shape[0] for i in images)
    width = sum(i.shape[1] for i in images)
    canvas = np.zeros((height + height % 2, width + width % 2, 3), np.uint8)
    x = 0
    for image in images:
        canvas[: image.shape[0], x : x + image.shape[1]] = image
        x += image.shape[1]
    return canvas


def video(rec: Recording, out: Path, fps: float | None) -> tuple[int, tuple[int, ...]]:
    """Write the recording's camera frames to ``out`` (any container ffmpeg knows by its
    suffix); returns the video's frame count and (H, W, 3)."""
    keys = cameras(rec)
    if not keys:
        raise RecordingError(
            "the recording has no camera frames (no uint8 (H, W, 3) observation; it has: "
            f"{', '.join(rec.frames[0].observations) if rec.frames else 'no frames'})"
        )
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise ValueError(
            "--video needs imageio and imageio-ffmpeg: pip install 'xil-server[video]'"
        ) from None
    if fps is not None and not fps > 0:
        raise ValueError(f"--fps {fps:g}: a rate above 0 expected")
    rate = fps or float(rec.header["model"].get("control_rate_hz") or 20.0)
    out.parent.mkdir(parents=True, exist_ok=True)
    # Written under another name and renamed when complete: a video that fails midway leaves
    # no file that looks finished (nor overwrites one). The suffix tells ffmpeg the container.
    partial = out.with_name(f".{out.stem}.partial{out.suffix}")
    count = 0
    shape: tuple[int, ...] = ()
    try:
        # macro_block_size 1: imageio would otherwise resize to multiples of 16; tile pads.
        writer: Any = imageio.get_writer(partial, format="FFMPEG", fps=rate, macro_block_size=1)
        # closing, not ``with writer``: imageio's writer closes only when nothing was raised,
        # and an ffmpeg left running would finish the file after it was removed.
        with contextlib.closing(writer):
            for frame in rec.frames:
                image = tile([frame.observations[k] for k in keys])
                # Held for its control steps: at most a chunk's (recording.read checks).
                for _ in range(max(1, len(frame.executed))):
                    writer.append_data(image)
                    count += 1
                shape = image.shape
        partial.replace(out)
    finally:
        partial.unlink(missing_ok=True)
    return count, shape


def run(args: argparse.Namespace, connection: dict[str, Any]) -> int:
    """``xil replay``: read the recording (refused whole if anything in it is wrong), then
    ``--info``, ``--video`` and/or ``--server``."""
    rec = recording.read(args.file)
    if not (args.info or args.video or args.server):
        raise ValueError("xil replay needs --server HOST:PORT, --video OUT.mp4 or --info")
    if args.info:
        info(rec, args.file)
    if args.video:
        count, shape = video(rec, args.video, args.fps)
        print(
            f"video: {count} frames of {shape[1]}x{shape[0]} ({', '.join(cameras(rec))}) -> {args.video}"
        )
    return compare(rec, args, connection) if args.server else 0
