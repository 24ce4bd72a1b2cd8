"""torch eager vs onnxruntime, side by side, for the shipped model and a paper-sized one.

For each model: export it to ONNX (a temporary directory), load both runtimes with the same
thread count, then time them round by round on the same observations at batch 1 and batch 16:
each round calls torch and onnxruntime ``PolicyEngine.predict`` once, and which goes first
alternates between rounds (the second of a pair runs with warmer caches). Whole predictions
are timed (normalization, encoder, every denoising step), not single graph calls.

Both runtimes' worker threads wait the same way: the served onnxruntime session does not
spin (``session.intra_op.allow_spinning`` 0, xil_server/runtime/onnx_runtime.py), so torch's
OpenMP threads are made passive too (``OMP_WAIT_POLICY=PASSIVE``, read when torch loads its
OpenMP runtime, hence set before any import here). Prints a table and, last, one JSON line
(also written to results/benchmarks/runtimes.json).

The paper-sized model (embedding 256, 8 decoder-only layers, two 128 px RGB cameras through
separate ResNet-18 trunks, plus the Lift state) has random weights: latency does not depend
on them.

    python -m benchmarks.runtimes [--threads 2] [--seconds 4]
"""

from __future__ import annotations

import os

# Before torch is imported (below, through xil_server): libgomp reads it once, at load.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import functools
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import paper_sized_model, time_round, write_result
from xil_server.export.onnx import export_model
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.serving.run import default_model_dir


def time_pair(
    engines: dict[str, PolicyEngine],
    batch: int,
    seconds: float,
    min_runs: int = 5,
    steps: int | None = None,
) -> dict[str, list[float]]:
    """Whole predictions (``steps`` denoising steps; None: the model's default) of every
    engine on the same observations, round by round, which goes first alternating; wall ms."""
    any_engine = next(iter(engines.values()))
    obs = example_observations(any_engine.meta, any_engine.normalizer, batch)
    rngs = [np.random.default_rng(i) for i in range(batch)]
    for engine in engines.values():  # warm-up (and, compiled, the compilation)
        engine.predict(obs, steps, rngs)
    times: dict[str, list[float]] = {name: [] for name in engines}
    calls = {name: functools.partial(e.predict, obs, steps, rngs) for name, e in engines.items()}
    flipped = dict(reversed(list(calls.items())))
    start, rounds = time.perf_counter(), 0
    while rounds < min_runs or rounds % 2 or time.perf_counter() - start < seconds:
        time_round(flipped if rounds % 2 else calls, times)  # each goes first half the time
        rounds += 1
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="intra-op threads, both runtimes")
    parser.add_argument("--seconds", type=float, default=4.0, help="per model and batch size")
    args = parser.parse_args()

    result: dict[str, object] = {
        "threads": args.threads,
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"],
        "onnx_allow_spinning": "0",
    }
    print(
        f"{'model':<16}{'batch':>6}{'torch p50':>12}{'onnx p50':>12}{'onnx/torch':>12}{'runs':>7}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        models = {
            "shipped": default_model_dir(),
            "paper_sized": paper_sized_model(Path(tmp) / "paper-sized"),
        }
        for label, path in models.items():
            export_model(path, Path(tmp) / f"{label}-onnx")
            engines = {
                "torch": load_engine(path, threads=args.threads),
                "onnx": load_engine(Path(tmp) / f"{label}-onnx", threads=args.threads),
            }
            result[f"{label}_denoising_steps"] = engines["torch"].steps.default
            for batch in (1, 16):
                times = time_pair(engines, batch, args.seconds)
                t, o = float(np.median(times["torch"])), float(np.median(times["onnx"]))
                key = f"{label}_b{batch}"
                result[f"{key}_torch_p50_ms"] = round(t, 3)
                result[f"{key}_onnx_p50_ms"] = round(o, 3)
                result[f"{key}_onnx_over_torch_ratio"] = round(o / t, 3)
                runs = len(times["torch"])
                print(f"{label:<16}{batch:>6}{t:>10.2f}ms{o:>10.2f}ms{o / t:>12.3f}{runs:>7}")
    write_result("runtimes", result)


if __name__ == "__main__":
    main()
