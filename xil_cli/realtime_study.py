"""``xil realtime-study`` (docs/realtime.md): success and completion time against injected
latency for every execution strategy, on a model served by ``xil serve``.

Each cell (strategy, latency) runs ``xil eval --realtime`` episodes with the injected latency
alone (``latency="injected"``: the loopback round trip, a few ms on a shared machine, would
add a noisy period to every request) and stores its per-episode rows in
``OUT/cells/<strategy>_<ms>.json``. A rerun resumes: a cell with fewer episodes than asked
runs only the missing seeds, so a study can be grown by rerunning with more ``--episodes``.
Then OUT.md (the table), OUT.json and the plots OUT_success.png, OUT_completion.png and
OUT_smoothness.png are written.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.realtime.base import STRATEGIES, RealtimeOptions
from clients.realtime.rtc import BEYOND
from clients.sim.runner import wilson_interval
from clients.sim.tasks import task_spec
from xil_cli.realtime import LATENCIES_MS


@dataclass
class StudyConfig:
    out: Path  # OUT.md, OUT.json, OUT_*.png, and OUT/cells/
    strategies: tuple[str, ...]
    latencies_ms: tuple[float, ...] = LATENCIES_MS
    episodes: int = 10
    seed_start: int = 100_000
    horizon: int = 200
    task: str = "Lift"
    server: str = ""  # "" = spawn `xil serve --model MODEL` on a free loopback port
    model: Path = Path("models/lift-state-beso")
    model_name: str = ""
    workers: int = 1
    bid_samples: int = 4
    rtc_horizon: int = 0  # RealtimeOptions': 0 = half the chunk
    rtc_method: str = "guided"
    # Every cell's chunks asked with this latency budget instead of the model's default
    # step count (docs/wire.md, "Latency budgets"); None: the default steps.
    deadline_ms: float | None = None
    command: str = ""

    def options(self, strategy: str, latency: float) -> RealtimeOptions:
        """The real-time options of one cell: the injected latency alone, and this study's
        settings of the cell's own strategy (the other strategies' stay at RealtimeOptions'
        defaults, so a cell's stored options change only with what changes the cell)."""
        settings: dict[str, dict[str, Any]] = {
            "bid": {"bid_samples": self.bid_samples},
            "rtc": {"rtc_horizon": self.rtc_horizon, "rtc_method": self.rtc_method},
        }
        own = settings.get(strategy, {})
        return RealtimeOptions(
            strategy=strategy, inject_latency_ms=f"{latency:g}", latency="injected", **own
        )

    def cell_path(self, strategy: str, latency: float) -> Path:
        return self.out / "cells" / f"{strategy}_{latency:g}ms.json"


@contextmanager
def _server(cfg: StudyConfig) -> Iterator[str]:
    """The target to evaluate: ``cfg.server``, or a spawned ``xil serve`` with the defaults."""
    if cfg.server:
        yield cfg.server
        return
    from xil_server.serving.process import served

    with served(cfg.model, env=dict(os.environ)) as target:
        yield target


def run_cell(cfg: StudyConfig, target: str, strategy: str, latency: float) -> dict[str, Any]:
    """The cell's stored rows, topped up to ``cfg.episodes``."""
    from clients.sim.evaluate import EvalConfig, evaluate

    path = cfg.cell_path(strategy, latency)
    cell = json.loads(path.read_text()) if path.exists() else {"per_episode": []}
    have = len(cell["per_episode"])
    rt = cfg.options(strategy, latency)
    stored = (
        None
        if "realtime" not in cell
        else {**cell["realtime"], "deadline_ms": cell.get("deadline_ms")}
    )
    wanted = {**asdict(rt), "deadline_ms": cfg.deadline_ms}
    if stored is not None and stored != wanted:
        changed = sorted(k for k in {*stored, *wanted} if stored.get(k) != wanted.get(k))
        was = ", ".join(f"{k} {stored.get(k)!r}" for k in changed)
        now = ", ".join(f"{k} {wanted.get(k)!r}" for k in changed)
        raise ValueError(
            f"{path} was run with {was}, not {now}: its episodes cannot be topped up with "
            "these options (use another --out)"
        )
    if have < cfg.episodes:
        report = evaluate(
            EvalConfig(
                server=target,
                model=cfg.model_name,
                task=cfg.task,
                episodes=cfg.episodes - have,
                seed_start=cfg.seed_start + have,
                horizon=cfg.horizon,
                workers=cfg.workers,
                realtime=rt,
                deadline_ms=cfg.deadline_ms,
            ),
            progress=False,
        )
        cell = {
            "strategy": strategy,
            "latency_ms": latency,
            "model": report["model"],
            "realtime": report["config"]["realtime"],
            "deadline_ms": cfg.deadline_ms,
            "per_episode": cell["per_episode"] + report["per_episode"],
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(cell, indent=1) + "\n")
    cell["per_episode"] = cell["per_episode"][: cfg.episodes]
    return cell


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def cell_stats(cell: dict[str, Any]) -> dict[str, Any]:
    """One row of the table, from the cell's per-episode rows."""
    rows = cell["per_episode"]
    n, wins = len(rows), sum(r["success"] for r in rows)
    low, high = wilson_interval(wins, n)
    return {
        "strategy": cell["strategy"],
        "latency_ms": cell["latency_ms"],
        "episodes": n,
        "successes": wins,
        "success_rate": wins / max(1, n),
        "success_ci95": [low, high],
        "mean_completion_s": _mean(won := [r["time_s"] for r in rows if r["success"]]),
        # the median too: with few episodes one late success moves the mean by a period or ten
        "median_completion_s": float(np.median(won)) if won else math.nan,
        "mean_idle_steps": _mean([r["idle_steps"] for r in rows]),
        "jump_max": max((r["jump_max"] for r in rows), default=math.nan),
        "jump_mean": _mean([r["jump_mean"] for r in rows]),
        "jerk_rms": _mean([r["jerk_rms"] for r in rows]),
        "requests": sum(r["requests"] for r in rows),
        # rtc: requests made once the queue was dry, the expected delay beyond the chunk
        BEYOND: sum(r.get(BEYOND, 0) for r in rows),
    }


def add_ratios(stats: list[dict[str, Any]]) -> None:
    """Each row's mean completion time over its strategy's at 0 ms (issue 12's criterion:
    at most 1.15 at 200 ms), and its success minus that of 0 ms in points (within 5)."""
    base = {s["strategy"]: s for s in stats if s["latency_ms"] == 0}
    for s in stats:
        zero = base.get(s["strategy"])
        s["completion_ratio_vs_0ms"] = (
            s["mean_completion_s"] / zero["mean_completion_s"] if zero else math.nan
        )
        s["success_points_vs_0ms"] = (
            100 * (s["success_rate"] - zero["success_rate"]) if zero else math.nan
        )


def table(stats: list[dict[str, Any]], cfg: StudyConfig) -> list[str]:
    lines = [
        "| strategy | latency ms | success | vs 0 ms | 95 % CI | completion s mean / median | "
        "vs 0 ms | idle steps | jump max | jump mean | jerk rms /s² |",
        "| --- |" + " ---: |" * 10,
    ]
    for s in stats:
        low, high = s["success_ci95"]
        lines.append(
            f"| {s['strategy']} | {s['latency_ms']:g} | {100 * s['success_rate']:.0f} % "
            f"({s['successes']}/{s['episodes']}) | {s.get('success_points_vs_0ms', math.nan):+.0f} | "
            f"{100 * low:.0f}-{100 * high:.0f} % | "
            f"{s['mean_completion_s']:.2f} / {s['median_completion_s']:.2f} | "
            f"{s.get('completion_ratio_vs_0ms', math.nan):.2f}x | "
            f"{s['mean_idle_steps']:.1f} | {s['jump_max']:.2f} | "
            f"{s['jump_mean']:.3f} | {s['jerk_rms']:.0f} |"
        )
    return lines


def notes(stats: list[dict[str, Any]]) -> list[str]:
    """What the table cannot show: the cells whose rtc requests had the expected delay
    beyond the chunk, so they were made once the queue was dry (docs/realtime.md)."""
    beyond = [s for s in stats if s.get(BEYOND)]
    if not beyond:
        return []
    cells = "; ".join(
        f"{s['strategy']} at {s['latency_ms']:g} ms: {s[BEYOND]} of {s['requests']}" for s in beyond
    )
    return [
        "Requests made with the expected delay beyond the chunk (no count of executed actions "
        f"reaches it, so rtc requested once the queue was dry): {cells}."
    ]


def plot(stats: list[dict[str, Any]], cfg: StudyConfig) -> list[Path]:
    from xil_cli.plots import line_plot

    figures = {
        "success": ("success rate (%)", lambda s: 100 * s["success_rate"]),
        "completion": ("mean completion time of successes (s)", lambda s: s["mean_completion_s"]),
        "smoothness": ("mean jump |a_t - a_{t-1}| (arm dims)", lambda s: s["jump_mean"]),
    }
    paths = []
    for name, (label, value) in figures.items():
        lines = {}
        for strategy in cfg.strategies:
            mine = [s for s in stats if s["strategy"] == strategy]
            lines[strategy] = ([s["latency_ms"] for s in mine], [value(s) for s in mine])
        path = cfg.out.with_name(f"{cfg.out.name}_{name}.png")
        title = f"{cfg.task}: {label.split(' (')[0]}"
        paths.append(line_plot(path, lines, "injected latency (ms)", label, title))
    return paths


def default_strategies() -> tuple[str, ...]:
    """Every strategy."""
    return tuple(STRATEGIES)


def study_from_args(args: Any, command: str) -> int:
    """``xil realtime-study`` (its flags in ``add_study_flags``)."""
    cfg = StudyConfig(
        out=args.out,
        strategies=tuple(s for s in args.strategies.split(",") if s) or default_strategies(),
        latencies_ms=tuple(float(v) for v in args.latencies.split(",") if v),
        episodes=args.episodes,
        seed_start=args.seed_start,
        horizon=args.horizon or task_spec(args.task).horizon,
        task=args.task,
        server=args.server,
        model=args.model,
        model_name=args.model_name,
        workers=args.workers,
        bid_samples=args.bid_samples,
        rtc_horizon=args.rtc_horizon,
        rtc_method=args.rtc_method,
        deadline_ms=args.deadline_ms,
        command=command,
    )
    unknown = [s for s in cfg.strategies if s not in STRATEGIES]
    if unknown:
        raise ValueError(
            f"--strategies {', '.join(unknown)}: expected some of {', '.join(STRATEGIES)}"
        )
    run_study(cfg, progress=not args.quiet)
    print(
        f"xil realtime-study: {cfg.out.with_suffix('.md')}, {cfg.out.with_suffix('.json')}, plots"
    )
    return 0


def run_study(cfg: StudyConfig, progress: bool = True) -> list[dict[str, Any]]:
    stats = []
    model: dict[str, Any] = {}
    with _server(cfg) as target:
        for strategy in cfg.strategies:
            for latency in cfg.latencies_ms:
                cell = run_cell(cfg, target, strategy, latency)
                stats.append(cell_stats(cell))
                if progress:
                    add_ratios(stats)  # against the strategy's 0 ms row, once it ran
                    print(table([stats[-1]], cfg)[-1], flush=True)
                model = cell.get("model", {})
    add_ratios(stats)
    write_results(cfg, stats, model)
    return stats


# What the table says of each strategy's options (sync has none).
_DESCRIBE = {
    "async": lambda rt: f"async threshold {rt.async_threshold:g} of the chunk, {rt.aggregator}",
    "ensemble": lambda rt: f"ensemble m {rt.ensemble_m:g}",
    "bid": lambda rt: f"bid {rt.bid_samples} samples",
    "rtc": lambda rt: (
        f"rtc s = {rt.rtc_horizon or 'half the chunk'} (never below the delay), {rt.rtc_method}"
    ),
}


def settings_text(cfg: StudyConfig) -> str:
    """The settings the study's strategies run with: each described from the options its
    cells get (``StudyConfig.options``)."""
    parts = [_DESCRIBE[s](cfg.options(s, 0)) for s in cfg.strategies if s in _DESCRIBE]
    return f"Strategy settings: {'; '.join(parts)}." if parts else ""


def write_results(cfg: StudyConfig, stats: list[dict[str, Any]], model: dict[str, Any]) -> None:
    from xil.provenance import git_commit

    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    pngs = plot(stats, cfg)
    episodes = sorted({s["episodes"] for s in stats})
    md = [
        f"# Real-time execution on {cfg.task}: success and completion time against latency",
        "",
        f"Written by `{cfg.command}` (docs/realtime.md) at commit {git_commit()}.",
        f"Model: {model.get('name', '?')} ({model.get('runtime', '?')}), served by `xil serve` "
        f"with the default settings. {', '.join(map(str, episodes))} episodes per cell (seeds "
        f"from {cfg.seed_start}), horizon {cfg.horizon} control steps at the model's control "
        "rate. Latency: the injected value alone, fixed per request; the environment advances "
        "one control period per executed action and holds its pose while the queue is dry "
        "(idle steps). Completion time: simulated seconds of the successful episodes; vs 0 ms: "
        "the success difference in points and the mean completion-time ratio against the same "
        "strategy at 0 ms. Jumps (from the first motion on): "
        "L2 norm of a_t - a_{t-1} over the arm dims (holds included); jerk: RMS second "
        "difference / period².",
        settings_text(cfg),
        "",
        *table(stats, cfg),
        "",
        *(line for note in notes(stats) for line in (note, "")),
        *(f"![{p.stem}]({p.name})" for p in pngs),
        "",
    ]
    cfg.out.with_suffix(".md").write_text("\n".join(md))
    cfg.out.with_suffix(".json").write_text(
        json.dumps({"command": cfg.command, "model": model, "cells": stats}, indent=2) + "\n"
    )
