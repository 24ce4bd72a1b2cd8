"""The comparison table of one or several sweeps (markdown and JSON), from the cells'
records alone: no torch, no simulator, so tables merge anywhere."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def _ordered(values: list[Any]) -> list[Any]:
    return list(dict.fromkeys(values))  # first appearance order, no repeats


def markdown(cells: list[dict[str, Any]], commands: list[str]) -> str:
    """The comparison table: rows the first axis, columns the second (one row per cell
    for other grids), then one line per cell with its size, training and latency."""

    def fmt(c: dict[str, Any]) -> str:
        lo, hi = c["success_ci95"]
        return f"{100 * c['success_rate']:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"

    names = _ordered([n for c in cells for n in c["axes"]])
    seeds = _ordered([(c["episodes"], c.get("seed_start")) for c in cells])
    about = " or ".join(f"{n} seeds" + (f" from {s}" if s is not None else "") for n, s in seeds)
    lines = [f"Success over {about} (95 % Wilson CI).", ""]
    by = {tuple(c["axes"].get(n) for n in names): c for c in cells}
    if len(names) == 2:
        rows = _ordered([c["axes"][names[0]] for c in cells])
        cols = _ordered([c["axes"][names[1]] for c in cells])
        lines.append(f"| {names[0]} \\\\ {names[1]} | " + " | ".join(map(str, cols)) + " |")
        lines.append("|---" * (len(cols) + 1) + "|")
        for r in rows:
            row = [fmt(by[(r, c)]) if (r, c) in by else "-" for c in cols]
            lines.append(f"| {r} | " + " | ".join(row) + " |")
    else:
        lines.append("| " + " | ".join(names) + " | success |")
        lines.append("|---" * (len(names) + 1) + "|")
        for c in cells:
            lines.append("| " + " | ".join(str(c["axes"][n]) for n in names) + f" | {fmt(c)} |")
    lines += ["", "| cell | parameters | train steps | batch | train time | mean length | p50 latency |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in cells:
        lines.append(
            f"| {c['cell']} | {c['parameters']:,} | {c['train_steps']} | "
            f"{c.get('batch_size', '-')} | {c['train_s']:.0f} s "
            f"| {c['mean_episode_length']:.1f} | {c['latency_p50_ms']:.1f} ms |"
        )
    lines.append("")
    lines += [f"Command: `{command}`" for command in commands]
    lines.append("")
    return "\n".join(lines)


def write_table(out: Path, cells: list[dict[str, Any]], commands: list[str]) -> None:
    """``out``.json (commands + cells) and ``out``.md, the table."""
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"commands": commands, "cells": cells}
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown(cells, commands))


def train_seconds(run: Path) -> float:
    """Wall time a cell spent training, over every run that trained it: ``elapsed_s`` in
    metrics.jsonl restarts at 0 when a run resumes, so sum each run's last value."""
    total, last = 0.0, 0.0
    for line in (run / "metrics.jsonl").read_text().splitlines():
        elapsed = float(json.loads(line)["elapsed_s"])
        if elapsed < last:  # a new run started
            total += last
        last = elapsed
    return round(total + last, 1)


def finished_cell(run: Path) -> dict[str, Any]:
    """The table record of an evaluated cell (``run``/eval.json), its train time summed over
    every run that trained it (records from before resuming counted only the last)."""
    record: dict[str, Any] = json.loads((run / "eval.json").read_text())["sweep"]
    return {**record, "train_s": train_seconds(run)}


def finished_cells(out: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """The cells of a sweep directory that are evaluated (``<cell>/eval.json``), in the
    order they finished, and the sweep command from their checkpoints' provenance: a table
    of a sweep that is still running, or was stopped."""
    reports = sorted(Path(out).glob("*/eval.json"), key=lambda f: f.stat().st_mtime)
    cells, commands = [], []
    for report in reports:
        run = report.parent
        cells.append(finished_cell(run))
        config = json.loads((run / "model" / "config.json").read_text())
        commands.append(config.get("provenance", {}).get("command", f"(sweep in {out})"))
    return cells, list(dict.fromkeys(commands))


def merge_results(paths: list[Path]) -> tuple[list[dict[str, Any]], list[str]]:
    """Cells and commands of several sweeps, in order: each path a results.json or a sweep
    directory (its finished cells). A cell that appears twice is refused (which run's
    number would the table show?)."""
    cells: list[dict[str, Any]] = []
    commands: list[str] = []
    for path in map(Path, paths):
        if path.is_dir():
            found, cmds = finished_cells(path)
        else:
            record = json.loads(path.read_text())
            found, cmds = record["cells"], record.get("commands") or [record["command"]]
        if not found:
            raise ValueError(f"{path}: no finished cells")
        commands += cmds
        for c in found:
            if any(c["cell"] == seen["cell"] for seen in cells):
                raise ValueError(f"{path}: cell {c['cell']!r} is already in an earlier file")
            cells.append(c)
    return cells, commands
