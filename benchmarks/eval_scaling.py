"""Evaluation throughput with 1 and 2 workers (``xil eval --workers``, or ``--ray`` tasks).

Serves the shipped Lift state model (``models/lift-state-beso``, BESO, 4 denoising steps) with
``xil serve`` on this machine, so the server shares the cores with the simulators, and runs
the same seeded Lift episodes through ``clients.sim.evaluate`` with 1 worker and with 2,
alternating the order round by round (1, 2 then 2, 1) so a slow spell of the machine hits both
alike. Every run is a fresh evaluation (workers started, environments built, episodes run,
workers stopped); the driver notes when each episode's result arrives. A run's episodes per
minute are counted after every worker's first episode (``steady``: start-up and each worker's
environment build left out), and over the whole evaluation (``end_to_end``: what one
``xil eval`` of that many episodes takes). The figures per worker count are medians over
rounds. Prints one line per run and, last, one JSON line (also written to
results/benchmarks/eval_scaling.json; with ``--executor ray``, eval_scaling_ray.json).

    python -m benchmarks.eval_scaling [--rounds 3] [--episodes 24] [--executor processes|ray]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

import clients.sim.runner as runner
from benchmarks.common import ROOT, start_server, stop_server, write_result
from clients.sim.evaluate import EvalConfig, evaluate
from training.distributed import available_cores

MODEL = ROOT / "models" / "lift-state-beso"
SEED = 100_000
NAMES = {1: "one", 2: "two"}


@contextmanager
def arrivals() -> Iterator[list[float]]:
    """When each episode's result reaches the driver (perf_counter), through the runner's
    progress line, which it calls once per finished episode."""
    times: list[float] = []
    shown = runner._progress

    def note(done: int, total: int, successes: int) -> None:
        times.append(time.perf_counter())

    runner._progress = note
    try:
        yield times
    finally:
        runner._progress = shown


def run_once(target: str, workers: int, episodes: int, executor: str) -> dict[str, Any]:
    """One evaluation with ``workers`` workers: its episodes per minute, steady and whole."""
    cfg = EvalConfig(
        server=target,
        episodes=episodes,
        seed_start=SEED,
        workers=workers,
        ray="local" if executor == "ray" else None,
    )
    with arrivals() as times:
        start = time.perf_counter()
        report = evaluate(cfg, progress=True)
        seconds = time.perf_counter() - start
    if len(times) != episodes or report["episodes"] != episodes:
        raise RuntimeError(f"{len(times)} results for {episodes} episodes")
    warm = times[workers - 1]  # every worker has finished one episode
    return {
        "steady": 60 * (episodes - workers) / (times[-1] - warm),
        "end_to_end": 60 * episodes / seconds,
        "startup_s": warm - start,
        "successes": report["successes"],
    }


def run(rounds: int, episodes: int, executor: str) -> dict[str, object]:
    counts = [1, 2]
    runs: dict[int, list[dict[str, Any]]] = {n: [] for n in counts}
    proc, target = start_server(["--model", str(MODEL)])
    try:
        for r in range(rounds):
            for n in counts if r % 2 == 0 else counts[::-1]:
                result = run_once(target, n, episodes, executor)
                runs[n].append(result)
                print(
                    f"round {r + 1}: {n} worker(s): {result['steady']:6.1f} episodes/min "
                    f"steady, {result['end_to_end']:6.1f} end to end, start-up "
                    f"{result['startup_s']:.1f} s",
                    flush=True,
                )
    finally:
        stop_server(proc)
    successes = {r["successes"] for n in counts for r in runs[n]}
    if len(successes) != 1:  # the same seeded episodes must play out alike in every run
        raise RuntimeError(f"runs disagree on successes: {sorted(successes)}")

    def median(n: int, key: str) -> float:
        return float(np.median([r[key] for r in runs[n]]))

    one, two = NAMES[1], NAMES[2]
    return {
        "model": "models/lift-state-beso (served by xil serve on this machine, 1 thread)",
        "task": "Lift",
        "executor": executor,
        "episodes_per_run": episodes,
        "rounds": rounds,
        "cores": available_cores(),
        "successes_per_run": successes.pop(),
        **{
            f"{NAMES[n]}_worker{'s' if n > 1 else ''}_{key}_episodes_per_min": round(
                median(n, key), 1
            )
            for n in counts
            for key in ("steady", "end_to_end")
        },
        **{f"{NAMES[n]}_startup_s": round(median(n, "startup_s"), 2) for n in counts},
        **{
            f"{NAMES[n]}_runs": [
                {k: round(v, 2) for k, v in r.items() if k != "successes"} for r in runs[n]
            ]
            for n in counts
        },
        f"end_to_end_{two}_over_{one}_ratio": round(
            median(2, "end_to_end") / median(1, "end_to_end"), 3
        ),
        f"{two}_over_{one}_episodes_per_min_ratio": round(
            median(2, "steady") / median(1, "steady"), 3
        ),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="runs of each worker count")
    p.add_argument("--episodes", type=int, default=24, help="episodes per run")
    p.add_argument("--executor", choices=["processes", "ray"], default="processes")
    a = p.parse_args()
    if a.rounds < 1 or a.episodes < 6:
        raise SystemExit("--rounds must be at least 1 and --episodes at least 6")
    name = "eval_scaling" if a.executor == "processes" else "eval_scaling_ray"
    write_result(name, run(a.rounds, a.episodes, a.executor))


if __name__ == "__main__":
    main()
