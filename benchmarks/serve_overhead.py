"""What the gRPC service adds on top of in-process inference, measured side by side.

Starts ``xil serve`` for a model in a subprocess (its own process, as in deployment), then
alternates one in-process ``PolicyEngine.predict`` and one ``Predict`` round trip over
loopback with the same observation, so machine noise hits both alike. Prints a table and,
last, one JSON line.

    python benchmarks/serve_overhead.py [--model DIR] [--requests 300] [--steps K]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from clients.client import PolicyClient
from xil_server.runtime.engine import load_engine
from xil_server.serving.server import default_model_dir


def start_server(model: Path, threads: int) -> tuple[subprocess.Popen[bytes], str]:
    ready = Path(tempfile.mkdtemp()) / "port"
    cmd = [sys.executable, "-m", "xil_cli", "serve", "--model", str(model), "--port", "0"]
    cmd += ["--threads", str(threads)]
    proc = subprocess.Popen([*cmd, "--ready-file", str(ready)], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while not ready.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("the server did not start")
        time.sleep(0.05)
    return proc, f"127.0.0.1:{ready.read_text().strip()}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument(
        "--steps", type=int, default=None, help="denoising steps (default: model's)"
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="runtime threads, the same in both processes"
    )
    args = parser.parse_args()

    engine = load_engine(args.model, threads=args.threads)
    history = engine.config.obs_history
    rng = np.random.default_rng(0)
    frame = {
        o.name: rng.normal(size=(history, *o.shape)).astype(o.dtype)
        for o in engine.spec.observations
    }
    batch = {k: v[None] for k, v in frame.items()}
    proc, target = start_server(args.model, args.threads)
    local, remote = [], []
    try:
        with PolicyClient(target) as client:
            client.wait_ready()
            for i in range(args.warmup + args.requests):
                t0 = time.perf_counter()
                engine.predict(batch, args.steps, [np.random.default_rng(i)])
                t1 = time.perf_counter()
                client.predict(frame, steps=args.steps, seed=i)
                t2 = time.perf_counter()
                if i >= args.warmup:
                    local.append((t1 - t0) * 1e3)
                    remote.append((t2 - t1) * 1e3)
    finally:
        proc.terminate()
        proc.wait(timeout=30)

    local_p50, remote_p50 = float(np.median(local)), float(np.median(remote))
    result = {
        "benchmark": "serve_overhead",
        "model": args.model.name,
        "denoising_steps": args.steps or engine.steps.default,
        "requests": args.requests,
        "threads": args.threads,
        "in_process_p50_ms": round(local_p50, 3),
        "in_process_p99_ms": round(float(np.percentile(local, 99)), 3),
        "grpc_p50_ms": round(remote_p50, 3),
        "grpc_p99_ms": round(float(np.percentile(remote, 99)), 3),
        "overhead_p50_ms": round(remote_p50 - local_p50, 3),
        "grpc_over_in_process_p50_ratio": round(remote_p50 / local_p50, 3),
    }
    print(
        f"model {result['model']}, {result['denoising_steps']} denoising steps, "
        f"{args.requests} requests each, interleaved"
    )
    print(
        f"  in-process predict  p50 {local_p50:8.3f} ms   p99 {result['in_process_p99_ms']:8.3f} ms"
    )
    print(f"  gRPC round trip     p50 {remote_p50:8.3f} ms   p99 {result['grpc_p99_ms']:8.3f} ms")
    print(f"  ratio (gRPC / in-process, p50) {result['grpc_over_in_process_p50_ratio']:.3f}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
