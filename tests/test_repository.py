"""Repository hygiene that a test can check: the project cites no file outside itself."""

from __future__ import annotations

import re
import subprocess

from tests.conftest import ROOT

# A fact the code relies on lives in the repository (docs/ or the comment itself), never in
# a file a clone does not have.
OUTSIDE = re.compile(r"FACTS\.md|\.\./shared/")


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True)
    return [f for f in out.stdout.splitlines() if not f.startswith(".ci/")]


def test_no_file_cites_a_file_outside_the_repository() -> None:
    hits = []
    for name in tracked_files():
        path = ROOT / name
        if not path.is_file() or path.suffix in {".safetensors", ".onnx", ".hdf5", ".png"}:
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        hits += [
            f"{name}:{i + 1}" for i, line in enumerate(text.splitlines()) if OUTSIDE.search(line)
        ]
    assert not hits, f"cite the repository's docs/ instead: {hits}"
