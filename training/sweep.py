"""Train a grid over the X-IL axes on one dataset, evaluate every cell in the simulator, and
write one comparison table (markdown and JSON), like the paper's Table 1.

An axis is ``NAME=V1,V2,...``. The names ``encoder``, ``backbone``, ``architecture`` and
``head`` set that axis' member by its ``type`` (``backbone=transformer,mamba`` replaces
``policy.backbone`` with ``{"type": "mamba"}``, so member-specific fields take their
defaults); any other name is a dotted config field whose values are JSON
(``policy.dim=64,128``). Finished cells are skipped when the sweep is run again, so an
interrupted sweep continues where it stopped; a cell interrupted while training resumes
from its latest checkpoint.

Output directory::

    <cell>/                 the training run (train_config.json, metrics.jsonl, model/)
    <cell>/eval.json        the evaluation report
    results.json            every cell: axes, success rate and CI, lengths, timings
    results.md              the table (rows: first axis, columns: second axis)
"""

from __future__ import annotations

import copy
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clients.sim.evaluate import EvalConfig, evaluate
from clients.sim.tasks import task_spec
from training.config import TrainConfig, load_train_config
from training.tables import finished_cell, train_seconds, write_table
from training.trainer import Trainer, latest_checkpoint
from xil_server.config import parse_value, set_override
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

MEMBER_AXES = {
    "backbone": "policy.backbone",
    "architecture": "policy.architecture",
    "head": "policy.head",
}


@dataclass
class Axis:
    name: str
    values: list[Any]

    @classmethod
    def parse(cls, text: str) -> Axis:
        name, sep, values = text.partition("=")
        if not sep or not values:
            raise ValueError(f"axis {text!r} is not NAME=V1,V2,...")
        return cls(name, [parse_value(v) for v in values.split(",")])

    def overrides(self, value: Any) -> dict[str, Any]:
        if self.name in MEMBER_AXES:
            return {MEMBER_AXES[self.name]: {"type": value}}
        if self.name == "encoder":  # one-encoder configs: keep its keys, swap its type
            return {"policy.encoders.0.type": value}
        return {self.name: value}


@dataclass
class SweepConfig:
    base: dict[str, Any]  # the training config file's content
    axes: list[Axis]
    out: Path
    overrides: list[str] = field(default_factory=list)  # applied to every cell
    episodes: int = 50
    seed_start: int = 100_000
    denoising_steps: int | None = None
    workers: int = 1
    horizon: int | None = None  # None: the task's
    command: str = ""


def cell_name(axes: list[Axis], values: tuple[Any, ...]) -> str:
    return "__".join(f"{a.name.split('.')[-1]}-{v}" for a, v in zip(axes, values, strict=True))


def cell_config(cfg: SweepConfig, values: tuple[Any, ...]) -> TrainConfig:
    raw = copy.deepcopy(cfg.base)
    for axis, value in zip(cfg.axes, values, strict=True):
        for key, v in axis.overrides(value).items():
            set_override(raw, key, v)
    train = load_train_config(raw, cfg.overrides)
    return train.model_copy(update={"name": cell_name(cfg.axes, values)})


def run_cell(cfg: SweepConfig, values: tuple[Any, ...], progress: bool) -> dict[str, Any]:
    name = cell_name(cfg.axes, values)
    run = cfg.out / name
    report_file = run / "eval.json"
    if report_file.is_file():  # done in an earlier run of the sweep
        return finished_cell(run)
    train_cfg = cell_config(cfg, values)
    trainer = Trainer(train_cfg, run, command=cfg.command)
    resumed = latest_checkpoint(run)  # an interrupted cell continues from its last checkpoint
    if resumed is not None:
        trainer.resume(resumed)
    resumed_at = trainer.step
    model = trainer.fit(progress=progress)
    task = train_cfg.task or "Lift"
    server = PolicyServer({name: load_engine(model)}, ServerConfig(port=0)).start()
    try:
        report = evaluate(
            EvalConfig(
                server=server.target,
                task=task,
                episodes=cfg.episodes,
                seed_start=cfg.seed_start,
                denoising_steps=cfg.denoising_steps,
                horizon=cfg.horizon or task_spec(task).horizon,
                workers=cfg.workers,
            ),
            progress=progress,
        )
    finally:
        server.stop()
    report["sweep"] = {
        "cell": name,
        "axes": {a.name: v for a, v in zip(cfg.axes, values, strict=True)},
        "success_rate": report["success_rate"],
        "success_ci95": report["success_ci95"],
        "successes": report["successes"],
        "episodes": report["episodes"],
        "mean_episode_length": report["mean_episode_length"],
        "latency_p50_ms": report["latency_ms"]["p50"],
        "parameters": trainer.policy.num_parameters(),
        "train_steps": train_cfg.steps,
        "batch_size": train_cfg.batch_size,
        "seed_start": cfg.seed_start,
        "train_s": train_seconds(run),
        "resumed_at_step": resumed_at,
    }
    report_file.write_text(json.dumps(report, indent=2) + "\n")
    return report["sweep"]


def run_sweep(cfg: SweepConfig, progress: bool = True) -> list[dict[str, Any]]:
    cfg.out.mkdir(parents=True, exist_ok=True)
    grid = list(itertools.product(*(a.values for a in cfg.axes)))
    for values in grid:  # validate every cell before spending time on any
        cell_config(cfg, values)
    cells = []
    for i, values in enumerate(grid):
        if progress:
            print(f"sweep: cell {i + 1}/{len(grid)}: {cell_name(cfg.axes, values)}", flush=True)
        cells.append(run_cell(cfg, values, progress))
    write_table(cfg.out / "results", cells, [cfg.command])
    return cells
