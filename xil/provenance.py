"""Where a result came from: the code's git commit, recorded in reports, demo measurements and
benchmark files. Needs only the standard library (and a ``git`` on PATH, else None)."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit() -> str | None:
    """The repository's HEAD commit (with ``-dirty`` for uncommitted changes), None outside
    a git checkout. Changes under ``results/`` do not count: they are what the commands
    write, not code that changes what is measured (one benchmark's file written before the
    next benchmark runs would otherwise mark the second dirty)."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"],
            cwd=root, capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("-dirty" if status.strip() else "")


def portable(command: str) -> str:
    """``command`` as a clone can read it, for the records a checkout commits: an absolute
    path outside this repository (where a run kept its recordings or scratch reports on one
    machine) becomes ``DIR/<name>``."""
    root = Path(__file__).resolve().parents[1]
    words = []
    for word in command.split(" "):
        if word.startswith("/") and not Path(word).resolve().is_relative_to(root):
            word = f"DIR/{Path(word).name}"
        words.append(word)
    return " ".join(words)
