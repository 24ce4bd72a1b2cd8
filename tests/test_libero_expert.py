"""The LIBERO-Object expert's geometry and phases on synthetic observations (numpy only, no
simulator: its measured success over the official init states is in
results/libero_object_expert.md, written by ``python -m clients.libero.expert``)."""

from __future__ import annotations

import numpy as np
import pytest

from clients.libero.expert import BasketExpert, Footprint, Phase, finger_yaw, wrap_half


def _quat_xyzw(matrix: np.ndarray) -> np.ndarray:
    """Reference conversion (Shepperd, trace branch: valid for the rotations used here)."""
    w = np.sqrt(1.0 + np.trace(matrix)) / 2
    if w > 1e-6:
        x = (matrix[2, 1] - matrix[1, 2]) / (4 * w)
        y = (matrix[0, 2] - matrix[2, 0]) / (4 * w)
        z = (matrix[1, 0] - matrix[0, 1]) / (4 * w)
        return np.array([x, y, z, w])
    x = np.sqrt(max(0.0, 1 + matrix[0, 0] - matrix[1, 1] - matrix[2, 2])) / 2
    y = (matrix[0, 1] + matrix[1, 0]) / (4 * x)
    z = (matrix[0, 2] + matrix[2, 0]) / (4 * x)
    return np.array([x, y, z, (matrix[2, 1] - matrix[1, 2]) / (4 * x)])


@pytest.mark.parametrize("heading", [0.0, 0.3, -1.2, 2.5])
def test_finger_yaw_is_the_heading_of_the_gripper_y_axis(heading: float) -> None:
    """A gripper pointing down (180 degrees about x) turned by ``heading`` about the world z
    axis: its y axis, (0, -1, 0) before the turn, points at heading - 90 degrees."""
    c, s = np.cos(heading), np.sin(heading)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    down = np.diag([1.0, -1.0, -1.0])
    rotation = turn @ down
    expected = np.arctan2(rotation[1, 1], rotation[0, 1])
    assert finger_yaw(_quat_xyzw(rotation)) == pytest.approx(expected, abs=1e-9)
    assert wrap_half(finger_yaw(_quat_xyzw(rotation)) - (heading - np.pi / 2)) == pytest.approx(
        0.0, abs=1e-9
    )


def test_wrap_half_treats_opposite_directions_as_one() -> None:
    assert wrap_half(np.pi) == pytest.approx(0.0)
    assert wrap_half(np.pi / 2 + 0.1) == pytest.approx(-np.pi / 2 + 0.1)
    assert wrap_half(-0.2) == pytest.approx(-0.2)


DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: 180 degrees about x, fingers along world -y
OBJ = np.array([0.05, -0.10, 0.01])
BASKET = np.array([0.0, 0.25, -0.005])


def _obs(eef: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "robot0_eef_pos": eef,
        "robot0_eef_quat": DOWN,
        "cream_cheese_1_pos": OBJ,
        "basket_1_pos": BASKET,
    }


def test_phases_follow_the_pick_and_place() -> None:
    """With the end effector put at each phase's goal, the expert walks through all seven
    phases, closing for the grasp and opening over the basket; a flat box (top 1.8 cm) is
    gripped floor_clearance above its bottom, the highest of the three grip-height rules."""
    flat = Footprint(top=0.018, bottom=0.0, narrow=np.array([0.0, 1.0]))
    expert = BasketExpert("cream_cheese_1", grasp_steps=3)
    grip = np.array([OBJ[0], OBJ[1], 0.012])
    goals = {
        Phase.HOVER: grip + np.array([0, 0, expert.hover]),
        Phase.DESCEND: grip,
        Phase.LIFT: np.array([OBJ[0], OBJ[1], expert.carry_z]),
        Phase.CARRY: np.array([BASKET[0], BASKET[1], expert.carry_z]),
        Phase.LOWER: BASKET + np.array([0, 0, expert.drop_above]),
    }
    seen, grippers = [], []
    eef = np.array([-0.15, 0.0, 0.25])
    for _ in range(40):
        action = expert.act(_obs(eef), flat)
        seen.append(expert.phase)
        grippers.append(action[6])
        eef = goals.get(expert.phase, eef)
    assert list(dict.fromkeys(seen)) == list(Phase)
    closed = [g for p, g in zip(seen, grippers, strict=True) if p is Phase.GRASP]
    assert closed and all(g == 1.0 for g in closed)
    assert grippers[-1] == -1.0 and seen[-1] is Phase.RELEASE


def test_action_points_at_the_hover_goal_and_aligns_the_fingers() -> None:
    """Far from the goal the translation saturates toward it; the yaw command turns the
    fingers (now along y) toward the box's narrow direction (x here): a quarter turn."""
    box = Footprint(top=0.10, bottom=0.0, narrow=np.array([1.0, 0.0]))
    expert = BasketExpert("cream_cheese_1")
    eef = np.array([0.05, -0.10, 0.30])
    action = expert.act(_obs(eef), box)
    hover = np.array([OBJ[0], OBJ[1], 0.10 - expert.grasp_depth + expert.hover])
    np.testing.assert_allclose(action[:3], np.clip(expert.gain * (hover - eef), -1, 1), atol=1e-6)
    assert abs(action[5]) == pytest.approx(min(1.0, expert.yaw_gain * np.pi / 2))
    assert action[6] == -1.0
