"""``xil steps-study``: success and latency against the number of denoising steps, the
paper's steps study, for several models served by ``xil serve`` with the default settings.

Each cell (model, step count) is one ``xil eval --denoising-steps N`` run of the same seeds,
stored in ``OUT/cells/<label>_<N>.json`` (the report without its per-request lists). A rerun
skips finished cells, so an interrupted study continues where it stopped. Then OUT.md (the
table), OUT.json and OUT_success.png / OUT_latency.png are written.

    xil steps-study --model beso=runs/a/model --model rf=runs/b/model --task PickPlaceCan \\
        --steps 1,4,8,12,16 --episodes 50 --out results/steps_can
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

STEPS = (1, 4, 8, 12, 16)  # the paper's steps study


@dataclass
class StepsConfig:
    out: Path  # OUT.md, OUT.json, OUT_*.png, OUT/cells/
    models: list[tuple[str, Path]]  # (label, model directory), in table order
    task: str
    horizon: int
    steps: tuple[int, ...] = STEPS
    episodes: int = 50
    seed_start: int = 100_000
    workers: int = 1
    command: str = ""

    def cell_path(self, label: str, steps: int) -> Path:
        return self.out / "cells" / f"{label}_{steps}.json"


def run_cell(cfg: StepsConfig, target: str, label: str, steps: int) -> dict[str, Any]:
    """The stored cell, or one evaluation at ``steps`` denoising steps."""
    from clients.sim.evaluate import EvalConfig, evaluate

    path = cfg.cell_path(label, steps)
    if path.exists():
        cell: dict[str, Any] = json.loads(path.read_text())
        if cell["episodes"] == cfg.episodes and cell["seed_start"] == cfg.seed_start:
            return cell
    report = evaluate(
        EvalConfig(
            server=target,
            task=cfg.task,
            episodes=cfg.episodes,
            seed_start=cfg.seed_start,
            horizon=cfg.horizon,
            denoising_steps=steps,
            workers=cfg.workers,
        ),
        progress=False,
    )
    keep = ("model", "successes", "episodes", "success_rate", "success_ci95")
    cell = {
        "label": label,
        "steps": steps,
        "served_steps": report["denoising_steps"],  # what the server says it ran
        "seed_start": cfg.seed_start,
        **{k: report[k] for k in keep},
        "mean_episode_length": report["mean_episode_length"],
        "round_trip_ms": report["latency_ms"],  # p50 / p95 / p99 / mean over every request
        "requests": report["requests"],
        "git_commit": report.get("git_commit"),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cell, indent=1) + "\n")
    return cell


def run_study(cfg: StepsConfig, progress: bool = True) -> list[dict[str, Any]]:
    from xil_server.serving.process import served

    cells = []
    for label, model in cfg.models:
        with served(model, env=dict(os.environ)) as target:
            for steps in cfg.steps:
                cells.append(run_cell(cfg, target, label, steps))
                if progress:
                    print(table([cells[-1]])[-1], flush=True)
    write_results(cfg, cells)
    return cells


def table(cells: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| model | denoising steps | success | 95 % CI | mean length | round trip p50 / p95 ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for c in cells:
        low, high = c["success_ci95"]
        lat = c["round_trip_ms"]
        lines.append(
            f"| {c['label']} | {c['steps']} | {100 * c['success_rate']:.0f} % "
            f"({c['successes']}/{c['episodes']}) | {100 * low:.0f}-{100 * high:.0f} % | "
            f"{c['mean_episode_length']:.1f} | {lat['p50']:.1f} / {lat['p95']:.1f} |"
        )
    return lines


def plot(cfg: StepsConfig, cells: list[dict[str, Any]]) -> list[Path]:
    from xil_cli.plots import line_plot

    figures = {
        "success": ("success rate (%)", lambda c: 100 * c["success_rate"]),
        "latency": ("round trip p50 (ms)", lambda c: c["round_trip_ms"]["p50"]),
    }
    paths = []
    for name, (label, value) in figures.items():
        lines, bands = {}, {}
        for model, _ in cfg.models:
            mine = [c for c in cells if c["label"] == model]
            lines[model] = ([c["steps"] for c in mine], [value(c) for c in mine])
            low = [100 * c["success_ci95"][0] for c in mine]
            bands[model] = (low, [100 * c["success_ci95"][1] for c in mine])
        path = cfg.out.with_name(f"{cfg.out.name}_{name}.png")
        title = f"{cfg.task}: {label.split(' (')[0]} against denoising steps"
        shaded = bands if name == "success" else None  # each point's 95 % Wilson interval
        paths.append(line_plot(path, lines, "denoising steps", label, title, shaded, cfg.steps))
    return paths


def write_results(cfg: StepsConfig, cells: list[dict[str, Any]]) -> None:
    from xil.provenance import git_commit

    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(cfg, cells)
    models = ", ".join(f"{label} = `{path}`" for label, path in cfg.models)
    md = [
        f"# Denoising steps on {cfg.task}: success and latency",
        "",
        f"Written by `{cfg.command}` at commit {git_commit()}.",
        f"Models: {models}; each served by `xil serve` with the default settings and evaluated "
        f"on {cfg.episodes} episodes per cell (seeds from {cfg.seed_start}, the same seeds in "
        f"every cell), horizon {cfg.horizon} control steps, whole chunks executed. Round trip: "
        "the client's time per chunk request over loopback on this machine (one request at a "
        "time).",
        "",
        *table(cells),
        "",
        *(f"![{p.stem}]({p.name})" for p in pngs),
        "",
    ]
    cfg.out.with_suffix(".md").write_text("\n".join(md))
    record = {"command": cfg.command, "task": cfg.task, "cells": cells}
    cfg.out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")


def parse_model(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise ValueError(f"--model {text!r}: expected LABEL=MODEL_DIR, e.g. beso=runs/a/model")
    return label, Path(path)


def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model", action="append", required=True, metavar="LABEL=DIR", help="repeat per model"
    )
    p.add_argument("--task", default="Lift", help="robosuite task (docs/tasks.md)")
    p.add_argument("--steps", default=",".join(map(str, STEPS)), help="comma-separated")
    p.add_argument("--episodes", type=int, default=50, help="per cell")
    p.add_argument("--seed-start", type=int, default=100_000)
    p.add_argument("--horizon", type=int, default=None, help="default: the task's horizon")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="OUT.md, OUT.json, OUT/cells/")
    p.add_argument("--quiet", action="store_true")


def study_from_args(args: argparse.Namespace, command: str) -> int:
    from clients.sim.tasks import task_spec

    cfg = StepsConfig(
        out=args.out,
        models=[parse_model(m) for m in args.model],
        task=args.task,
        horizon=args.horizon or task_spec(args.task).horizon,
        steps=tuple(int(s) for s in args.steps.split(",") if s),
        episodes=args.episodes,
        seed_start=args.seed_start,
        workers=args.workers,
        command=command,
    )
    missing = [str(path) for _, path in cfg.models if not (path / "config.json").is_file()]
    if missing:
        raise ValueError(f"--model: no model directory (config.json) at {', '.join(missing)}")
    cells = run_study(cfg, progress=not args.quiet)
    if args.quiet:
        print("\n".join(table(cells)))
    print(f"xil steps-study: {cfg.out.with_suffix('.md')}, {cfg.out.with_suffix('.json')}, plots")
    return 0
