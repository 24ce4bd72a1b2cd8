"""What the gRPC service adds on top of in-process inference, measured side by side, and
where that time goes.

For each model, starts ``xil serve`` in a subprocess (its own process, as in deployment) and
a bare gRPC echo server (``--echo-server``: grpcio's thread-pool server, a raw-bytes handler
that answers a fixed response as long as Predict's, nothing else), then alternates, round by
round, one in-process ``PolicyEngine.predict``, one ``Predict`` round trip over loopback
with the same observation, and one echo round trip (and one to the same echo on
``grpc.aio``) over a channel with the client's options, each echo after an in-process call
of its own as Predict is, so machine noise hits all alike. Where a Predict's time goes (means over the measured
requests, ms):

- ``client_encode``: ``PolicyClient.request`` (select, cast and encode the observations);
- ``client_decode``: decoding the response's chunk (timed alone on a real response);
- ``server_receive``: in the server, from a thread taking the call until its message is in
  hand (``xil_call_phase_seconds{phase="receive"}``: the wait for the message, one thread
  hand-off);
- ``server_codec``, ``server_queue``, ``server_inference``: the phases of
  ``xil_request_phase_seconds`` (decode and checks; queue wait; the model call's own timer);
- ``server_other``: the rest of the handler (``xil_call_phase_seconds{phase="handler"}``
  minus the phases above: parsing, the batcher's bookkeeping, the engine outside its timer,
  building the response);
- ``transport``: the rest of the round trip (gRPC's serialization, HTTP/2 over loopback,
  the server's thread hand-off from its polling thread to a handler thread, the client
  thread's wake-up); ``echo`` is that floor measured on its own, and ``echo_aio`` the same
  echo on ``grpc.aio`` (one event loop, no thread pool), what a move to it could gain.

Models: the shipped state model and a two-camera image model (two 128 px RGB cameras
through ResNet-18 trunks, embedding 256, 8 layers; random weights). Prints a table and,
last, one JSON line (also written to results/benchmarks/serve_overhead.json).

    python -m benchmarks.serve_overhead [--requests 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from concurrent import futures
from pathlib import Path
from typing import Any

import grpc
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from benchmarks.common import paper_sized_model, start_server, stop_server, write_result
from benchmarks.doors import free_port
from clients.client import PolicyClient, decode_chunk, request_options
from xil.v1 import policy_pb2 as pb
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.process import spawn_server
from xil_server.serving.run import default_model_dir

PHASES = ("queue", "codec", "inference")  # xil_request_phase_seconds, per model
CALL_PHASES = ("receive", "handler")  # xil_call_phase_seconds, method Predict
SPLIT = (
    "client_encode",
    "transport",
    "server_receive",
    "server_codec",
    "server_queue",
    "server_inference",
    "server_other",
    "client_decode",
)
ECHO_METHOD = "/xil.bench.Echo/Echo"


def phase_totals(metrics_port: int) -> dict[str, tuple[float, float]]:
    """(sum of seconds, count) per phase: the model phases of xil_request_phase_seconds
    (all models) and the Predict phases of xil_call_phase_seconds."""
    url = f"http://127.0.0.1:{metrics_port}/metrics"
    with urllib.request.urlopen(url, timeout=10) as response:
        text = response.read().decode()
    totals = {phase: [0.0, 0.0] for phase in (*PHASES, *CALL_PHASES)}
    for family in text_string_to_metric_families(text):
        wanted: tuple[str, ...]
        if family.name == "xil_request_phase_seconds":
            wanted = PHASES
        elif family.name == "xil_call_phase_seconds":
            wanted = CALL_PHASES
        else:
            continue
        for sample in family.samples:
            phase = sample.labels.get("phase", "")
            if phase not in wanted or sample.labels.get("method", "Predict") != "Predict":
                continue
            if sample.name.endswith("_sum"):
                totals[phase][0] += sample.value
            elif sample.name.endswith("_count"):
                totals[phase][1] += sample.value
    return {phase: (s, c) for phase, (s, c) in totals.items()}


def phase_means_ms(
    before: dict[str, tuple[float, float]], after: dict[str, tuple[float, float]]
) -> dict[str, float]:
    """Mean ms per phase over the requests between two readings."""
    out = {}
    for phase in before:
        total = after[phase][0] - before[phase][0]
        count = after[phase][1] - before[phase][1]
        out[phase] = total / count * 1e3 if count else float("nan")
    return out


def serve_echo(response_bytes: int) -> None:
    """The echo server (``--echo-server N``): prints its port, answers N bytes per call."""
    response = b"\0" * response_bytes

    def echo(requests: Iterator[bytes], context: grpc.ServicerContext) -> bytes:
        next(requests)  # like xil's handlers: a request stream of raw bytes, one message
        return response

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    server.add_generic_rpc_handlers((echo_handler(grpc.stream_unary_rpc_method_handler(echo)),))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    server.wait_for_termination()


def serve_echo_aio(response_bytes: int) -> None:
    """The same echo on grpc.aio (``--echo-server N --aio``): one asyncio event loop runs
    the handler, no thread pool."""
    import asyncio

    response = b"\0" * response_bytes

    async def echo(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        return response

    async def run() -> None:
        server = grpc.aio.server()
        server.add_generic_rpc_handlers((echo_handler(grpc.unary_unary_rpc_method_handler(echo)),))
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        print(port, flush=True)
        await server.wait_for_termination()

    asyncio.run(run())


def echo_handler(handler: grpc.RpcMethodHandler) -> grpc.GenericRpcHandler:
    service, method = ECHO_METHOD.strip("/").split("/")
    return grpc.method_handlers_generic_handler(service, {method: handler})


def start_echo(response_bytes: int, aio: bool) -> tuple[subprocess.Popen[bytes], str]:
    command = [sys.executable, "-m", "benchmarks.serve_overhead", "--echo-server"]
    command += [str(response_bytes), *(["--aio"] if aio else [])]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE)
    assert proc.stdout is not None
    return proc, f"127.0.0.1:{proc.stdout.readline().decode().strip()}"


def decode_ms(response: pb.PredictResponse, rounds: int = 200) -> float:
    """Mean ms of decoding ``response``'s chunk, as ``PolicyClient.send`` does."""
    start = time.perf_counter()
    for _ in range(rounds):
        decode_chunk(response.chunk)
    return (time.perf_counter() - start) / rounds * 1e3


def echo_call(
    echo: grpc.UnaryUnaryMultiCallable, payload: bytes, metadata: Any, seed: int
) -> object:
    """One echo round trip, with the call arguments the client gives Predict."""
    return echo(payload, timeout=30, metadata=metadata, wait_for_ready=True)


def start_against(tree: Path, args: list[str]) -> tuple[subprocess.Popen[bytes], str]:
    """``xil serve ARGS`` from another checkout of the code (``--against DIR``): that
    tree first on PYTHONPATH."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return spawn_server(["--port", "0", *args], stdout=subprocess.DEVNULL, env=env)


def measure(
    model: Path, requests: int, warmup: int, threads: int, against: Path | None = None
) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Per measured round (ms): in-process, Predict, the two echoes and, with ``against``,
    Predict to that checkout's server (each after an in-process call of its own, as
    Predict), and the client's encode; and the means (ms) of the server's phases and of
    the client's decode."""
    engine = load_engine(model, threads=threads)
    batch = example_observations(engine.meta, engine.normalizer, 1)
    frame = {k: v[0] for k, v in batch.items()}  # (T, *frame): what a client sends
    metrics_port = free_port()
    args = ["--model", str(model), "--threads", str(threads)]
    proc, target = start_server([*args, "--metrics-port", str(metrics_port)])
    times: dict[str, list[float]] = {"local": [], "remote": [], "encode": []}
    with contextlib.ExitStack() as stack:
        stack.callback(stop_server, proc)
        client = stack.enter_context(PolicyClient(target))
        client.wait_ready()
        request = client.request(frame, request_options(None, 0, ""))
        response = client.stub.Predict(request, timeout=30)
        payload = request.SerializeToString()
        calls: dict[str, Callable[[int], object]] = {}
        for aio in (False, True):
            echo_proc, echo_target = start_echo(response.ByteSize(), aio)
            stack.callback(stop_server, echo_proc)
            # A channel with the client's options, the same metadata and call arguments.
            echo = stack.enter_context(PolicyClient(echo_target)).channel.unary_unary(ECHO_METHOD)
            calls["echo_aio" if aio else "echo"] = functools.partial(
                echo_call, echo, payload, client.metadata
            )
        if against is not None:
            other_proc, other_target = start_against(against, args)
            stack.callback(stop_server, other_proc)
            other = stack.enter_context(PolicyClient(other_target))
            other.wait_ready()
            calls["against"] = lambda i: other.send(
                other.request(frame, request_options(None, i, ""))
            )
        for name in calls:
            times[name] = []
        for i in range(warmup + requests):
            if i == warmup:
                before = phase_totals(metrics_port)
            t0 = time.perf_counter()
            engine.predict(batch, None, [np.random.default_rng(i)])
            t1 = time.perf_counter()
            options = request_options(None, i, "")
            client.send(client.request(frame, options))  # = client.predict
            t2 = time.perf_counter()
            if i >= warmup:
                times["local"].append((t1 - t0) * 1e3)
                times["remote"].append((t2 - t1) * 1e3)
            for name, call in calls.items():
                # After an in-process call too: each meets the same idle server threads
                # and busy client as Predict (not a warm channel).
                engine.predict(batch, None, [np.random.default_rng(i)])
                t0 = time.perf_counter()
                call(i)
                if i >= warmup:
                    times[name].append((time.perf_counter() - t0) * 1e3)
        phases = phase_means_ms(before, phase_totals(metrics_port))
        for _ in range(requests):  # the client's encode on its own, after the rounds
            t0 = time.perf_counter()
            client.request(frame, request_options(None, 0, ""))
            times["encode"].append((time.perf_counter() - t0) * 1e3)
        phases["client_decode"] = decode_ms(response)
    return times, phases


def split(times: dict[str, list[float]], phases: dict[str, float]) -> dict[str, float]:
    """Mean ms of each part of a Predict round trip (SPLIT); they add up to its mean."""
    handler = phases["handler"]
    out = {
        "client_encode": float(np.mean(times["encode"])),
        "server_receive": phases["receive"],
        "server_codec": phases["codec"],
        "server_queue": phases["queue"],
        "server_inference": phases["inference"],
        "client_decode": phases["client_decode"],
    }
    out["server_other"] = handler - sum(out[f"server_{p}"] for p in ("receive", *PHASES))
    out["transport"] = (
        float(np.mean(times["remote"])) - handler - out["client_encode"] - out["client_decode"]
    )
    return {k: out[k] for k in SPLIT}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300, help="per model (images: a third)")
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1, help="runtime threads, both sides")
    parser.add_argument("--echo-server", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument(
        "--against",
        type=Path,
        default=None,
        help="another checkout of the code (e.g. from `git archive COMMIT`): its `xil serve` "
        "too, interleaved; writes serve_overhead_against.json",
    )
    parser.add_argument("--aio", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo_server is not None:
        (serve_echo_aio if args.aio else serve_echo)(args.echo_server)
        return

    result: dict[str, object] = {"threads": args.threads}
    splits: dict[str, dict[str, float]] = {}
    head = ("in-process p50", "gRPC p50", "overhead", "ratio", "echo p50", "aio echo p50")
    print(f"{'model':<12}" + "".join(f"{h:>15}" for h in head))
    with tempfile.TemporaryDirectory() as tmp:
        models = {
            "shipped": (default_model_dir(), args.requests),
            "two_camera": (
                paper_sized_model(Path(tmp) / "two-camera"),
                max(30, args.requests // 3),
            ),
        }
        for label, (path, n) in models.items():
            times, phases = measure(path, n, args.warmup, args.threads, args.against)
            local, remote = times["local"], times["remote"]
            lp, rp = float(np.median(local)), float(np.median(remote))
            ep, ap = (float(np.median(times[k])) for k in ("echo", "echo_aio"))
            splits[label] = split(times, phases)
            result[f"{label}_requests"] = n
            result[f"{label}_in_process_p50_ms"] = round(lp, 3)
            result[f"{label}_grpc_p50_ms"] = round(rp, 3)
            result[f"{label}_in_process_mean_ms"] = round(float(np.mean(local)), 3)
            result[f"{label}_grpc_mean_ms"] = round(float(np.mean(remote)), 3)
            result[f"{label}_grpc_p99_ms"] = round(float(np.percentile(remote, 99)), 3)
            result[f"{label}_overhead_p50_ms"] = round(rp - lp, 3)
            result[f"{label}_grpc_over_in_process_p50_ratio"] = round(rp / lp, 3)
            result[f"{label}_echo_p50_ms"] = round(ep, 3)
            result[f"{label}_echo_aio_p50_ms"] = round(ap, 3)
            # Issue 30's goal (<= 1.3): what Predict adds to the model call / gRPC's own floor.
            result[f"{label}_overhead_over_echo_p50_ratio"] = round((rp - lp) / ep, 3)
            for part, ms in splits[label].items():
                result[f"{label}_{part}_mean_ms"] = round(ms, 3)
            # What the round trip adds outside the server's model call (its mean minus the
            # call's own timer and the queue), and how much slower the same model ran inside
            # the server than in this process: both processes share the machine's caches, and
            # this one's in-process calls (one before each Predict and each echo) evict the
            # server's model between its calls; that part is not the service's code.
            parts = splits[label]
            service = float(np.mean(remote)) - parts["server_inference"] - parts["server_queue"]
            result[f"{label}_outside_model_call_mean_ms"] = round(service, 3)
            excess = parts["server_inference"] - float(np.mean(local))
            result[f"{label}_model_call_excess_mean_ms"] = round(excess, 3)
            row = [f"{ms:.2f}ms" for ms in (lp, rp, rp - lp)] + [f"{rp / lp:.3f}"]
            row += [f"{ms:.2f}ms" for ms in (ep, ap)]
            print(f"{label:<12}" + "".join(f"{cell:>15}" for cell in row))
            if args.against is not None:
                op = float(np.median(times["against"]))
                result[f"{label}_against_grpc_p50_ms"] = round(op, 3)
                result[f"{label}_against_overhead_p50_ms"] = round(op - lp, 3)
                result[f"{label}_grpc_over_against_p50_ratio"] = round(rp / op, 3)
                print(f"{label:<12}{'against':>15}{op:>13.2f}ms{op - lp:>13.2f}ms")
    print("\nwhere a Predict round trip's time goes (means, ms; see the module docstring)")
    names = [part.replace("server_", "").replace("client_", "") for part in SPLIT]
    print(f"{'model':<12}" + "".join(f"{n:>11}" for n in names))
    for label, parts in splits.items():
        print(f"{label:<12}" + "".join(f"{ms:>11.3f}" for ms in parts.values()))
    if args.against is not None:
        result["against"] = str(args.against)
    write_result("serve_overhead_against" if args.against else "serve_overhead", result)


if __name__ == "__main__":
    main()
