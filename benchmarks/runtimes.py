"""torch eager vs onnxruntime, side by side, for the shipped model and a paper-sized one.

For each model: export it to ONNX (a temporary directory), load both runtimes with the same
thread count, then alternate one torch and one onnxruntime ``PolicyEngine.predict`` on the same
observations at batch 1 and batch 16. Whole predictions are timed (normalization, encoder,
every denoising step), not single graph calls. Prints a table and, last, one JSON line.

The paper-sized model (embedding 256, 8 decoder-only layers, two 128 px RGB cameras through
separate ResNet-18 trunks, plus the Lift state) has random weights: latency does not depend
on them.

    python -m benchmarks.runtimes [--threads 2] [--seconds 4]
"""

from __future__ import annotations

import argparse
import functools
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import paper_sized_model, time_round
from xil_server.export.onnx import export_model
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.serving.server import default_model_dir


def time_pair(
    engines: dict[str, PolicyEngine], batch: int, seconds: float, min_runs: int = 5
) -> dict[str, list[float]]:
    any_engine = next(iter(engines.values()))
    obs = example_observations(any_engine.meta, any_engine.normalizer, batch)
    rngs = [np.random.default_rng(i) for i in range(batch)]
    for engine in engines.values():  # warm-up
        engine.predict(obs, None, rngs)
    times: dict[str, list[float]] = {name: [] for name in engines}
    calls = {name: functools.partial(e.predict, obs, None, rngs) for name, e in engines.items()}
    start = time.perf_counter()
    while len(times["torch"]) < min_runs or time.perf_counter() - start < seconds:
        time_round(calls, times)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="intra-op threads, both runtimes")
    parser.add_argument("--seconds", type=float, default=4.0, help="per model and batch size")
    args = parser.parse_args()

    result: dict[str, object] = {"benchmark": "runtimes", "threads": args.threads}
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
    print(json.dumps(result))


if __name__ == "__main__":
    main()
