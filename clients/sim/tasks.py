"""The robosuite task registry: one ``TaskSpec`` per task, everything that differs between
tasks in one place (docs/tasks.md: the table, and how to add a task).

Observation names are robosuite 1.5.2's. robomimic's low-dim files (made with robosuite
1.2) use the same ``robot0_*`` names and store the object block, robosuite's
``object-state``, as ``object``; the state keys below are that block's parts under their
robosuite names, so a policy sees each quantity by name. ``robomimic`` names the robomimic
dataset of the task where there is one.

Seeds: demonstrations use seeds below ``EVAL_SEED_START``, evaluations seeds from it on, so
a policy is never evaluated on an episode it was trained on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from clients.sim.experts import CanExpert, DoorExpert, LiftExpert, SquareExpert, StackExpert
from clients.sim.experts.base import ScriptedExpert

EVAL_SEED_START = 100_000  # first evaluation seed; demonstrations stay below it

# Every task's robot observations (robosuite's proprio block and its parts).
ROBOT_KEYS = (
    "robot0_joint_pos",  # (7,)
    "robot0_joint_pos_cos",
    "robot0_joint_pos_sin",
    "robot0_joint_vel",
    "robot0_joint_acc",
    "robot0_eef_pos",  # (3,)
    "robot0_eef_quat",  # (4,) xyzw
    "robot0_eef_quat_site",  # (4,) float32
    "robot0_gripper_qpos",  # (2,)
    "robot0_gripper_qvel",  # (2,)
)
# The policy's proprio input: robomimic's robot keys, plus the fingers' velocity.
PROPRIO_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "robot0_gripper_qvel")
FRONT_CAMERAS = ("frontview", "birdview", "agentview")
ROBOT_CAMERAS = ("robot0_robotview", "robot0_eye_in_hand")
CAMERAS = (*FRONT_CAMERAS, "sideview", *ROBOT_CAMERAS)


@dataclass(frozen=True)
class TaskSpec:
    """What differs between tasks."""

    env_name: str  # robosuite environment name
    horizon: int  # control steps per episode (demos and evaluation), at 20 Hz
    object_keys: tuple[str, ...]  # the object observations, in robosuite's object-state order
    expert: Callable[[], ScriptedExpert]  # the scripted demonstrator
    cameras: tuple[str, ...] = CAMERAS  # the model's cameras
    robomimic: str = ""  # robomimic dataset name, "" where robomimic has none

    @property
    def state_keys(self) -> tuple[str, ...]:
        """The default low-dim policy input."""
        return (*PROPRIO_KEYS, *self.object_keys)

    @property
    def low_dim_keys(self) -> tuple[str, ...]:
        """Every low-dim observation robosuite returns for the task."""
        return (*ROBOT_KEYS, *self.object_keys, "robot0_proprio-state", "object-state")


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec(
        env_name="Lift",
        horizon=200,
        # cube_pos (3,), cube_quat (4,) xyzw, gripper_to_cube_pos (3,) = cube_pos - eef_pos
        object_keys=("cube_pos", "cube_quat", "gripper_to_cube_pos"),
        expert=LiftExpert,
        robomimic="lift",
    ),
    "PickPlaceCan": TaskSpec(
        env_name="PickPlaceCan",
        horizon=400,
        object_keys=("Can_pos", "Can_quat", "Can_to_robot0_eef_pos", "Can_to_robot0_eef_quat"),
        expert=CanExpert,
        cameras=(*FRONT_CAMERAS, *ROBOT_CAMERAS),  # this arena has no sideview
        robomimic="can",
    ),
    "NutAssemblySquare": TaskSpec(
        env_name="NutAssemblySquare",
        horizon=400,
        object_keys=(
            "SquareNut_pos",
            "SquareNut_quat",
            "SquareNut_to_robot0_eef_pos",
            "SquareNut_to_robot0_eef_quat",
        ),
        expert=SquareExpert,
        robomimic="square",
    ),
    "Stack": TaskSpec(
        env_name="Stack",
        horizon=250,
        object_keys=(
            "cubeA_pos",
            "cubeA_quat",
            "cubeB_pos",
            "cubeB_quat",
            "cubeA_to_cubeB",
            "gripper_to_cubeA",
            "gripper_to_cubeB",
        ),
        expert=StackExpert,
    ),
    "Door": TaskSpec(
        env_name="Door",
        horizon=250,
        # hinge_qpos and handle_qpos are 0-d (shape ()): angles in radians
        object_keys=(
            "door_pos",
            "handle_pos",
            "hinge_qpos",
            "door_to_eef_pos",
            "handle_to_eef_pos",
            "handle_qpos",
        ),
        expert=DoorExpert,
    ),
}

# Default low-dim policy input for Lift: 21 dims in total.
STATE_KEYS: tuple[str, ...] = TASKS["Lift"].state_keys


def task_spec(task: str) -> TaskSpec:
    """The task's spec, or a ValueError listing the tasks there are."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; supported: {', '.join(sorted(TASKS))}")
    return TASKS[task]
