"""Dynamic batching on vs off, side by side: 16 concurrent clients for a fixed time each.

Starts ``xil serve`` twice for the same model (``--max-batch-size 16`` and ``1``), runs
``--clients`` threads that each send ``Predict`` back to back for ``--seconds``, and reports
throughput, p50 and p99 for both and the throughput ratio. Prints a table and, last, one JSON
line.

    python -m benchmarks.batching [--model DIR] [--clients 16] [--seconds 15] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

from benchmarks.common import percentiles, start_server, stop_server
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.server import default_model_dir


def run(model: Path, batch: int, clients: int, seconds: float, threads: int) -> dict[str, float]:
    engine = load_engine(model, threads=1)
    frame = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    proc, target = start_server(
        ["--model", str(model), "--threads", str(threads), "--max-batch-size", str(batch)]
    )
    latencies: list[list[float]] = [[] for _ in range(clients)]
    errors = [0] * clients
    start_at = time.monotonic() + 1.0  # everyone starts together, after connecting
    stop_at = start_at + seconds

    def client_loop(i: int) -> None:
        with PolicyClient(target) as client:
            client.predict(frame)  # connect and warm up
            time.sleep(max(0.0, start_at - time.monotonic()))
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                try:
                    client.predict(frame, seed=i)
                except Exception:
                    errors[i] += 1
                    continue
                latencies[i].append((time.perf_counter() - t0) * 1e3)

    try:
        workers = [threading.Thread(target=client_loop, args=(i,)) for i in range(clients)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
    finally:
        stop_server(proc)
    flat = [x for lat in latencies for x in lat]
    return {"throughput_rps": len(flat) / seconds, "errors": sum(errors), **percentiles(flat)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--threads", type=int, default=2, help="server runtime threads")
    args = parser.parse_args()

    on = run(args.model, 16, args.clients, args.seconds, args.threads)
    off = run(args.model, 1, args.clients, args.seconds, args.threads)
    ratio = on["throughput_rps"] / off["throughput_rps"]
    print(
        f"{args.model.name}: {args.clients} clients, {args.seconds:g} s each, {args.threads} threads"
    )
    for label, r in (("batching on ", on), ("batching off", off)):
        print(f"  {label}  {r['throughput_rps']:8.1f} req/s   p50 {r['p50']:8.2f} ms   "
              f"p99 {r['p99']:8.2f} ms   errors {r['errors']:.0f}")  # fmt: skip
    print(f"  throughput ratio (on / off) {ratio:.2f}")
    result = {
        "benchmark": "batching",
        "model": args.model.name,
        "clients": args.clients,
        "seconds": args.seconds,
        **{f"on_{k}": v for k, v in on.items()},
        **{f"off_{k}": v for k, v in off.items()},
        "throughput_on_over_off_ratio": round(ratio, 3),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
