"""robosuite environments for the X-IL policy server (state-only, no rendering).

Seeding: robosuite 1.5.2 draws every random quantity (object placement through the
placement sampler, robot joint-init noise, construction-time draws such as Lift's cube
size) from one ``numpy.random.Generator``, ``env.rng``, which the placement sampler and
the objects hold by reference. ``reset(env, seed)`` therefore overwrites that
generator's state in place, so every holder sees the reseeded stream, and then resets.
"""

from __future__ import annotations

import copy
import json
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

# robosuite logs a page of warnings at import and at every env construction (missing private
# macros, controller parts a Panda does not have); keep errors only.
logging.disable(logging.WARNING)
try:
    import robosuite
finally:
    logging.disable(logging.NOTSET)
_rs_log = logging.getLogger("robosuite_logs")
_rs_log.setLevel(logging.ERROR)
_rs_log.propagate = False

# Arm controller shared by all tasks: OSC_POSE, delta actions in the base frame,
# 7-d action in [-1, 1] (+-1 = +-0.05 m, +-0.5 rad), gripper -1 open, +1 close.
CONTROLLER = "BASIC"
ROBOT = "Panda"
CONTROL_FREQ = 20

# Model construction draws from env.rng too (Lift samples its cube size once, at
# construction). Without a seed we still use a fixed one, so that every process
# builds the same model and reset(env, seed) alone determines the episode.
DEFAULT_BUILD_SEED = 0


@dataclass(frozen=True)
class TaskSpec:
    """What differs between tasks; add Stack, Door, PickPlaceCan here."""

    env_name: str
    state_keys: tuple[str, ...]


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec(
        env_name="Lift",
        state_keys=(
            "robot0_eef_pos",  # (3,)
            "robot0_eef_quat",  # (4,) xyzw
            "robot0_gripper_qpos",  # (2,)
            "robot0_gripper_qvel",  # (2,)
            "cube_pos",  # (3,)
            "cube_quat",  # (4,) xyzw
            "gripper_to_cube_pos",  # (3,) cube_pos - eef_pos
        ),
    ),
}

# Default low-dim policy input for Lift: 21 dims in total.
STATE_KEYS: tuple[str, ...] = TASKS["Lift"].state_keys


def _spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; supported: {', '.join(sorted(TASKS))}")
    return TASKS[task]


def controller_config() -> dict[str, Any]:
    """The composite controller configuration every task uses."""
    return dict(robosuite.load_composite_controller_config(controller=CONTROLLER, robot=ROBOT))


def env_kwargs(task: str, *, horizon: int = 200, seed: int | None = None) -> dict[str, Any]:
    """Keyword arguments for ``robosuite.make`` (JSON-serialisable)."""
    _spec(task)
    return {
        "robots": ROBOT,
        "controller_configs": controller_config(),
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "use_camera_obs": False,
        "use_object_obs": True,
        "control_freq": CONTROL_FREQ,
        "horizon": horizon,
        # Soft resets reuse the compiled model: milliseconds instead of 0.2 s.
        "hard_reset": False,
        "seed": DEFAULT_BUILD_SEED if seed is None else seed,
    }


def make_env(task: str = "Lift", *, horizon: int = 200, seed: int | None = None) -> Any:
    """Build a state-only robosuite environment for ``task``.

    ``seed`` seeds model construction (and the stream before the first ``reset``);
    ``None`` means ``DEFAULT_BUILD_SEED`` so the model is the same in every process.
    """
    spec = _spec(task)
    kwargs = env_kwargs(task, horizon=horizon, seed=seed)
    env = robosuite.make(spec.env_name, **kwargs)
    # Remember how it was built, for env_metadata().
    env._xil_task = task
    env._xil_kwargs = kwargs
    return env


def seed_env(env: Any, seed: int) -> None:
    """Reseed robosuite's generator in place (see the module docstring)."""
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state


def reset(env: Any, seed: int) -> dict[str, np.ndarray]:
    """Reset so the initial state is a deterministic function of ``seed``."""
    seed_env(env, seed)
    return dict(env.reset())


def is_success(env: Any) -> bool:
    """robosuite's own task-success check."""
    return bool(env._check_success())


def env_metadata(env: Any) -> dict[str, Any]:
    """robomimic-style ``env_args`` (env_name, type, env_kwargs) plus provenance.

    ``type`` 1 is robomimic's EnvType.ROBOSUITE_TYPE.
    """
    kwargs = copy.deepcopy(getattr(env, "_xil_kwargs", {}))
    task = getattr(env, "_xil_task", type(env).__name__)
    meta = {
        "env_name": task,
        "type": 1,
        "env_kwargs": kwargs,
        "robot": ROBOT,
        "controller": CONTROLLER,
        "control_freq": int(env.control_freq),
        "horizon": int(env.horizon),
        "robosuite_version": robosuite.__version__,
    }
    json.dumps(meta)  # fail here, not in the HDF5 writer, if something is not JSON
    return meta
