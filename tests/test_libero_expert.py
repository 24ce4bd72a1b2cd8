"""The LIBERO pick-and-place expert's geometry and phases on synthetic observations (numpy
only, no simulator): into the basket (LIBERO-Object) and a bowl gripped by its rim onto the
plate (LIBERO-Spatial). Its measured success over the official init states is in
results/libero_object_expert.md and results/libero_spatial_expert.md, written by
``python -m clients.libero.expert``."""

from __future__ import annotations

import numpy as np
import pytest

from clients.libero.expert import (
    BOX_TURN,
    CLEARANCE,
    FINGER_BELOW,
    FINGER_HALF_WIDTH,
    FINGER_REACH,
    GRID_STEP,
    HAND_BOTTOM,
    HAND_HALF_LENGTH,
    HAND_HALF_WIDTH,
    SETUPS,
    Footprint,
    Phase,
    PickPlaceExpert,
    _grid,
    escape,
    finger_yaw,
    grasp_yaw,
    hand_clearance,
    rim_grasp,
    tilt,
    wrap_half,
    wrist_turn,
)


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
    expert = PickPlaceExpert("cream_cheese_1", grasp_steps=3)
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
    expert = PickPlaceExpert("cream_cheese_1")
    eef = np.array([0.05, -0.10, 0.30])
    action = expert.act(_obs(eef), box)
    hover = np.array([OBJ[0], OBJ[1], 0.10 - expert.grasp_depth + expert.hover])
    np.testing.assert_allclose(action[:3], np.clip(expert.gain * (hover - eef), -1, 1), atol=1e-6)
    assert abs(action[5]) == pytest.approx(min(1.0, expert.yaw_gain * np.pi / 2))
    assert action[6] == -1.0


GRIP = np.array([0.0, 0.0, 0.012])


def test_hand_clearance_against_the_hand_box() -> None:
    """Fingers closing along x (yaw 0): a tall point 9 cm out on the closing line lies 1.3 cm
    inside the hand's half-length; one out at (0.2, 0.1) lies hypot(0.097, 0.068) outside
    the corner; a point below the hand's bottom never counts."""
    inside = np.array([[0.09, 0.0, 0.08]])
    corner = np.array([[0.2, 0.1, 0.08]])
    low = np.array([[0.09, 0.0, 0.012 + HAND_BOTTOM - 0.001]])
    assert hand_clearance(0.0, GRIP, inside) == pytest.approx(0.09 - HAND_HALF_LENGTH)
    expected = np.hypot(0.2 - HAND_HALF_LENGTH, 0.1 - HAND_HALF_WIDTH)
    assert hand_clearance(0.0, GRIP, corner) == pytest.approx(expected)
    assert hand_clearance(0.0, GRIP, low) == np.inf
    # turned a quarter, the hand lies along y: the inside point is 9 cm across, 5.8 cm clear
    assert hand_clearance(np.pi / 2, GRIP, inside) == pytest.approx(0.09 - HAND_HALF_WIDTH)


def test_grasp_yaw_turns_the_least_that_clears() -> None:
    """A tall point at (0.09, 0.03), 0.0949 m out at 0.3217 rad: the hand clears it by
    CLEARANCE once r |sin(0.3217 - t)| >= HAND_HALF_WIDTH + CLEARANCE, i.e. t <= -0.137; the
    33-turn grid over +-BOX_TURN (steps of 0.025) first clears at -0.15. Nothing near: the
    narrow axis itself."""
    point = np.array([[0.09, 0.03, 0.08]])
    assert grasp_yaw(0.0, False, GRIP, point) == pytest.approx(-0.15)
    assert hand_clearance(-0.125, GRIP, point) < CLEARANCE <= hand_clearance(-0.15, GRIP, point)
    assert grasp_yaw(0.3, False, GRIP, np.array([[0.5, 0.5, 0.08]])) == pytest.approx(0.3)
    # a round object may turn up to a quarter: a point on the line at 5 cm needs asin(0.84)
    line = np.array([[0.05, 0.0, 0.08]])
    turn = grasp_yaw(0.0, True, GRIP, line)
    assert abs(turn) >= np.arcsin((HAND_HALF_WIDTH + CLEARANCE) / 0.05) > BOX_TURN
    assert hand_clearance(turn, GRIP, line) >= CLEARANCE


def test_first_act_plans_the_heading_clear_of_the_points() -> None:
    """Given the other objects' points, the expert fixes its grasp heading on the first act
    (grasp_yaw from the box's narrow axis) and turns the fingers toward it."""
    box = Footprint(top=0.018, bottom=0.0, narrow=np.array([1.0, 0.0]))
    expert = PickPlaceExpert("cream_cheese_1")
    points = OBJ + np.array([[0.09, 0.03, 0.07]])
    action = expert.act(_obs(np.array([0.05, -0.10, 0.30])), box, points)
    grip = np.array([OBJ[0], OBJ[1], 0.012])
    assert expert.yaw == pytest.approx(grasp_yaw(0.0, False, grip, points))
    now = finger_yaw(DOWN)  # fingers along -y: heading -pi/2
    wanted = wrap_half(expert.yaw - now)
    assert action[5] == pytest.approx(np.clip(expert.yaw_gain * wanted, -1, 1))


def test_the_object_suite_keeps_the_measured_expert() -> None:
    """LIBERO-Object's setup is the expert's defaults (the basket, no rim grasp, no fixtures):
    the parameters results/libero_object_expert.md was measured with."""
    assert SETUPS["libero_object"].prefix == "basket" and not SETUPS["libero_object"].params
    expert = PickPlaceExpert("cream_cheese_1")
    assert (expert.destination, expert.carry_z, expert.drop_above, expert.grasp_depth) == (
        "basket_1", 0.30, 0.12, 0.03,
    )  # fmt: skip
    assert not (expert.centre or expert.fixtures or expert.level or expert.integral)
    assert expert.rim is None and expert.release_gap is None


def test_hand_clearance_counts_the_open_fingers_only_when_asked() -> None:
    """Fingers closing along x, grip site at z 0.012: a point at (0.045, 0, 0.02) lies below
    the hand's bottom (0.038), so the hand alone never meets it; the open fingers reach 5 cm
    along: it is 0.5 cm inside their span. At (0.07, 0, 0.02) it is 2 cm beyond it; 2 cm
    below the grip (under the fingertips) it never counts."""
    point = np.array([[0.045, 0.0, 0.02]])
    assert hand_clearance(0.0, GRIP, point) == np.inf
    assert hand_clearance(0.0, GRIP, point, fingers=True) == pytest.approx(0.045 - FINGER_REACH)
    beyond = np.array([[0.07, 0.0, 0.02]])
    assert hand_clearance(0.0, GRIP, beyond, fingers=True) == pytest.approx(0.07 - FINGER_REACH)
    assert hand_clearance(0.0, GRIP, np.array([[0.045, 0.0, 0.012 - FINGER_BELOW - 0.001]]),
                          fingers=True) == np.inf  # fmt: skip
    across = np.array([[0.0, 0.03, 0.02]])  # beside the fingers: 3 cm - 1.3 cm
    assert hand_clearance(0.0, GRIP, across, fingers=True) == pytest.approx(
        0.03 - FINGER_HALF_WIDTH
    )


def test_rim_grasp_turns_round_the_bowl_the_least_that_clears() -> None:
    """A bowl of rim radius 4.7 cm at the origin, gripped at z 0.03, fingers closing along the
    radius. An obstacle point at (0.08, 0, 0.02) is in the open fingers' band (z from 0.017 to
    the hand's bottom 0.056). With the grip at heading t, the point lies |0.08 sin t| across
    the closing line and |0.08 cos t - 0.047| along it, so the fingers' rectangle (5 cm along,
    1.3 cm across) clears it by CLEARANCE once 0.08 sin t >= 0.023: t >= 0.2916. The 64
    headings round the circle are 2 pi / 64 = 0.0982 apart: three steps (0.2945, clear by
    1.02 cm) on the side listed first, the negative one. Nothing in the way: ``base``."""
    point = np.array([[0.08, 0.0, 0.02]])
    step = 2 * np.pi / 64
    assert rim_grasp(np.zeros(2), 0.047, 0.0, point, 0.03) == pytest.approx(-3 * step)
    for k, clear in ((2, False), (3, True)):
        grip = np.array([0.047 * np.cos(k * step), 0.047 * np.sin(k * step), 0.03])
        assert (hand_clearance(k * step, grip, point, fingers=True) >= CLEARANCE) is clear
    far = np.array([[0.5, 0.5, 0.02]])
    assert rim_grasp(np.zeros(2), 0.047, 2.0, far, 0.03) == pytest.approx(2.0)
    assert rim_grasp(np.zeros(2), 0.047, 2.0, None, 0.03) == pytest.approx(2.0)


def test_rim_grasp_picks_among_the_wall_segments() -> None:
    """Given the wall segments' headings (0.5, 3.0, -2.9) and base pi (the robot's side), the
    nearest is 3.0 (0.14 rad off), then -2.9 (0.24 off, across the -x axis). A point 8 cm out
    at heading 3.0, in the fingers' band, blocks 3.0; at -2.9 the point lies 3.0 cm across the
    closing line (1.7 cm clear of the fingers): -2.9."""
    sides = np.array([0.5, 3.0, -2.9])
    assert rim_grasp(np.zeros(2), 0.047, np.pi, None, 0.03, sides) == pytest.approx(3.0)
    point = np.array([[0.08 * np.cos(3.0), 0.08 * np.sin(3.0), 0.02]])
    assert rim_grasp(np.zeros(2), 0.047, np.pi, point, 0.03, sides) == pytest.approx(-2.9)
    grip = np.array([0.047 * np.cos(-2.9), 0.047 * np.sin(-2.9), 0.03])
    assert hand_clearance(-2.9, grip, point, fingers=True) == pytest.approx(0.0169, abs=2e-4)


def test_wrist_turn_keeps_joint_7_mid_range() -> None:
    """A closing line 1.51 rad clockwise (-1.51) of the fingers', joint 7 at 0.76: the short
    way ends at 0.76 + 1.51 = 2.27 (the arm's own turn toward the object then added 0.4
    more, near the 2.90 limit); pi - 1.51 = 1.63 the other way ends at -0.87: that one.
    With joint 7 at -0.76 the short way ends at 0.75 and wins. A turn of 1.51 + pi is never
    considered (more than a quarter turn + WRIST_SLACK)."""
    assert wrist_turn(-1.51, 0.76) == pytest.approx(np.pi - 1.51)
    assert wrist_turn(-1.51, -0.76) == pytest.approx(-1.51)
    assert wrist_turn(0.2, 3.0) == pytest.approx(0.2)  # the only option within the slack


def test_fixture_grid_is_never_coarser_than_its_step() -> None:
    """A drawer wall 20 x 0.8 x 4 cm: 21 x 2 x 5 points, neighbours at most GRID_STEP apart
    once scaled by the half-extents, corners included."""
    half = np.array([0.1, 0.004, 0.02])
    grid = _grid(half)
    assert grid.shape == (21 * 2 * 5, 3)
    for axis in range(3):
        levels = np.unique(grid[:, axis]) * half[axis]
        assert np.max(np.diff(levels)) <= GRID_STEP + 1e-12
        assert levels[0] == pytest.approx(-half[axis]) and levels[-1] == pytest.approx(half[axis])


BOWL = np.array([0.0, -0.10, 0.90])
PLATE = np.array([0.05, 0.20, 0.902])
RIM = 0.047
# pointing down, fingers closing along world x (heading 0): DOWN turned a quarter about z
ALONG_X = _quat_xyzw(
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
)


def _bowl_obs(eef: np.ndarray, bowl: np.ndarray, quat: np.ndarray = DOWN) -> dict[str, np.ndarray]:
    return {
        "robot0_eef_pos": eef,
        "robot0_eef_quat": quat,
        "robot0_joint_pos": np.zeros(7),  # joint 7 mid-range: turns go the short way
        "akita_black_bowl_1_pos": bowl,
        "plate_1_pos": PLATE,
    }


def test_tilt_turns_the_gripper_back_to_straight_down() -> None:
    """Pointing down: nothing to turn. Tipped by 0.1 rad about world x (its z axis, (0, 0,
    -1) before, now (0, sin 0.1, -cos 0.1)): turning back is -0.1 rad about x."""
    assert np.allclose(tilt(DOWN), 0.0) and np.allclose(tilt(ALONG_X), 0.0)
    c, s = np.cos(0.1), np.sin(0.1)
    tipped = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(tilt(_quat_xyzw(tipped)), [-0.1, 0.0, 0.0], atol=1e-9)


def test_a_tilted_bowl_is_gripped_below_its_rim_where_the_fingers_close() -> None:
    """The rim 1.2 cm lower on the gripped side (the robot's, -x) than the bowl's top: the
    grip goes grasp_depth (1.5 cm) below that local rim (top_near), not below the top."""
    side = BOWL[:2] + np.array([-RIM, 0.0])
    points = np.array([[*side, 0.94], [BOWL[0] + RIM, BOWL[1], 0.952], [*BOWL[:2], 0.90]])
    shape = Footprint(top=0.952, bottom=0.90, narrow=None, rim=RIM, points=points)
    assert shape.top_near(side) == pytest.approx(0.94)
    assert shape.top_near(np.array([1.0, 1.0])) == pytest.approx(0.952)  # none near: the top
    expert = PickPlaceExpert("akita_black_bowl_1", "plate_1", **SETUPS["libero_spatial"].params)
    eef = np.array([0.0, -0.30, 1.17])
    action = expert.act(_bowl_obs(eef, BOWL, ALONG_X), shape)
    hover = np.array([side[0], side[1], 0.94 - 0.015 + expert.hover])
    np.testing.assert_allclose(action[:3], np.clip(expert.gain * (hover - eef), -1, 1), atol=1e-6)


def test_a_bowl_goes_rim_first_onto_the_plate_with_its_centre_over_it() -> None:
    """The spatial setup walks through all seven phases. With nothing in the way it grips
    the rim point facing the robot (heading pi, the -x side): (-0.047, -0.10), 1.5 cm below
    the top (0.95), the fingers closing along x. Once held, the grip is 4.7 cm on the -x side
    of the bowl's centre, so it carries to the plate's xy plus that offset, (0.003, 0.20), at
    carry_z 1.25, and opens drop_above (7 cm) above the plate's origin: z 0.972."""
    shape = Footprint(top=0.95, bottom=0.90, narrow=None, rim=RIM)
    params = SETUPS["libero_spatial"].params
    expert = PickPlaceExpert("akita_black_bowl_1", "plate_1", **{**params, "grasp_steps": 3})
    grip = np.array([-0.047, -0.10, 0.935])
    place = np.array([0.003, 0.20])
    goals = {
        Phase.HOVER: grip + np.array([0, 0, expert.hover]),
        Phase.DESCEND: grip,
        Phase.LIFT: np.array([grip[0], grip[1], 1.25]),
        Phase.CARRY: np.array([*place, 1.25]),
        Phase.LOWER: np.array([*place, 0.972]),
    }
    seen, grippers = [], []
    eef, bowl = np.array([-0.25, -0.05, 1.17]), BOWL
    for _ in range(40):
        action = expert.act(_bowl_obs(eef, bowl, ALONG_X), shape)
        seen.append(expert.phase)
        grippers.append(action[6])
        eef = goals.get(expert.phase, eef)
        if expert.phase.value >= Phase.LIFT.value:  # held: the bowl moves with the hand
            bowl = eef + np.array([RIM, 0.0, -0.035])
    assert expert.side == pytest.approx(np.pi) and expert.yaw == pytest.approx(0.0)
    assert list(dict.fromkeys(seen)) == list(Phase)
    assert grippers[-1] == -1.0 and seen[-1] is Phase.RELEASE
    np.testing.assert_allclose(eef, goals[Phase.LOWER], atol=1e-9)


def test_the_bowl_is_released_once_it_is_down_on_the_plate_and_over_it() -> None:
    """Lowering, the hand still 4 cm above its release height (the arm stalls under a tilted
    bowl), the bowl centred over the plate: the fingers open once the bowl's origin is within
    release_gap (3 cm) of the plate's, not before. With the bowl 2 cm off the plate's centre
    (more than align, 1.2 cm) they stay closed, and the hand holds its height while it moves
    back over the plate: no downward command."""
    shape = Footprint(top=0.95, bottom=0.90, narrow=None, rim=RIM)
    expert = PickPlaceExpert("akita_black_bowl_1", "plate_1", **SETUPS["libero_spatial"].params)
    expert.act(_bowl_obs(np.array([-0.25, -0.05, 1.17]), BOWL, ALONG_X), shape)
    expert.phase = Phase.LOWER
    eef = np.array([PLATE[0] - RIM, PLATE[1], 1.012])
    assert expert.act(_bowl_obs(eef, PLATE + np.array([0.0, 0.0, 0.031]), ALONG_X), shape)[6] == 1.0
    assert expert.phase is Phase.LOWER
    off = expert.act(_bowl_obs(eef, PLATE + np.array([0.02, 0.0, 0.029]), ALONG_X), shape)
    assert expert.phase is Phase.LOWER and off[6] == 1.0
    assert off[0] < 0 and off[2] == pytest.approx(0.0, abs=1e-6)  # back toward -x, no lower
    expert.act(_bowl_obs(eef, PLATE + np.array([0.0, 0.0, 0.029]), ALONG_X), shape)
    assert expert.phase is Phase.RELEASE


def test_a_bowl_left_behind_does_not_send_the_hand_away() -> None:
    """Carrying with the bowl 50 cm behind (a missed grasp): the offset added to the plate's
    position is cut to the rim's radius + 2 cm, so the carry goal stays by the plate."""
    shape = Footprint(top=0.95, bottom=0.90, narrow=None, rim=RIM)
    expert = PickPlaceExpert("akita_black_bowl_1", "plate_1", **SETUPS["libero_spatial"].params)
    expert.act(_bowl_obs(np.array([0.0, -0.3, 1.17]), BOWL), shape)
    expert.phase = Phase.CARRY
    eef = np.array([0.0, 0.40, 1.25])  # bowl at (0, -0.10): 0.5 m behind along -y
    action = expert.act(_bowl_obs(eef, BOWL), shape)
    goal = np.array([PLATE[0], PLATE[1] + (RIM + 0.02), 1.25])
    np.testing.assert_allclose(action[:3], np.clip(expert.gain * (goal - eef), -1, 1), atol=1e-6)


def test_escape_slides_a_bowl_out_from_under_a_cabinet_top() -> None:
    """A bowl at the origin (rim 4.7 cm, top 0.95) whose -y side lies under a board at z 0.96
    (points from y -0.03 back, x -0.05..0.05): the board's points within rim + 1.5 cm
    (6.2 cm) of its centre are over it, the nearest 3 cm behind, so the lift moves it +y until
    that one is 6.2 cm away: 3.2 cm, the 0.5 cm grid's 3.5 cm. Nothing over it (the board
    below the bowl's top, or no points): no slide."""
    xs, ys = np.linspace(-0.05, 0.05, 11), np.linspace(-0.03, -0.15, 13)
    board = np.array([[x, y, 0.96] for x in xs for y in ys])
    bowl = np.array([0.0, 0.0, 0.90])
    shape = Footprint(top=0.95, bottom=0.90, narrow=None, rim=RIM)
    np.testing.assert_allclose(escape(bowl, shape, board, 1.25), [0.0, 0.035], atol=1e-12)
    low = board - np.array([0.0, 0.0, 0.02])
    np.testing.assert_allclose(escape(bowl, shape, low, 1.25), [0.0, 0.0])
    np.testing.assert_allclose(escape(bowl, shape, None, 1.25), [0.0, 0.0])
