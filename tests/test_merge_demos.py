"""``xil merge-demos``: LIBERO demo files recorded in parallel, one task each, merge into the
file that one ``xil demos --suite`` over both tasks writes: every dataset, every demo's
attributes and every file attribute equal. Files recorded with other settings, or holding
the same demo twice, are refused with the attribute or the seed named, and nothing is written.

The recordings are real: ``xil demos --suite libero_object`` in the LIBERO venv, one
state-only episode of tasks 0 and 1 (LIBERO-Object resets replay a seed exactly), and robosuite
Lift demos of seeds 0 and 1 in the main venv."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from tests.conftest import require_env
from tests.test_libero_demos import ROOT
from training.dataset import DemoDataset
from training.merge import MergeError, merge_demos


def _xil_demos(out: Path, *args: str) -> Path:
    done = subprocess.run(
        [sys.executable, "-m", "xil_cli", "demos", *args, "--out", str(out), "--quiet"],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
        timeout=900,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    require_env(ROOT / ".venv-libero", "libero")
    root = tmp_path_factory.mktemp("merge")
    suite = ("--suite", "libero_object", "--episodes-per-task", "1", "--state-only")
    return {
        tasks: _xil_demos(root / f"tasks{tasks}.hdf5", *suite, "--tasks", tasks)
        for tasks in ("0-1", "0", "1")
    }


def _contents(path: Path) -> dict[str, Any]:
    """Every attribute and dataset of a file, by its HDF5 path."""
    out: dict[str, Any] = {}

    def visit(name: str, node: h5py.Group | h5py.Dataset) -> None:
        if isinstance(node, h5py.Dataset):
            out[name] = node[()]
        for key, value in node.attrs.items():
            out[f"{name}@{key}"] = value

    with h5py.File(path) as f:
        f.visititems(visit)  # every group and dataset below the root, "data" included
    return out


def test_parts_merge_into_the_file_one_command_writes(
    recorded: dict[str, Path], tmp_path: Path
) -> None:
    merged = tmp_path / "merged.hdf5"
    counts = merge_demos([recorded["0"], recorded["1"]], merged)
    whole, got = _contents(recorded["0-1"]), _contents(merged)
    assert sorted(got) == sorted(whole)
    for key, value in whole.items():
        assert np.array_equal(got[key], value), key
    assert counts["demos"] == 2 and counts["kept"] == 2
    data = DemoDataset.load(merged, ("robot0_eef_pos", "object-slots"), obs_history=1, chunk=4)
    assert data.n_demos == 2 and len(set(data.instructions)) == 2


def test_robosuite_parts_of_one_task_merge_by_seed(tmp_path: Path) -> None:
    """robosuite files of one task, recorded from other --seed-start, merge the same way."""
    lift = ("--task", "Lift")
    whole = _xil_demos(tmp_path / "whole.hdf5", *lift, "--episodes", "2")
    parts = [
        _xil_demos(tmp_path / f"part{s}.hdf5", *lift, "--episodes", "1", "--seed-start", s)
        for s in ("0", "1")
    ]
    merge_demos(parts, tmp_path / "merged.hdf5")
    expected, got = _contents(whole), _contents(tmp_path / "merged.hdf5")
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        assert np.array_equal(got[key], value), key


def _with_attr(src: Path, dst: Path, key: str, value: str) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        f["data"].attrs[key] = value
    return dst


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("settings", r"attribute 'perturb' differs: .*only files recorded with the same"),
        ("twice", r"both hold the demo of task 0, seed 0: the same recording twice"),
        ("out", r"--out .* is one of the inputs"),
    ],
)
def test_refusals_name_the_cause_and_write_nothing(
    recorded: dict[str, Path], tmp_path: Path, case: str, message: str
) -> None:
    first, out = recorded["0"], tmp_path / "merged.hdf5"
    if case == "settings":
        inputs = [first, _with_attr(recorded["1"], tmp_path / "other.hdf5", "perturb", '{"x": 1}')]
    elif case == "twice":
        inputs = [first, recorded["0-1"]]
    else:
        inputs, out = [first, recorded["1"]], first
    before = first.read_bytes()
    with pytest.raises(MergeError, match=message):
        merge_demos(inputs, out)
    assert first.read_bytes() == before
    assert case == "out" or not out.exists()
