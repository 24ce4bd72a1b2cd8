"""Scripted expert for LIBERO-Object: pick the named object up, place it in the basket.

It acts on the simulator's privileged state: the end effector's position and the poses of
the task's target object and the basket (``<object>_pos``). The target is the first object
of interest in the task's BDDL file, e.g. ``alphabet_soup_1``. Phases: hover above the
object, descend, close, lift to a safe height, carry above the basket, lower, open. The
actions are OSC_POSE deltas (``clients.sim.expert``'s conventions: +-1 = +-0.05 m, gripper -1
open, +1 closed) and keep the gripper's orientation.

``python -m clients.libero.expert --tasks 0-9 --init-states 0-49 --out results/libero_object_expert``
measures it over the official init states and writes ``.json`` and ``.md`` (the table).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping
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
    """The object's collision geometry in the world: its top and bottom heights and the
    horizontal direction (unit xy) of its narrowest width, or None for a round footprint."""

    top: float
    bottom: float
    narrow: np.ndarray | None


def footprint(env: Any, name: str) -> Footprint:
    """From the corners of the collision geoms' bounding boxes of ``name``'s body subtree
    (privileged simulator state, as the expert's object poses are)."""
    model, data = env.sim.model, env.sim.data
    root = model.body_name2id(env.objects_dict[name].root_body)
    corners = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while body not in (0, root):
            body = model.body_parentid[body]
        if body != root or (model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0):
            continue
        centre, half = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        rot = data.geom_xmat[g].reshape(3, 3)
        corners.append(data.geom_xpos[g] + (centre + signs * half) @ rot.T)
    pts = np.concatenate(corners)
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    _, axes = np.linalg.eigh(np.cov(xy.T))  # ascending: axes[:, 0] is the narrow direction
    widths = np.ptp(xy @ axes, axis=0)
    narrow = axes[:, 0] if widths[1] > 1.2 * widths[0] else None
    return Footprint(float(pts[:, 2].max()), float(pts[:, 2].min()), narrow)


def finger_yaw(quat_xyzw: np.ndarray) -> float:
    """Heading of the direction the Panda's fingers close along: the gripper's y axis, the
    second column of its rotation matrix, projected on the horizontal plane."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return float(np.arctan2(1.0 - 2.0 * (x * x + z * z), 2.0 * (x * y - z * w)))


def wrap_half(angle: float) -> float:
    """Wrap to [-pi/2, pi/2): closing along d or -d is the same grasp."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


class BasketExpert:
    """``act`` maps a LIBERO observation (and the object's footprint) to an action;
    ``target`` is the object to move."""

    def __init__(
        self,
        target: str,
        basket: str = "basket_1",
        *,
        hover: float = 0.10,
        grasp_depth: float = 0.03,
        carry_z: float = 0.30,
        drop_above: float = 0.12,
        grasp_steps: int = 15,
        gain: float = 12.0,
        yaw_gain: float = 3.0,
        floor_clearance: float = 0.012,
        descend_steps: int = 40,
    ) -> None:
        self.target, self.basket = target, basket
        self.hover = hover  # height above the object before descending
        self.grasp_depth = grasp_depth  # grip site below the object's top at the grasp
        self.carry_z = carry_z  # absolute height while carrying
        self.drop_above = drop_above  # grip height above the basket's origin when opening
        self.grasp_steps = grasp_steps  # control steps the fingers need to close
        self.gain = gain  # action units per metre of position error
        self.yaw_gain = yaw_gain  # action units per radian of yaw error
        self.floor_clearance = floor_clearance  # grip site above the object's bottom, at least
        self.descend_steps = descend_steps  # then close wherever the fingers are
        self.reset()

    def reset(self) -> None:
        self.phase = Phase.HOVER
        self.count = 0

    def act(self, obs: Mapping[str, np.ndarray], shape: Footprint) -> np.ndarray:
        """``shape``: the target's footprint now (``footprint(env, target)``)."""
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        obj = np.asarray(obs[f"{self.target}_pos"], dtype=np.float64)
        basket = np.asarray(obs[f"{self.basket}_pos"], dtype=np.float64)
        # Grip a tall object grasp_depth below its top, a flat one at half its height, but
        # never so low that the fingertips would press on the floor.
        height = max(
            shape.top - self.grasp_depth,
            (shape.top + shape.bottom) / 2,
            shape.bottom + self.floor_clearance,
        )
        grip = np.array([obj[0], obj[1], height])
        yaw_err = 0.0
        if shape.narrow is not None and self.phase.value <= Phase.DESCEND.value:
            wanted = float(np.arctan2(shape.narrow[1], shape.narrow[0]))
            yaw_err = wrap_half(wanted - finger_yaw(obs["robot0_eef_quat"]))
        goal, gripper = self._goal(eef, grip, basket, yaw_err)
        action = np.zeros(7)
        if goal is not None:
            action[:3] = self.gain * (goal - eef)
        action[5] = self.yaw_gain * yaw_err
        action[6] = gripper
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _goal(
        self, eef: np.ndarray, grip: np.ndarray, basket: np.ndarray, yaw_err: float
    ) -> tuple[np.ndarray | None, float]:
        """The phase's target position and gripper command, advancing the phase first."""
        up = np.array([0.0, 0.0, 1.0])
        targets = {
            Phase.HOVER: (grip + self.hover * up, OPEN),
            Phase.DESCEND: (grip, OPEN),
            Phase.GRASP: (None, CLOSE),
            Phase.LIFT: (np.array([eef[0], eef[1], self.carry_z]), CLOSE),
            Phase.CARRY: (np.array([basket[0], basket[1], self.carry_z]), CLOSE),
            Phase.LOWER: (basket + self.drop_above * up, CLOSE),
            Phase.RELEASE: (None, OPEN),
        }
        goal, _ = targets[self.phase]
        tolerance = 0.008 if self.phase is Phase.DESCEND else 0.015
        reached = goal is not None and float(np.linalg.norm(goal - eef)) < tolerance
        if self.phase in (Phase.HOVER, Phase.DESCEND):
            reached = reached and abs(yaw_err) < 0.05
        if self.phase is Phase.DESCEND:
            self.count += 1
            reached = reached or self.count >= self.descend_steps
        if self.phase in (Phase.GRASP, Phase.RELEASE):
            self.count += 1
            reached = self.count >= self.grasp_steps
        if reached and self.phase is not Phase.RELEASE:
            self.phase, self.count = Phase(self.phase.value + 1), 0
        return targets[self.phase]


def _target(task: Any) -> str:
    """The task's object to pick: the first object of interest that is not the basket."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    interest = robosuite_parse_problem(str(task.bddl))["obj_of_interest"]
    return next(name for name in interest if not name.startswith("basket"))


def rollout(sim: Any, env: Any, episode: Any, expert: BasketExpert) -> dict[str, Any]:
    obs = sim.reset(env, episode)
    expert.reset()
    for step in range(episode.horizon):
        action = expert.act(obs, footprint(env.env.env, expert.target))
        obs = sim.step(env, action.astype(np.float64))
        if sim.success(env):
            return {**episode.label(), "success": True, "length": step + 1, "latencies_ms": []}
    return {**episode.label(), "success": False, "length": episode.horizon, "latencies_ms": []}


def measure(suite: str, tasks: str, init_states: str) -> dict[str, Any]:
    """The expert on the official init states of ``tasks`` (state only, no rendering)."""
    from clients.libero.evaluate import LiberoSim, Observations, SuiteConfig, per_task
    from clients.libero.suite import HORIZONS
    from clients.sim.runner import summarize

    start = time.perf_counter()
    cfg = SuiteConfig(suite=suite, tasks=tasks, init_states=init_states)
    chosen = cfg.task_list()
    sim = LiberoSim(suite, Observations((), (), ()), HORIZONS[suite])
    results = []
    for task in chosen:
        expert = BasketExpert(_target(task))
        env = sim.make(str(task.index))
        try:
            for episode in cfg.episode_list([task]):
                results.append(rollout(sim, env, episode, expert))
                print(
                    f"task {task.index} init state {episode.init_state}: "
                    f"{'success' if results[-1]['success'] else 'failure'} "
                    f"({results[-1]['length']} steps)",
                    flush=True,
                )
        finally:
            sim.close(env)
    rows = per_task(chosen, results)
    return {
        **summarize(results),
        "suite": suite,
        "horizon": HORIZONS[suite],
        "suite_average": float(np.mean([r["success_rate"] for r in rows])),
        "per_task": [
            {k: v for k, v in r.items() if k not in ("latency_ms", "requests")} for r in rows
        ],
        "expert": "BasketExpert",
        "seconds": time.perf_counter() - start,
        "per_episode": [{k: v for k, v in e.items() if k != "latencies_ms"} for e in results],
    }


def table(report: dict[str, Any]) -> str:
    from clients.libero.evaluate import task_table

    lines = [
        f"# Scripted expert on {report['suite']}: official init states",
        "",
        f"`{report['command']}` (commit {report['git_commit']}); horizon {report['horizon']} "
        "steps, LIBERO's success check.",
        "",
        *task_table(report, latency=False, average="**average over tasks**"),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    import sys

    from xil_cli.record import git_commit

    parser = argparse.ArgumentParser(prog="python -m clients.libero.expert", description=__doc__)
    parser.add_argument("--suite", default="libero_object", choices=["libero_object"])
    parser.add_argument("--tasks", default="")
    parser.add_argument("--init-states", default="")
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    report = measure(args.suite, args.tasks, args.init_states)
    report["command"] = " ".join(["python -m clients.libero.expert", *(argv or sys.argv[1:])])
    report["git_commit"] = git_commit()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(table(report))
    print(table(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
