"""What the gRPC service adds on top of in-process inference, measured side by side.

For each model, starts ``xil serve`` in a subprocess (its own process, as in deployment),
then alternates one in-process ``PolicyEngine.predict`` and one ``Predict`` round trip over
loopback with the same observation, so machine noise hits both alike. Models: the shipped
state model and a two-camera image model (two 128 px RGB cameras through ResNet-18 trunks,
embedding 256, 8 layers; random weights). Prints a table and, last, one JSON line (also written to
results/benchmarks/serve_overhead.json).

    python -m benchmarks.serve_overhead [--requests 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import paper_sized_model, start_server, stop_server, write_result
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.server import default_model_dir


def measure(
    model: Path, requests: int, warmup: int, threads: int
) -> tuple[list[float], list[float]]:
    engine = load_engine(model, threads=threads)
    batch = example_observations(engine.meta, engine.normalizer, 1)
    frame = {k: v[0] for k, v in batch.items()}  # (T, *frame): what a client sends
    proc, target = start_server(["--model", str(model), "--threads", str(threads)])
    local, remote = [], []
    try:
        with PolicyClient(target) as client:
            client.wait_ready()
            for i in range(warmup + requests):
                t0 = time.perf_counter()
                engine.predict(batch, None, [np.random.default_rng(i)])
                t1 = time.perf_counter()
                client.predict(frame, seed=i)
                t2 = time.perf_counter()
                if i >= warmup:
                    local.append((t1 - t0) * 1e3)
                    remote.append((t2 - t1) * 1e3)
    finally:
        stop_server(proc)
    return local, remote


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300, help="per model (images: a third)")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="runtime threads, both sides")
    args = parser.parse_args()

    result: dict[str, object] = {"threads": args.threads}
    print(f"{'model':<16}{'in-process p50':>16}{'gRPC p50':>12}{'overhead':>11}{'ratio':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        models = {
            "shipped": (default_model_dir(), args.requests),
            "two_camera": (
                paper_sized_model(Path(tmp) / "two-camera"),
                max(30, args.requests // 3),
            ),
        }
        for label, (path, n) in models.items():
            local, remote = measure(path, n, args.warmup, args.threads)
            lp, rp = float(np.median(local)), float(np.median(remote))
            result[f"{label}_requests"] = n
            result[f"{label}_in_process_p50_ms"] = round(lp, 3)
            result[f"{label}_grpc_p50_ms"] = round(rp, 3)
            result[f"{label}_grpc_p99_ms"] = round(float(np.percentile(remote, 99)), 3)
            result[f"{label}_overhead_p50_ms"] = round(rp - lp, 3)
            result[f"{label}_grpc_over_in_process_p50_ratio"] = round(rp / lp, 3)
            print(f"{label:<16}{lp:>14.2f}ms{rp:>10.2f}ms{rp - lp:>9.2f}ms{rp / lp:>8.3f}")
    write_result("serve_overhead", result)


if __name__ == "__main__":
    main()
