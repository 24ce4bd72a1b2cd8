"""Scripted proportional expert for robosuite Lift.

Four phases: move above the cube with the gripper's yaw aligned to the cube's faces
(modulo 90 degrees, since the cube is symmetric), descend, close the gripper for a fixed
number of steps, lift. Actions are OSC_POSE deltas in the robot base frame,
``[dx, dy, dz, droll, dpitch, dyaw, gripper]`` in [-1, 1], where +-1 means +-0.05 m or
+-0.5 rad and the gripper is -1 open, +1 close.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum

import numpy as np

POS_SCALE = 0.05  # metres per unit of action (controller output_max)
ROT_SCALE = 0.5  # radians per unit of action
OPEN, CLOSE = -1.0, 1.0


class Phase(Enum):
    APPROACH = 0
    DESCEND = 1
    GRASP = 2
    LIFT = 3


def quat_yaw(quat_xyzw: np.ndarray) -> float:
    """Heading of the body's x axis projected on the horizontal plane."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    # First column of the rotation matrix: the body x axis in world coordinates.
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + z * w)
    return float(np.arctan2(r10, r00))


def wrap_quarter(angle: float) -> float:
    """Wrap to [-pi/4, pi/4): a cube looks the same every 90 degrees."""
    quarter = np.pi / 2
    return float((angle + quarter / 2) % quarter - quarter / 2)


class LiftExpert:
    """Proportional four-phase scripted expert; ``act`` maps a robosuite obs dict to an action."""

    name = "LiftExpert"

    def __init__(
        self,
        *,
        hover: float = 0.06,
        grasp_depth: float = 0.0,
        grasp_steps: int = 12,
        pos_gain: float = 15.0,
        yaw_gain: float = 3.0,
    ) -> None:
        self.hover = hover  # height above the cube centre before descending
        self.grasp_depth = grasp_depth  # grip-site offset below the cube centre at grasp
        self.grasp_steps = grasp_steps  # fingers need ~12 control steps to close fully
        self.pos_gain = pos_gain  # action units per metre of error
        self.yaw_gain = yaw_gain  # action units per radian of error
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.APPROACH
        self.grasp_count = 0

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        cube = np.asarray(obs["cube_pos"], dtype=np.float64)
        yaw_err = wrap_quarter(quat_yaw(obs["cube_quat"]) - quat_yaw(obs["robot0_eef_quat"]))
        self._advance(eef, cube, yaw_err)
        return self._command(eef, cube, yaw_err)

    def _advance(self, eef: np.ndarray, cube: np.ndarray, yaw_err: float) -> None:
        """Phase transitions; each depends only on the current observation and counter."""
        xy_err = float(np.linalg.norm(cube[:2] - eef[:2]))
        if self.phase is Phase.APPROACH:
            above = abs(cube[2] + self.hover - eef[2]) < 0.02
            if xy_err < 0.01 and above and abs(yaw_err) < 0.05:
                self.phase = Phase.DESCEND
        elif self.phase is Phase.DESCEND:
            # Close only when centred and low enough that both fingers straddle the cube.
            if eef[2] - (cube[2] - self.grasp_depth) < 0.01 and xy_err < 0.01:
                self.phase = Phase.GRASP
        elif self.phase is Phase.GRASP:
            self.grasp_count += 1
            if self.grasp_count >= self.grasp_steps:
                self.phase = Phase.LIFT

    def _command(self, eef: np.ndarray, cube: np.ndarray, yaw_err: float) -> np.ndarray:
        action = np.zeros(7)
        if self.phase is Phase.APPROACH:
            action[:3] = self._toward(cube + np.array([0.0, 0.0, self.hover]), eef)
            action[5] = self.yaw_gain * yaw_err
            action[6] = OPEN
        elif self.phase is Phase.DESCEND:
            action[:3] = self._toward(cube - np.array([0.0, 0.0, self.grasp_depth]), eef)
            action[5] = self.yaw_gain * yaw_err
            action[6] = OPEN
        elif self.phase is Phase.GRASP:
            action[6] = CLOSE  # hold still so the fingers close symmetrically
        else:
            action[2] = 1.0  # straight up at full speed; the cube rides in the fingers
            action[6] = CLOSE
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _toward(self, target: np.ndarray, eef: np.ndarray) -> np.ndarray:
        return self.pos_gain * (target - eef)
