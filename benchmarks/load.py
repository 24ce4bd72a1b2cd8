"""Soak test: many concurrent streaming sessions against one server for a fixed time.

Starts ``xil serve`` for a model, then ``--clients`` sessions (spread over ``--processes``
client processes, threads inside each) that each step an episode of observations through
``StreamActions`` until ``--seconds`` have passed, resetting every ``--episode`` frames.
Reports errors, latency percentiles and the server's resident memory after warm-up and at the
end (growth must stay under 10 %). Prints a table and, last, one JSON line. All traffic is on
loopback and the run stops by itself.

    python -m benchmarks.load [--clients 32] [--seconds 60] [--processes 4]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks.common import percentiles, rss_mb, start_server, stop_server
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.server import default_model_dir


def client_process(
    target: str, model: str, sessions: int, stop_at: float, episode: int, out: Any
) -> None:
    engine = load_engine(Path(model), threads=1)
    frames = example_observations(engine.meta, engine.normalizer, episode, seed=1)
    frames = {k: v[:, -1] for k, v in frames.items()}  # (episode, *frame)
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()

    def run(i: int) -> None:
        local: list[float] = []
        with PolicyClient(target, timeout_s=60) as client:
            session = client.session(seed=i)
            step = 0
            while time.monotonic() < stop_at:
                frame = {k: v[step % episode] for k, v in frames.items()}
                t0 = time.perf_counter()
                try:
                    if session.step(frame) is None:
                        raise RuntimeError("no chunk")
                except Exception as err:  # counted and reported, never hidden
                    with lock:
                        errors.append(repr(err)[:200])
                    continue
                local.append((time.perf_counter() - t0) * 1e3)
                step += 1
                if step % episode == 0:
                    session.reset(seed=i + step)
            session.close()
        with lock:
            latencies.extend(local)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.put({"latencies": latencies, "errors": errors})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--processes", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--episode", type=int, default=20, help="frames between resets")
    parser.add_argument("--threads", type=int, default=2, help="server runtime threads")
    args = parser.parse_args()

    proc, target = start_server(["--model", str(args.model), "--threads", str(args.threads)])
    try:
        time.sleep(1.0)
        rss_start = rss_mb(proc.pid)
        stop_at = time.monotonic() + 3.0 + args.seconds  # 3 s to start the clients
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        per = [
            args.clients // args.processes + (i < args.clients % args.processes)
            for i in range(args.processes)
        ]
        workers = [
            ctx.Process(target=client_process, args=(target, str(args.model), n, stop_at, args.episode, out))
            for n in per if n
        ]  # fmt: skip
        for w in workers:
            w.start()
        results = [out.get(timeout=args.seconds + 120) for _ in workers]
        for w in workers:
            w.join(timeout=30)
        rss_end = rss_mb(proc.pid)
    finally:
        stop_server(proc)

    latencies = [x for r in results for x in r["latencies"]]
    errors = [e for r in results for e in r["errors"]]
    growth = (rss_end - rss_start) / rss_start
    summary = {
        "benchmark": "load",
        "model": args.model.name,
        "clients": args.clients,
        "seconds": args.seconds,
        "chunks": len(latencies),
        "chunks_per_s": round(len(latencies) / args.seconds, 1),
        "errors": len(errors),
        **{f"latency_{k}_ms": v for k, v in percentiles(latencies).items()},
        "server_rss_start_mb": round(rss_start, 1),
        "server_rss_end_mb": round(rss_end, 1),
        "server_rss_growth_ratio": round(growth, 4),
    }
    print(f"{args.clients} streaming sessions for {args.seconds:g} s against {args.model.name}")
    print(f"  chunks {summary['chunks']} ({summary['chunks_per_s']}/s), errors {len(errors)}")
    print(f"  latency p50 {summary['latency_p50_ms']} ms, p95 {summary['latency_p95_ms']} ms, "
          f"p99 {summary['latency_p99_ms']} ms")  # fmt: skip
    print(f"  server memory {rss_start:.1f} MB -> {rss_end:.1f} MB ({100 * growth:+.1f} %)")
    for e in errors[:5]:
        print(f"  error: {e}")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
