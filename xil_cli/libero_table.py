"""``xil libero-table``: the LIBERO results as the paper's tables read them, written from the
reports that measured them (``xil eval --suite --report`` and ``python -m clients.libero.expert``).

One section per suite: a row per task, a column per policy (success and episodes), the suite
average (the mean of the per-task rates), then where every column comes from: its report, the
model, the runtime and the command that measured it. Nothing is typed in: a column is a
report file.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from xil.provenance import portable


def parse_columns(specs: list[str]) -> list[tuple[str, Path]]:
    """``["state BESO=results/a.json", ...]`` -> [(label, path)], each report present."""
    out = []
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label.strip() or not path:
            raise ValueError(f"--column {spec!r}: LABEL=REPORT.json expected")
        if not Path(path).is_file():
            raise ValueError(f"--column {spec!r}: no report at {path}")
        out.append((label.strip(), Path(path)))
    return out


def load_report(path: Path) -> dict[str, Any]:
    report = json.loads(path.read_text())
    missing = [k for k in ("suite", "per_task", "suite_average", "command") if k not in report]
    if missing:
        raise ValueError(
            f"{path}: not a LIBERO suite report (no {', '.join(missing)}); "
            "write one with `xil eval --suite ... --report` or python -m clients.libero.expert"
        )
    return report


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
    commit = str(report.get("git_commit", "?"))[:12]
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
