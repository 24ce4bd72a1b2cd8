"""``xil demos``: record scripted demonstrations to HDF5, or (``--measure-only``) measure the
scripted experts and write their success table.

``--measure-only --task all --episodes 100 --out results/experts`` runs each task's expert on
the demonstration seeds ``seed_start .. seed_start + episodes - 1``, writes each task's result
to ``results/experts/<task>.json`` as soon as it is measured (``--resume`` keeps those measured
with the same settings, so an interrupted run goes on where it stopped), then the
table ``results/experts.md`` and ``results/experts.json`` of every task measured there (each
row names the commit it was measured at).
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path
from typing import Any

from clients.sim.experts.perturb import Perturbation

IMAGE_SIZE = 84  # robosuite demos' camera size without --image-size (LIBERO's: 128)


def _csv(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def run(args: argparse.Namespace, command: str) -> int:
    perturb = Perturbation.parse(args.perturb) if args.perturb else None
    if args.measure_only:
        return _measure(args, command, perturb)
    return _record(args, perturb)


def _record(args: argparse.Namespace, perturb: Perturbation | None) -> int:
    from clients.sim.options import EnvOptions
    from clients.sim.pointcloud import PointCloudConfig
    from training.demos import record_demos

    image_size = args.image_size or IMAGE_SIZE
    cloud = None
    if args.pointcloud:
        cloud = PointCloudConfig(
            num_points=args.pointcloud,
            cameras=_csv(args.pointcloud_cameras) or PointCloudConfig.cameras,
            rgb=args.pointcloud_rgb,
            sampling=args.pointcloud_sampling,
            image_size=image_size,
        )
    options = EnvOptions.create(
        _csv(args.cameras), image_size=image_size, depth=args.depth, pointcloud=cloud
    )
    summary = record_demos(
        args.task,
        args.episodes,
        args.out,
        seed_start=args.seed_start,
        max_steps=args.max_steps,
        progress=not args.quiet,
        options=options,
        perturb=perturb,
    )
    print(
        f"xil demos: attempted {summary.attempted}, kept {summary.kept} successful episodes "
        f"({summary.total_steps} steps) in {summary.seconds:.1f} s -> {args.out}"
    )
    return 0 if summary.kept == args.episodes else 1


def _tasks(text: str) -> list[str]:
    from clients.sim.tasks import TASKS, task_spec

    names = list(TASKS) if text == "all" else list(_csv(text))
    for name in names:
        task_spec(name)  # a clear error for an unknown one
    return names


def _measure(args: argparse.Namespace, command: str, perturb: Perturbation | None) -> int:
    from training.demos import measure_expert
    from xil.provenance import git_commit

    commit = git_commit() or "unknown"
    out = Path(args.out)
    per_task = out.with_suffix("") if out.suffix else out
    per_task.mkdir(parents=True, exist_ok=True)
    for task in _tasks(args.task):
        path = per_task / f"{task}.json"
        settings = {
            "episodes": args.episodes,
            "seed_start": args.seed_start,
            "max_steps": args.max_steps,
            "perturb": None if perturb is None else perturb.to_dict(),
            "commit": commit,
        }
        if args.resume and path.exists() and _same_settings(json.loads(path.read_text()), settings):
            print(f"xil demos: {task}: kept {path} (same settings)")
            continue
        row = measure_expert(
            task,
            args.episodes,
            seed_start=args.seed_start,
            max_steps=args.max_steps,
            perturb=perturb,
            progress=not args.quiet,
        )
        row["settings"] = settings
        row["command"] = command
        row["date"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
        path.write_text(json.dumps(row, indent=2) + "\n")
        print(f"xil demos: {task}: {row['successes']}/{row['episodes']} -> {path}")
    write_expert_table(per_task, _measured(per_task), command)
    print(per_task.with_suffix(".md").read_text())
    return 0


def _same_settings(row: dict[str, Any], settings: dict[str, Any]) -> bool:
    """The same episodes, seeds, steps and perturbation; the commit may differ (the table
    shows each row's)."""
    old = {k: v for k, v in row.get("settings", {}).items() if k != "commit"}
    return old == {k: v for k, v in settings.items() if k != "commit"}


def _measured(per_task: Path) -> list[dict[str, Any]]:
    """Every task measured in ``per_task`` (this run's and earlier ones'), in registry order."""
    from clients.sim.tasks import TASKS

    paths = [per_task / f"{task}.json" for task in TASKS]
    return [json.loads(p.read_text()) for p in paths if p.exists()]


def write_expert_table(base: Path, rows: list[dict[str, Any]], command: str) -> None:
    """``base``.md (the table) and ``base``.json (the rows) from measured experts."""
    lines = [
        "# Scripted experts: success over consecutive demonstration seeds",
        "",
        f"Written by `{command}`.",
        "",
        "| task | expert | seeds | successes | success | 95 % Wilson | mean steps | horizon "
        "| failed seeds | commit |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = r["success_ci95"]
        failed = ", ".join(map(str, r["failed_seeds"][:10])) or "-"
        if len(r["failed_seeds"]) > 10:
            failed += ", ..."
        lines.append(
            f"| {r['task']} | {r['expert']} | {r['seeds'][0]}-{r['seeds'][1]} "
            f"| {r['successes']}/{r['episodes']} | {100 * r['success_rate']:.0f} % "
            f"| {100 * low:.0f}-{100 * high:.0f} % | {r['mean_length']:.0f} | {r['horizon']} "
            f"| {failed} | {str(r['settings']['commit'])[:12]} |"
        )
    perturbed = [r for r in rows if r.get("perturb")]
    if perturbed:
        lines += ["", f"Perturbed execution: `{json.dumps(perturbed[0]['perturb'])}`."]
    base.with_suffix(".md").write_text("\n".join(lines) + "\n")
    base.with_suffix(".json").write_text(
        json.dumps({"command": command, "rows": rows}, indent=2) + "\n"
    )
