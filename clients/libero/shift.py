"""Layouts the official init states never produce (``xil eval --suite S --layout-shift K``).

A shifted episode starts from the official init state it names and moves the task's movable
objects that stand on the table (the BDDL ``(:init (On obj <workspace>_<region>))`` facts
whose region lies on the table or floor). An object standing on one of them (a bowl on the
cookie box) moves with it by the same step; objects in a drawer, on the cabinet or the stove
keep their place.

- ``permute[:SEED]``: those objects exchange their positions (a derangement: none keeps its
  own); each keeps its own height above the table and its own orientation, so it stays upright.
- ``jitter:R[:SEED]``: each is moved by a uniform draw in a disc of radius R metres, inside
  the box that the BDDL regions on the table span.

The draw of task t, init state j, try k comes from ``numpy.random.default_rng((SEED,
crc32(suite), t, j, k))``: a shifted evaluation is the same layout by seed, on any machine.

A layout is kept only if it is physically valid: right after placing, no two bodies (objects,
fixtures, robot) interpenetrate deeper than they do in the official state by more than
``PENETRATION`` (LIBERO's object meshes rest up to centimetres into the floor there); then the world runs
``SETTLE_STEPS`` MuJoCo steps with the arm held at its pose, after which no moved object has
slid or sunk by more than ``DRIFT`` nor tilted by more than ``TILT``, none has fallen off the
table, and still no contact penetrates. A refused draw is followed by the next try, up to
``TRIES``; a task and init state with no valid draw in ``TRIES`` raises ``LayoutRefused``.
The settled state (velocities zeroed, time as the official state's) replaces the official
init state; the evaluation then runs exactly as on an official one.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

KINDS = ("permute", "jitter")
TRIES = 50
PENETRATION = 0.005  # m: resting contacts in the official states reach about -1 mm
SETTLE_STEPS = 300  # MuJoCo steps of 2 ms: 0.6 s of simulated time
DRIFT = 0.02  # m an object may move while settling
TILT = 0.35  # rad it may tilt while settling
FALL = 0.05  # m below its placed height: it fell off the table (or into something)


class LayoutRefused(RuntimeError):
    """No physically valid layout in ``TRIES`` draws."""


@dataclass(frozen=True)
class LayoutShift:
    kind: str
    seed: int = 0
    radius: float = 0.0  # jitter's R, metres

    @classmethod
    def parse(cls, text: str) -> LayoutShift:
        """``permute``, ``permute:7``, ``jitter:0.1``, ``jitter:0.1:7``."""
        parts = text.strip().split(":")
        kind = parts[0]
        if kind not in KINDS:
            raise ValueError(
                f"--layout-shift {text!r}: unknown kind {kind!r}; use permute[:SEED] or "
                "jitter:R[:SEED] (R in metres)"
            )
        if kind == "jitter":
            if len(parts) not in (2, 3):
                raise ValueError(f"--layout-shift {text!r}: jitter needs a radius, jitter:R[:SEED]")
            try:
                radius = float(parts[1])
            except ValueError:
                raise ValueError(
                    f"--layout-shift {text!r}: radius {parts[1]!r} is no number"
                ) from None
            if not 0.0 < radius <= 0.3:
                raise ValueError(f"--layout-shift {text!r}: radius must lie in (0, 0.3] m")
            seed_part = parts[2:]
        else:
            if len(parts) > 2:
                raise ValueError(
                    f"--layout-shift {text!r}: permute takes only a seed, permute[:SEED]"
                )
            radius, seed_part = 0.0, parts[1:]
        if seed_part and not re.fullmatch(r"\d+", seed_part[0]):
            raise ValueError(f"--layout-shift {text!r}: seed {seed_part[0]!r} is no integer >= 0")
        return cls(kind, int(seed_part[0]) if seed_part else 0, radius)

    @property
    def spec(self) -> str:
        return (
            f"jitter:{self.radius:g}:{self.seed}"
            if self.kind == "jitter"
            else f"permute:{self.seed}"
        )

    def rng(self, suite: str, task: int, init_state: int, attempt: int) -> np.random.Generator:
        return np.random.default_rng(
            (self.seed, zlib.crc32(suite.encode()), task, init_state, attempt)
        )

    def draw(self, rng: np.random.Generator, xy: np.ndarray, bounds: np.ndarray) -> np.ndarray:
        """(n, 2) new positions of the ``xy`` (n, 2) objects; ``bounds`` [[xmin, ymin], [xmax,
        ymax]] (jitter's box). Pure numpy: the physics checks come after."""
        n = len(xy)
        if self.kind == "permute":
            return xy[derangement(rng, n)]
        out = np.empty_like(xy)
        for i in range(n):
            for _ in range(1000):  # the disc always overlaps the box: its centre is inside
                r, a = self.radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
                p = xy[i] + r * np.array([np.cos(a), np.sin(a)])
                if np.all(p >= bounds[0]) and np.all(p <= bounds[1]):
                    break
            else:
                p = np.clip(xy[i], bounds[0], bounds[1])
            out[i] = p
        return out


def derangement(rng: np.random.Generator, n: int) -> np.ndarray:
    """A uniformly drawn permutation of range(n) with no fixed point (n >= 2)."""
    if n < 2:
        raise ValueError(f"permute needs two objects on the table to exchange; this task has {n}")
    while True:
        order = rng.permutation(n)
        if np.all(order != np.arange(n)):
            return order


def _on(problem: Mapping[str, Any]) -> dict[str, str]:
    """{object: what it stands on} from the BDDL's ``(:init (On A B))`` facts."""
    facts = [tuple(f) for f in problem["initial_state"] if len(f) == 3 and f[0].lower() == "on"]
    return {f[1]: f[2] for f in facts}


def movable_on_table(problem: Mapping[str, Any], workspace: str) -> list[str]:
    """The objects a shift moves, in BDDL order (``problem``: LIBERO's robosuite_parse_problem):
    those standing on one of the table's regions."""
    objects = [o for names in problem["objects"].values() for o in names]
    placed = _on(problem)
    return [o for o in objects if placed.get(o, "").startswith(workspace + "_")]


def riders(problem: Mapping[str, Any], names: Sequence[str]) -> dict[str, list[str]]:
    """{name: the objects standing on it, directly or on one another}: they move with it."""
    placed = _on(problem)
    out: dict[str, list[str]] = {}
    for name in names:
        found, frontier = [], [name]
        while frontier:
            below = frontier.pop()
            above = [o for o, support in placed.items() if support == below and o not in found]
            found += above
            frontier += above
        out[name] = found
    return out


def table_bounds(problem: Mapping[str, Any], workspace: str, offset: Sequence[float]) -> np.ndarray:
    """[[xmin, ymin], [xmax, ymax]], world frame: the box the BDDL's regions on the table
    (target ``workspace``) span, each range (x0, y0, x1, y1) relative to the workspace's
    ``offset``."""
    ranges = [
        r
        for region in problem["regions"].values()
        if region.get("target") == workspace
        for r in region.get("ranges", [])
    ]
    if not ranges:
        raise ValueError(f"the BDDL file has no region on {workspace!r}")
    box = np.asarray(ranges, dtype=np.float64)
    low = np.array([box[:, 0].min(), box[:, 1].min()]) + np.asarray(offset[:2])
    high = np.array([box[:, 2].max(), box[:, 3].max()]) + np.asarray(offset[:2])
    return np.stack([low, high])


@dataclass
class Layouts:
    """Shifted init states for one task's environment (``control``: LIBERO's ControlEnv),
    computed once per init state."""

    control: Any
    suite: str
    task: Any  # clients.libero.suite.Task
    shift: LayoutShift
    cache: dict[int, tuple[np.ndarray, dict[str, Any]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from libero.libero.envs.bddl_utils import robosuite_parse_problem

        raw = self.control.env
        problem = robosuite_parse_problem(str(self.task.bddl))
        self.workspace = raw.workspace_name
        self.names = movable_on_table(problem, self.workspace)
        self.riders = riders(problem, self.names)
        self.bounds = table_bounds(problem, self.workspace, raw.workspace_offset)

    def state(self, init_state: int, official: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """The shifted state of ``init_state`` and what it took (tries, refusals, moves)."""
        if init_state not in self.cache:
            self.cache[init_state] = self._search(init_state, official)
        return self.cache[init_state]

    def _search(self, init_state: int, official: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        refusals: list[str] = []
        # The official states are not at rest (objects start centimetres above the table and
        # drop, some slide): the shift starts from the settled state, so that what moves
        # while the shifted layout settles is the shift's doing.
        base = settle(self.control, official)
        xy = place(self.control, base, self.names, None, self.riders)[:, :2]
        for attempt in range(TRIES):
            rng = self.shift.rng(self.suite, self.task.index, init_state, attempt)
            target = self.shift.draw(rng, xy, self.bounds)
            state, reason = try_layout(self.control, base, self.names, target, self.riders)
            if reason is None:
                moved = np.linalg.norm(target - xy, axis=1)
                return state, {
                    "tries": attempt + 1,
                    "refused": refusals,
                    "objects": self.names,
                    "moved_m": [round(float(m), 4) for m in moved],
                }
            refusals.append(reason)
        raise LayoutRefused(
            f"{self.suite} task {self.task.index} init state {init_state}: no valid "
            f"{self.shift.spec} layout in {TRIES} tries; the first refusals: {refusals[:3]}"
        )


def _joint(raw: Any, name: str) -> str:
    return str(raw.objects_dict[name].joints[0])


def place(
    control: Any,
    official: np.ndarray,
    names: Sequence[str],
    target: np.ndarray | None,
    carried: Mapping[str, Sequence[str]] | None = None,
) -> np.ndarray:
    """Set ``official`` and move each of ``names`` to its ``target`` (n, 2) xy, keeping its
    height and orientation, and what it ``carried`` by the same step; (n, 3) positions before
    the move."""
    raw = control.env
    sim = raw.sim
    _set(sim, official)
    before = np.array([sim.data.get_joint_qpos(_joint(raw, n))[:3] for n in names])
    if target is not None:
        for name, p0, xy in zip(names, before, target, strict=True):
            for moved in (name, *(carried or {}).get(name, ())):
                qpos = np.array(sim.data.get_joint_qpos(_joint(raw, moved)))
                qpos[:2] = xy if moved == name else qpos[:2] + xy - p0[:2]
                sim.data.set_joint_qpos(_joint(raw, moved), qpos)
                sim.data.set_joint_qvel(_joint(raw, moved), np.zeros(6))
        sim.forward()
    return before


def contact_depths(control: Any, names: Sequence[str]) -> dict[tuple[str, str], float]:
    """The deepest penetration (m, >= 0) per pair of bodies in contact, one of them in
    ``names``; bodies by their root's name (an object, a fixture, the robot, the floor)."""
    raw = control.env
    model, data = raw.sim.model, raw.sim.data
    roots = {int(model.body_name2id(raw.objects_dict[n].root_body)): n for n in names}
    out: dict[tuple[str, str], float] = {}
    for i in range(data.ncon):
        c = data.contact[i]
        a = int(model.body_rootid[model.geom_bodyid[c.geom1]])
        b = int(model.body_rootid[model.geom_bodyid[c.geom2]])
        if a != b and (a in roots or b in roots):
            first, second = sorted(str(roots.get(r) or model.body_id2name(r)) for r in (a, b))
            out[first, second] = max(out.get((first, second), 0.0), -float(c.dist))
    return out


def penetrations(
    control: Any,
    names: Sequence[str],
    baseline: Mapping[tuple[str, str], float],
    tolerance: float = PENETRATION,
) -> list[str]:
    """Pairs that penetrate deeper than in ``baseline`` (the official state: LIBERO's own
    meshes rest up to centimetres into the floor) by more than ``tolerance``."""
    return [
        f"{a} in {b} by {1000 * depth:.1f} mm"
        for (a, b), depth in contact_depths(control, names).items()
        if depth > baseline.get((a, b), 0.0) + tolerance
    ]


def _tilt(q0: np.ndarray, q1: np.ndarray) -> float:
    """Angle (rad) between two unit quaternions (MuJoCo's wxyz or xyzw alike)."""
    return float(2 * np.arccos(min(1.0, abs(float(np.dot(q0, q1))))))


def try_layout(
    control: Any,
    official: np.ndarray,
    names: Sequence[str],
    target: np.ndarray,
    carried: Mapping[str, Sequence[str]] | None = None,
) -> tuple[np.ndarray, str | None]:
    """Place ``names`` at ``target`` (and what they ``carried`` with them) on top of
    ``official``, check and settle; the settled state and None, or the official state and
    why the layout is refused."""
    raw = control.env
    sim = raw.sim
    names = [*names, *(o for n in names for o in (carried or {}).get(n, ()))]
    place(control, official, names, None)
    baseline = contact_depths(control, names)
    place(control, official, names[: len(target)], target, carried)
    deep = penetrations(control, names, baseline)
    if deep:
        return official, "interpenetration after placing: " + "; ".join(deep[:3])
    joints = [_joint(raw, n) for n in names]
    placed = np.array([sim.data.get_joint_qpos(j) for j in joints])
    _run_still(control)
    settled = np.array([sim.data.get_joint_qpos(j) for j in joints])
    for name, p0, p1 in zip(names, placed, settled, strict=True):
        drift = float(np.linalg.norm(p1[:3] - p0[:3]))
        if p1[2] < p0[2] - FALL:
            return official, f"{name} fell {100 * (p0[2] - p1[2]):.1f} cm while settling"
        if drift > DRIFT:
            return official, f"{name} moved {100 * drift:.1f} cm while settling"
        if _tilt(p0[3:], p1[3:]) > TILT:
            return official, f"{name} tilted {_tilt(p0[3:], p1[3:]):.2f} rad while settling"
    deep = penetrations(control, names, baseline)
    if deep:
        return official, "interpenetration after settling: " + "; ".join(deep[:3])
    return _rest_state(control, official), None


def _run_still(control: Any) -> None:
    """SETTLE_STEPS MuJoCo steps with the arm and gripper held at their pose (without its
    controller the arm would sag)."""
    raw = control.env
    sim, robot = raw.sim, raw.robots[0]
    arm_q = [*robot._ref_joint_pos_indexes, *robot._ref_gripper_joint_pos_indexes]
    arm_v = [*robot._ref_joint_vel_indexes, *robot._ref_gripper_joint_vel_indexes]
    hold = sim.data.qpos[arm_q].copy()
    for _ in range(SETTLE_STEPS):
        sim.step()
        sim.data.qpos[arm_q] = hold
        sim.data.qvel[arm_v] = 0.0
    sim.forward()


def _rest_state(control: Any, like: np.ndarray) -> np.ndarray:
    """The simulation's flattened state with every velocity zeroed, at ``like``'s time."""
    sim = control.env.sim
    sim.data.qvel[:] = 0.0
    sim.forward()
    state = np.array(sim.get_state().flatten())
    state[0] = like[0]
    return state


def _set(sim: Any, state: np.ndarray) -> None:
    """``state`` and nothing else: a flattened state omits the solver's warm start and the
    last controls, which would make the same state settle differently after another episode."""
    sim.set_state_from_flattened(state)
    for name in ("qacc_warmstart", "ctrl", "qfrc_applied", "xfrc_applied"):
        getattr(sim.data, name)[:] = 0.0
    sim.forward()


def settle(control: Any, state: np.ndarray) -> np.ndarray:
    """``state`` after SETTLE_STEPS with the arm held still, at rest."""
    _set(control.env.sim, state)
    _run_still(control)
    return _rest_state(control, state)


def object_xy(control: Any, state: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(n, 2) positions of ``names`` in ``state``."""
    return place(control, state, names, None)[:, :2]


def expert_check(suite: str, tasks: str, init_states: str, shift: str) -> dict[str, Any]:
    """The scripted expert (clients.libero.expert) on the shifted layouts of ``tasks`` x
    ``init_states``: does the task stay solvable? State only, no rendering."""
    import time

    from clients.libero.evaluate import LiberoSim, Observations, SuiteConfig, per_task
    from clients.libero.expert import EXPERT_VERSION, expert_for, rollout, soft_reset
    from clients.libero.suite import HORIZONS
    from xil.provenance import git_commit

    spec = LayoutShift.parse(shift).spec
    cfg = SuiteConfig(suite=suite, tasks=tasks, init_states=init_states, layout_shift=spec)
    start = time.perf_counter()
    chosen = cfg.task_list()
    sim = LiberoSim(suite, Observations((), (), ()), HORIZONS[suite], layout_shift=spec)
    results: list[dict[str, Any]] = []
    for task in chosen:
        env = sim.make(str(task.index))
        soft_reset(env.env)
        expert = expert_for(suite, task)
        try:
            for episode in cfg.episode_list([task]):
                result = rollout(sim, env, episode, expert)
                assert episode.init_state is not None and env.layouts is not None
                layout = env.layouts.state(episode.init_state, env.states[episode.init_state])[1]
                results.append(
                    {k: v for k, v in result.items() if k != "latencies_ms"} | {"layout": layout}
                )
                print(
                    f"task {task.index} init state {episode.init_state}: "
                    f"{'success' if result['success'] else 'failure'} ({result['length']} "
                    f"steps, layout after {layout['tries']} tries)",
                    flush=True,
                )
        finally:
            sim.close(env)
    rows = per_task(chosen, [r | {"latencies_ms": []} for r in results])
    return {
        "suite": suite,
        "expert": f"PickPlaceExpert version {EXPERT_VERSION}",
        "layout_shift": spec,
        "tasks": tasks,
        "init_states": init_states,
        "episodes": len(results),
        "successes": sum(r["success"] for r in results),
        "success_rate": float(np.mean([r["success"] for r in results])),
        "suite_average": float(np.mean([r["success_rate"] for r in rows])),
        "layout_tries": {
            "mean": float(np.mean([r["layout"]["tries"] for r in results])),
            "max": int(max(r["layout"]["tries"] for r in results)),
        },
        "per_task": [{k: v for k, v in r.items() if k != "latency_ms"} for r in rows],
        "git_commit": git_commit(),
        "seconds": time.perf_counter() - start,
        "per_episode": results,
    }


def main(argv: list[str] | None = None) -> int:
    import argparse
    import json
    from pathlib import Path

    p = argparse.ArgumentParser(
        prog="python -m clients.libero.shift",
        description="the scripted expert on shifted LIBERO layouts (run in .venv-libero)",
    )
    p.add_argument("--suite", required=True)
    p.add_argument("--layout-shift", required=True, metavar="KIND[:SEED]")
    p.add_argument("--tasks", default="")
    p.add_argument("--init-states", default="")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    report = expert_check(args.suite, args.tasks, args.init_states, args.layout_shift)
    report["command"] = "python -m clients.libero.shift " + " ".join(
        argv if argv is not None else __import__("sys").argv[1:]
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"expert on {report['layout_shift']}: {report['successes']}/{report['episodes']} "
        f"({100 * report['success_rate']:.1f} %) -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
