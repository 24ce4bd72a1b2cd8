"""``xil replay`` on hostile recordings: every header value has its documented type, the
chunks and executed actions have the header's ``chunk_length`` and ``action_dim``, and a file
that breaks either is refused with one line naming the field, what arrived and what was
expected (exit code 2), before ``--info`` prints or ``--video`` writes anything. The files are
written by the project's own recorder, then edited or packed by hand; no server is needed."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from clients import recording
from clients.client import Chunk
from clients.sim.evaluate import EvalConfig
from clients.sim.runner import Episode
from tests.test_recording import _messages, _write
from xil import msgpack_arrays
from xil.v1 import policy_pb2 as pb
from xil_cli import replay
from xil_cli.main import main

ACTION_DIM, CHUNK, FRAMES, HORIZON = 2, 3, 2, 10
IMAGE = (8, 6, 3)


def _info() -> pb.PolicyInfo:
    info = pb.PolicyInfo(
        model="tiny", version="step-1", action_dim=ACTION_DIM, chunk_length=CHUNK,
        obs_history=1, control_rate_hz=20.0, min_denoising_steps=1, max_denoising_steps=10,
        default_denoising_steps=4, components={"head": "beso"}, runtime="torch",
        action_low=-1.0, action_high=1.0,
        metadata={"task": "Lift"},
    )  # fmt: skip
    info.observations.add(name="cube_pos", dtype="float32", shape=[3])
    info.observations.add(name="agentview_image", dtype="uint8", shape=list(IMAGE))
    return info


def write_recording(path: Path) -> Path:
    """A finished two-frame episode, written by clients.recording's Recorder."""
    options = EvalConfig(model="tiny", horizon=HORIZON, record=str(path.parent))
    with path.open("xb") as file:
        recorder = recording.Recorder(file, ACTION_DIM)
        recorder.write(recording.header(options, _info(), Episode(seed=7, horizon=HORIZON)))
        for i in range(FRAMES):
            sent = {
                "cube_pos": np.full(3, i, np.float32),
                "agentview_image": np.full(IMAGE, 60 * i, np.uint8),
            }
            actions = np.full((CHUNK, ACTION_DIM), i, np.float32)
            recorder.frame(sent, True, Chunk(actions, 4, 1.5), 2.5)
            for action in actions:
                recorder.executed(action.astype(np.float64))
        recorder.finish(False, FRAMES * CHUNK)
    return path


@pytest.fixture()
def good(tmp_path: Path) -> Path:
    return write_recording(tmp_path / "good.xilrec")


def _set(messages: list[Any], where: tuple[Any, ...], value: Any) -> None:
    target = messages
    for key in where[:-1]:
        target = target[key]
    target[where[-1]] = value


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "", "--info printed before the file was refused"
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


def test_the_written_recording_reads_and_renders(
    good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(good), "--info"]) == 0
    out = capsys.readouterr().out
    assert f"{FRAMES} frames, {FRAMES} chunks, {FRAMES * CHUNK} actions executed" in out
    video = tmp_path / "good.mp4"
    assert main(["replay", str(good), "--video", str(video)]) == 0
    assert f"video: {FRAMES * CHUNK} frames of 6x8" in capsys.readouterr().out
    assert video.stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.mp4", "good.xilrec"]


# Message 0 is the header, 1.. the frames, -1 the footer: (where, value, error).
HOSTILE = {
    "bytes for a string": (
        (0, "created"),
        b"\x00\x01",
        "header: field 'created' is bytes, str expected",
    ),
    "array in the options": (
        (0, "options", "server"),
        np.zeros(3, np.float32),
        "header options 'server' is an array float32 (3,), a plain msgpack value expected",
    ),
    "bytes key": ((0, "options", b"k"), 1, "header options: key b'k' is bytes, str expected"),
    "array for the model name": (
        (0, "model", "model"),
        np.zeros(2, np.uint8),
        "header model: field 'model' is an array uint8 (2,), str expected",
    ),
    "string for action_dim": (
        (0, "model", "action_dim"),
        "2",
        "header model: field 'action_dim' is str, int expected",
    ),
    "zero chunk_length": (
        (0, "model", "chunk_length"),
        0,
        "header model: chunk_length is 0, at least 1 expected",
    ),
    "string for the control rate": (
        (0, "model", "control_rate_hz"),
        "fast",
        "header model: field 'control_rate_hz' is str, float expected",
    ),
    "bytes in an observation shape": (
        (0, "model", "observations", 0, "shape"),
        [b"3"],
        "header model observation 'cube_pos': shape [b'3'], a list of at most 8 integers",
    ),
    "an unknown observation dtype": (
        (0, "model", "observations", 0, "dtype"),
        "complex64",
        "header model observation 'cube_pos': dtype 'complex64', one of float16, float32",
    ),
    "bytes for the episode horizon": (
        (0, "episode", "horizon"),
        b"10",
        "header episode: field 'horizon' is bytes, int expected",
    ),
    "bytes for the instruction": (
        (0, "session", "instruction"),
        b"go",
        "header session: field 'instruction' is bytes, str expected",
    ),
    "executed of 2**26 empty rows": (
        (1, "executed"),
        np.zeros((1 << 26, 0)),
        f"frame 0: executed is float64 (67108864, 0), (n <= {CHUNK}, {ACTION_DIM}) float64 "
        "expected",
    ),
    "executed of another action_dim": (
        (1, "executed"),
        np.zeros((CHUNK, 5)),
        f"frame 0: executed is float64 ({CHUNK}, 5), (n <= {CHUNK}, {ACTION_DIM}) float64",
    ),
    "executed beyond the chunk": (
        (2, "executed"),
        np.zeros((CHUNK + 1, ACTION_DIM)),
        f"frame 1: executed is float64 ({CHUNK + 1}, {ACTION_DIM}), (n <= {CHUNK}",
    ),
    "executed as integers": (
        (1, "executed"),
        np.zeros((CHUNK, ACTION_DIM), np.int64),
        f"frame 0: executed is int64 ({CHUNK}, {ACTION_DIM}), (n <= {CHUNK}, {ACTION_DIM}) float64",
    ),
    "a chunk of another shape": (
        (1, "chunk"),
        np.zeros((CHUNK + 2, ACTION_DIM), np.float32),
        f"frame 0: chunk is float32 ({CHUNK + 2}, {ACTION_DIM}), ({CHUNK}, {ACTION_DIM}) "
        "float32 expected",
    ),
    "a float64 chunk": (
        (2, "chunk"),
        np.zeros((CHUNK, ACTION_DIM)),
        f"frame 1: chunk is float64 ({CHUNK}, {ACTION_DIM}), ({CHUNK}, {ACTION_DIM}) float32",
    ),
    "a footer length unlike the executed rows": (
        (-1, "length"),
        99,
        f"the footer says 99 steps were executed, the frames hold {2 * CHUNK}",
    ),
}


@pytest.mark.parametrize(("where", "value", "error"), HOSTILE.values(), ids=HOSTILE.keys())
def test_hostile_values_are_refused_naming_the_field(
    good: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    where: tuple[Any, ...],
    value: Any,
    error: str,
) -> None:
    messages = _messages(good)
    _set(messages, where, value)
    bad = _write(tmp_path / "bad.xilrec", messages)
    line = _refused(["replay", str(bad), "--info"], capsys)
    assert line.startswith(f"xil replay: error: {bad}: "), line
    assert error in line


def test_a_header_nested_deeper_than_json_can_print_is_refused(
    good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Hand-packed: 1000 nested arrays (msgpack decodes up to 1023 levels; json.dumps and
    # Python's recursion limit give up before that).
    messages = _messages(good)
    messages[0]["options"]["server"] = "PLACEHOLDER"
    raw = msgpack_arrays.packb(messages[0])
    nested = b"\x91" * 1000 + b"\x90"
    raw = raw.replace(msgpack.packb("PLACEHOLDER"), nested)
    bad = tmp_path / "deep.xilrec"
    bad.write_bytes(raw + b"".join(msgpack_arrays.packb(m) for m in messages[1:]))
    line = _refused(["replay", str(bad), "--info"], capsys)
    assert f"header options 'server'{'[0]' * (recording.MAX_DEPTH - 2)} is nested deeper" in line


def test_too_many_executed_rows_for_the_horizon_are_refused(
    good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    messages = _messages(good)
    messages[0]["episode"]["horizon"] = CHUNK + 1  # two full chunks were executed
    bad = _write(tmp_path / "bad.xilrec", messages)
    line = _refused(["replay", str(bad), "--info"], capsys)
    assert f"frame 1: {2 * CHUNK} actions executed, beyond the episode's horizon of" in line


def test_a_frame_of_a_million_maps_is_refused_before_they_are_built(
    good: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    messages = _messages(good)
    messages[2]["observations"] = [{}] * (1 << 20)  # 1 MiB of msgpack
    bad = _write(tmp_path / "bad.xilrec", messages)
    line = _refused(["replay", str(bad), "--info"], capsys)
    assert "frame 1 (or the footer) is unreadable" in line
    assert "1048576 items, beyond the limit max_array_len" in line


def _run_cli(*argv: str) -> subprocess.CompletedProcess[str]:
    # The installed entry point's code path, in a process of its own: a runaway --video is a
    # timeout here, not a hung test session.
    code = "import sys; from xil_cli.main import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run(
        [sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120
    )


def test_video_of_a_hostile_executed_array_writes_nothing(good: Path, tmp_path: Path) -> None:
    """An ``executed`` of shape (2**26, 0), packed by hand (60 bytes), would hold the frame's
    image for 67 million video frames."""
    messages = _messages(good)
    raw = [msgpack_arrays.packb(m) for m in messages]
    frame = {**messages[1], "executed": "PLACEHOLDER"}
    hostile = {b"__ndarray__": True, b"data": b"", b"dtype": "<f8", b"shape": [1 << 26, 0]}
    raw[1] = msgpack_arrays.packb(frame).replace(
        msgpack.packb("PLACEHOLDER"), msgpack.packb(hostile)
    )
    bad = tmp_path / "bad.xilrec"
    bad.write_bytes(b"".join(raw))
    video = tmp_path / "out.mp4"
    done = _run_cli("replay", str(bad), "--video", str(video))
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip() == (
        f"xil replay: error: {bad}: frame 0: executed is float64 (67108864, 0), "
        f"(n <= {CHUNK}, {ACTION_DIM}) float64 expected"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.xilrec", "good.xilrec"]


def test_info_of_a_hostile_header_is_one_line_in_the_real_cli(good: Path, tmp_path: Path) -> None:
    messages = _messages(good)
    messages[0]["created"] = b"\xff"
    bad = _write(tmp_path / "bad.xilrec", messages)
    done = _run_cli("replay", str(bad), "--info")
    assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
    assert done.stdout == ""
    assert done.stderr.strip() == (
        f"xil replay: error: {bad}: header: field 'created' is bytes, str expected"
    )


def test_a_video_that_fails_midway_leaves_no_file(
    good: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[int] = []
    real = replay.tile

    def failing(images: list[np.ndarray]) -> np.ndarray:
        calls.append(1)
        if len(calls) == 2:
            raise ValueError("the disk is full")
        return real(images)

    monkeypatch.setattr(replay, "tile", failing)
    video = tmp_path / "out.mp4"
    assert main(["replay", str(good), "--video", str(video)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.xilrec"]
