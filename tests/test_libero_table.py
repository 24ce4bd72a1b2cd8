"""``xil libero-table``: the LIBERO results page, from the committed expert report and a
report that leaves tasks out; refusals name what was wrong; the committed page is what its
own command writes from the committed reports."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from xil_cli.libero_table import markdown, parse_columns
from xil_cli.main import main

ROOT = Path(__file__).resolve().parents[1]
EXPERT = ROOT / "results" / "libero_object_expert.json"


def _partial(tmp_path: Path) -> Path:
    """The expert's report cut to tasks 2 and 5, with one failure moved into task 5."""
    report = json.loads(EXPERT.read_text())
    rows = [dict(r) for r in report["per_task"] if r["task"] in (2, 5)]
    rows[1].update(successes=rows[1]["episodes"] - 1)
    rows[1]["success_rate"] = rows[1]["successes"] / rows[1]["episodes"]
    report.update(
        per_task=rows, suite_average=(rows[0]["success_rate"] + rows[1]["success_rate"]) / 2
    )
    report.update(command="xil eval --suite libero_object --tasks 2,5", model={"name": "m"})
    del report["expert"]
    path = tmp_path / "partial.json"
    path.write_text(json.dumps(report))
    return path


def test_page_has_a_row_per_task_a_column_per_report_and_each_source(tmp_path: Path) -> None:
    partial = _partial(tmp_path)
    out = tmp_path / "results" / "libero.md"
    assert main(["libero-table", "--column", f"expert={EXPERT}", "--column", f"policy={partial}",
                 "--out", str(out)]) == 0  # fmt: skip
    text = out.read_text()
    expert = json.loads(EXPERT.read_text())
    rows = {r["task"]: r for r in expert["per_task"]}
    for task, row in rows.items():
        theirs = "not run" if task not in (2, 5) else None
        line = next(x for x in text.splitlines() if x.startswith(f"| {task} | "))
        assert row["instruction"] in line
        assert f"{100 * row['success_rate']:.1f} % ({row['successes']}/{row['episodes']})" in line
        if theirs:
            assert line.endswith("| not run |")
    five = next(x for x in text.splitlines() if x.startswith("| 5 | "))
    assert five.endswith(f"| {100 * 49 / 50:.1f} % (49/50) |")
    average = next(x for x in text.splitlines() if "average over tasks" in x)
    assert average.endswith(f"**{100 * expert['suite_average']:.1f} %** | **99.0 %** |")
    assert (
        f"`{expert['command']}`" in text and "`xil eval --suite libero_object --tasks 2,5`" in text
    )
    assert "(../partial.json)" in text  # linked relative to the page
    assert text.count("## libero_object") == 1


def test_committed_page_is_what_its_command_writes(monkeypatch: pytest.MonkeyPatch) -> None:
    """A cell typed into results/libero.md by hand, or a report changed after the page was
    written, fails here: the page's "Written by" command is run again on the committed
    reports."""
    monkeypatch.chdir(ROOT)  # the command names its reports relative to the repository root
    page = ROOT / "results" / "libero.md"
    text = page.read_text()
    written_by = re.search(r"^Written by `(xil libero-table .+)`\.$", text, re.MULTILINE)
    assert written_by, "results/libero.md names no `xil libero-table` command"
    argv = shlex.split(written_by.group(1))
    specs = [argv[i + 1] for i, flag in enumerate(argv) if flag == "--column"]
    assert argv[argv.index("--out") + 1] == "results/libero.md"
    assert markdown(parse_columns(specs), written_by.group(1), Path("results/libero.md")) == text


def test_bad_columns_and_reports_are_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"LABEL=REPORT\.json expected"):
        parse_columns(["no-equals-sign"])
    with pytest.raises(ValueError, match="no report at"):
        parse_columns([f"x={tmp_path / 'absent.json'}"])
    robosuite = tmp_path / "lift.json"
    robosuite.write_text(json.dumps({"success_rate": 1.0, "command": "xil eval"}))
    with pytest.raises(
        ValueError, match=r"not a LIBERO suite report \(no suite, per_task, suite_average"
    ):
        markdown(parse_columns([f"x={robosuite}"]), "xil libero-table", tmp_path / "t.md")
