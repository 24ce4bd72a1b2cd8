"""Scripted pick-and-place expert for LIBERO-Object (into the basket) and LIBERO-Spatial (a
black bowl onto the plate).

It acts on the simulator's privileged state: the end effector's position and the poses of
the task's target object and its destination (``<object>_pos``). Both come from the task's
BDDL file: the target is the first object of interest that is not the destination, e.g.
``alphabet_soup_1`` or ``akita_black_bowl_1``; the destination is the suite's (``SETUPS``:
``basket_1``, ``plate_1``), with its own carry height, release height and grasp. Phases:
hover above the grip point, descend, close, lift to a safe height, carry above the
destination, lower, open. The actions are OSC_POSE deltas (``clients.sim.expert``'s
conventions: +-1 = +-0.05 m, gripper -1 open, +1 closed) and keep the gripper pointing down.

``python -m clients.libero.expert --suite libero_spatial --tasks 0-9 --out
results/libero_spatial_expert`` measures it over the official init states and writes
``.json`` and ``.md`` (the table).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from clients.sim.expert import CLOSE, OPEN


class Phase(Enum):
    HOVER = 0
    DESCEND = 1
    GRASP = 2
    LIFT = 3
    CARRY = 4
    LOWER = 5
    RELEASE = 6


@dataclass(frozen=True)
class Footprint:
    """The object's collision geometry in the world: its top and bottom heights, the
    horizontal direction (unit xy) of its narrowest width, or None for a round footprint, and
    the rim's radius (the median horizontal distance of the upper half's geoms from the
    footprint's centre: a bowl's wall), and the (N, 3) collision-box corners it was read from
    (a tilted bowl's rim is not equally high all round). ``sides``: the headings from the
    centre of the upper half's geoms at least WALL_MIN_HALF long (a bowl's wall segments):
    the rim points to grip, not the seams between segments, where the fingers slip."""

    top: float
    bottom: float
    narrow: np.ndarray | None
    rim: float = 0.0
    points: np.ndarray | None = None
    sides: np.ndarray | None = None  # headings (rad) of the rim's wall segments, see footprint

    def top_near(self, xy: np.ndarray, radius: float = 0.015) -> float:
        """The highest of ``points`` within ``radius`` (m, horizontally) of ``xy``; ``top``
        where none is."""
        if self.points is None:
            return self.top
        near = self.points[np.hypot(*(self.points[:, :2] - xy).T) <= radius]
        return float(near[:, 2].max()) if len(near) else self.top


def _geoms(model: Any, root: int) -> list[int]:
    """The collision geoms (contype or conaffinity set) in body ``root``'s subtree."""
    out = []
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while body not in (0, root):
            body = model.body_parentid[body]
        if body == root and (model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0):
            out.append(g)
    return out


# Where on each geom's bounding box the planner looks: its 8 corners (objects, small), or a
# grid at most GRID_STEP apart on it (fixtures: a cabinet's top or a drawer's wall is wider
# than the hand or longer than a finger is wide, so its corners alone would miss them).
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
GRID_STEP = 0.01


def _grid(half: np.ndarray) -> np.ndarray:
    """(K, 3) points in [-1, 1]^3 (a box's corners included), at most GRID_STEP apart on a
    box of half-extents ``half``."""
    axes = [np.linspace(-1, 1, max(2, int(np.ceil(2 * h / GRID_STEP)) + 1)) for h in half]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _owner_geoms(env: Any, name: str) -> list[int]:
    owner = env.objects_dict[name] if name in env.objects_dict else env.fixtures_dict[name]
    return _geoms(env.sim.model, env.sim.model.body_name2id(owner.root_body))


def _box_points(env: Any, geoms: list[int], grid: bool = False) -> np.ndarray:
    model, data = env.sim.model, env.sim.data
    out = []
    for g in geoms:
        centre, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        rot = data.geom_xmat[g].reshape(3, 3)
        signs = _grid(half) if grid else _CORNERS
        out.append(data.geom_xpos[g] + (centre + signs * half) @ rot.T)
    return np.concatenate(out)


def corners(env: Any, name: str, grid: bool = False) -> np.ndarray:
    """(8 * G, 3) world corners of the bounding boxes of the G collision geoms in ``name``'s
    body subtree (privileged simulator state, as the expert's object poses are); ``name``: a
    movable object, or a fixture (``env.fixtures_dict``); ``grid``: points GRID_STEP apart."""
    return _box_points(env, _owner_geoms(env, name), grid)


WALL_MIN_HALF = 0.006  # m: shorter upper geoms are seams, not wall segments to grip


def footprint(env: Any, name: str) -> Footprint:
    """The top, bottom, narrow direction and rim of ``name``'s collision geometry."""
    geoms = _owner_geoms(env, name)
    pts = _box_points(env, geoms)
    centre = pts[:, :2].mean(axis=0)
    xy = pts[:, :2] - centre
    _, axes = np.linalg.eigh(np.cov(xy.T))  # ascending: axes[:, 0] is the narrow direction
    widths = np.ptp(xy @ axes, axis=0)
    narrow = axes[:, 0] if widths[1] > 1.2 * widths[0] else None
    top, bottom = float(pts[:, 2].max()), float(pts[:, 2].min())
    xpos = env.sim.data.geom_xpos[geoms]
    high = xpos[:, 2] > (top + bottom) / 2
    upper = xpos[high, :2] - centre
    rim = float(np.median(np.hypot(upper[:, 0], upper[:, 1]))) if len(upper) else 0.0
    # a segment's length along the wall: the middle of its three half-sizes (a wall box is
    # thin radially and tallest vertically)
    long = np.sort(env.sim.model.geom_aabb[geoms][:, 3:], axis=1)[:, 1] >= WALL_MIN_HALF
    walls = xpos[high & long, :2] - centre
    sides = np.arctan2(walls[:, 1], walls[:, 0]) if len(walls) else None
    return Footprint(top, bottom, narrow, rim, pts, sides)


def obstacles(env: Any, target: str, fixtures: bool = False) -> np.ndarray:
    """(N, 3) collision-box points of every movable object but ``target`` (corners), and with
    ``fixtures`` of every fixture too (a grid on each box): what the hand must not land on."""
    points = [corners(env, n) for n in env.objects_dict if n != target]
    if fixtures:
        points += [corners(env, n, grid=True) for n in env.fixtures_dict]
    return np.concatenate(points)


def _outside(
    yaw: float, centre: np.ndarray, points: np.ndarray, half: tuple[float, float]
) -> float:
    """How far (m) the nearest of ``points`` (N, >=2) lies outside the horizontal rectangle
    centred at ``centre`` (xy) with half-extents ``half`` (along heading ``yaw``, across it);
    negative: inside; inf: no points."""
    if not len(points):
        return np.inf
    c, s = np.cos(yaw), np.sin(yaw)
    rel = points[:, :2] - centre[:2]
    along = np.abs(rel @ np.array([c, s])) - half[0]
    across = np.abs(rel @ np.array([-s, c])) - half[1]
    outside = np.hypot(np.maximum(along, 0), np.maximum(across, 0))
    inside = np.minimum(np.maximum(along, across), 0)
    return float(np.min(outside + inside))


def hand_clearance(
    yaw: float, grip: np.ndarray, points: np.ndarray, fingers: bool = False
) -> float:
    """How far (m) the nearest of ``points`` (N, 3) that stands above the hand's bottom lies
    outside the Panda hand's horizontal rectangle when the grip site is at ``grip`` and the
    fingers close along heading ``yaw``; negative: inside. The hand's collision box, measured
    in the sim (robosuite 1.4.0's Panda gripper): half-extents HAND_HALF_LENGTH along the
    closing direction, HAND_HALF_WIDTH across it, bottom HAND_BOTTOM above the grip site.
    ``fingers``: the open fingers too, the points from FINGER_BELOW below the grip up to the
    hand's bottom within FINGER_REACH along and FINGER_HALF_WIDTH across."""
    high = points[points[:, 2] > grip[2] + HAND_BOTTOM]
    gap = _outside(yaw, grip, high, (HAND_HALF_LENGTH, HAND_HALF_WIDTH))
    if fingers:
        low = points[
            (points[:, 2] > grip[2] - FINGER_BELOW) & (points[:, 2] <= grip[2] + HAND_BOTTOM)
        ]
        gap = min(gap, _outside(yaw, grip, low, (FINGER_REACH, FINGER_HALF_WIDTH)))
    return gap


HAND_HALF_LENGTH = 0.103  # Panda hand collision box, along the fingers' closing direction
HAND_HALF_WIDTH = 0.032  # across it
HAND_BOTTOM = 0.026  # its lowest point above the grip site (robot0_eef_pos)
# The open fingers' collision boxes (measured likewise, fully open): out to 5 cm from the grip
# site along the closing direction, 1.3 cm either side across it, 1.3 cm below it.
FINGER_REACH = 0.05
FINGER_HALF_WIDTH = 0.013
FINGER_BELOW = 0.013
CLEARANCE = 0.01  # wanted gap between the hand and any other object at the grasp
# How far the closing direction may turn off a box's narrow axis (rad): 0.4 still spans the
# cream cheese box (4.2 x 8.2 cm) within the 8 cm opening.
BOX_TURN = 0.4


def grasp_yaw(base: float, round_: bool, grip: np.ndarray, points: np.ndarray) -> float:
    """The closing heading for the grasp: ``base`` (a box's narrow axis, or the fingers' heading
    now for a round object) unless the hand would then come within CLEARANCE of another object;
    then the turn (within BOX_TURN for a box, any for a round object) that leaves the widest
    gap, the smallest such turn on ties."""
    reach = np.pi / 2 if round_ else BOX_TURN
    turns = sorted(np.linspace(-reach, reach, 33), key=abs)  # 0 first
    gaps = [hand_clearance(base + t, grip, points) for t in turns]
    clear = [t for t, gap in zip(turns, gaps, strict=True) if gap >= CLEARANCE]
    turn = clear[0] if clear else turns[int(np.argmax(gaps))]
    return wrap_half(base + turn)


def finger_yaw(quat_xyzw: np.ndarray) -> float:
    """Heading of the direction the Panda's fingers close along: the gripper's y axis, the
    second column of its rotation matrix, projected on the horizontal plane."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return float(np.arctan2(1.0 - 2.0 * (x * x + z * z), 2.0 * (x * y - z * w)))


def tilt(quat_xyzw: np.ndarray) -> np.ndarray:
    """(3,) the rotation vector (world frame, rad) that turns the gripper's z axis (the third
    column of its rotation matrix) back onto straight down, (0, 0, -1)."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    axis = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
    cross = np.cross(axis, [0.0, 0.0, -1.0])
    sin, cos = float(np.linalg.norm(cross)), float(-axis[2])
    if sin < 1e-12:
        return np.zeros(3)
    return cross / sin * float(np.arctan2(sin, cos))


WRIST_SLACK = 0.35  # rad: how much longer than the short way the fingers may turn


def wrist_turn(yaw_err: float, wrist: float) -> float:
    """The fingers' turn (world yaw, rad) onto a closing line ``yaw_err`` (wrapped to half a
    turn) away: that, or the same line half a turn either way, whichever leaves joint 7 (now
    ``wrist``) nearest the middle of its range, among the turns at most WRIST_SLACK longer
    than a quarter turn. The gripper points down, so a world yaw of +d turns joint 7 by -d;
    the arm's own motion to the object turns it on top, which the short way can push
    into its limit (2.8973 rad)."""
    options = [yaw_err + k * np.pi for k in (0, -1, 1)]
    options = [e for e in options if abs(e) <= np.pi / 2 + WRIST_SLACK]
    return min(options, key=lambda e: abs(wrist - e))


def wrap_half(angle: float) -> float:
    """Wrap to [-pi/2, pi/2): closing along d or -d is the same grasp."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


def rim_grasp(
    centre: np.ndarray,
    radius: float,
    base: float,
    points: np.ndarray | None,
    height: float,
    sides: np.ndarray | None = None,
) -> float:
    """The heading (rad) of the rim point to grip on a round open object (a bowl) of rim
    ``radius`` centred at ``centre`` (xy): the fingers close across the wall there, along the
    radius, so the heading is both where the grip point lies from the centre and the closing
    direction. The candidates: ``sides`` (headings of the wall's segments), or 64 around the
    circle; the one nearest ``base`` first, then the least turn whose hand, at the grip point
    and ``height``, clears ``points`` by CLEARANCE; the widest gap if none does."""
    if sides is None:
        turns = sorted(np.linspace(-np.pi, np.pi, 64, endpoint=False), key=abs)  # 0 first
    else:
        turns = sorted(
            (float(np.arctan2(np.sin(a - base), np.cos(a - base))) for a in sides), key=abs
        )
    if points is None:
        return float(np.arctan2(np.sin(base + turns[0]), np.cos(base + turns[0])))
    gaps = []
    for turn in turns:
        heading = base + turn
        grip = np.array([*(centre + radius * np.array([np.cos(heading), np.sin(heading)])), height])
        gaps.append(hand_clearance(heading, grip, points, fingers=True))
    clear = [t for t, gap in zip(turns, gaps, strict=True) if gap >= CLEARANCE]
    turn = clear[0] if clear else turns[int(np.argmax(gaps))]
    return float(np.arctan2(np.sin(base + turn), np.cos(base + turn)))


INTEGRAL_BAND = 0.03  # m: the integral term sums an axis' error only this close to the goal


class PickPlaceExpert:
    """``act`` maps a LIBERO observation (and the object's footprint) to an action;
    ``target`` is the object to move, ``destination`` the object it goes in or on.

    The destination's parameters: ``carry_z`` (absolute height of the grip while carrying,
    above everything in the way), ``drop_above`` (the grip's height above the destination's
    origin when the fingers open) and ``centre`` (carry the object's centre over the
    destination's, not the grip: a rim grasp holds the object off its centre). ``rim``: grip a
    round open object (a bowl) on one side of its rim instead of across it, preferably the
    rim point at heading ``rim`` (rad) from its centre (None: no rim grasp). ``release_gap``:
    also open once the object's origin is at most this high above the destination's (a held
    bowl that tilts touches the plate before the hand reaches its release height: the arm
    then stalls short of it). ``fixtures``: the
    grasp's heading is planned clear of fixtures (a cabinet, a stove) too."""

    def __init__(
        self,
        target: str,
        destination: str = "basket_1",
        *,
        hover: float = 0.10,
        grasp_depth: float = 0.03,
        carry_z: float = 0.30,
        drop_above: float = 0.12,
        centre: bool = False,
        release_gap: float | None = None,
        rim: float | None = None,
        fixtures: bool = False,
        grasp_steps: int = 15,
        gain: float = 12.0,
        yaw_gain: float = 3.0,
        floor_clearance: float = 0.012,
        descend_steps: int = 40,
        descend_tolerance: float = 0.008,
        integral: float = 0.0,
        level: bool = False,
        wrist: bool = False,
        align: float | None = None,
    ) -> None:
        self.target, self.destination = target, destination
        self.hover = hover  # height above the object before descending
        self.grasp_depth = grasp_depth  # grip site below the object's top at the grasp
        self.carry_z = carry_z  # absolute height while carrying
        self.drop_above = drop_above  # grip height above the destination's origin when opening
        self.centre, self.rim, self.fixtures = centre, rim, fixtures
        self.release_gap = release_gap  # open once the object is this low over the destination
        self.grasp_steps = grasp_steps  # control steps the fingers need to close
        self.gain = gain  # action units per metre of position error
        self.yaw_gain = yaw_gain  # action units per radian of yaw error
        self.floor_clearance = floor_clearance  # grip site above the object's bottom, at least
        self.descend_steps = descend_steps  # then close wherever the fingers are
        self.descend_tolerance = descend_tolerance  # distance to the grip point to close at
        # Action units per metre-step of position error summed while holding the object
        # (per axis, within INTEGRAL_BAND of the phase's goal, reset on each phase): OSC_POSE does not
        # model the payload, and a bowl held by its rim leaves the hand a steady 1-2 cm off
        # its goal, which the proportional term alone never closes.
        self.integral = integral
        # Turn the gripper back to pointing straight down (OSC_POSE's delta rotation holds
        # whatever orientation the hand has: a payload off the fingers' centre, a bowl held
        # by its rim, tilts it step by step, and the fingertips drift centimetres away).
        self.level = level
        # Plan the fingers' turn once, the way that keeps joint 7 mid-range (``wrist_turn``),
        # and hold to it; False: each step the shorter way onto the closing line
        self.wrist = wrist
        # Lowering, stop going down (and do not release) while the grip is more than this
        # far (m, horizontally) from its place: the arm, reaching far and going down fast,
        # drifted 3 cm back toward the robot
        self.align = align
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.HOVER
        self.count = 0
        self.yaw: float | None = None  # the closing heading of the grasp, chosen on the first act
        self.side: float | None = None  # rim grasp: heading of the grip point from the centre
        self.summed = np.zeros(3)  # the integral term's error sum in this phase
        self.heading: float | None = None  # wrist: the fingers' planned heading
        self.points: np.ndarray | None = None  # the obstacles' points read on the first act
        self.escape: np.ndarray | None = None  # fixtures: the lift's end point (xy)

    def act(
        self, obs: Mapping[str, np.ndarray], shape: Footprint, points: np.ndarray | None = None
    ) -> np.ndarray:
        """``shape``: the target's footprint now (``footprint(env, target)``); ``points``: the
        other objects (``obstacles(env, target)``), read on the first call to choose the
        grasp's heading clear of them; None: a box's narrow axis, a round object's any."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(obs[f"{self.target}_pos"], dtype=np.float64)
        place = np.asarray(obs[f"{self.destination}_pos"], dtype=np.float64)
        low = self.release_gap is not None and obj[2] - place[2] <= self.release_gap
        if self.centre:  # the grip's place when the object's centre is over the destination's
            # (the offset bounded by the rim's radius and 2 cm: an object not held, left
            # behind, must not send the hand away)
            held = eef[:2] - obj[:2]
            held *= min(1.0, (shape.rim + 0.02) / max(float(np.linalg.norm(held)), 1e-9))
            place = place + np.array([held[0], held[1], 0.0])
        # Grip a tall object grasp_depth below its top, a flat one at half its height, but
        # never so low that the fingertips would press on the floor.
        height = max(
            shape.top - self.grasp_depth,
            (shape.top + shape.bottom) / 2,
            shape.bottom + self.floor_clearance,
        )
        now = finger_yaw(obs["robot0_eef_quat"])
        if points is not None:
            self.points = points
        if self.fixtures and self.phase is Phase.LIFT and self.escape is None:
            self.escape = eef[:2] + escape(obj, shape, self.points, self.carry_z)
        if self.rim is not None:
            if self.side is None:
                self.side = rim_grasp(obj[:2], shape.rim, self.rim, points, height, shape.sides)
                self.yaw = wrap_half(self.side)
            side = obj[:2] + shape.rim * np.array([np.cos(self.side), np.sin(self.side)])
            # grasp_depth below the rim where the fingers close on it
            z = max(shape.top_near(side) - self.grasp_depth, shape.bottom + self.floor_clearance)
            grip = np.array([side[0], side[1], z])
        else:
            grip = np.array([obj[0], obj[1], height])
        if self.yaw is None and (shape.narrow is not None or points is not None):
            base = now if shape.narrow is None else float(np.arctan2(*shape.narrow[::-1]))
            round_ = shape.narrow is None
            self.yaw = base if points is None else grasp_yaw(base, round_, grip, points)
        yaw_err = 0.0
        if self.yaw is not None and self.phase.value <= Phase.DESCEND.value:
            yaw_err = wrap_half(self.yaw - now)
            if self.wrist:
                if self.heading is None:  # the direction the fingers' y axis ends up at
                    self.heading = now + wrist_turn(yaw_err, float(obs["robot0_joint_pos"][6]))
                yaw_err = float(np.arctan2(np.sin(self.heading - now), np.cos(self.heading - now)))
        phase = self.phase
        goal, gripper = self._goal(eef, grip, place, yaw_err, low)
        action = np.zeros(7)
        if goal is not None:
            action[:3] = self.gain * (goal - eef)
        if self.phase is not phase:
            self.summed = np.zeros(3)
        holding = Phase.LIFT.value <= self.phase.value <= Phase.LOWER.value
        if self.integral and holding and goal is not None:
            error = goal - eef
            self.summed += np.where(np.abs(error) < INTEGRAL_BAND, error, 0.0)
            action[:3] += self.integral * self.summed
        if self.level:
            action[3:5] = self.yaw_gain * tilt(obs["robot0_eef_quat"])[:2]
        action[5] = self.yaw_gain * yaw_err
        action[6] = gripper
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _goal(
        self,
        eef: np.ndarray,
        grip: np.ndarray,
        place: np.ndarray,
        yaw_err: float,
        low: bool = False,
    ) -> tuple[np.ndarray | None, float]:
        """The phase's target position and gripper command, advancing the phase first;
        ``place``: where the grip goes over the destination (its xy; its z the origin's);
        ``low``: the object is down on the destination (``release_gap``)."""
        up = np.array([0.0, 0.0, 1.0])
        targets = {
            Phase.HOVER: (grip + self.hover * up, OPEN),
            Phase.DESCEND: (grip, OPEN),
            Phase.GRASP: (None, CLOSE),
            Phase.LIFT: (
                np.array([*(eef[:2] if self.escape is None else self.escape), self.carry_z]),
                CLOSE,
            ),
            Phase.CARRY: (np.array([place[0], place[1], self.carry_z]), CLOSE),
            Phase.LOWER: (place + self.drop_above * up, CLOSE),
            Phase.RELEASE: (None, OPEN),
        }
        off = float(np.hypot(place[0] - eef[0], place[1] - eef[1]))
        aligned = self.align is None or off <= self.align
        if not aligned:  # hold the height until over the place again
            targets[Phase.LOWER] = (np.array([place[0], place[1], eef[2]]), CLOSE)
        goal, _ = targets[self.phase]
        tolerance = self.descend_tolerance if self.phase is Phase.DESCEND else 0.015
        reached = goal is not None and float(np.linalg.norm(goal - eef)) < tolerance
        if self.phase in (Phase.HOVER, Phase.DESCEND):
            reached = reached and abs(yaw_err) < 0.05
        if self.phase is Phase.LOWER:  # (the held height is no goal to reach)
            reached = aligned and (reached or low)
        if self.phase is Phase.DESCEND:
            self.count += 1
            reached = reached or self.count >= self.descend_steps
        if self.phase in (Phase.GRASP, Phase.RELEASE):
            self.count += 1
            reached = self.count >= self.grasp_steps
        if reached and self.phase is not Phase.RELEASE:
            self.phase, self.count = Phase(self.phase.value + 1), 0
        return targets[self.phase]


@dataclass(frozen=True)
class Setup:
    """A suite's pick-and-place: the destination (the object of interest named ``prefix``_N)
    and the expert's parameters for it (PickPlaceExpert's keywords)."""

    prefix: str
    params: Mapping[str, Any]


SETUPS = {
    # the basket stands on the floor (origin z about 0); the measured LIBERO-Object expert:
    # PickPlaceExpert's defaults, unchanged
    "libero_object": Setup("basket", {}),
    # Objects stand on a table whose top is at z 0.90; the wooden cabinet's top is at 1.13 and
    # a bowl on it reaches 1.18, so the grip carries at 1.25 (the bowl, held 3.5 cm above its
    # bottom, clears 1.21). The bowl (10.7 cm wide, 5 cm tall, rim radius 4.7 cm) is wider
    # than the 8 cm opening: gripped on its rim, 1.5 cm below the top (closing within 4 mm of
    # that: the finger pads span 1.7 cm), so the hand's bottom (2.6 cm above the grip) stays
    # 1.1 cm above the far rim. Released with the grip 7 cm
    # above the plate's origin: the bowl's bottom about 1.5 cm above the plate's top (1.7 cm
    # above its origin), or as soon as the bowl's origin (its bottom) is within 3 cm of the
    # plate's. LIBERO's On(bowl, plate) wants their centres within 3 cm horizontally
    # (check_ontop): the bowl's centre, not the grip, is carried over the plate's. The rim
    # point gripped is the one facing the robot (it stands on the table's -x side) unless the
    # hand would meet something there: the plate is near the arm's reach, and holding the
    # bowl by its far side would put the hand 9 cm further out.
    "libero_spatial": Setup(
        "plate",
        {
            "carry_z": 1.25,
            "drop_above": 0.07,
            "grasp_depth": 0.015,
            "descend_tolerance": 0.004,
            "integral": 1.0,
            "level": True,
            "wrist": True,
            "align": 0.012,
            "centre": True,
            "release_gap": 0.03,
            "rim": float(np.pi),
            "fixtures": True,
        },
    ),
}


def escape(
    obj: np.ndarray, shape: Footprint, points: np.ndarray | None, ceiling: float
) -> np.ndarray:
    """(2,) how far (m, horizontally) to move while lifting the object at ``obj`` so that no
    obstacle point above its top (up to ``ceiling``) stays over it: a bowl in a drawer whose
    back lies under the cabinet's top comes out forward. Zero when nothing is over it."""
    if points is None:
        return np.zeros(2)
    reach = shape.rim + ESCAPE_MARGIN
    rel = points[:, :2] - obj[:2]
    over = (
        (points[:, 2] > shape.top - 0.005) & (points[:, 2] < ceiling) & (np.hypot(*rel.T) < reach)
    )
    if not over.any():
        return np.zeros(2)
    away = -rel[over].mean(axis=0)
    away /= max(float(np.linalg.norm(away)), 1e-9)
    for d in np.arange(0.005, 0.105, 0.005):
        if np.all(np.hypot(*(rel[over] - d * away).T) >= reach):
            return d * away
    return 0.10 * away


ESCAPE_MARGIN = 0.015  # m beyond the rim that an obstacle over the object must clear


def expert_for(suite: str, task: Any) -> PickPlaceExpert:
    """The suite's expert for ``task`` (a clients.libero.suite.Task): the target and the
    destination from the BDDL file's objects of interest."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    if suite not in SETUPS:
        raise ValueError(f"no scripted expert for {suite!r}; available: {', '.join(SETUPS)}")
    setup = SETUPS[suite]
    interest = robosuite_parse_problem(str(task.bddl))["obj_of_interest"]
    destination = next(n for n in interest if n.startswith(setup.prefix))
    target = next(n for n in interest if not n.startswith(setup.prefix))
    return PickPlaceExpert(target, destination, **setup.params)


def rollout(
    sim: Any,
    env: Any,
    episode: Any,
    expert: PickPlaceExpert,
    record: Callable[[dict[str, np.ndarray], np.ndarray], None] | None = None,
    execute: Callable[[np.ndarray], np.ndarray] | None = None,
) -> dict[str, Any]:
    """One episode of ``expert`` in ``sim`` (a LiberoSim: ``env.env`` is LIBERO's environment),
    until LIBERO's success check holds or the horizon ends; ``record(obs, action)`` sees every
    observation and the expert's action from it; ``execute(action)``: the action the
    environment is stepped with instead (a perturbation; default the expert's own)."""
    obs = sim.reset(env, episode)
    expert.reset()
    for step in range(episode.horizon):
        raw = env.env.env
        points = obstacles(raw, expert.target, expert.fixtures) if step == 0 else None
        action = expert.act(obs, footprint(raw, expert.target), points)
        if record is not None:
            record(obs, action)
        executed = action if execute is None else execute(action)
        obs = sim.step(env, executed.astype(np.float64))
        if sim.success(env):
            return {**episode.label(), "success": True, "length": step + 1, "latencies_ms": []}
    return {**episode.label(), "success": False, "length": episode.horizon, "latencies_ms": []}


def soft_reset(control: Any) -> None:
    """Make LIBERO's environment ``control`` reset without rebuilding the model from XML
    (robosuite's ``hard_reset``): about 3 s saved per episode. A reset still samples the
    objects' placement; an evaluation episode then sets a full sim state (an init state) on
    top, so the rebuild changes nothing it sees."""
    control.env.hard_reset = False


# Bumped whenever the expert's behaviour changes: a measurement resumes only results of the
# same version (each task file also records the commit it was measured at).
EXPERT_VERSION = 2


def task_file(out: Path, index: int) -> Path:
    """One task's measurement: OUT.task<index>.json, kept so that a rerun resumes."""
    return out.with_name(f"{out.name}.task{index}.json")


def measure_task(
    suite: str, index: int, init_states: str, out: Path, run: bool = True
) -> dict[str, Any]:
    """The expert on task ``index``'s official init states (state only, no rendering),
    written to ``task_file(out, index)`` after every episode. Episodes that file already
    holds, measured by the same EXPERT_VERSION, are kept: a rerun resumes where one stopped.
    ``run=False``: only those already measured."""
    from clients.libero.evaluate import LiberoSim, Observations, SuiteConfig
    from clients.libero.suite import HORIZONS
    from xil.provenance import git_commit

    cfg = SuiteConfig(suite=suite, tasks=str(index), init_states=init_states)
    (task,) = cfg.task_list()
    path, commit = task_file(out, index), git_commit()
    done: dict[str, Any] = {
        "task": index,
        "expert_version": EXPERT_VERSION,
        "git_commit": commit,
        "seconds": 0.0,
        "per_episode": [],
    }
    if path.exists() and json.loads(path.read_text()).get("expert_version") == EXPERT_VERSION:
        done = json.loads(path.read_text())
    measured = {e["init_state"] for e in done["per_episode"]}
    todo = [e for e in cfg.episode_list([task]) if e.init_state not in measured]
    wanted = [e.init_state for e in cfg.episode_list([task])]
    if not todo or not run:
        print(f"task {index}: {len(measured)} episodes measured before ({path}), kept")
        return _only(done, wanted)
    sim = LiberoSim(suite, Observations((), (), ()), HORIZONS[suite])
    expert = expert_for(suite, task)
    env = sim.make(str(index))
    soft_reset(env.env)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        for episode in todo:
            start = time.perf_counter()
            result = rollout(sim, env, episode, expert)
            done["per_episode"].append({k: v for k, v in result.items() if k != "latencies_ms"})
            done["seconds"] += time.perf_counter() - start
            path.write_text(json.dumps(done, indent=2) + "\n")
            print(
                f"task {index} init state {episode.init_state}: "
                f"{'success' if result['success'] else 'failure'} ({result['length']} steps)",
                flush=True,
            )
    finally:
        sim.close(env)
    return _only(done, wanted)


def _only(done: dict[str, Any], init_states: list[int | None]) -> dict[str, Any]:
    """A task's measurement restricted to ``init_states``, in their order (the task file
    keeps every episode measured)."""
    by_state = {e["init_state"]: e for e in done["per_episode"]}
    episodes = [by_state[j] for j in init_states if j in by_state]
    return {**done, "per_episode": episodes, "wanted": len(init_states)}


def combine(suite: str, parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The suite report from per-task measurements (``measure_task``)."""
    from clients.libero.evaluate import per_task
    from clients.libero.suite import HORIZONS, task
    from clients.sim.runner import summarize

    results = [{**e, "latencies_ms": []} for p in parts for e in p["per_episode"]]
    rows = per_task([task(suite, p["task"]) for p in parts], results)
    return {
        **summarize(results),
        "suite": suite,
        "horizon": HORIZONS[suite],
        "suite_average": float(np.mean([r["success_rate"] for r in rows])),
        "per_task": [
            {k: v for k, v in r.items() if k not in ("latency_ms", "requests")} for r in rows
        ],
        "expert": "PickPlaceExpert",
        "seconds": float(sum(p["seconds"] for p in parts)),
        "task_commits": {str(p["task"]): p["git_commit"] for p in parts},
        "incomplete": {  # task -> [measured, asked for]: a run still going on
            str(p["task"]): [len(p["per_episode"]), p["wanted"]]
            for p in parts
            if len(p["per_episode"]) < p["wanted"]
        },
        "per_episode": [  # the task as an int, as in the evaluation's report
            {**{k: v for k, v in e.items() if k != "latencies_ms"}, "task": int(e["task"])}
            for e in results
        ],
    }


def table(report: dict[str, Any]) -> str:
    from clients.libero.evaluate import task_table

    lines = [
        f"# Scripted expert on {report['suite']}: official init states",
        "",
        f"`{report['command']}` (expert measured at commit "
        f"{', '.join(sorted(set(report['task_commits'].values())))}); horizon "
        f"{report['horizon']} steps, LIBERO's success check, no cameras rendered.",
        "",
        *task_table(report, latency=False, average="**average over tasks**"),
    ]
    if report["incomplete"]:
        partial = ", ".join(f"task {t}: {n} of {m}" for t, (n, m) in report["incomplete"].items())
        lines += ["", f"Partial: init states measured so far ({partial}); the run resumes."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    import sys

    from clients.libero.suite import num_tasks, parse_ranges

    parser = argparse.ArgumentParser(prog="python -m clients.libero.expert", description=__doc__)
    parser.add_argument("--suite", default="libero_object", choices=sorted(SETUPS))
    parser.add_argument("--tasks", default="", help="e.g. 0,3-5 (default all)")
    parser.add_argument("--init-states", default="", help="e.g. 0-9 (default all 50)")
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        help="writes OUT.json and OUT.md, and OUT.task<i>.json per task (kept: a rerun "
        "measures only the episodes they lack)",
    )
    parser.add_argument(
        "--table-only",
        action="store_true",
        help="measure nothing: the table of what the task files hold (while a run goes on)",
    )
    args = parser.parse_args(argv)
    n = num_tasks(args.suite)
    indices = parse_ranges(args.tasks, n, "--tasks") if args.tasks else list(range(n))
    parts = []
    for index in indices:
        part = measure_task(args.suite, index, args.init_states, args.out, not args.table_only)
        if part["per_episode"]:
            parts.append(part)
        if not parts:
            continue
        report = combine(args.suite, parts)
        measuring = [a for a in (argv or sys.argv[1:]) if a != "--table-only"]
        report["command"] = " ".join(["python -m clients.libero.expert", *measuring])
        report["git_commit"] = parts[-1]["git_commit"]
        args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(table(report))
    if not parts:
        raise SystemExit(f"no episodes measured yet for --tasks {args.tasks or 'all'}")
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
