"""The figures of docs/benchmarks.md and docs/backbones.md are the files' figures, as the
README's are (tests/test_readme.py): every `key` = value they quote equals that key in the
results/ file named beside it, no ratio-like figure (two or more decimals, or a multiple such
as 1.3x) stands anywhere on them but as such a quote, and a commit named beside a results/
file is the commit that file was measured on."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT

DOCS = ROOT / "docs"
PAGES = ("benchmarks.md", "backbones.md")
# How many quoted figures each page holds at least: a page that quotes none checks nothing.
LEAST = {"benchmarks.md": 2, "backbones.md": 18}

LINK = re.compile(r"\]\(([^)#\s]+\.json)(?:#[^)]*)?\)")  # [name](../results/x.json)
NAMED = re.compile(r"(?<![\w./])(results/[\w./-]+\.json)")  # a bare results/x.json
PAIR = re.compile(r"`([A-Za-z0-9_]+)` = (-?\d+(?:\.\d+)?)")
# 1.103, 0.899 (a ratio's precision), 1.3x, 12x: figures only a results/ file may hold
FIGURE = re.compile(r"(?<![\w.])(?:\d+\.\d{2,}(?![\w.])|\d+(?:\.\d+)?x\b)")
COMMIT = re.compile(r"(?<![\w/.-])[0-9a-f]{7,40}(?![\w/.-])")


@dataclass
class Quote:
    text: str  # the table row, list item or paragraph the pair stands in
    key: str
    value: float
    file: Path


def results_file(target: str, base: Path) -> Path | None:
    path = (base / target).resolve()
    return path if path.is_relative_to(ROOT / "results") else None


def mentions(text: str) -> list[tuple[int, Path]]:
    """(offset, file) of each results/ JSON file a piece of a page links or names."""
    found = [(m.start(), results_file(m.group(1), DOCS)) for m in LINK.finditer(text)]
    found += [(m.start(), results_file(m.group(1), ROOT)) for m in NAMED.finditer(text)]
    return sorted((at, path) for at, path in found if path is not None)


def blocks(page: str) -> list[list[str]]:
    """A page's blocks (paragraphs, lists, tables: runs of non-blank lines, code blocks left
    out; a paragraph ending in a colon and what it introduces are one block), each split into
    its units: a table's rows, a list's items, a paragraph whole."""
    out: list[list[str]] = []
    introduced = False
    for chunk in re.split(r"\n\s*\n", re.sub(r"```.*?```", "", page, flags=re.S)):
        units: list[str] = []
        for line in chunk.strip("\n").splitlines():
            if not units or line.startswith("|") or re.match(r"\s*([-*]|\d+\.) ", line):
                units.append(line)
            else:
                units[-1] += "\n" + line
        if introduced:
            out[-1].extend(units)
        else:
            out.append(units)
        introduced = chunk.rstrip().endswith(":")
    return out


def nearest(found: list[tuple[int, Path]], at: int) -> Path | None:
    """The file named last before offset ``at``, else the first after it."""
    before = [path for offset, path in found if offset < at]
    return before[-1] if before else (found[0][1] if found else None)


def quotes(name: str) -> list[Quote]:
    """Each `key` = value of a page with the file it quotes: the one named nearest before it
    in its own row, item or paragraph (else after it), else in its block (a table's header,
    the sentence that introduces a list)."""
    out = []
    for units in blocks((DOCS / name).read_text()):
        whole, offset = "\n".join(units), 0
        for unit in units:
            for m in PAIR.finditer(unit):
                path = nearest(mentions(unit), m.start()) or nearest(
                    mentions(whole), offset + m.start()
                )
                assert path is not None, f"{name}: `{m.group(1)}` is quoted beside no file"
                out.append(Quote(unit, m.group(1), float(m.group(2)), path))
            offset += len(unit) + 1
    return out


def report(path: Path) -> dict[str, Any]:
    assert path.exists(), f"{path} does not exist"
    return json.loads(path.read_text())


@pytest.mark.parametrize("name", PAGES)
def test_quoted_figures_equal_their_files(name: str) -> None:
    found = quotes(name)
    assert len(found) >= LEAST[name], f"{name} quotes {len(found)} figures"
    for q in found:
        result = report(q.file)
        assert q.key in result, f"{name}: {q.file.name} has no `{q.key}`:\n{q.text}"
        assert q.value == result[q.key], (name, q.file.name, q.key, q.value, result[q.key])


@pytest.mark.parametrize("name", PAGES)
def test_no_figure_is_typed_in_but_as_a_quote(name: str) -> None:
    """A ratio-like figure is a `key` = value beside its file, never a number typed in from a
    file (or from a run no file holds)."""
    page = (DOCS / name).read_text()
    text = re.sub(r"```.*?```", lambda m: "\n" * m.group().count("\n"), page, flags=re.S)
    for number, line in enumerate(PAIR.sub("`quoted`", text).splitlines(), 1):
        loose = FIGURE.findall(line)
        assert not loose, f"{name}:{number}: {loose} not quoted as `key` = value: {line}"


@pytest.mark.parametrize("name", PAGES)
def test_commits_named_beside_a_file_are_its_commit(name: str) -> None:
    """'on commit 4456f6e' beside backbones.json: the run the page describes is the one
    committed, not an earlier one the file no longer holds."""
    for units in blocks((DOCS / name).read_text()):
        whole = "\n".join(units)
        files = {path for _, path in mentions(whole)}
        if not files:
            continue
        for commit in COMMIT.findall(whole):
            if not re.search(r"\d", commit) or not re.search(r"[a-f]", commit):
                continue  # a word or a number, not a commit
            measured = {report(path).get("commit", "") for path in files}
            assert any(m.startswith(commit) for m in measured), (name, commit, measured)
