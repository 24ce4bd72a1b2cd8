"""`xil sweep`: a grid over the axes is trained, evaluated in robosuite and tabulated."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT
from training.demos import record_demos
from training.sweep import Axis, SweepConfig, cell_config, run_sweep
from xil_server.checkpoint import read_json


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep-demos") / "lift.hdf5"
    record_demos("Lift", 2, out, seed_start=0, progress=False)
    return out


def tiny(demos: Path, out: Path, axes: list[str]) -> SweepConfig:
    return SweepConfig(
        base=read_json(ROOT / "configs" / "lift_state_beso.json"),
        axes=[Axis.parse(a) for a in axes],
        out=out,
        overrides=[
            f"data={demos}",
            "steps=3",
            "batch_size=8",
            "policy.dim=16",
            "policy.architecture.n_layers=1",
            "checkpoint_every=100",
        ],
        episodes=1,
        horizon=10,
        command="xil sweep (test)",
    )


def test_axes_set_members_by_type_and_fields_by_path(demos: Path, tmp_path: Path) -> None:
    cfg = tiny(demos, tmp_path, ["backbone=mamba,xlstm", "head=bc,ddpm", "policy.chunk=5"])
    train = cell_config(cfg, ("mamba", "ddpm", 5))
    assert train.policy.backbone.type == "mamba"
    assert train.policy.head.type == "ddpm"
    assert train.policy.chunk == 5 and train.steps == 3
    assert train.name == "backbone-mamba__head-ddpm__chunk-5"
    with pytest.raises(ValueError, match="NAME=V1"):
        Axis.parse("backbone")


def test_sweep_trains_evaluates_and_tabulates(demos: Path, tmp_path: Path) -> None:
    cfg = tiny(demos, tmp_path / "sweep", ["backbone=transformer,mamba", "head=bc,rf"])
    cells = run_sweep(cfg, progress=False)
    assert [c["cell"] for c in cells] == [
        "backbone-transformer__head-bc",
        "backbone-transformer__head-rf",
        "backbone-mamba__head-bc",
        "backbone-mamba__head-rf",
    ]
    for c in cells:
        assert c["episodes"] == 1 and 0.0 <= c["success_rate"] <= 1.0
        assert (tmp_path / "sweep" / c["cell"] / "model" / "config.json").is_file()
    table = (tmp_path / "sweep" / "results.md").read_text()
    assert "| backbone \\\\ head | bc | rf |" in table
    assert "| mamba |" in table and "Command: `xil sweep (test)`" in table
    assert json.loads((tmp_path / "sweep" / "results.json").read_text())["cells"] == cells
    # Run again: finished cells are reused, not retrained.
    stamp = (tmp_path / "sweep" / cells[0]["cell"] / "eval.json").stat().st_mtime_ns
    assert run_sweep(cfg, progress=False) == cells
    assert (tmp_path / "sweep" / cells[0]["cell"] / "eval.json").stat().st_mtime_ns == stamp


def test_cli_refuses_a_bad_axis_before_training(demos: Path, tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "xil_cli", "sweep", "--config", "configs/lift_state_beso.json",
         "--data", str(demos), "--out", str(tmp_path / "s"), "--grid", "head=beso,nope"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2
    assert "nope" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "s" / "head-beso").exists()
