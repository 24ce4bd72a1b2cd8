"""Run the action service until SIGTERM/SIGINT, then drain gracefully."""

from __future__ import annotations

import logging
import os
import signal
import threading
from pathlib import Path

from grpc_health.v1 import health_pb2

from xil_server.runtime.engine import load_engine
from xil_server.serving.service import ServerLimits, build_server

log = logging.getLogger("xil.serve")

# The model shipped in the repository (``models/``), served when no --model is given.
SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "lift-state-beso"


def default_model_dir() -> Path:
    return Path(os.environ.get("XIL_MODEL", SHIPPED_MODEL))


def serve(
    model: Path | None,
    host: str = "127.0.0.1",
    port: int = 50051,
    name: str | None = None,
    device: str = "cpu",
    grace_s: float = 5.0,
    limits: ServerLimits | None = None,
    ready_file: Path | None = None,
    threads: int | None = 1,
) -> None:
    """``threads``: the runtime's intra-op threads. 1 by default: at batch 1 a second thread gains
    little, and when a simulator or another process shares the cores, spinning threads are
    several times slower (see benchmarks/serve_overhead.py). None keeps torch's default."""
    path = Path(model) if model is not None else default_model_dir()
    engine = load_engine(path, device=device, threads=threads)
    model_name = name or engine.meta.name
    server, bound, health_servicer = build_server(
        {model_name: engine}, f"{host}:{port}", limits=limits
    )
    server.start()
    log.info(
        "serving %s (%s runtime, %s) on %s:%d",
        model_name,
        engine.runtime.name,
        "+".join(engine.config.components().values()),
        host,
        bound,
    )
    print(
        f"xil serve: {model_name} ({engine.runtime.name}) listening on {host}:{bound}", flush=True
    )
    if ready_file is not None:
        Path(ready_file).write_text(f"{bound}\n")

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: draining", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    stop.wait()
    health_servicer.enter_graceful_shutdown()
    health_servicer.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
    server.stop(grace_s).wait()
    print("xil serve: stopped", flush=True)
