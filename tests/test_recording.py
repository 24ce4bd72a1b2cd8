"""Episode recordings: ``xil eval --record`` writes what was sent, returned and executed, frame
by frame; ``xil replay --server`` gets the recorded chunks back from the same model and seed
and names the first frame that differs otherwise; truncated or malformed recordings are refused
naming the frame; ``xil replay --video`` renders an image model's camera frames. Real server on
loopback, the shipped model, real robosuite episodes."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from clients import recording
from clients.client import PolicyClient
from clients.sim.env import EnvOptions, make_env, reset
from clients.sim.evaluate import EvalConfig, RobosuiteSim
from clients.sim.rendering import gl_unavailable_reason
from clients.sim.runner import Episode, run_episode
from tests.conftest import SHIPPED_MODEL, tiny_config, write_model
from tests.test_sim_eval import CAMERA_SPEC
from xil import msgpack_arrays
from xil_cli.main import main
from xil_cli.replay import replay, tile
from xil_server.checkpoint import load_meta
from xil_server.config import ObservationSpec, PolicySpec, ResNetEncoderConfig, StateEncoderConfig
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

_GL_REASON = gl_unavailable_reason()
SEED = 100_000
HORIZON = 30  # the shipped model needs about 40 steps: no episode ends early
HISTORY_KEYS = ("robot0_eef_pos", "cube_pos")
IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


@pytest.fixture(scope="module")
def target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One server: the shipped model; ``other``, random weights over the shipped model's
    observations and chunk; ``history``, a sampling model with an observation history of 2
    (its evaluation sends predict=False frames); ``cameras``, a tiny image model."""
    models = tmp_path_factory.mktemp("models")
    shipped = load_meta(SHIPPED_MODEL)
    other = write_model(
        models / "other",
        tiny_config(
            obs_history=1,
            chunk=shipped.policy.chunk,
            encoders=[StateEncoderConfig(keys=[o.name for o in shipped.spec.observations])],
        ),
        shipped.spec,
    )
    history = write_model(
        models / "history",
        tiny_config(obs_history=2, encoders=[StateEncoderConfig(keys=HISTORY_KEYS)]),
        PolicySpec(
            observations=tuple(ObservationSpec(name=k, shape=(3,)) for k in HISTORY_KEYS),
            action_dim=7,
            task="Lift",
        ),
    )
    cameras = write_model(
        models / "cameras",
        tiny_config(
            obs_history=1,
            encoders=[
                StateEncoderConfig(keys=HISTORY_KEYS, hidden_dim=32),
                ResNetEncoderConfig(keys=IMAGE_KEYS),
            ],
        ),
        CAMERA_SPEC,
    )
    engines = {
        "shipped": load_engine(SHIPPED_MODEL),
        **{p.name: load_engine(Path(p)) for p in (other, history, cameras)},
    }
    server = PolicyServer(engines, ServerConfig(port=0)).start()
    yield server.target
    server.stop()


def _eval(target: str, model: str, out: Path, *more: str) -> dict[str, Any]:
    report = out.parent / f"{out.name}-report.json"
    argv = ["eval", "--server", target, "--model-name", model, "--seed-start", str(SEED)]
    argv += ["--horizon", str(HORIZON), "--record", str(out), "--report", str(report), "--quiet"]
    assert main([*argv, *more]) == 0
    return dict(json.loads(report.read_text()))


@pytest.fixture(scope="module")
def recorded(target: str, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """Two shipped-model episodes recorded by two worker processes, and the eval report."""
    out = tmp_path_factory.mktemp("recorded") / "shipped"
    return out, _eval(target, "shipped", out, "--episodes", "2", "--workers", "2")


# The two workers' sessions of ``recorded`` run at the same time on the server, and a
# prediction computed beside another one can round differently in its last bit (6e-8 seen on
# frame 0, where both sessions start together) from the same prediction replayed alone.
REPLAY_ATOL = "1e-6"


def _messages(path: Path) -> list[Any]:
    with path.open("rb") as f:
        return list(msgpack_arrays.unpack_stream(f))


def _write(path: Path, messages: list[Any]) -> Path:
    path.write_bytes(b"".join(msgpack_arrays.packb(m) for m in messages))
    return path


def _ends(path: Path) -> list[int]:
    """Where each message of the file ends (plain msgpack)."""
    unpacker = msgpack.Unpacker(io.BytesIO(path.read_bytes()), raw=True)
    ends = []
    for _ in unpacker:
        ends.append(unpacker.tell())
    return ends


def _refusal(path: Path, capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["replay", str(path), "--info"]) == 2
    return capsys.readouterr().err


# --- what is recorded ---------------------------------------------------------------------


def test_workers_record_what_was_sent_returned_and_executed(
    recorded: tuple[Path, dict], target: str
) -> None:
    out, report = recorded
    names = sorted(p.name for p in out.iterdir())
    assert names == [f"Lift-seed{SEED}.xilrec", f"Lift-seed{SEED + 1}.xilrec"]
    with PolicyClient(target, model="shipped") as client:
        info = client.info
    env = make_env("Lift", horizon=HORIZON)
    try:
        for episode in report["per_episode"]:
            rec = recording.read(out / f"Lift-seed{episode['seed']}.xilrec")
            head = rec.header
            assert head["session"] == {
                "model": "shipped",
                "instruction": "",
                "denoising_steps": None,
                "seed": episode["seed"],
            }
            assert head["model"] == recording.model_info(info)
            assert head["task"] == "Lift"
            assert head["options"]["horizon"] == HORIZON and head["options"]["workers"] == 2
            assert rec.footer == {
                "kind": "footer",
                "success": episode["success"],
                "length": episode["length"],
                "frames": len(rec.frames),
            }
            # The first frame is the environment's reset, as the client sent it.
            first = reset(env, episode["seed"])
            sent = rec.frames[0].observations
            assert list(sent) == [o.name for o in info.observations]
            for key, value in sent.items():
                np.testing.assert_array_equal(value, first[key].astype(np.float32), err_msg=key)
                assert value.dtype == np.float32
            # History 1: every frame asks for a chunk and all of it is executed.
            for frame in rec.frames:
                assert frame.predict and frame.chunk is not None
                assert frame.chunk.shape == (info.chunk_length, info.action_dim)
                np.testing.assert_array_equal(frame.executed, frame.chunk[: len(frame.executed)])
                assert frame.round_trip_ms > 0 and frame.inference_ms is not None
            assert sum(len(f.executed) for f in rec.frames) == episode["length"]
    finally:
        env.close()


def test_each_frame_is_on_disk_before_the_next_actions_run(target: str, tmp_path: Path) -> None:
    """Read the recording from the disk at every simulator step of a running episode: it
    holds every frame but the one whose actions are executing (a crash loses at most that)."""
    cfg = EvalConfig(server=target, model="shipped", horizon=HORIZON, record=str(tmp_path))
    path = tmp_path / f"Lift-seed{SEED}.xilrec"
    seen: list[tuple[int, int]] = []

    class Checking(RobosuiteSim):
        def step(self, env: Any, action: np.ndarray) -> dict[str, np.ndarray]:
            seen.append((len(seen), len(recording.read(path).frames)))
            return super().step(env, action)

    sim = Checking("Lift", HORIZON, EnvOptions())
    with PolicyClient(target, model="shipped") as client:
        env = sim.make("Lift")
        try:
            run_episode(client, sim, env, Episode(seed=SEED, horizon=HORIZON), cfg)
        finally:
            env.close()
    chunk = load_meta(SHIPPED_MODEL).policy.chunk
    assert seen == [(step, step // chunk) for step in range(HORIZON)]
    assert len(recording.read(path).frames) == -(-HORIZON // chunk)


def test_a_full_directory_is_refused_before_any_episode(
    recorded: tuple[Path, dict], target: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = recorded
    before = {p: p.read_bytes() for p in out.iterdir()}
    argv = ["eval", "--server", target, "--model-name", "shipped", "--seed-start", str(SEED)]
    assert main([*argv, "--episodes", "1", "--record", str(out), "--quiet"]) == 2
    assert f"Lift-seed{SEED}.xilrec" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.iterdir()} == before


# --- replay -------------------------------------------------------------------------------


def test_replay_serves_the_recorded_actions(
    recorded: tuple[Path, dict], target: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out, report = recorded
    for episode in report["per_episode"]:
        path = out / f"Lift-seed{episode['seed']}.xilrec"
        assert main(["replay", str(path), "--server", target, "--atol", REPLAY_ATOL]) == 0
        text = capsys.readouterr().out
        chunks = len(recording.read(path).frames)
        assert f"identical: all {chunks} chunks match the recording (max abs difference " in text
        assert f"tolerance {float(REPLAY_ATOL):g})" in text


def test_replay_resends_the_predict_false_frames(
    target: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A history-2 model's evaluation sends every frame, most with predict=False; the replay
    sends them too (dropping them changes the served windows, and so the chunks)."""
    _eval(target, "history", tmp_path / "history", "--episodes", "1")
    path = tmp_path / "history" / f"Lift-seed{SEED}.xilrec"
    rec = recording.read(path)
    chunk = 4  # tiny_config's
    assert [f.predict for f in rec.frames] == [i % chunk == 0 for i in range(HORIZON)]
    assert main(["replay", str(path), "--server", target]) == 0
    assert "identical: all 8 chunks" in capsys.readouterr().out
    with PolicyClient(target, model="history") as client:
        dropped = replay(replace(rec, frames=[f for f in rec.frames if f.predict]), client)
    assert all(d.max_abs > 1e-3 for d in dropped[1:])  # the first window is the same


def test_replay_names_the_first_differing_frame(
    recorded: tuple[Path, dict], target: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = recorded[0] / f"Lift-seed{SEED}.xilrec"
    frames = len(recording.read(path).frames)
    assert main(["replay", str(path), "--server", target, "--model-name", "other"]) == 1
    text = capsys.readouterr().out
    assert "served other" in text
    assert (
        f"different: {frames} of {frames} chunks differ by more than 0; the first at frame 0"
        in text
    )

    # The same model with another seed: the recording's header edited.
    messages = _messages(path)
    messages[0]["session"]["seed"] = SEED + 7
    reseeded = _write(tmp_path / "reseeded.xilrec", messages)
    assert main(["replay", str(reseeded), "--server", target]) == 1
    assert "the first at frame 0" in capsys.readouterr().out

    # Only the last recorded chunk edited: the first difference is there.
    messages = _messages(path)
    messages[frames]["chunk"] = messages[frames]["chunk"] + np.float32(0.25)
    edited = _write(tmp_path / "edited.xilrec", messages)
    assert main(["replay", str(edited), "--server", target, "--atol", REPLAY_ATOL]) == 1
    text = capsys.readouterr().out
    assert f"the first at frame {frames - 1} (max abs difference 0.25)" in text
    assert f"different: 1 of {frames} chunks" in text
    assert main(["replay", str(edited), "--server", target, "--atol", "0.3"]) == 0


# --- bad recordings -----------------------------------------------------------------------


def test_a_truncated_recording_is_refused_with_the_frame(
    recorded: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    source = recorded[0] / f"Lift-seed{SEED}.xilrec"
    data, ends = source.read_bytes(), _ends(source)
    frames = len(ends) - 2  # header, frames, footer
    cut = tmp_path / "cut.xilrec"

    cut.write_bytes(data[:-3])  # into the footer
    err = _refusal(cut, capsys)
    assert f"frame {frames} (or the footer) is unreadable or cut short" in err
    assert f"frames 0-{frames - 1} are whole" in err

    cut.write_bytes(data[: ends[2] + 40])  # into frame 2 (message 3)
    err = _refusal(cut, capsys)
    assert "frame 2 (or the footer) is unreadable or cut short" in err
    assert "frames 0-1 are whole" in err and "the stream ends inside a message" in err

    cut.write_bytes(data[:20])  # into the header
    assert "the header is unreadable" in _refusal(cut, capsys)

    # Cut at a message boundary before the footer (a crash between two frames): readable,
    # and said to be unfinished.
    cut.write_bytes(data[: ends[-2]])
    assert main(["replay", str(cut), "--info"]) == 0
    assert "footer: none (the episode did not finish" in capsys.readouterr().out


def _edit(path: Path, index: int, fields: dict[str, Any]) -> list[Any]:
    """The file's messages, message ``index`` with ``fields`` set (None: removed)."""
    messages = _messages(path)
    for key, value in fields.items():
        if value is None:
            del messages[index][key]
        else:
            messages[index][key] = value
    return messages


@pytest.mark.parametrize(
    ("index", "fields", "error"),
    [
        (0, {"format": "something-else"}, "format 'something-else', 'xil-episode-recording'"),
        (0, {"version": 2}, "format version 2; this reader reads version 1"),
        (0, {"session": None}, "header: field 'session' is missing"),
        (0, {"kind": "frame"}, "the first message is not a recording header"),
        (2, {"index": 5}, "frame 1: it says it is frame 5"),
        (2, {"chunk": None}, "frame 1: predict is True but the frame has no chunk"),
        (2, {"executed": np.zeros(3)}, "frame 1: executed is float64 (3,), (n <= 10, 7) float64"),
        (2, {"observations": [1, 2]}, "frame 1: observations is list, a map expected"),
        (2, {"observations": {}}, "frame 1: observations [], the model declares ['cube_pos',"),
        (0, {"task": None}, "header: field 'task' is missing"),
        (0, {"model": {"observations": "x"}}, "header: model observations is not a list"),
        (-1, {"frames": 99}, "the footer counts 99 frames, the file has"),
    ],
)
def test_malformed_recordings_are_refused_naming_what_is_wrong(
    recorded: tuple[Path, dict],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    index: int,
    fields: dict[str, Any],
    error: str,
) -> None:
    source = recorded[0] / f"Lift-seed{SEED}.xilrec"
    bad = _write(tmp_path / "bad.xilrec", _edit(source, index, fields))
    assert error in _refusal(bad, capsys)


def test_a_frame_unlike_the_models_observations_is_refused(
    recorded: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    messages = _messages(recorded[0] / f"Lift-seed{SEED}.xilrec")
    observations = messages[3]["observations"]
    observations["cube_pos"] = observations["cube_pos"].astype(np.float64)
    bad = _write(tmp_path / "bad.xilrec", messages)
    err = _refusal(bad, capsys)
    assert "frame 2: observation 'cube_pos' is float64 (3,), the model declares float32 (3,)" in err


def test_files_that_are_not_recordings_are_refused(
    recorded: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.xilrec"
    bad.write_bytes(b"")
    assert "the file is empty" in _refusal(bad, capsys)
    bad.write_text('{"format": "json, not msgpack"}')
    assert "the first message is not a recording header" in _refusal(bad, capsys)
    # A frame whose array claims more bytes than it holds, in the middle of the file.
    messages = _messages(recorded[0] / f"Lift-seed{SEED}.xilrec")
    raw = [msgpack_arrays.packb(m) for m in messages[:2]]
    raw.append(
        msgpack.packb({"kind": "frame", "chunk": {b"__ndarray__": True, b"data": b"x",
                                                  b"dtype": "<f4", b"shape": [2]}})
    )  # fmt: skip
    bad.write_bytes(b"".join(raw))
    err = _refusal(bad, capsys)
    assert "frame 1 (or the footer) is unreadable" in err and "1 data bytes" in err
    # A pickle is not msgpack (and is never unpickled).
    bad.write_bytes(b"\x80\x04\x95\x05\x00\x00\x00\x00\x00\x00\x00K\x01.")
    assert "the first message is not a recording header" in _refusal(bad, capsys)


def test_a_libero_episode_is_recorded_in_the_libero_venv(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``xil eval --suite --record`` runs in .venv-libero (robosuite 1.4.0): its recording is
    named by suite, task and init state, holds the task's instruction, and replays."""
    if _GL_REASON is not None:
        pytest.skip(_GL_REASON)
    from tests import test_libero  # skips this test where .venv-libero is not built

    models = test_libero._models(tmp_path / "models")
    server = PolicyServer({"lang": load_engine(models / "libero-lang")}, ServerConfig(port=0))
    target = server.start().target
    try:
        done = test_libero._xil_eval(
            "--suite", "libero_object", "--tasks", "0", "--init-states", "3",
            "--horizon", "3", "--server", target, "--record", str(tmp_path / "rec"), "--quiet",
        )  # fmt: skip
        assert done.returncode == 0, done.stdout + done.stderr
        path = tmp_path / "rec" / "libero_object-task0-init3.xilrec"
        rec = recording.read(path)
        assert rec.header["session"]["instruction"] == test_libero.INSTRUCTION
        assert rec.header["task"] == "libero_object-task0"
        assert rec.header["episode"] == {"seed": 3, "task": "0", "init_state": 3, "horizon": 3}
        assert [f.predict for f in rec.frames] == [True, False, False]  # history 2
        assert main(["replay", str(path), "--server", target]) == 0
        assert "identical: all 1 chunks" in capsys.readouterr().out
    finally:
        server.stop()


# --- video --------------------------------------------------------------------------------


@pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")
def test_video_of_an_image_models_recording(
    target: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import imageio.v2 as imageio

    horizon = 8
    argv = ["eval", "--server", target, "--model-name", "cameras", "--episodes", "1"]
    argv += ["--horizon", str(horizon), "--record", str(tmp_path / "rec"), "--quiet"]
    assert main(argv) == 0
    path = tmp_path / "rec" / "Lift-seed100000.xilrec"
    rec = recording.read(path)
    video = tmp_path / "episode.mp4"
    assert main(["replay", str(path), "--video", str(video)]) == 0
    assert f"video: {horizon} frames of 64x32" in capsys.readouterr().out

    frames = imageio.mimread(video, format="FFMPEG")
    assert len(frames) == horizon  # each recorded frame held for its 4 executed steps
    assert all(f.shape == (32, 64, 3) for f in frames)  # 32x32 and 24x32 side by side
    first = tile([rec.frames[0].observations[k] for k in IMAGE_KEYS])
    assert np.abs(frames[0].astype(float) - first).mean() < 8  # H.264 is lossy


def test_video_of_a_recording_without_images_is_refused(
    recorded: tuple[Path, dict], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = recorded[0] / f"Lift-seed{SEED}.xilrec"
    video = tmp_path / "none.mp4"
    assert main(["replay", str(path), "--video", str(video)]) == 2
    assert "the recording has no camera frames" in capsys.readouterr().err
    assert not video.exists()


def test_replay_needs_something_to_do(
    recorded: tuple[Path, dict], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(recorded[0] / f"Lift-seed{SEED}.xilrec")]) == 2
    assert "--server HOST:PORT, --video OUT.mp4 or --info" in capsys.readouterr().err


def test_record_and_realtime_are_refused_together(tmp_path: Path) -> None:
    """A real-time episode's requests cannot be replayed frame by frame: refused up front,
    before a directory is made or an episode runs."""
    from clients.realtime.base import RealtimeOptions
    from clients.sim.runner import RunOptions

    options = RunOptions(record=str(tmp_path / "rec"), realtime=RealtimeOptions(strategy="sync"))
    with pytest.raises(ValueError, match="cannot be combined with --realtime"):
        recording.check_directory(options, [])
    assert not (tmp_path / "rec").exists()
