"""LIBERO through the action service: the real ``xil serve`` (this venv) serves random-weight
models, and ``xil eval --suite`` runs the LIBERO client in the LIBERO venv (``make libero``:
robosuite 1.4.0 cannot be imported beside this venv's 1.5.2), here launched through the main
``xil``, which re-runs the command in ``.venv-libero``. One real episode in all (LIBERO's cold
start is about half a minute); the refusal needs no environment."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.sim.rendering import gl_unavailable_reason
from tests.conftest import require_env, tiny_config, write_model
from xil_server.config import (
    ObservationSpec,
    PolicySpec,
    ResNetEncoderConfig,
    StateEncoderConfig,
)
from xil_server.serving.process import spawn_server

ROOT = Path(__file__).resolve().parents[1]
LIBERO_VENV = ROOT / ".venv-libero"
require_env(LIBERO_VENV, "libero")  # skipped without it; under CI=true, a failure

# libero_object task 0; a task_embedding model refuses any other instruction, or none.
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
# object-slots: the suite-wide layout (clients/libero/suite.py), 11 kinds x 11 in libero_object
STATE_KEYS = {
    "robot0_eef_pos": 3,
    "robot0_gripper_qpos": 2,
    "alphabet_soup_1_pos": 3,
    "object-slots": 121,
}
CAMERA = "agentview_image"
CHUNK = 4
_GL_REASON = gl_unavailable_reason()  # the LIBERO venv renders with the same system GL


def _models(root: Path) -> Path:
    """``libero-lang``: state + a 32 px agentview, language through a task embedding of the
    one instruction, observation history 2 (every frame goes to the server). ``libero-cube``:
    asks for robosuite Lift keys that no LIBERO task has."""
    spec = PolicySpec(
        observations=(
            *(ObservationSpec(name=k, shape=(d,)) for k, d in STATE_KEYS.items()),
            ObservationSpec(name=CAMERA, shape=(32, 32, 3), dtype="uint8"),
        ),
        action_dim=7,
        task="libero_object",
    )
    config = tiny_config(
        obs_history=2,
        chunk=CHUNK,
        encoders=[
            StateEncoderConfig(keys=tuple(STATE_KEYS), hidden_dim=32),
            ResNetEncoderConfig(keys=(CAMERA,)),
            {"type": "task_embedding", "instructions": [INSTRUCTION]},
        ],
    )
    write_model(root / "libero-lang", config, spec)
    cube = PolicySpec(
        observations=(
            ObservationSpec(name="robot0_eef_pos", shape=(3,)),
            ObservationSpec(name="cube_pos", shape=(3,)),
            ObservationSpec(name="gripper_to_cube_pos", shape=(3,)),
        ),
        action_dim=7,
    )
    cube_config = tiny_config(
        encoders=[StateEncoderConfig(keys=("robot0_eef_pos", "cube_pos", "gripper_to_cube_pos"))]
    )
    write_model(root / "libero-cube", cube_config, cube)
    return root


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    models = _models(tmp_path_factory.mktemp("libero-models"))
    proc, target = spawn_server(
        ["--models", str(models), "--port", "0", "--default-model", "libero-lang"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    yield target
    proc.terminate()
    proc.wait(timeout=30)


def _xil_eval(*args: str) -> subprocess.CompletedProcess[str]:
    """The main venv's ``xil eval`` (it re-runs itself in .venv-libero for --suite)."""
    return subprocess.run(
        [sys.executable, "-m", "xil_cli", "eval", *args],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")
def test_libero_episode_through_stream_actions(server: str, tmp_path: Path) -> None:
    """A real libero_object episode from official init state 3 of task 0, 7 steps with two of
    each 4-action chunk executed (requests at steps 0, 2, 4, 6), the instruction accepted by a
    model that refuses any other; the report has the per-task row and the suite average."""
    report_path = tmp_path / "report.json"
    done = _xil_eval(
        "--suite", "libero_object", "--tasks", "0", "--init-states", "3",
        "--horizon", "7", "--execute", "2", "--server", server,
        "--model-name", "libero-lang", "--report", str(report_path), "--quiet",
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(report_path.read_text())
    assert report["suite"] == "libero_object" and report["horizon"] == 7
    assert report["per_episode"] == [
        {"seed": 3, "task": 0, "init_state": 3, "success": False, "length": 7}
    ]
    assert report["requests"] == 4  # ceil(7 / 2) chunks asked for
    (row,) = report["per_task"]
    assert row["instruction"] == INSTRUCTION and row["episodes"] == 1
    assert report["suite_average"] == row["success_rate"] == 0.0
    assert report["observations"]["image_sizes"] == {"agentview": [32, 32]}
    assert f"| 0 | {INSTRUCTION} | 0.0 % (0/1)" in done.stdout


def test_model_asking_for_missing_keys_is_refused(server: str) -> None:
    done = _xil_eval(
        "--suite", "libero_object", "--tasks", "0-1", "--init-states", "0",
        "--server", server, "--model-name", "libero-cube", "--quiet",
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    assert "cannot produce: cube_pos, gripper_to_cube_pos;" in done.stderr
    assert "episode" not in done.stdout  # refused before the first one
