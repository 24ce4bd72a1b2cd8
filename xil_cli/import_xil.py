"""``xil import-xil RUN_DIR --out models/NAME``: a run of the reference X-IL code as this
project's model directory (config.json, model.safetensors, normalizer.safetensors), with a
provenance record of the run, the reference commit and the tensor mapping. No pickle is
executed (docs/import.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="the reference run directory (holds .hydra/)")
    p.add_argument("--out", type=Path, required=True, help="model directory to write")
    p.add_argument("--name", default=None, help="model name (default: the --out folder's)")
    p.add_argument(
        "--weights", default=None, help="NAME for NAME.pth (default: model_state_dict.pth)"
    )
    p.add_argument(
        "--task-embeddings",
        type=Path,
        default=None,
        help="the suite's task-embedding pickle (default: RUN/task_embeddings/<suite>.pkl)",
    )
    p.add_argument(
        "--task",
        default=None,
        help="the task the model says it was trained on (xil eval checks it; default: the "
        "run's task_suite), e.g. Lift for runs on this project's Lift demos in the LIBERO layout",
    )
    p.add_argument(
        "--points",
        type=int,
        default=None,
        help="a point-cloud run: points per cloud (default: RUN/run.json's observation_settings)",
    )
    p.add_argument(
        "--reference-commit",
        default=None,
        help="the reference code's commit the run was trained with (default: RUN/run.json's)",
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from xil_server.checkpoint import FORMAT_VERSION, CheckpointMeta, save_checkpoint
    from xil_server.importers.xil_reference import map_run, read_run
    from xil_server.policy import Policy

    # run.json: the record scripts/reference_xil.sh writes beside a run (not a reference file)
    record_file = args.run / "run.json"
    record = json.loads(record_file.read_text()) if record_file.is_file() else {}
    settings = record.get("observation_settings", {})
    points = args.points
    if points is None and "pointcloud" in settings:
        points = int(settings["pointcloud"]["num_points"])
    ref = read_run(args.run, args.weights, args.task_embeddings, points)
    imported = map_run(ref)
    if args.task:
        imported.spec = imported.spec.model_copy(update={"task": args.task})
    # Strict: every tensor the policy has is filled, with the shape it expects.
    policy = Policy(imported.config, imported.spec, pretrained=False)
    policy.load_state_dict({k: torch.from_numpy(v) for k, v in imported.weights.items()})
    commit = args.reference_commit or record.get("reference_commit")
    provenance: dict[str, object] = {
        "imported_from": "reference X-IL code (ALRhub/X_IL)",
        "run": args.run.resolve().name,
        "reference_commit": commit or "unknown",
        "combination": imported.combination,
        "files_sha256": ref.files,
        "weights": ref.weights_file.name,
        "mapping": imported.mapping,
    }
    if settings:
        # how the demos' observations were made (point clouds: cameras, points, workspace), so
        # xil eval's clients make the same ones (xil_server.serving.core reads it)
        provenance["observation_settings"] = settings
    name = args.name or args.out.name
    meta = CheckpointMeta(
        format_version=FORMAT_VERSION,
        name=name,
        policy=imported.config,
        spec=imported.spec,
        provenance=provenance,
    )
    save_checkpoint(args.out, meta, imported.weights, imported.normalizer)
    mapped = sum(1 for v in imported.mapping.values() if v.startswith(("encoders", "arch")))
    print(
        f"imported {args.run} ({imported.combination}): {len(imported.mapping)} reference "
        f"tensors ({mapped} renamed, {len(imported.mapping) - mapped} folded or dropped) -> "
        f"{len(imported.weights)} tensors, {policy.num_parameters()} parameters -> {args.out}"
    )
    return 0
