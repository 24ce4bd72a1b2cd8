"""results/README.md is the index of results/, and its figures are the files' figures: every
headline success rate (a report's totals, or the study cell its labels name) and every
`key` = value equals the file linked in the same row, every command shown is the one the file
records, every file in results/ is indexed, and every link of the results pages resolves.
The guides and the pages that hold moved run logs cite nothing a clone does not have."""

from __future__ import annotations

import re
import shlex
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT
from tests.test_readme import linked, report

RESULTS = ROOT / "results"
INDEX = RESULTS / "README.md"
COLUMNS = ("study", "command", "headline", "files")
# 97.5 % (195/200), optionally named by backticked labels and "at N ms" / "at N steps" before it
FIGURE = re.compile(r"([\d.]+) % \((\d+)/(\d+)\)")
QUALIFIER = re.compile(r"\bat (\d+) (ms|steps?)\b")
LABEL = re.compile(r"`([^`]+)`")
PAIR = re.compile(r"`([A-Za-z0-9_]+)` = (-?\d+(?:\.\d+)?)")
# Options that only say where a command ran; the index leaves them out.
WHERE = {"--server", "--report", "--out", "--quiet"}
# Plots and resume files take their study's name: realtime_door_success.png, experts/Lift.json.
PLOT = re.compile(r"_(success|completion|smoothness|latency)$")
TASK_FILE = re.compile(r"\.task\d+$")


def rows() -> list[dict[str, str]]:
    """Every row of the index's tables, as {column: cell}."""
    out = []
    header: list[str] | None = None
    for line in INDEX.read_text().splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
            assert tuple(header) == COLUMNS, f"an index table's columns are {COLUMNS}: {line}"
        elif not set(line) <= set("|-: "):
            out.append(dict(zip(header, cells, strict=True)))
    return out


ROWS = rows()


def row_id(row: dict[str, str]) -> str:
    return row["study"][:60]


def files_of(row: dict[str, str]) -> list[Path]:
    return linked(row["files"], RESULTS)


def json_files(row: dict[str, str]) -> list[Path]:
    return [p for p in files_of(row) if p.suffix == ".json"]


def records(node: Any) -> Iterator[dict[str, Any]]:
    """Every dict in a results file that counts successes: a report, a study cell, a
    pooled seed group, an expert row, a LIBERO task row."""
    if isinstance(node, dict):
        if isinstance(node.get("successes"), int) and isinstance(node.get("episodes"), int):
            yield node
        for value in node.values():
            yield from records(value)
    elif isinstance(node, list):
        for item in node:
            yield from records(item)


def strings(record: dict[str, Any]) -> set[str]:
    """The names a record answers to: its string values, those of its nested dicts (a
    sweep cell's ``axes``) included, not those of its lists (a report's episodes)."""
    out: set[str] = set()
    for value in record.values():
        if isinstance(value, str):
            out.add(value)
        elif isinstance(value, dict):
            out |= strings(value)
    return out


def matches(record: dict[str, Any], labels: list[str], qualifier: tuple[str, str] | None) -> bool:
    if not set(labels) <= strings(record):
        return False
    if qualifier is None:
        return True
    value, unit = qualifier
    field = "latency_ms" if unit == "ms" else "steps"
    return field in record and float(record[field]) == float(value)


def figures(headline: str) -> list[tuple[list[str], tuple[str, str] | None, str, int, int]]:
    """(labels, qualifier, percent, successes, episodes) of each figure in a headline;
    figures are separated by ';', each named by what precedes it in its clause."""
    out = []
    for clause in headline.split(";"):
        for m in FIGURE.finditer(clause):
            before = clause[: m.start()]
            q = QUALIFIER.search(before)
            out.append(
                (
                    LABEL.findall(before),
                    (q.group(1), q.group(2)) if q else None,
                    m.group(1),
                    int(m.group(2)),
                    int(m.group(3)),
                )
            )
    return out


FIGURE_ROWS = [r for r in ROWS if FIGURE.search(r["headline"])]
PAIR_ROWS = [r for r in ROWS if PAIR.search(r["headline"])]


def test_the_index_has_its_tables() -> None:
    assert len(ROWS) >= 50
    assert len(FIGURE_ROWS) >= 40 and len(PAIR_ROWS) >= 14


@pytest.mark.parametrize("row", FIGURE_ROWS, ids=row_id)
def test_headline_success_rates_equal_their_files(row: dict[str, str]) -> None:
    files = json_files(row)
    assert files, f"a headline figure needs its JSON file in the row: {row['study']}"
    for labels, qualifier, percent, successes, episodes in figures(row["headline"]):
        decimals = len(percent.split(".")[1]) if "." in percent else 0
        assert float(percent) == round(100 * successes / episodes, decimals), row["headline"]
        found = False
        for path in files:
            data = report(path)
            if labels or qualifier:
                candidates = [r for r in records(data) if matches(r, labels, qualifier)]
            else:  # no label: the file's own totals
                candidates = [data] if "successes" in data else []
            found |= any(
                (r["successes"], r["episodes"]) == (successes, episodes) for r in candidates
            )
        assert found, f"{labels} {qualifier} {successes}/{episodes} is in none of {files}"


@pytest.mark.parametrize("row", PAIR_ROWS, ids=row_id)
def test_headline_values_equal_their_files(row: dict[str, str]) -> None:
    files = json_files(row)
    assert len(files) == 1, row["study"]
    data = report(files[0])
    for key, value in PAIR.findall(row["headline"]):
        assert key in data, (files[0].name, key)
        assert float(value) == data[key], (files[0].name, key, data[key])


def recorded_commands(data: dict[str, Any]) -> list[list[str]]:
    commands = data.get("commands") or ([data["command"]] if "command" in data else [])
    return [shlex.split(c) for c in commands]


def shown_commands(row: dict[str, str]) -> list[list[str]]:
    return [
        shlex.split(span)
        for span in LABEL.findall(row["command"])
        if span.startswith(("xil ", "python -m "))
    ]


CHECKED = [r for r in ROWS if shown_commands(r) and any(json_files(r))]


@pytest.mark.parametrize("row", CHECKED, ids=row_id)
def test_commands_shown_are_the_files_commands(row: dict[str, str]) -> None:
    """The command shown is the recorded one, less the options that only say where it ran:
    each of its words is one the file's command holds. A benchmark file records its module
    instead (``benchmark``: ``batching_steps_4`` from ``benchmarks.batching --steps 4``)."""
    for shown in shown_commands(row):
        assert not WHERE & set(shown), f"leave out where it ran: {shown}"
        for path in json_files(row):
            data = report(path)
            if shown[:2] == ["python", "-m"] and shown[2].startswith("benchmarks."):
                module = shown[2].removeprefix("benchmarks.")
                assert (ROOT / "benchmarks" / f"{module}.py").is_file(), shown
                assert data["benchmark"].startswith(module), (path.name, data["benchmark"])
                continue
            recorded = recorded_commands(data)
            if not recorded:
                continue  # a report from before commands were recorded (the row says so)
            assert any(set(shown) <= set(words) for words in recorded), (path.name, shown)


def group(path: Path) -> str:
    """The study a results entry belongs to: its name without its extension, its plot kind
    or its task number (a directory: its name)."""
    if path.is_dir():
        return path.name
    stem = path.name.split(".")[0] if path.suffix != ".json" else path.stem
    stem = TASK_FILE.sub("", stem)
    return PLOT.sub("", stem) if path.suffix == ".png" else stem


def test_every_results_file_is_indexed() -> None:
    links = set(linked(INDEX.read_text(), RESULTS))
    indexed = {group(p) for p in links if p.parent == RESULTS} | {p.stem for p in links}
    missing = [
        p.relative_to(RESULTS).as_posix()
        for p in sorted([*RESULTS.iterdir(), *(RESULTS / "benchmarks").iterdir()])
        if p != INDEX and p.name != "benchmarks" and p not in links and group(p) not in indexed
    ]
    assert not missing, f"index these in results/README.md: {missing}"


def test_group_names() -> None:
    assert group(RESULTS / "realtime_door_perturbed_rtc50_s4_smoothness.png") == (
        "realtime_door_perturbed_rtc50_s4"
    )
    assert group(RESULTS / "libero_object_expert.task3.json") == "libero_object_expert"
    assert group(RESULTS / "train_x_metrics.jsonl") == "train_x_metrics"


@pytest.mark.parametrize("page", sorted(RESULTS.glob("*.md")), ids=lambda p: p.name)
def test_results_links_resolve(page: Path) -> None:
    for line in page.read_text().splitlines():
        for path in linked(line, page.parent):
            assert path.exists(), f"{page.name}: {path} does not exist"


# The guides a newcomer reads first, and the results pages that hold text moved out of docs/.
GUIDES = [
    ROOT / "README.md",
    ROOT / "docs" / "architecture.md",
    ROOT / "docs" / "libero.md",
    ROOT / "docs" / "realtime.md",
    INDEX,
    RESULTS / "libero_runs.md",
    RESULTS / "realtime_findings.md",
]
ELSEWHERE = re.compile(
    r"(?<![\w.~-])/(?:work|tmp|home|root)/|(?i:\bissue \d+)|FACTS\.md|\.\./shared/"
)


@pytest.mark.parametrize("page", GUIDES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_guides_cite_only_what_a_clone_has(page: Path) -> None:
    hits = [
        f"{page.name}:{i + 1}"
        for i, line in enumerate(page.read_text().splitlines())
        if ELSEWHERE.search(line)
    ]
    assert not hits, f"no machine paths or issue numbers: {hits}"
