"""The ``xil serve`` process: load the configured models, serve them until SIGTERM/SIGINT,
then drain gracefully."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from xil_server.checkpoint import CONFIG_FILE, CheckpointError
from xil_server.memory import M_ARENA_MAX, M_MMAP_THRESHOLD, malloc_trim, mallopt
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving import runtimes
from xil_server.serving.config import ServerConfig
from xil_server.serving.doors.openpi import ANNOUNCEMENT
from xil_server.serving.server import PolicyServer

log = logging.getLogger("xil.serve")

# The model shipped in the repository (``models/``), served when no model is configured.
SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "lift-state-beso"


def default_model_dir() -> Path:
    return Path(os.environ.get("XIL_MODEL", SHIPPED_MODEL))


def load_engine_for(path: Path, config: ServerConfig) -> PolicyEngine:
    """``path`` in the configured runtime (``--runtime``, see :mod:`.runtimes`)."""
    path = runtimes.resolve(Path(path), config)
    return load_engine(
        path, config.device, config.threads, config.instruction_cache, config.compile
    )


def load_models(config: ServerConfig) -> dict[str, PolicyEngine]:
    """Every configured model, or a refusal naming the model that cannot be loaded."""
    if config.models is not None:
        dirs = sorted(p for p in Path(config.models).iterdir() if (p / CONFIG_FILE).is_file())
        if not dirs:
            raise CheckpointError(f"{config.models}: no model directories (with {CONFIG_FILE})")
        return {d.name: load_engine_for(d, config) for d in dirs}
    path = Path(config.model) if config.model is not None else default_model_dir()
    engine = load_engine_for(path, config)
    return {config.model_name or engine.meta.name: engine}


# 8 MiB, not less: a model's own buffers at small batches stay below it (a 128 px camera's
# first convolution is 1 MiB at batch 1) and are reused from the heap; mapped, each would
# cost its page faults again on every request (benchmarks/serve_overhead.py shows it for
# the two-camera model). Near-limit requests (16 MiB in benchmarks.load --hostile, 64 MiB by
# default) are mapped and returned.
LARGE_BUFFER_BYTES = 8 << 20
TRIM_EVERY_S = 5.0


def return_large_buffers() -> bool:
    """Serve allocations of 8 MiB and more with their own mmap, returned to the system on
    free. glibc's default threshold rises after a large buffer is freed, so the next large
    request messages land in the heap, fragment it, and the server's resident memory grows
    round after round of near-limit requests.

    Every thread allocates from the one main arena: with a fixed threshold glibc also stops
    raising its trim threshold, and a thread arena (each RPC thread that runs a request
    inline gets one) then hands its free top back and faults it in again on every request.
    A no-op (False) off glibc."""
    return mallopt((M_ARENA_MAX, 1), (M_MMAP_THRESHOLD, LARGE_BUFFER_BYTES))


def raise_open_files_limit() -> tuple[int, int]:
    """Raise this process's soft limit on open files to its hard limit and return (soft,
    hard) as they are then. Every connection, finished or half-open, holds a descriptor;
    the common soft default of 1024 is reached by a thousand half-sent handshakes, after
    which even a health check cannot be accepted. The hard limit is the operator's (ulimit
    -Hn, a container's nofile): this never goes past it."""
    try:
        import resource
    except ImportError:  # not on this platform (Windows): nothing to raise
        return (-1, -1)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
        except (ValueError, OSError) as err:
            log.warning("cannot raise the open-files limit from %d to %d: %s", soft, target, err)
    return resource.getrlimit(resource.RLIMIT_NOFILE)


def serve(config: ServerConfig, ready_file: Path | None = None) -> None:
    """``config.threads``: the runtime's intra-op threads, 1 by default: at batch 1 a second
    thread gains little, and when a simulator or another process shares the cores, spinning
    threads are many times slower (docs/operations.md, "Threads")."""
    return_large_buffers()
    soft, _ = raise_open_files_limit()
    log.info("open files: at most %d", soft)
    server = PolicyServer(load_models(config), config).start()
    for name, handle in server.models.items():
        components = "+".join(handle.engine.config.components().values())
        log.info("model %s: %s runtime, %s", name, handle.engine.runtime.name, components)
    names = ", ".join(f"{n} ({h.engine.runtime.name})" for n, h in server.models.items())
    scheme = "tls" if config.tls else "insecure"
    print(f"xil serve: {names} listening on {config.host}:{server.port} ({scheme})", flush=True)
    if server.openpi is not None:
        print(f"{ANNOUNCEMENT}{server.openpi.url}", flush=True)
    if server.metrics_port is not None:
        print(f"xil serve: metrics on http://{config.metrics_host}:{server.metrics_port}/metrics")
    if ready_file is not None:
        Path(ready_file).write_text(f"{server.port}\n")

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: draining", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # Wait in short slices: the kernel may deliver SIGTERM to any thread (gRPC's and ours
    # included), and Python runs its handler only when the main thread wakes up; a wait
    # without a timeout could sleep through the signal.
    next_trim = time.monotonic() + TRIM_EVERY_S
    while not stop.wait(0.2):
        if time.monotonic() >= next_trim:
            malloc_trim()
            next_trim = time.monotonic() + TRIM_EVERY_S
    print(f"xil serve: draining (up to {config.drain_s:g} s for in-flight requests)", flush=True)
    finished = server.drain()
    left = "" if finished else " (grace period over: open work was cancelled)"
    print(f"xil serve: stopped{left}", flush=True)
    exit_promptly()


def exit_promptly(wait_s: float = 1.0) -> None:
    """Exit now even if a thread is still stuck in a call that gRPC failed to end: Python
    joins non-daemon threads (gRPC's pool) at exit, and one stuck call would keep the process
    up after the drain. Every call was cancelled by then, so nothing is lost."""
    deadline = time.monotonic() + wait_s
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
    stuck = [t.name for t in threading.enumerate() if t.is_alive() and not t.daemon]
    if len(stuck) > 1:  # the main thread is always there
        log.warning("exiting with %d threads still in calls", len(stuck) - 1)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
