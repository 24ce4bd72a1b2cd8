"""How far from the named object a served LIBERO policy closes its gripper, read from
``xil eval --suite ... --record DIR`` recordings (docs/recordings.md).

For each episode: the first executed action that closes the gripper (its last component
> 0), then the first frame sent after that chunk, i.e. with the gripper closed. On it, the
horizontal distance between the gripper (``robot0_eef_pos``) and the task's target (the
object its BDDL file moves, in its ``object-slots`` slot). A grasp that holds the object
keeps it within about 2 cm; a miss shows how far off the policy reached. Where the scene
holds more of the target's kind (LIBERO-Spatial's two black bowls, told apart only by the
instruction), it also says whether the gripper closed nearer the other one: the wrong bowl.
Writes a Markdown table per task (and the command) to ``--out``.

Runs in the LIBERO venv (the object layout and the targets come from the BDDL files; for a
repeated kind, the target's official init position from a LIBERO environment):

    .venv-libero/bin/python -m clients.libero.grasp_miss DIR --out results/NAME.md
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from clients import recording
from clients.libero import suite as ls


def target_slot(layout: tuple[str, ...], kind: str, slots: np.ndarray, position: Any) -> int:
    """The ``object-slots`` slot of the target, an object of ``kind``: the one slot of that
    kind, or, where the layout repeats the kind (LIBERO-Spatial's two black bowls, placed by
    where they stand), the one whose position on the first frame (``slots`` (n_slots, width))
    is nearest ``position()``, the target's official init position (called only then)."""
    candidates = [i for i, k in enumerate(layout) if k == kind]
    if not candidates:
        raise ValueError(f"the target's kind {kind!r} is none of the object kinds {layout}")
    if len(candidates) == 1:
        return candidates[0]
    where = np.asarray(position(), np.float64)[:3]
    return min(candidates, key=lambda i: float(np.linalg.norm(slots[i, :3] - where)))


@cache
def _target(suite: str, task: int) -> str:
    """The task's target instance, e.g. akita_black_bowl_1: what its expert picks (the BDDL
    file's object of interest that is not the destination)."""
    from clients.libero.expert import expert_for

    return expert_for(suite, ls.task(suite, task)).target


@cache
def _env(suite: str, task: int) -> tuple[Any, np.ndarray]:
    """The task's LIBERO environment (no cameras) and its official init states, read once."""
    spec = ls.task(suite, task)
    return ls.make_env(spec, (), (), ls.HORIZONS[suite]), spec.init_states()


def _init_position(suite: str, task: int, init_state: int) -> np.ndarray:
    """The target's position in official init state ``init_state`` (the scene as set, before
    the evaluation's settle steps: the objects rest there already)."""
    env, states = _env(suite, task)
    env.reset()
    obs = env.set_init_state(states[init_state])
    return np.asarray(obs[_target(suite, task) + "_pos"])


@cache
def _task_indices(suite: str) -> dict[str, int]:
    """Each task's instruction -> its index in ``suite``."""
    return {ls.task(suite, i).instruction: i for i in range(ls.num_tasks(suite))}


# A target whose height rose more than this above its first frame's was lifted (the bowls
# and bottles are carried about 0.3 m up; a nudge or a tilt moves them a few centimetres).
LIFTED_M = 0.05


@dataclass(frozen=True)
class Outcome:
    """One recording's outcome: its task and success, the horizontal miss (cm) when the
    gripper first closed and whether it was nearer another object of the target's kind then
    (both None if it never closed), whether the target was ever lifted and whether it was
    still up on the last frame (carried when the horizon ran out)."""

    task: int
    success: bool
    miss_cm: float | None
    other: bool | None
    lifted: bool
    held_at_end: bool


def outcome(path: Path, suite: str) -> Outcome:
    rec = recording.read(path)
    if rec.footer is None:
        raise ValueError(f"{path}: no footer, the episode did not finish")
    layout = ls.object_layout(suite)
    task = _task_indices(suite)[rec.header["session"]["instruction"]]
    kind = ls.category(_target(suite, task))
    init_state = rec.header["episode"].get("init_state")
    frames = [f.observations[ls.OBJECT_SLOTS].reshape(len(layout), -1) for f in rec.frames]
    slot = target_slot(layout, kind, frames[0], lambda: _init_position(suite, task, init_state))
    rise = np.array([f[slot, 2] for f in frames]) - frames[0][slot, 2]
    success, lifted, held = bool(rec.footer["success"]), rise.max() > LIFTED_M, rise[-1] > LIFTED_M
    closed = [i for i, f in enumerate(rec.frames) if (f.executed[:, -1] > 0).any()]
    if not closed or closed[0] + 1 >= len(rec.frames):
        return Outcome(task, success, None, None, bool(lifted), bool(held))
    after = closed[0] + 1
    eef = rec.frames[after].observations[ls.EEF_POS][:2]
    gaps = {
        i: float(np.linalg.norm(frames[after][i, :2] - eef))
        for i, k in enumerate(layout)
        if k == kind
    }
    other = min(gaps, key=gaps.__getitem__) != slot
    return Outcome(task, success, 100 * gaps[slot], other, bool(lifted), bool(held))


def table(rows: list[Outcome]) -> list[str]:
    lines = [
        "| task | episodes | successes | median miss, successes (cm) | median miss, failures "
        "(cm) | failures missing by > 2 cm | failures nearer another of its kind | failures "
        "that lifted it | of those, still up at the end | never closed |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def median(values: list[float]) -> str:
        return f"{np.median(values):.1f}" if values else "-"

    for task in sorted({r.task for r in rows}):
        mine = [r for r in rows if r.task == task]
        bad = [r for r in mine if not r.success]
        good_miss = [r.miss_cm for r in mine if r.success and r.miss_cm is not None]
        bad_miss = [r.miss_cm for r in bad if r.miss_cm is not None]
        lifted = [r for r in bad if r.lifted]
        n = len(bad)
        lines.append(
            f"| {task} | {len(mine)} | {len(mine) - n} | {median(good_miss)} "
            f"| {median(bad_miss)} | {sum(m > 2 for m in bad_miss)}/{n} "
            f"| {sum(bool(r.other) for r in bad)}/{n} | {len(lifted)}/{n} "
            f"| {sum(r.held_at_end for r in lifted)}/{len(lifted)} "
            f"| {sum(r.miss_cm is None for r in mine)} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", type=Path, help="an xil eval --record directory")
    parser.add_argument(
        "--suite", default="libero_object", choices=["libero_object", "libero_spatial"]
    )
    parser.add_argument("--out", type=Path, required=True, help="the Markdown table")
    args = parser.parse_args(argv)
    files = sorted(args.recordings.glob("*" + recording.SUFFIX))
    if not files:
        raise SystemExit(f"{args.recordings}: no {recording.SUFFIX} files")
    rows = [outcome(f, args.suite) for f in files]
    command = " ".join(["python -m clients.libero.grasp_miss", *(argv or sys.argv[1:])])
    text = [
        f"# Where the gripper closes: {len(files)} recorded {args.suite} episodes",
        "",
        f"Written by `{command}` (run in .venv-libero). A miss is the horizontal distance",
        "between the gripper and the task's target on the first frame after the gripper first",
        "closes; nearer another of its kind: the gripper was nearer another object of the",
        "target's kind then (a wrong pick); lifted: the target rose more than",
        f"{LIFTED_M * 100:.0f} cm above its start; still up at the end: it was carried when the",
        "horizon ran out.",
        "",
        *table(rows),
    ]
    args.out.write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
