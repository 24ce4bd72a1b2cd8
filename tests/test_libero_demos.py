"""``xil demos --suite``: scripted LIBERO-Object and LIBERO-Spatial demonstrations in LIBERO's
HDF5 schema, from init states LIBERO's sampler draws for recorded seeds, never the official
evaluation ones.

The recording runs in the LIBERO venv (``make libero``; the main ``xil`` re-runs the command
there): one real successful episode of libero_object task 0 with both cameras at 32 px. A
second process in that venv reads the task's official init states and replays the recorded
seed, independently of the recorder. The file is read back here with ``training.dataset``.
Then one real state-only episode of libero_spatial task 4, the bowl in the cabinet's drawer,
which must end with the bowl on the plate."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from clients.libero.demos import STATE_TOLERANCE, same_state
from clients.libero.suite import SLOT_WIDTH
from clients.sim.experts.perturb import Perturbation
from clients.sim.rendering import gl_unavailable_reason
from training.dataset import DemoDataset

ROOT = Path(__file__).resolve().parents[1]
LIBERO_PYTHON = ROOT / ".venv-libero" / "bin" / "python"
_GL_REASON = gl_unavailable_reason()
INSTRUCTION = "pick up the alphabet soup and place it in the basket"


def test_same_state_ignores_time_and_nothing_else() -> None:
    """Entry 0 of a flattened MuJoCo state is the time: a state equal but for it is the same;
    one qpos off by twice the tolerance is not."""
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 9))
    state = states[1].copy()
    state[0] += 5.0
    assert same_state(state, states).tolist() == [False, True, False]
    state[4] += 2 * STATE_TOLERANCE
    assert not same_state(state, states).any()
    with pytest.raises(ValueError, match="state has 8 entries, the others 9"):
        same_state(state[:8], states)


_REFERENCE = """
import json, sys
import numpy as np
from clients.libero import suite as ls
suite, index, seed, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
task = ls.task(suite, index)
def start(noise):
    env = ls.make_env(task, (), (), 10, noise)
    env.seed(seed)
    env.reset()
    return env.get_sim_state()
np.savez(out, official=task.init_states(), replay=start(ls.ROBOT_INIT_NOISE), home=start(0.0))
"""


def _reference(suite: str, task: int, seed: int, tmp_path: Path) -> Any:
    """A second process in the LIBERO venv: a fresh environment of the task, seeded and
    reset once: the state the seed gives; also the official states and the home-pose start."""
    out = tmp_path / f"reference-{suite}-{task}.npz"
    replay = subprocess.run(
        [str(LIBERO_PYTHON), "-c", _REFERENCE, suite, str(task), str(seed), str(out)],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"},
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert replay.returncode == 0, replay.stderr
    return np.load(out)


@pytest.mark.requires_env(ROOT / ".venv-libero", "libero")
@pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")
def test_demo_from_a_seeded_state_in_libero_schema(tmp_path: Path) -> None:
    out = tmp_path / "demos.hdf5"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "xil_cli", "demos", "--suite", "libero_object", "--tasks", "0",
         "--episodes-per-task", "1", "--image-size", "32", "--seed-start", "7",
         "--out", str(out), "--quiet"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "kept 1 successful episodes" in done.stdout

    keys = ("robot0_eef_pos", "alphabet_soup_1_pos", "agentview_image", "robot0_eye_in_hand_image")
    data = DemoDataset.load(out, keys, obs_history=1, chunk=4)
    assert data.n_demos == 1 and set(data.instructions) == {INSTRUCTION}
    assert data.obs["agentview_image"].shape[1:] == (32, 32, 3)
    assert data.settings["image_size"] == {"agentview": [32, 32], "robot0_eye_in_hand": [32, 32]}
    with h5py.File(out) as f:
        assert json.loads(f["data"].attrs["problem_info"])["language_instruction"] == INSTRUCTION
        demo = f["data/demo_0"]
        seed, initial = int(demo.attrs["seed"]), np.asarray(demo.attrs["init_state"])
        rewards, actions = np.asarray(demo["rewards"]), np.asarray(demo["actions"])
        slots = np.asarray(demo["obs/object-slots"]).reshape(len(rewards), -1, SLOT_WIDTH)
        soup, eef = (
            np.asarray(demo["obs/alphabet_soup_1_pos"]),
            np.asarray(demo["obs/robot0_eef_pos"]),
        )
    # object-slots' first slot is the alphabet soup (kinds sorted by name): its pose and its
    # offset from the gripper agree with LIBERO's own keys on every frame.
    np.testing.assert_allclose(slots[:, 0, :3], soup, atol=1e-6)
    np.testing.assert_allclose(slots[:, 0, 7:10], soup - eef, atol=1e-6)
    assert seed == 7  # task 0's first seed: --seed-start + 1000 * task
    assert rewards[-1] == 1.0 and actions.shape == (len(rewards), 7)

    ref = _reference("libero_object", 0, seed, tmp_path)
    # The recorded seed gives the recorded state again ...
    np.testing.assert_allclose(ref["replay"][1:], initial[1:], atol=1e-9)
    # The arm does not start at its home pose (qpos 1..7 of the flattened state are its
    # joints): it is drawn around it with a spread like the official states' (0.02 rad sd).
    offsets = initial[1:8] - ref["home"][1:8]
    assert 1e-3 < np.abs(offsets).max() < 0.1, offsets
    assert np.abs(ref["official"][:, 1:8] - ref["home"][1:8]).max() > 1e-3  # theirs too
    # ... and that state is none of the 50 official ones: every one differs somewhere by more
    # than a millimetre (LIBERO's sampler scatters the objects by centimetres).
    official = ref["official"]
    assert official.shape == (50, len(initial))
    gaps = np.abs(official[:, 1:] - initial[1:]).max(axis=1)
    assert gaps.min() > 1e-3, gaps.min()


SPATIAL = "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate"


@pytest.mark.requires_env(ROOT / ".venv-libero", "libero")
def test_spatial_demo_takes_the_bowl_from_the_drawer_to_the_plate(tmp_path: Path) -> None:
    """LIBERO's own success check ended the episode (reward 1 on its last step), and the
    recorded observations agree: the bowl rose out of the drawer above the cabinet's top
    (1.13 m) and ended on the plate, centres within 3 cm, as LIBERO's On() wants."""
    out = tmp_path / "spatial.hdf5"
    done = subprocess.run(
        [sys.executable, "-m", "xil_cli", "demos", "--suite", "libero_spatial", "--tasks", "4",
         "--episodes-per-task", "1", "--state-only", "--seed-start", "7", "--out", str(out),
         "--quiet"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert "kept 1 successful episodes" in done.stdout
    keys = ("robot0_eef_pos", "akita_black_bowl_1_pos", "plate_1_pos")
    data = DemoDataset.load(out, keys, obs_history=1, chunk=4)
    assert data.n_demos == 1 and set(data.instructions) == {SPATIAL}
    with h5py.File(out) as f:
        assert f["data"].attrs["suite"] == "libero_spatial"
        demo = f["data/demo_0"]
        # task 4's seeds start at --seed-start + 1000 * 4; a failed attempt moves to the next
        seed, initial = int(demo.attrs["seed"]), np.asarray(demo.attrs["init_state"])
        assert int(demo.attrs["task"]) == 4 and 4007 <= seed < 4007 + 12
        bowl, plate = (
            np.asarray(demo["obs/akita_black_bowl_1_pos"]),
            np.asarray(demo["obs/plate_1_pos"]),
        )
        rewards = np.asarray(demo["rewards"])
    assert rewards[-1] == 1.0 and rewards[:-1].sum() == 0
    assert bowl[0, 2] > 1.0  # in the top drawer, above the table's 0.90
    assert bowl[:, 2].max() > 1.15  # lifted clear of the cabinet
    assert np.linalg.norm(bowl[-1, :2] - plate[-1, :2]) < 0.03
    # The bowl's drawer is a fixture. A reset that skips the rebuild samples the fixtures anew
    # without moving them, which started this bowl 0.9 m above its drawer (and task 7's "on
    # the stove" 41 cm from the stove). With the rebuild, the recorded start is one a fresh
    # environment gives for the seed up to the placement's own spread: not to the bit, since
    # a rebuilding reset also depends on the placement before it, which the recorder's earlier
    # attempts drew.
    fresh = _reference("libero_spatial", 4, seed, tmp_path)["replay"]
    np.testing.assert_allclose(fresh[1:], initial[1:], atol=0.05)


PERTURB = "sigma=0.2,push_prob=0.05,push_steps=5,push_scale=0.5,seed=3"


@pytest.mark.requires_env(ROOT / ".venv-libero", "libero")
def test_perturbed_demo_executes_the_perturbation_and_records_the_expert(
    tmp_path: Path,
) -> None:
    """``--perturb`` on a suite (DART-style): the environment stepped with the expert's action
    perturbed, the label is the expert's own. Replaying the perturbation's stream for the
    recorded seed on the recorded labels gives exactly the recorded executed actions."""
    out = tmp_path / "perturbed.hdf5"
    done = subprocess.run(
        [sys.executable, "-m", "xil_cli", "demos", "--suite", "libero_object", "--tasks", "0",
         "--episodes-per-task", "1", "--state-only", "--seed-start", "7", "--perturb", PERTURB,
         "--out", str(out), "--quiet"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
        timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    with h5py.File(out) as f:
        settings = json.loads(f["data"].attrs["perturb"])
        demo = f["data/demo_0"]
        seed = int(demo.attrs["seed"])
        labels, executed = np.asarray(demo["actions"]), np.asarray(demo["executed_actions"])
    perturbation = Perturbation.parse(PERTURB)
    assert settings == perturbation.to_dict()
    perturber = perturbation.for_episode(seed)
    np.testing.assert_array_equal(executed, np.stack([perturber(a) for a in labels]))
    assert np.abs(executed[:, :3] - labels[:, :3]).max() > 0.1  # it did perturb
