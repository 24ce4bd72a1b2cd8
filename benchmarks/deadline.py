"""A latency budget against a fixed step count, as the load rises (RequestOptions.deadline_ms).

The shipped Lift model behind a real server on loopback (step-level batching). At each load
(1, 4 and 16 clients, each sending back to back), rounds alternate two kinds of request:
``deadline_ms`` = the budget, and the fixed step count the budget got at one client (the
choice a user tuning ``denoising_steps`` by hand on an idle server would make). Interleaved
round by round, so the machine's slow spells hit both. Per load: each kind's round-trip
p50/p99 (at the client), the budgeted requests' mean step count, the misses the server
counted (``xil_deadline_misses_total``: arrival at the model to answer, the budget's own
definition), and the ratios p99 / budget. Goal: ``budget_p99_over_budget_ratio`` <= 1 at
every load; the fixed step count passes the budget as clients are added.

    python -m benchmarks.deadline [--budget-ms 30] [--requests 40] [--rounds 3]
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

import grpc
import numpy as np

from benchmarks.common import ROOT, percentiles, write_result
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

MODEL = ROOT / "models" / "lift-state-beso"
LOADS = (1, 4, 16)


def burst(
    target: str, obs: dict[str, np.ndarray], clients: int, requests: int, options: dict[str, Any]
) -> tuple[list[float], list[int]]:
    """``clients`` threads sending ``requests`` Predicts each: round trips (ms), steps run."""
    times: list[float] = []
    steps: list[int] = []
    lock = threading.Lock()
    payload = tensors.encode_map(obs)

    def client(k: int) -> None:
        stub = pb_grpc.PolicyServiceStub(grpc.insecure_channel(target))
        for i in range(requests):
            request = pb.PredictRequest(
                observations=payload, options=pb.RequestOptions(seed=k * requests + i, **options)
            )
            t0 = time.perf_counter()
            chunk = stub.Predict(request, timeout=30).chunk
            with lock:
                times.append((time.perf_counter() - t0) * 1e3)
                steps.append(chunk.denoising_steps)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return times, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--budget-ms", type=float, default=30.0)
    parser.add_argument("--requests", type=int, default=40, help="per client and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    engine = load_engine(MODEL, threads=1)
    server = PolicyServer({"lift": engine}, ServerConfig(port=0)).start()
    obs = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    budget = {"deadline_ms": args.budget_ms}

    def misses() -> float:
        value = server.metrics.registry.get_sample_value(
            "xil_deadline_misses_total", {"model": "lift"}
        )
        return value or 0.0

    try:
        burst(server.target, obs, 1, args.requests, budget)  # the plan learns the idle server
        _, idle_steps = burst(server.target, obs, 1, args.requests, budget)
        fixed = {"denoising_steps": int(np.median(idle_steps))}
        result: dict[str, Any] = {
            "budget_ms": args.budget_ms,
            "fixed_steps": fixed["denoising_steps"],
        }
        print(f"budget {args.budget_ms} ms; fixed step count (the budget's at 1 client): {fixed}")
        for clients in LOADS:
            per_client = max(4, args.requests // clients)
            burst(server.target, obs, clients, per_client, budget)  # follow the new load first
            times: dict[str, list[float]] = {"budget": [], "fixed": []}
            steps: list[int] = []
            missed, answered = 0.0, 0
            for _ in range(args.rounds):
                before = misses()
                t, s = burst(server.target, obs, clients, per_client, budget)
                missed, answered = missed + misses() - before, answered + len(t)
                times["budget"] += t
                steps += s
                times["fixed"] += burst(server.target, obs, clients, per_client, fixed)[0]
            key = f"clients{clients}"
            for kind, values in times.items():
                p = percentiles(values)
                result[f"{key}_{kind}_p50_ms"], result[f"{key}_{kind}_p99_ms"] = p["p50"], p["p99"]
                result[f"{key}_{kind}_p99_over_budget_ratio"] = round(p["p99"] / args.budget_ms, 3)
            result[f"{key}_budget_mean_steps"] = round(float(np.mean(steps)), 2)
            result[f"{key}_budget_miss_fraction"] = round(missed / answered, 4)
            print(
                f"{clients:>2} clients: budget p99 {result[f'{key}_budget_p99_ms']} ms at "
                f"{result[f'{key}_budget_mean_steps']} steps (server misses "
                f"{result[f'{key}_budget_miss_fraction']:.2%}); fixed {fixed['denoising_steps']}"
                f" steps p99 {result[f'{key}_fixed_p99_ms']} ms"
            )
        result["budget_p99_over_budget_ratio"] = max(
            result[f"clients{c}_budget_p99_over_budget_ratio"] for c in LOADS
        )
        result["fixed_p99_over_budget_ratio"] = max(
            result[f"clients{c}_fixed_p99_over_budget_ratio"] for c in LOADS
        )
    finally:
        server.stop()
    write_result("deadline", result)


if __name__ == "__main__":
    main()
