"""The README's figures are the files' figures: every success rate or benchmark ratio it
quotes next to a link to a results/ file equals that file, every evaluation summary it shows
agrees with the committed report of the same model and seeds, and every link resolves. It
stays a guide: short, naming every shipped model, linking every docs/ page."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT

README = (ROOT / "README.md").read_text()
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
# Pages written on other branches of the same change (the operating reference and the
# numerics notes); linked already.
PENDING = {ROOT / "docs" / "operations.md", ROOT / "docs" / "numerics.md"}


def linked(line: str, base: Path = ROOT) -> list[Path]:
    return [(base / target).resolve() for target in LINK.findall(line) if "://" not in target]


def report(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def quoted_lines(kind: str) -> list[tuple[str, Path]]:
    """(line, file) for each README line that links a results/ file of ``kind``
    ("eval": evaluation reports, "benchmarks": benchmark results)."""
    out = []
    for line in README.splitlines():
        for path in linked(line):
            rel = path.relative_to(ROOT).as_posix() if path.is_relative_to(ROOT) else ""
            if kind == "eval" and re.fullmatch(r"results/eval_[^/]+\.json", rel):
                out.append((line, path))
            if kind == "benchmarks" and rel.startswith("results/benchmarks/"):
                out.append((line, path))
    return out


def test_quoted_success_rates_equal_their_reports() -> None:
    lines = quoted_lines("eval")
    assert len(lines) >= 4
    quoted = 0
    for line, path in lines:
        r = report(path)
        for percent, successes, episodes in re.findall(r"([\d.]+) % \((\d+)/(\d+)\)", line):
            assert (int(successes), int(episodes)) == (r["successes"], r["episodes"]), line
            decimals = len(percent.split(".")[1]) if "." in percent else 0
            assert float(percent) == round(100 * r["success_rate"], decimals), line
            quoted += 1
    assert quoted >= 4  # the shipped model's three, the RGB policy's


def test_quoted_benchmark_ratios_equal_their_files() -> None:
    lines = quoted_lines("benchmarks")
    assert len(lines) >= 5
    for line, path in lines:
        result = report(path)
        pairs = re.findall(r"`([a-z0-9_]+)` = ([\d.]+)", line)
        assert pairs, f"a benchmark row quotes no `key` = value: {line}"
        for key, value in pairs:
            assert "ratio" in key, key  # only interleaved comparisons are quoted
            assert float(value) == result[key], (path.name, key)


SUMMARY = re.compile(
    r"model +(\S+) \((\w+)\)\n.*?episodes +(\d+) \(seeds (\d+)\.\.(\d+)\)\n.*?"
    r"success rate +([\d.]+) % \((\d+)/(\d+).*?\n"
    r"mean episode length +([\d.]+) steps\n.*?requests +(\d+)",
    re.S,
)


def covering_reports(model: str, runtime: str, first: int, last: int) -> list[dict[str, Any]]:
    out = []
    for path in sorted((ROOT / "results").glob("eval_*.json")):
        r = report(path)
        seeds = [e["seed"] for e in r["per_episode"]]
        if (r["model"]["name"], r["model"]["runtime"]) == (model, runtime) and {
            first,
            last,
        } <= set(seeds):
            out.append(r)
    assert out, f"no committed report of {model} ({runtime}) covers {first}..{last}"
    return out


def agrees(r: dict[str, Any], block: tuple[str, ...]) -> bool:
    """Whether report ``r`` holds what an evaluation output ``block`` shows for its seeds."""
    _, _, n, first, last, percent, successes, episodes, length, requests = block
    shown = [e for e in r["per_episode"] if int(first) <= e["seed"] <= int(last)]
    return (
        len(shown) == int(n) == int(episodes)
        and int(successes) == sum(e["success"] for e in shown)
        and float(percent) == round(100 * int(successes) / int(n), 1)
        and float(length) == round(float(np.mean([e["length"] for e in shown])), 1)
        and (int(n) != r["episodes"] or int(requests) == r["requests"])
    )


def test_shown_evaluation_output_agrees_with_the_reports() -> None:
    """The `make demo` and `xil eval` outputs shown are what a committed report of the same
    model and seeds holds: evaluations are seeded, so they replay exactly. (Several models
    may share a name, e.g. a retrained candidate: one of their reports must agree.)"""
    blocks = SUMMARY.findall(README)
    assert len(blocks) >= 2
    for block in blocks:
        model, runtime, _, first, last = block[:5]
        candidates = covering_reports(model, runtime, int(first), int(last))
        assert any(agrees(r, block) for r in candidates), block


@pytest.mark.parametrize(
    "page", [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))], ids=lambda p: p.name
)
def test_links_resolve(page: Path) -> None:
    for line in page.read_text().splitlines():
        for path in linked(line, page.parent):
            assert path.exists() or path in PENDING, f"{page.name}: {path} does not exist"


def test_readme_stays_a_guide() -> None:
    """Studies and their discussion live in results/ (results/README.md indexes them)."""
    assert len(README.splitlines()) <= 260
    assert "results/README.md" in README


def test_readme_names_every_shipped_model() -> None:
    shipped = sorted(p.name for p in (ROOT / "models").iterdir() if (p / "config.json").is_file())
    assert shipped
    for name in shipped:
        assert f"| `{name}`" in README, f"the README's model table lacks {name}"


def test_readme_links_every_docs_page() -> None:
    pages = set(linked(README))
    missing = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.resolve() not in pages]
    assert not missing, f"link these from the README: {missing}"
