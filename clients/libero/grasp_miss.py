"""How far from the named object a served LIBERO policy closes its gripper, read from
``xil eval --suite ... --record DIR`` recordings (docs/recordings.md).

For each episode: the first executed action that closes the gripper (its last component
> 0), then the first frame sent after that chunk, i.e. with the gripper closed. On it, the
horizontal distance between the gripper (``robot0_eef_pos``) and the object the instruction
names (its ``object-slots`` slot). A grasp that holds the object keeps it within about 2 cm;
a miss shows how far off the policy reached. Writes a Markdown table per task (and the
command) to ``--out``.

Runs in the LIBERO venv (the suite's object layout reads its BDDL files):

    .venv-libero/bin/python -m clients.libero.grasp_miss DIR --out results/NAME.md
"""

from __future__ import annotations

import argparse
import re
import sys
from functools import cache
from pathlib import Path

import numpy as np

from clients import recording
from clients.libero import suite as ls


def target_kind(instruction: str, layout: tuple[str, ...]) -> str:
    """The object kind to pick: ``pick up the bbq sauce and place it in the basket`` ->
    bbq_sauce (LIBERO-Object's instructions; a spatial one names a bowl by where it stands)."""
    match = re.fullmatch(r"pick up the (.+) and place it in the basket", instruction)
    kind = match[1].replace(" ", "_") if match else None
    if kind not in layout:
        raise ValueError(f"{instruction!r} names none of the object kinds {layout}")
    return kind


@cache
def _task_indices(suite: str) -> dict[str, int]:
    """Each task's instruction -> its index in ``suite``."""
    return {ls.task(suite, i).instruction: i for i in range(ls.num_tasks(suite))}


def miss_cm(path: Path, suite: str) -> tuple[int, bool, float | None]:
    """(task, success, horizontal miss in cm, None if the gripper never closed) of one file."""
    rec = recording.read(path)
    if rec.footer is None:
        raise ValueError(f"{path}: no footer, the episode did not finish")
    success = bool(rec.footer["success"])
    layout = ls.object_layout(suite)
    instruction = rec.header["session"]["instruction"]
    slot = layout.index(target_kind(instruction, layout))
    task = _task_indices(suite)[instruction]
    closed = [i for i, f in enumerate(rec.frames) if (f.executed[:, -1] > 0).any()]
    if not closed or closed[0] + 1 >= len(rec.frames):
        return task, success, None
    obs = rec.frames[closed[0] + 1].observations
    slots = obs[ls.OBJECT_SLOTS].reshape(len(layout), -1)
    gap = slots[slot, :2] - obs[ls.EEF_POS][:2]
    return task, success, 100 * float(np.linalg.norm(gap))


def table(rows: list[tuple[int, bool, float | None]]) -> list[str]:
    lines = [
        "| task | episodes | successes | median miss, successes (cm) | median miss, failures "
        "(cm) | failures missing by > 2 cm | never closed |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def median(values: list[float]) -> str:
        return f"{np.median(values):.1f}" if values else "-"

    for task in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == task]
        good = [m for _, s, m in mine if s and m is not None]
        bad = [m for _, s, m in mine if not s and m is not None]
        failures = sum(1 for _, s, _ in mine if not s)
        lines.append(
            f"| {task} | {len(mine)} | {len(mine) - failures} | {median(good)} | {median(bad)} "
            f"| {sum(m > 2 for m in bad)}/{failures} | {sum(m is None for _, _, m in mine)} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recordings", type=Path, help="an xil eval --record directory")
    parser.add_argument("--suite", default="libero_object", choices=["libero_object"])
    parser.add_argument("--out", type=Path, required=True, help="the Markdown table")
    args = parser.parse_args(argv)
    files = sorted(args.recordings.glob("*" + recording.SUFFIX))
    if not files:
        raise SystemExit(f"{args.recordings}: no {recording.SUFFIX} files")
    rows = [miss_cm(f, args.suite) for f in files]
    command = " ".join(["python -m clients.libero.grasp_miss", *(argv or sys.argv[1:])])
    text = [
        f"# Where the gripper closes: {len(files)} recorded {args.suite} episodes",
        "",
        f"Written by `{command}` (run in .venv-libero). A miss is the horizontal distance",
        "between the gripper and the named object on the first frame after the gripper first",
        "closes.",
        "",
        *table(rows),
    ]
    args.out.write_text("\n".join(text) + "\n")
    print("\n".join(text))


if __name__ == "__main__":
    main()
