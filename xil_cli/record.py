"""``xil record``: merge an ``xil eval --report`` file into a model's ``config.json``.

A checkpoint's records are written by commands, never by hand: ``xil train`` writes the
provenance, this tool the ``evaluation`` block. Each evaluation record is a pure function of
the report it cites (``evaluation_record``), so a test can recompute it from the committed
report and catch a record edited by hand or a report that changed after it was merged.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from xil.provenance import portable
from xil_server.checkpoint import CONFIG_FILE, CheckpointError, CheckpointMeta, load_meta


def evaluation_record(report: dict[str, Any], report_path: str) -> dict[str, Any]:
    """The record of one evaluation, from its report (``clients.sim.evaluate.evaluate``'s or
    ``clients.libero.evaluate.evaluate_suite``'s dict) and the path the record cites it by (as given, relative to where the command ran)."""
    cfg = report["config"]
    return {
        "report": report_path,
        "report_sha256": hashlib.sha256(Path(report_path).read_bytes()).hexdigest(),
        "command": portable(command)
        if isinstance(command := report.get("command"), str)
        else command,
        "git_commit": report.get("git_commit"),
        # a LIBERO report (xil eval --suite) names its suite, tasks and init states instead
        **(
            {"task": cfg["task"], "seed_start": cfg["seed_start"]}
            if "suite" not in report
            else {
                "suite": report["suite"],
                "tasks": cfg["tasks"],
                "init_states": cfg["init_states"],
            }
        ),
        "episodes": report["episodes"],
        "successes": report["successes"],
        "success_rate": report["success_rate"],
        "success_ci95": report["success_ci95"],
        "mean_episode_length": report["mean_episode_length"],
        "denoising_steps": report["denoising_steps"],
        "execute": cfg["execute"],  # actions executed per chunk; None: the whole chunk
        "horizon": cfg["horizon"],
        "runtime": report["model"]["runtime"],
    }


def _check_same_model(meta: CheckpointMeta, report: dict[str, Any], report_path: str) -> None:
    served = report["model"]
    if (served["name"], served["version"]) != (meta.name, meta.version):
        raise ValueError(
            f"{report_path}: evaluates model {served['name']!r} version {served['version']!r}, "
            f"but the model directory holds {meta.name!r} version {meta.version!r}"
        )


def write_meta(model: Path, meta: CheckpointMeta) -> None:
    """Replace ``model/config.json`` atomically, in save_checkpoint's format."""
    target = Path(model) / CONFIG_FILE
    fd, tmp = tempfile.mkstemp(prefix=f".{CONFIG_FILE}.", dir=model)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(meta.model_dump_json(indent=2) + "\n")
        os.chmod(tmp, target.stat().st_mode & 0o777)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def record_evaluation(model: Path, report_path: str, name: str) -> dict[str, Any]:
    """Merge the report at ``report_path`` into ``model``'s config as ``evaluation[name]``
    (replacing a record of that name); returns the record."""
    if not name:
        raise ValueError("--name: give the record a name, e.g. test or validation")
    meta = load_meta(model)
    try:
        report = json.loads(Path(report_path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{report_path}: not an xil eval report ({err})") from None
    if not isinstance(report, dict) or "config" not in report or "model" not in report:
        raise ValueError(f"{report_path}: not an xil eval report (no config / model)")
    _check_same_model(meta, report, report_path)
    record = evaluation_record(report, report_path)
    meta.evaluation = {**(meta.evaluation or {}), name: record}
    try:
        write_meta(model, CheckpointMeta.model_validate(meta.model_dump()))
    except OSError as err:
        raise CheckpointError(f"{model}: cannot write {CONFIG_FILE} ({err})") from None
    return record
