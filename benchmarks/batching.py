"""Dynamic batching on vs off, interleaved: concurrent clients, alternating windows.

Starts ``xil serve`` twice for the same model, both up for the whole run, with one runtime
thread each (``--threads 1``; a second thread only competes with the other server and the
clients for the cores): one with ``--max-batch-size 16`` (on), one with ``1`` (off). Then
``--clients`` threads send ``Predict`` back to back to whichever server the current window
names; windows alternate on, off, on, off, ... (``--windows`` of ``--window-s`` each), and
between two windows the clients drain (no request in flight) before the next one starts, so
every window starts clean and a slow spell of the machine hits both modes alike. Reports
throughput, p50 and p99 per mode over its windows and the throughput ratio. Prints a table
and, last, one JSON line (also written to results/benchmarks/batching.json).

    python -m benchmarks.batching [--model DIR] [--clients 16] [--windows 10] [--window-s 2]
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

from benchmarks.common import percentiles, start_server, stop_server, write_result
from clients.client import PolicyClient
from xil_server.runtime.engine import example_observations, load_engine
from xil_server.serving.server import default_model_dir

MODES = ("on", "off")
BATCH = {"on": 16, "off": 1}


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
    model: Path, clients: int, windows: int, window_s: float, threads: int
) -> dict[str, dict[str, float]]:
    engine = load_engine(model, threads=1)
    frame = {k: v[0] for k, v in example_observations(engine.meta, engine.normalizer, 1).items()}
    servers = {
        mode: start_server(
            ["--model", str(model), "--threads", str(threads), "--max-batch-size", str(BATCH[mode])]
        )
        for mode in MODES
    }
    state = Windows()
    latencies: dict[str, list[float]] = {mode: [] for mode in MODES}
    errors = dict.fromkeys(MODES, 0)
    done = threading.Event()
    record = threading.Lock()

    def client_loop(i: int) -> None:
        conns = {mode: PolicyClient(target) for mode, (_, target) in servers.items()}
        for conn in conns.values():
            conn.predict(frame)  # connect and warm up
        while not done.is_set():
            mode = state.begin()
            if mode is None:
                time.sleep(0.001)
                continue
            t0 = time.perf_counter()
            try:
                conns[mode].predict(frame, seed=i)
                with record:
                    latencies[mode].append((time.perf_counter() - t0) * 1e3)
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
            mode = MODES[window % 2]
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
    return {
        mode: {
            "throughput_rps": len(latencies[mode]) / elapsed[mode],
            "requests": len(latencies[mode]),
            "seconds": round(elapsed[mode], 3),
            "errors": errors[mode],
            **percentiles(latencies[mode]),
        }
        for mode in MODES
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=default_model_dir())
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--windows", type=int, default=10, help="alternating on/off windows")
    parser.add_argument("--window-s", type=float, default=2.0, help="seconds per window")
    parser.add_argument("--threads", type=int, default=1, help="runtime threads per server")
    args = parser.parse_args()

    r = run(args.model, args.clients, args.windows, args.window_s, args.threads)
    ratio = r["on"]["throughput_rps"] / r["off"]["throughput_rps"]
    print(
        f"{args.model.name}: {args.clients} clients, {args.windows} windows of "
        f"{args.window_s:g} s alternating on/off, {args.threads} thread(s) per server"
    )
    for mode in MODES:
        m = r[mode]
        print(f"  batching {mode:<3}  {m['throughput_rps']:8.1f} req/s   p50 {m['p50']:8.2f} ms   "
              f"p99 {m['p99']:8.2f} ms   errors {m['errors']:.0f}")  # fmt: skip
    print(f"  throughput ratio (on / off) {ratio:.2f}")
    result: dict[str, object] = {
        "model": args.model.name,
        "clients": args.clients,
        "windows": args.windows,
        "window_s": args.window_s,
        "threads": args.threads,
        **{f"{mode}_{k}": round(v, 3) for mode in MODES for k, v in r[mode].items()},
        "throughput_on_over_off_ratio": round(ratio, 3),
    }
    write_result("batching", result)


if __name__ == "__main__":
    main()
