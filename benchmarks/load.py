"""Soak test: many concurrent streaming sessions against one server, quiet or beside hostile
clients.

Starts ``xil serve`` for a model, then ``--clients`` well-behaved sessions (spread over
``--processes`` client processes, threads inside each) that each step an episode of
observations through ``StreamActions`` for ``--seconds``, resetting every ``--episode``
frames. Reports errors, chunks per second (over the time the sessions really ran), latency
percentiles and the server's resident memory.

``--hostile`` serves all three doors (xil.v1, openpi's websocket, the Open Inference
Protocol) with a token, and runs the sessions three times: quiet, then two passes beside
hostile clients (stalled calls that never send their message, streams aborted after a garbage
first message, undecodable unary calls, sessions cancelled mid-episode, near-limit messages,
and the attacks of :mod:`benchmarks.hostile`: reflection and probe floods, door attacks,
million-key requests, sessions beyond the limit), with good openpi and OIP clients and a
health prober beside the xil.v1 sessions; then rounds of near-limit requests. It reports
good-client errors of every door, the slowest health check, p50 / p99 for both modes,
`xil_active_sessions` before and after, RSS after pass 1 and pass 2, RSS growth per
near-limit round, and how long SIGTERM took to exit. All traffic is on loopback and the run
stops by itself.

    python -m benchmarks.load [--clients 32] [--seconds 60] [--processes 4] [--batching step]
        (results/benchmarks/load_quiet.json: errors, p99_over_p50_ratio)
    python -m benchmarks.load --hostile [--clients 8] [--seconds 10] [--processes 2]
        (results/benchmarks/load.json)
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import queue
import signal
import socket
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from benchmarks import hostile
from benchmarks.common import percentiles, rss_mb, start_server, stop_server, write_result
from clients.client import PolicyClient
from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.run import default_model_dir

PREDICT = "/xil.v1.PolicyService/Predict"
STREAM = "/xil.v1.PolicyService/StreamActions"
NEAR_LIMIT_BYTES = 16 << 20  # the hostile server's message limit (near-limit requests)


TOKEN = "load-benchmark-token"
MODEL_NAME = "policy"


def client_process(
    target: str, model: str, sessions: int, stop_at: float, episode: int, out: Any
) -> None:
    engine = load_engine(Path(model), threads=1)
    frames = example_observations(engine.meta, engine.normalizer, episode, seed=1)
    frames = {k: v[:, -1] for k, v in frames.items()}  # (episode, *frame)
    latencies: list[float] = []
    errors: list[str] = []
    spans: list[tuple[float, float]] = []  # (first step sent, last step answered) per session
    lock = threading.Lock()

    def run(i: int) -> None:
        local: list[float] = []
        with PolicyClient(target, timeout_s=60, token=TOKEN) as client:
            session = client.session(seed=i)
            step = 0
            first = time.time()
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
            last = time.time()
            session.close()
        with lock:
            latencies.extend(local)
            spans.append((first, last))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.put({"latencies": latencies, "errors": errors, "spans": spans})


def good_clients(args: argparse.Namespace, target: str, seconds: float) -> dict[str, Any]:
    """Run the well-behaved sessions for ``seconds``; chunks per second over the wall time
    the sessions actually ran (first step of any to last answer of any), not ``seconds``:
    the client processes take a few seconds to start, and ran less than the window."""
    stop_at = time.monotonic() + 5.0 + seconds  # 5 s for the processes to start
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
    results = [out.get(timeout=seconds + 180) for _ in workers]
    for w in workers:
        w.join(timeout=30)
    latencies = [x for r in results for x in r["latencies"]]
    errors = [e for r in results for e in r["errors"]]
    spans = [s for r in results for s in r["spans"]]
    duration = max(s[1] for s in spans) - min(s[0] for s in spans)
    return {
        "chunks": len(latencies),
        "seconds_measured": round(duration, 2),
        "chunks_per_s": round(len(latencies) / duration, 1),
        "errors": len(errors),
        "error_examples": errors[:3],
        **{f"latency_{k}_ms": v for k, v in percentiles(latencies).items()},
    }


# --------------------------------------------------------------------------- hostile clients


@dataclass(frozen=True)
class Hostile:
    """Where the hostile server listens and what its good clients send."""

    target: str
    url: str  # the openpi door
    token: str
    metrics_port: int
    max_sessions: int
    good_sessions: int
    frame: pb.StreamRequest
    observation: dict[str, np.ndarray]  # the frame's, for the other doors' clients

    @property
    def door_port(self) -> int:
        return int(self.url.rsplit(":", 1)[1])


def hostile_round(server: Hostile) -> None:
    """One of each kind of hostile traffic, each bounded in time."""
    target, frame = server.target, server.frame
    active = scrape(server.metrics_port, "xil_active_sessions")
    # Sessions beyond the limit, only once the good ones are open (they would be refused
    # too otherwise: a limit is a limit), and never in their place.
    beyond = server.max_sessions - int(active) + 8 if active >= server.good_sessions else 0
    hostile.grpc_attacks(target, server.token, beyond)
    hostile.door_attacks(server.door_port, server.url, server.token)
    near_limit_round(target, count=1)
    channel = grpc.insecure_channel(target)
    try:
        # Stalled unary calls: headers, then nothing (cancelled after a while).
        stalled = [channel.stream_stream(PREDICT)(iter(queue.Queue().get, None)) for _ in range(8)]
        # Streams aborted after a garbage first message.
        for _ in range(8):
            q: queue.Queue[bytes | None] = queue.Queue()
            q.put(b"\xff\xfe garbage")
            call = channel.stream_stream(STREAM)(iter(q.get, None))
            time.sleep(0.002)
            call.cancel()
        # Undecodable unary messages.
        for _ in range(8):
            with contextlib.suppress(grpc.RpcError):
                channel.unary_unary(PREDICT)(b"\xff\xff\xff\xff", timeout=5)
        # Sessions cancelled mid-episode.
        reset = pb.StreamRequest(reset=pb.Reset()).SerializeToString()
        for _ in range(4):
            messages = iter([reset, frame.SerializeToString()])
            call = channel.stream_stream(STREAM)(messages)
            with contextlib.suppress(grpc.RpcError, StopIteration):
                next(call)
            call.cancel()
        time.sleep(0.2)
        for call in stalled:
            call.cancel()
    finally:
        channel.close()


def beside(server: Hostile, seconds: float, attack: bool) -> Callable[[], dict[str, Any]]:
    """Start the hostile rounds (if ``attack``), the other doors' good clients and the health
    prober for as long as the good sessions run; returns what stops them and sums them up."""
    stop_at = time.monotonic() + 5.0 + seconds  # as long as the good clients
    obs = server.observation
    tallies = {name: hostile.Tally() for name in ("openpi", "oip", "health")}
    threads = [
        hostile.until(stop_at, hostile.openpi_client(server.url, server.token, obs, tallies["openpi"]), 0.02),
        hostile.until(stop_at, hostile.oip_client(server.target, server.token, MODEL_NAME, obs, tallies["oip"]), 0.02),
        hostile.until(stop_at, lambda: tallies["health"].time(lambda: hostile.health_check(server.target)), 0.1),
    ]  # fmt: skip
    if attack:
        threads.append(hostile.until(stop_at, lambda: hostile_round(server)))

    def finish() -> dict[str, Any]:
        for thread in threads:
            thread.join()
        return {name: tally.summary() for name, tally in tallies.items()}

    return finish


def near_limit_round(target: str, count: int = 4) -> None:
    """Requests just under the message limit (refused without being parsed)."""
    payload = b"\x0a" + b"\xff" * 3 + b"\x01"  # a field header; the bytes are never parsed
    raw = payload + b"\x00" * (NEAR_LIMIT_BYTES - len(payload) - 4096)
    channel = grpc.insecure_channel(target, options=[("grpc.max_send_message_length", -1)])
    try:
        for _ in range(count):
            with contextlib.suppress(grpc.RpcError):
                channel.unary_unary(PREDICT)(raw, timeout=30)
    finally:
        channel.close()


def scrape(port: int, name: str) -> float:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
        for line in reply.read().decode().splitlines():
            if line.startswith(name + " "):
                return float(line.split()[1])
    raise KeyError(name)


def threads_of(pid: int) -> int:
    """The server's thread count (Linux /proc): RPC threads stay once started."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("Threads:"):
            return int(line.split()[1])
    raise RuntimeError(f"no thread count for pid {pid}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hostile_mode(args: argparse.Namespace) -> dict[str, Any]:
    metrics_port, door_port = free_port(), free_port()
    token_file = Path(tempfile.mkdtemp(prefix="xil-load-")) / "tokens"
    token_file.write_text(TOKEN + "\n")
    max_sessions = args.clients + 8
    proc, target = start_server(
        ["--model", str(args.model), "--threads", str(args.threads), "--set", f"model_name={MODEL_NAME}",
         "--max-message-bytes", str(NEAR_LIMIT_BYTES), "--metrics-port", str(metrics_port),
         "--token-file", str(token_file), "--openpi-port", str(door_port),
         "--drain-s", "5", "--set", "first_message_s=2",
         "--set", f"sessions.max_sessions={max_sessions}"]
    )  # fmt: skip
    engine = load_engine(Path(args.model), threads=1)
    frame_obs = {
        k: v[0, -1] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()
    }
    frame = pb.StreamRequest(
        frame=pb.Frame(observations=tensors.encode_map(frame_obs), predict=True)
    )
    server = Hostile(
        target,
        f"ws://127.0.0.1:{door_port}",
        TOKEN,
        metrics_port,
        max_sessions,
        args.clients,
        frame,
        frame_obs,
    )
    result: dict[str, Any] = {}
    try:
        time.sleep(1.0)
        sessions_baseline = scrape(metrics_port, "xil_active_sessions")
        result["rss_start_mb"] = round(rss_mb(proc.pid), 1)
        for name in ("quiet", "hostile_pass1", "hostile_pass2"):
            finish = beside(server, args.seconds, attack=name != "quiet")
            result[name] = good_clients(args, target, args.seconds)
            result[name]["doors"] = finish()
            time.sleep(2.5)  # the first-message bound lets every stalled call go
            result[name]["rss_after_mb"] = round(rss_mb(proc.pid), 1)
            result[name]["server_threads_after"] = threads_of(proc.pid)
        rounds = []
        for _ in range(args.rounds):
            near_limit_round(target)
            time.sleep(0.3)  # the round's buffers are freed
            rounds.append(round(rss_mb(proc.pid), 1))
        result["near_limit_rss_mb"] = rounds
        result["near_limit_growth_last_round_mb"] = round(rounds[-1] - rounds[-2], 2)
        growth = (rounds[-1] - rounds[0]) / (len(rounds) - 1)
        result["near_limit_growth_per_round_mb"] = round(growth, 2)
        time.sleep(2.5)
        result["active_sessions_baseline"] = sessions_baseline
        result["active_sessions_after"] = scrape(metrics_port, "xil_active_sessions")
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        result["sigterm_exit_code"] = proc.wait(timeout=60)
        result["sigterm_exit_s"] = round(time.monotonic() - start, 2)
    finally:
        stop_server(proc)
    p1, p2 = result["hostile_pass1"]["rss_after_mb"], result["hostile_pass2"]["rss_after_mb"]
    result["rss_pass2_over_pass1_ratio"] = round(p2 / p1, 4)
    quiet, loud = result["quiet"], result["hostile_pass2"]
    result["p99_over_p50_quiet_ratio"] = round(quiet["latency_p99_ms"] / quiet["latency_p50_ms"], 2)
    result["p99_over_p50_hostile_ratio"] = round(loud["latency_p99_ms"] / loud["latency_p50_ms"], 2)
    passes = [result[m] for m in ("quiet", "hostile_pass1", "hostile_pass2")]
    result["good_client_errors"] = sum(
        p["errors"] + p["doors"]["openpi"]["errors"] + p["doors"]["oip"]["errors"] for p in passes
    )
    result["health_errors"] = sum(p["doors"]["health"]["errors"] for p in passes)
    result["health_max_ms"] = max(p["doors"]["health"]["latency_max_ms"] for p in passes)
    return result


def quiet_mode(args: argparse.Namespace) -> dict[str, Any]:
    proc, target = start_server(
        ["--model", str(args.model), "--threads", str(args.threads), "--batching", args.batching]
    )
    try:
        time.sleep(1.0)
        rss_start = rss_mb(proc.pid)
        summary = good_clients(args, target, args.seconds)
        rss_end = rss_mb(proc.pid)
    finally:
        stop_server(proc)
    return {
        **summary,
        "server_rss_start_mb": round(rss_start, 1),
        "server_rss_end_mb": round(rss_end, 1),
        "server_rss_growth_ratio": round((rss_end - rss_start) / rss_start, 4),
        "p99_over_p50_ratio": round(summary["latency_p99_ms"] / summary["latency_p50_ms"], 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--processes", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--episode", type=int, default=20, help="frames between resets")
    parser.add_argument("--threads", type=int, default=2, help="server runtime threads")
    parser.add_argument("--hostile", action="store_true", help="beside hostile clients")
    parser.add_argument("--rounds", type=int, default=12, help="near-limit rounds (hostile)")
    parser.add_argument("--batching", choices=("step", "request"), default="step")
    args = parser.parse_args()

    run = hostile_mode if args.hostile else quiet_mode
    result = {
        "mode": "hostile" if args.hostile else "quiet",
        "model": args.model.name,
        "clients": args.clients,
        "seconds": args.seconds,
        **({} if args.hostile else {"batching": args.batching}),
        **run(args),
    }
    for name in ("quiet", "hostile_pass1", "hostile_pass2"):
        part = result.get(name, result) if args.hostile else result
        print(f"{name if args.hostile else 'quiet'}: {part['chunks']} chunks in "
              f"{part['seconds_measured']} s ({part['chunks_per_s']}/s), errors {part['errors']}, "
              f"p50 {part['latency_p50_ms']} ms, p99 {part['latency_p99_ms']} ms")  # fmt: skip
        if not args.hostile:
            break
    # Two files: the quiet soak (32 sessions: errors, p99 / p50) and the hostile one.
    write_result("load" if args.hostile else "load_quiet", result)


if __name__ == "__main__":
    main()
