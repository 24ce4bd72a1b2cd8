"""What real-time chunking costs: p50 of an RTC request over a plain one at the same step count.

For the shipped model (and its ONNX export), at batch 1 and batch 16, the model call a
request (or a batch of 16 requests) makes, ``PolicyEngine.predict``, is timed round by round
for each candidate: plain, hard inpainting, and guided inpainting (torch only: onnxruntime
has no vector-Jacobian product). The order of the candidates rotates between rounds, so a
slow spell of the machine hits them alike. Each RTC row continues a previous chunk of its
own (3 actions executed, delay 3, horizon 5). Then, through a real ``xil serve`` process
(torch), the same comparison for whole Predict round trips at batch 1.

Goal (issue 12): guided <= 2.2x plain. Prints a table and, last, one JSON line (also written
to results/benchmarks/rtc.json).

    python -m benchmarks.rtc [--threads 1] [--seconds 4]
"""

from __future__ import annotations

import os

# Before torch is imported (below, through xil_server): libgomp reads it once, at load.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import functools
import json
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from benchmarks.common import start_server, stop_server, time_round, write_result
from clients.client import PolicyClient, RtcPrefix
from xil_server.export.onnx import export_model
from xil_server.rtc import Prefix
from xil_server.runtime.engine import PolicyEngine, example_observations, load_engine
from xil_server.serving.run import default_model_dir

EXECUTED, DELAY, HORIZON = 3, 3, 5


def interleaved(
    calls: Mapping[str, Callable[[], object]], seconds: float, min_rounds: int = 10
) -> dict[str, list[float]]:
    """Rounds of every call, the order rotated each round, for ``seconds`` (and at least
    ``min_rounds``, a multiple of the number of calls so each goes first as often)."""
    for call in calls.values():  # warm-up
        call()
    names = list(calls)
    times: dict[str, list[float]] = {name: [] for name in names}
    start, rounds = time.perf_counter(), 0
    while rounds < min_rounds or rounds % len(names) or time.perf_counter() - start < seconds:
        order = names[rounds % len(names) :] + names[: rounds % len(names)]
        time_round({name: calls[name] for name in order}, times)
        rounds += 1
    return times


def engine_calls(engine: PolicyEngine, batch: int) -> dict[str, Callable[[], object]]:
    obs = example_observations(engine.meta, engine.normalizer, batch)
    steps = engine.steps.default
    previous = engine.predict(obs, steps, [np.random.default_rng(b) for b in range(batch)])
    rngs = [np.random.default_rng(100 + b) for b in range(batch)]
    calls: dict[str, Callable[[], object]] = {
        "plain": functools.partial(engine.predict, obs, steps, rngs)
    }
    for method in engine.rtc_methods:
        prefixes = [Prefix(a[EXECUTED:], DELAY, HORIZON, method) for a in previous.actions]
        calls[method] = functools.partial(engine.predict, obs, steps, rngs, None, prefixes)
    return calls


def server_calls(target: str, engine: PolicyEngine) -> dict[str, Callable[[], object]]:
    client = PolicyClient(target)
    obs = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    previous = client.predict(obs, seed=0).actions[EXECUTED:]
    calls: dict[str, Callable[[], object]] = {"plain": functools.partial(client.predict, obs)}
    for method in client_methods(client):
        prefix = RtcPrefix(previous, EXECUTED, DELAY, HORIZON, method)
        calls[method] = functools.partial(client.predict, obs, prefix=prefix)
    return calls


def client_methods(client: PolicyClient) -> list[str]:
    return list(json.loads(client.info.metadata["rtc.methods"]))


def ratios(times: dict[str, list[float]], key: str, result: dict[str, object], label: str) -> None:
    p50 = {name: float(np.median(t)) for name, t in times.items()}
    row = f"{label:<22}"
    for name in ("plain", "hard", "guided"):
        if name not in p50:
            row += f"{'-':>10}"
            continue
        result[f"{key}_{name}_p50_ms"] = round(p50[name], 3)
        row += f"{p50[name]:>8.2f}ms"
        if name != "plain":
            result[f"{key}_{name}_over_plain_p50_ratio"] = round(p50[name] / p50["plain"], 3)
    print(f"{row}{len(times['plain']):>7}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads, both runtimes")
    parser.add_argument("--seconds", type=float, default=4.0, help="per runtime and batch size")
    args = parser.parse_args()

    model = default_model_dir()
    result: dict[str, object] = {
        "model": model.name,
        "threads": args.threads,
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"],
        "executed_delay_horizon": [EXECUTED, DELAY, HORIZON],
    }
    print(f"{'case':<22}{'plain':>10}{'hard':>10}{'guided':>10}{'rounds':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        export_model(model, Path(tmp) / "onnx")
        engines = {
            "torch": load_engine(model, threads=args.threads),
            "onnx": load_engine(Path(tmp) / "onnx", threads=args.threads),
        }
        result["denoising_steps"] = engines["torch"].steps.default
        for name, engine in engines.items():
            for batch in (1, 16):
                times = interleaved(engine_calls(engine, batch), args.seconds)
                ratios(times, f"{name}_b{batch}", result, f"{name} batch {batch}")
    proc, target = start_server(["--model", str(model), "--threads", str(args.threads)])
    try:
        times = interleaved(server_calls(target, engines["torch"]), args.seconds)
        ratios(times, "server_torch_b1", result, "server torch batch 1")
    finally:
        stop_server(proc)
    # The headline keys of the goal (guided <= 2.2x plain).
    for batch in (1, 16):
        result[f"guided_over_plain_p50_ratio_batch{batch}"] = result[
            f"torch_b{batch}_guided_over_plain_p50_ratio"
        ]
    write_result("rtc", result)


if __name__ == "__main__":
    main()
