"""Dynamic batching off, per request and per step, interleaved: concurrent clients with
mixed step counts, alternating windows.

Starts ``xil serve`` three times for the same model, all up for the whole run, with one
runtime thread each (``--threads 1``; a second thread only competes with the other servers
and the clients for the cores): ``off`` (``--max-batch-size 1``), ``request``
(``--max-batch-size 16``, the default mode: a batch is requests of one step count, run start
to end, step counts taking turns) and ``step`` (``--max-batch-size 16 --batching step``:
requests join the running batch at its next denoising step, any step count). Then
``--clients`` threads send ``Predict`` back to back to whichever server the current window
names, client i with denoising steps ``STEPS[i % len(STEPS)]`` (``--steps``, default
2,4,8,16: users choose the step count per request); windows cycle off, request, step, ...
(``--windows`` of ``--window-s`` each), and between two windows the clients drain (no request
in flight) before the next one starts, so every window starts clean and a slow spell of the
machine hits every mode alike. Reports throughput, p50 and p99 per mode and per step count
over its windows, and the ratios (step over request mode's p99: over all requests, and per
step count). Prints a table and, last, one JSON line (also written to
results/benchmarks/batching.json; with other ``--steps``, e.g. 4, to
results/benchmarks/batching_steps_4.json).

    python -m benchmarks.batching [--model DIR] [--clients 16] [--windows 12] [--window-s 2]
        [--steps 2,4,8,16]
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from benchmarks.common import percentiles, start_server, stop_server, write_result
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.run import default_model_dir

MODES = ("off", "request", "step")
DEFAULT_STEPS = "2,4,8,16"
SERVE_ARGS = {
    "off": ["--max-batch-size", "1"],
    "request": ["--max-batch-size", "16", "--batching", "request"],
    "step": ["--max-batch-size", "16", "--batching", "step"],
}


class Windows:
    """Which server the clients talk to now (None: drain), and how many requests are in flight."""

    def __init__(self) -> None:
        self.mode: str | None = None
        self.in_flight = 0
        self.lock = threading.Lock()

    def begin(self) -> str | None:
        with self.lock:
            if self.mode is not None:
                self.in_flight += 1
            return self.mode

    def end(self) -> None:
        with self.lock:
            self.in_flight -= 1

    def drain(self) -> None:
        with self.lock:
            self.mode = None
        while True:
            with self.lock:
                if self.in_flight == 0:
                    return
            time.sleep(0.001)


def run(
    model: Path, clients: int, windows: int, window_s: float, threads: int, steps: list[int]
) -> dict[str, dict[str, float]]:
    engine = load_engine(model, threads=1)
    frame = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    servers = {
        mode: start_server(["--model", str(model), "--threads", str(threads), *SERVE_ARGS[mode]])
        for mode in MODES
    }
    state = Windows()
    # (steps, ms) of every answered request, per mode
    latencies: dict[str, list[tuple[int, float]]] = {mode: [] for mode in MODES}
    errors = dict.fromkeys(MODES, 0)
    done = threading.Event()
    record = threading.Lock()

    def client_loop(i: int) -> None:
        n_steps = steps[i % len(steps)]
        conns = {mode: PolicyClient(target) for mode, (_, target) in servers.items()}
        for conn in conns.values():
            conn.predict(frame, steps=n_steps)  # connect and warm up
        while not done.is_set():
            mode = state.begin()
            if mode is None:
                time.sleep(0.001)
                continue
            t0 = time.perf_counter()
            try:
                conns[mode].predict(frame, steps=n_steps, seed=i)
                with record:
                    latencies[mode].append((n_steps, (time.perf_counter() - t0) * 1e3))
            except Exception:
                with record:
                    errors[mode] += 1
            finally:
                state.end()
        for conn in conns.values():
            conn.close()

    workers = [threading.Thread(target=client_loop, args=(i,)) for i in range(clients)]
    elapsed = dict.fromkeys(MODES, 0.0)
    try:
        for w in workers:
            w.start()
        time.sleep(2.0)  # every client connected and warmed up
        for window in range(windows):
            mode = MODES[window % len(MODES)]
            t0 = time.perf_counter()
            state.mode = mode
            time.sleep(window_s)
            state.drain()  # requests begun in the window finish; their time counts
            elapsed[mode] += time.perf_counter() - t0
    finally:
        done.set()
        for w in workers:
            w.join()
        for proc, _ in servers.values():
            stop_server(proc)
    return {mode: summary(latencies[mode], elapsed[mode], errors[mode], steps) for mode in MODES}


def summary(
    latencies: list[tuple[int, float]], seconds: float, errors: int, steps: list[int]
) -> dict[str, float]:
    """Throughput and percentiles over all requests of a mode, and p50 / p99 per step count."""
    out: dict[str, float] = {
        "throughput_rps": len(latencies) / seconds,
        "requests": len(latencies),
        "seconds": round(seconds, 3),
        "errors": errors,
        **percentiles([ms for _, ms in latencies]),
    }
    for n in sorted(set(steps)):
        of_n = [ms for s, ms in latencies if s == n]
        if of_n:
            p = percentiles(of_n)
            out[f"steps{n}_p50"], out[f"steps{n}_p99"] = p["p50"], p["p99"]
    return out


def per_steps_p99_ratios(r: dict[str, dict[str, float]], steps: list[int]) -> dict[str, float]:
    """Step over request mode's p99 for each step count. Over all requests, step mode's p99
    is its longest requests' (a request takes its steps x the flight's step time, and the
    short ones, answered sooner, come back more often), request mode's about one round of
    batches for every step count: these say where each mode's tail is."""
    out = {}
    for n in sorted(set(steps)):
        key = f"steps{n}_p99"
        if key in r["step"] and key in r["request"]:
            out[f"steps{n}_p99_step_over_request_ratio"] = r["step"][key] / r["request"][key]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--windows", type=int, default=12, help="windows, cycling the modes")
    parser.add_argument("--window-s", type=float, default=2.0, help="seconds per window")
    parser.add_argument("--threads", type=int, default=1, help="runtime threads per server")
    parser.add_argument("--steps", default=DEFAULT_STEPS, help="step counts, client i the i-th")
    args = parser.parse_args()
    steps = [int(s) for s in args.steps.split(",")]

    r = run(args.model, args.clients, args.windows, args.window_s, args.threads, steps)
    print(
        f"{args.model.name}: {args.clients} clients with steps {args.steps}, {args.windows} "
        f"windows of {args.window_s:g} s cycling {', '.join(MODES)}, {args.threads} thread(s) "
        "per server"
    )
    for mode in MODES:
        m = r[mode]
        per = "  ".join(
            f"{n}: {m.get(f'steps{n}_p50', float('nan')):.1f}" for n in sorted(set(steps))
        )
        print(f"  {mode:<8} {m['throughput_rps']:8.1f} req/s   p50 {m['p50']:8.2f} ms   "
              f"p99 {m['p99']:8.2f} ms   errors {m['errors']:.0f}   p50 by steps {per}")  # fmt: skip
    ratios = {
        "throughput_request_over_off_ratio": r["request"]["throughput_rps"] / r["off"]["throughput_rps"],
        "throughput_step_over_request_ratio": r["step"]["throughput_rps"] / r["request"]["throughput_rps"],
        "p50_step_over_request_ratio": r["step"]["p50"] / r["request"]["p50"],
        "p99_step_over_request_ratio": r["step"]["p99"] / r["request"]["p99"],
        **{f"{mode}_p99_over_p50_ratio": r[mode]["p99"] / r[mode]["p50"] for mode in MODES},
        **per_steps_p99_ratios(r, steps),
    }  # fmt: skip
    for key, value in ratios.items():
        print(f"  {key} {value:.3f}")
    result: dict[str, object] = {
        "model": args.model.name,
        "clients": args.clients,
        "windows": args.windows,
        "window_s": args.window_s,
        "threads": args.threads,
        "steps": steps,
        **{f"{mode}_{k}": round(v, 3) for mode in MODES for k, v in r[mode].items()},
        **{k: round(v, 3) for k, v in ratios.items()},
    }
    # Other step counts than the default mix are another question: their own file.
    default = args.steps == DEFAULT_STEPS
    write_result(
        "batching" if default else f"batching_steps_{args.steps.replace(',', '_')}", result
    )


if __name__ == "__main__":
    main()
