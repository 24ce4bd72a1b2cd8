"""``xil record`` writes a model's evaluation records from ``xil eval --report`` files, and the
shipped models' records are exactly what it writes from the reports they cite."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.conftest import ROOT, SHIPPED_MODEL
from xil_cli.main import main
from xil_cli.record import evaluation_record
from xil_server.checkpoint import load_checkpoint, load_meta

LIBERO_MODEL = ROOT / "models" / "libero-object-state-beso"
LIBERO_SPATIAL_MODEL = ROOT / "models" / "libero-spatial-state-beso"
DOOR_MODEL = ROOT / "models" / "door-state-beso"

# Each shipped model's records: record name -> (the fields that say what was evaluated,
# episodes, runtime). Lift: 50 test seeds from 100000, 50 validation seeds from 200000, and its
# ONNX export (`xil export`, served by onnxruntime) on the test seeds. LIBERO-Object: all 500
# official init states in torch and from its ONNX export, and init states 0-9 of every task in
# torch (the first look, before the full run). LIBERO-Spatial: all 500 official init states in
# torch and from its ONNX export. Door: 50 test seeds from 100000.
LIBERO_OBJECT = {"suite": "libero_object", "tasks": ""}
LIBERO_SPATIAL = {"suite": "libero_spatial", "tasks": ""}
SHIPPED_EVALUATIONS: dict[Path, dict[str, tuple[dict[str, object], int, str]]] = {
    SHIPPED_MODEL: {
        "test": ({"seed_start": 100_000}, 50, "torch"),
        "validation": ({"seed_start": 200_000}, 50, "torch"),
        "onnx_test": ({"seed_start": 100_000}, 50, "onnxruntime"),
    },
    LIBERO_MODEL: {
        "official": ({**LIBERO_OBJECT, "init_states": ""}, 500, "torch"),
        "onnx_official": ({**LIBERO_OBJECT, "init_states": ""}, 500, "onnxruntime"),
        "official_init0-9": ({**LIBERO_OBJECT, "init_states": "0-9"}, 100, "torch"),
    },
    LIBERO_SPATIAL_MODEL: {
        "official": ({**LIBERO_SPATIAL, "init_states": ""}, 500, "torch"),
        "onnx_official": ({**LIBERO_SPATIAL, "init_states": ""}, 500, "onnxruntime"),
    },
    DOOR_MODEL: {"test": ({"task": "Door", "seed_start": 100_000}, 50, "torch")},
}


@pytest.mark.parametrize("model", list(SHIPPED_EVALUATIONS), ids=lambda path: path.name)
def test_shipped_records_are_what_the_tool_writes(
    model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(ROOT)  # records cite their reports relative to the repository root
    meta = load_meta(model)
    evaluation = meta.evaluation or {}
    assert set(evaluation) == set(SHIPPED_EVALUATIONS[model])
    for name, record in evaluation.items():
        report = json.loads(Path(record["report"]).read_text())
        assert record == evaluation_record(report, record["report"]), name
        fields, episodes, runtime = SHIPPED_EVALUATIONS[model][name]
        assert {key: record[key] for key in fields} == fields, name
        assert (record["episodes"], record["runtime"]) == (episodes, runtime), name
        assert (report["model"]["name"], report["model"]["version"]) == (meta.name, meta.version)
        assert record["git_commit"] and not record["git_commit"].endswith("-dirty"), name


@pytest.mark.parametrize("model", list(SHIPPED_EVALUATIONS), ids=lambda path: path.name)
def test_shipped_provenance_has_no_hand_written_fields(model: Path) -> None:
    """The provenance holds the fields ``xil train`` writes (training.trainer), nothing else."""
    written_by_train = {
        "data", "data_sha256", "demos", "samples", "command", "seed", "git_commit",
        "parameters", "observation_settings", "steps",
    }  # fmt: skip
    assert set(load_meta(model).provenance) <= written_by_train


@pytest.fixture
def model_copy(tmp_path: Path) -> Path:
    return Path(shutil.copytree(SHIPPED_MODEL, tmp_path / "lift-state-beso"))


def report_file(tmp_path: Path, **model: str) -> Path:
    """The shipped test report, optionally claiming another model."""
    report = json.loads((ROOT / "results" / "eval_lift_state_beso_test.json").read_text())
    report["model"].update(model)
    out = tmp_path / "r.json"
    out.write_text(json.dumps(report, indent=2) + "\n")
    return out


def test_record_merges_a_report(
    model_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    before = load_meta(model_copy)
    assert (
        main(["record", "--model", str(model_copy), "--evaluation", "r.json", "--name", "x"]) == 2
    )
    report = report_file(tmp_path)
    argv = ["record", "--model", str(model_copy), "--evaluation", "r.json", "--name", "x"]
    assert main(argv) == 0
    after = load_meta(model_copy)
    expected = evaluation_record(json.loads(report.read_text()), "r.json")
    assert after.evaluation == {**(before.evaluation or {}), "x": expected}
    assert after.model_dump(exclude={"evaluation"}) == before.model_dump(exclude={"evaluation"})
    # Recording again under the same name replaces the record; the model still loads.
    report_file(tmp_path, runtime="onnxruntime")
    assert main(argv) == 0
    assert load_checkpoint(model_copy).meta.evaluation["x"]["runtime"] == "onnxruntime"


def test_record_refuses_another_models_report(
    model_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = report_file(tmp_path, version="step-2000")
    config = (model_copy / "config.json").read_text()
    argv = ["record", "--model", str(model_copy), "--evaluation", str(report), "--name", "x"]
    assert main(argv) == 2
    assert "version 'step-2000'" in capsys.readouterr().err
    assert (model_copy / "config.json").read_text() == config
