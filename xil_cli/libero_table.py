"""``xil libero-table``: the LIBERO results as the paper's tables read them, written from the
reports that measured them (``xil eval --suite --report`` and ``python -m clients.libero.expert``).

One section per suite: a row per task, a column per policy (success and episodes), the suite
average (the mean of the per-task rates), then where every column comes from: its report, the
model, the runtime, the layouts (official, or a ``--layout-shift``) and the command that
measured it. Nothing is typed in: a column is a report file, or ``REPORT@INIT_STATES``: that
report's episodes of those init states only (an official run over all 50 beside a shifted run
over a few).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from xil.provenance import portable


def parse_columns(specs: list[str]) -> list[tuple[str, Path]]:
    """``["state BESO=results/a.json", "official=results/b.json@0-2", ...]`` -> [(label,
    path)], each report present (the ``@INIT_STATES`` suffix stays on the path's name)."""
    out = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        path = path.partition("@")[0] if "@" in path else path
        subset = spec.partition("@")[2] if "@" in spec.partition("=")[2] else ""
        if not sep or not label.strip() or not path:
            raise ValueError(f"--column {spec!r}: LABEL=REPORT.json expected")
        if not Path(path).is_file():  # (without its @INIT_STATES)
            raise ValueError(f"--column {spec!r}: no report at {path}")
        out.append((label.strip(), Path(path + (f"@{subset}" if subset else ""))))
    return out


def _split(path: Path) -> tuple[Path, str]:
    """``results/a.json@0-2`` -> (results/a.json, "0-2")."""
    name, _, subset = path.name.partition("@")
    return path.with_name(name), subset


def restrict(report: dict[str, Any], subset: str) -> dict[str, Any]:
    """``report`` with only the episodes of init states ``subset`` (e.g. "0-2"), its per-task
    rows and average recomputed from them."""
    wanted: set[int] = set()
    for part in subset.split(","):
        low, _, high = part.partition("-")
        wanted.update(range(int(low), int(high or low) + 1))
    episodes = [e for e in report["per_episode"] if e.get("init_state") in wanted]
    if not episodes:
        raise ValueError(f"the report has no episode of init states {subset}")
    rows = []
    for row in report["per_task"]:
        mine = [e for e in episodes if int(e["task"]) == int(row["task"])]
        if mine:
            wins = sum(bool(e["success"]) for e in mine)
            rows.append(row | {"successes": wins, "episodes": len(mine),
                               "success_rate": wins / len(mine)})  # fmt: skip
    average = sum(r["success_rate"] for r in rows) / len(rows)
    return report | {
        "per_task": rows,
        "suite_average": average,
        "episodes": len(episodes),
        "successes": sum(bool(e["success"]) for e in episodes),
        "success_rate": sum(bool(e["success"]) for e in episodes) / len(episodes),
        "subset": subset,
    }


def load_report(path: Path) -> dict[str, Any]:
    path, subset = _split(path)
    report = json.loads(path.read_text())
    missing = [k for k in ("suite", "per_task", "suite_average", "command") if k not in report]
    if missing:
        raise ValueError(
            f"{path}: not a LIBERO suite report (no {', '.join(missing)}); "
            "write one with `xil eval --suite ... --report` or python -m clients.libero.expert"
        )
    return restrict(report, subset) if subset else report


def _cell(row: dict[str, Any]) -> str:
    return f"{100 * row['success_rate']:.1f} % ({row['successes']}/{row['episodes']})"


def _source(label: str, path: Path, report: dict[str, Any], base: Path) -> str:
    model = report.get("model") or {}
    if "expert" in report:
        what = f"scripted expert `{report['expert']}`"
    else:
        what = f"model `{model.get('name', '?')}` ({model.get('version', '?')}), "
        what += f"{model.get('runtime', '?')} runtime"
        if report.get("denoising_steps"):
            what += f", {report['denoising_steps']} denoising steps"
    if report.get("layout_shift"):
        what += f", layouts shifted by `{report['layout_shift']}`"
    if report.get("subset"):
        what += f", init states {report['subset']} of the report"
    commit = str(report.get("git_commit", "?"))[:12]
    path = _split(path)[0]
    return (
        f"- **{label}**: [{path.name}]({os.path.relpath(path, base)}), {what}, {report['episodes']} episodes, "
        f"commit `{commit}`:\n  `{portable(report['command'])}`"
    )


def suite_section(
    suite: str, columns: list[tuple[str, Path, dict[str, Any]]], base: Path
) -> list[str]:
    """The Markdown of one suite: per-task rows x policy columns, the average, the sources
    (linked relative to ``base``, the page's folder)."""
    tasks: dict[int, str] = {}
    for _, _, report in columns:
        for row in report["per_task"]:
            tasks.setdefault(int(row["task"]), row["instruction"])
    head = ["task", "instruction", *(label for label, _, _ in columns)]
    lines = [f"## {suite}", "", "| " + " | ".join(head) + " |"]
    lines.append("| ---: | --- |" + " ---: |" * len(columns))
    by_task = [{int(r["task"]): r for r in report["per_task"]} for _, _, report in columns]
    for index in sorted(tasks):
        cells = [_cell(rows[index]) if index in rows else "not run" for rows in by_task]
        lines.append(f"| {index} | {tasks[index]} | " + " | ".join(cells) + " |")
    averages = [f"**{100 * report['suite_average']:.1f} %**" for _, _, report in columns]
    lines.append("| | **average over tasks** | " + " | ".join(averages) + " |")
    lines += ["", "Each column's source:", ""]
    lines += [_source(label, path, report, base) for label, path, report in columns]
    return lines


def markdown(columns: list[tuple[str, Path]], command: str, out: Path) -> str:
    """The page ``out``: one section per suite, in the order the columns name them."""
    loaded = [(label, path, load_report(path)) for label, path in columns]
    suites = list(dict.fromkeys(report["suite"] for _, _, report in loaded))
    lines = [
        "# LIBERO results",
        "",
        "Success over LIBERO's official init states, served over gRPC to the LIBERO client "
        "(docs/libero.md); a cell is successes / episodes, the average is the mean of the "
        "per-task rates, as the paper's tables read.",
        "",
        f"Written by `{command}`.",
        "",
    ]
    if any(report.get("layout_shift") for _, _, report in loaded):
        lines[4:4] = [
            "A column whose source names a layout shift ran on those init states with the "
            "objects moved (`xil eval --layout-shift`, docs/libero.md).",
            "",
        ]
    for suite in suites:
        chosen = [c for c in loaded if c[2]["suite"] == suite]
        lines += [*suite_section(suite, chosen, out.parent), ""]
    return "\n".join(lines)


def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--column",
        action="append",
        required=True,
        metavar="LABEL=REPORT",
        help="a policy's column: its label and its suite report (repeatable, in column order)",
    )
    p.add_argument("--out", type=Path, required=True, help="the Markdown file to write")


def run(args: argparse.Namespace, command: str) -> int:
    text = markdown(parse_columns(args.column), command, args.out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0
