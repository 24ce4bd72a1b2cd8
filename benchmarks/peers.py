"""``xil serve`` against a peer: the same engine behind openpi's own websocket server.

openpi's ``WebsocketPolicyServer`` (package ``openpi-server``, the ``bench`` extra) wraps the
shipped model's engine in-process: each message runs ``PolicyEngine.predict`` on one row,
with no validation and no batching. ``xil serve`` serves the same checkpoint with the same
thread count. One client, batch 1, the same observation and seed; the requests alternate one
by one (the order flipping each round), so a noisy spell of the machine hits all alike:

- ``openpi``: openpi-client -> openpi's server (the peer);
- ``xil_predict``: this project's client -> ``xil.v1 Predict``;
- ``xil_openpi_door``: openpi-client -> ``xil serve --openpi-port`` (what openpi users get);
- ``xil_stream``: a ``StreamActions`` session step (this project's client; a session's noise
  follows its frame index, so its actions differ from the others' for the same seed);
- ``in_process``: the same engine called in this process, no server: each server's
  ``*_overhead_p50_ms`` is its p50 minus this one's.

Each server runs in its own process. Prints one JSON line, also written to
results/benchmarks/peers.json (ratios: xil p50 / openpi p50).

    python -m benchmarks.peers [--requests 300] [--warmup 20]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

from benchmarks.common import start_server, stop_server, write_result
from benchmarks.doors import compare, free_port, openpi_door, predict_door, stream_door
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.run import default_model_dir


def serve_openpi(model_dir: Path, port: int) -> None:
    """openpi's server around the engine (run in a subprocess: ``--serve-openpi PORT``)."""
    try:
        from openpi_server.websocket_policy_server import WebsocketPolicyServer
    except ImportError:
        sys.exit("benchmarks.peers needs openpi-server (the bench extra: make bench installs it)")

    engine = load_engine(model_dir, threads=1)
    names = [o.name for o in engine.spec.observations]

    class EnginePolicy:  # openpi_client.base_policy.BasePolicy's one method
        def infer(self, obs: dict) -> dict:
            window = {k: np.asarray(obs[k])[None, None] for k in names}  # (1, 1, *frame)
            rng = np.random.default_rng(int(obs["seed"]))
            return {"actions": engine.predict(window, None, [rng]).actions[0]}

        def reset(self) -> None:
            pass

    WebsocketPolicyServer(EnginePolicy(), host="127.0.0.1", port=port).serve_forever()


def start_openpi(model_dir: Path) -> tuple[subprocess.Popen[bytes], int]:
    port = free_port()
    command = [sys.executable, "-m", "benchmarks.peers", "--serve-openpi", str(port)]
    proc = subprocess.Popen([*command, "--model", str(model_dir)])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # ready once its /healthz answers
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1)
            return proc, port
        except OSError:
            if proc.poll() is not None:
                raise RuntimeError("openpi's server exited") from None
            time.sleep(0.5)
    proc.kill()
    raise RuntimeError("openpi's server did not start within 120 s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--serve-openpi", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    model_dir = args.model or default_model_dir()
    if args.serve_openpi is not None:
        serve_openpi(model_dir, args.serve_openpi)
        return

    engine = load_engine(model_dir, threads=1)
    frame = {k: v[0, 0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    door_port = free_port()
    xil, target = start_server(
        ["--model", str(model_dir), "--threads", "1", "--openpi-port", str(door_port)]
    )
    try:
        peer, peer_port = start_openpi(model_dir)
    except BaseException:
        stop_server(xil)  # not left running when openpi's server cannot start
        raise
    try:
        with PolicyClient(target) as client:
            client.wait_ready()
            model = client.info.model
        window = {k: v[None, None] for k, v in frame.items()}  # (1, 1, *frame)
        calls = {
            "openpi": openpi_door(peer_port, target, model, frame),
            "xil_predict": predict_door(target, model, frame),
            "xil_openpi_door": openpi_door(door_port, target, model, frame),
            "xil_stream": stream_door(target, model, frame),
            # The engine alone, in this process: what each server adds is its p50 minus this.
            "in_process": lambda seed: engine.predict(
                window, None, [np.random.default_rng(seed)]
            ).actions[0],
        }
        result = {"model": model} | compare(calls, args.requests, args.warmup)  # vs openpi
        p50 = {name: float(result[f"{name}_p50_ms"]) for name in calls}  # type: ignore[arg-type]
        for name in ("openpi", "xil_predict", "xil_openpi_door", "xil_stream"):
            result[f"{name}_overhead_p50_ms"] = round(p50[name] - p50["in_process"], 3)
    finally:
        stop_server(xil)
        stop_server(peer)
    write_result("peers", result)


if __name__ == "__main__":
    main()
