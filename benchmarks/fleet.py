"""Many robots against the peers: 1, 4 and 16 concurrent robots, each replaying a recorded Lift
episode's observations, against four servers of the shipped model.

The targets, all up for the whole run (one runtime thread per server process):

- ``openpi``: openpi's own websocket server around this project's engine (``openpi-server``,
  built by :mod:`benchmarks.peers`), one openpi-client connection per robot;
- ``xil_door``: ``xil serve``'s openpi websocket door, one openpi-client connection per robot;
- ``xil_stream``: ``xil.v1 StreamActions`` on the same ``xil serve``, one
  :class:`~clients.client.Session` per robot;
- ``xil_replicas``: two ``xil serve`` replicas (the one above and a second) behind
  :class:`~clients.client.PolicyClient`'s round-robin balancing (a comma list of both), one
  session per robot; sessions spread over both (``*_busier_replica_share``: the share of
  StreamActions responses the busier replica answered).

The observations: one seeded Lift episode (seed 100000) played by the shipped model in
robosuite through ``xil eval --execute 1 --record`` against the ``xil serve`` above, once,
then held in memory (44 frames; ``--no-record``, or a machine without robosuite, uses
:func:`~xil_server.runtime.engine.example_observations` instead: ``observations`` says
which). No simulator runs while the robots do: each robot sends the episode's frames in a
loop (robot ``r`` starting at frame ``r``) and executes nothing, so the servers are what is
measured. The robots are threads in ``--processes`` client processes (robot ``r`` in process
``r mod P``; 16 robots = 4 processes of 4 threads), each process keeping one
``PolicyClient`` (one gRPC channel, one HTTP/2 stream per session) for the run.

A robot executes ``--execute`` actions of each chunk (default 1: it re-plans every control
step, as temporal ensembling or real-time chunking do) at the model's control rate
(``control_rate_hz``, 20 Hz), so it needs a chunk every ``execute / rate`` s. Two modes:

- ``paced``: each robot sends its requests on that wall-clock schedule (robots' phases spread
  evenly over one period); a reply that arrives after the next request was due makes that
  step late (``*_late_fraction``), and the next request goes as soon as it arrives;
- ``saturated``: each robot sends its next request as soon as its reply arrives: the
  servers' capacity.

``actions/s`` is the fleet's total: chunks received in the measured window (all robots) x
``execute`` / the window's seconds. Paced, its ceiling is robots x rate (320 at 16 robots):
a server that keeps up reaches it and one that does not falls short; saturated, it is the
action rate the server's answers could feed. ``p50``/``p99`` are of every robot's round trips
in the window, pooled. ``*_mean_batch`` is the ``xil serve`` processes' mean batch size over
the windows (their Prometheus ``xil_batch_size``); ``*_server_cores`` and ``*_client_cores``
are the CPU time the target's server processes and the client processes used over the
measured windows, per second (the machine has ``machine.cpu_count`` cores in all).

The runs interleave: round by round, for each robot count and mode, one window per target,
the targets' order reversing from one group to the next, so a slow spell of the machine hits
all alike. Every ``*_ratio`` is an xil target's figure over openpi's for the same robot count
and mode. Prints one JSON line, also written to results/benchmarks/fleet.json.

    python -m benchmarks.fleet [--robots 1,4,16] [--rounds 3] [--window-s 2] [--processes 4]
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
import traceback
import urllib.request
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import percentiles, start_server, stop_server, write_result
from benchmarks.doors import free_port
from clients.client import PolicyClient

TARGETS = ("openpi", "xil_door", "xil_stream", "xil_replicas")
BASELINE = "openpi"
MODES = ("saturated", "paced")
RECORD_SEED = 100000  # the first test seed of the shipped model's evaluations
Frame = dict[str, np.ndarray]
Step = Callable[[Mapping[str, np.ndarray], int], object]  # (frame, seed) -> the chunk
Key = tuple[str, int, str]  # (target, robots, mode)


@dataclass(frozen=True)
class Endpoints:
    """Where each target listens (loopback)."""

    openpi_port: int  # openpi's server
    door_port: int  # xil serve's openpi door
    target: str  # xil serve, gRPC
    replicas: str  # both xil serve replicas, a comma list
    model: str


@dataclass(frozen=True)
class Plan:
    """One robot's part of a window: from ``start``, ``warmup_s`` unmeasured, then
    ``window_s`` measured (replies arriving in it count); ``period_s`` None: saturated."""

    start: float  # time.monotonic() (CLOCK_MONOTONIC, one clock for every process)
    warmup_s: float
    window_s: float
    period_s: float | None
    phase_s: float = 0.0  # paced: this robot's first request is due at start + phase_s


@dataclass
class RobotStats:
    round_trips_ms: list[float] = field(default_factory=list)  # replies in the window
    chunks: int = 0  # replies received in the window
    late: int = 0  # paced: replies in the window that came after the next request was due
    errors: list[str] = field(default_factory=list)


def drive(
    step: Step, frames: Sequence[Mapping[str, np.ndarray]], plan: Plan, offset: int = 0
) -> RobotStats:
    """One robot: send frames (from ``offset``, looping) until the window ends, paced or back
    to back; returns its :class:`RobotStats`. A failed request ends the robot's window."""
    stats = RobotStats()
    measure_from = plan.start + plan.warmup_s
    end = measure_from + plan.window_s
    due = plan.start + plan.phase_s
    i = 0
    while True:
        if plan.period_s is not None:
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        sent = time.monotonic()
        if sent >= end:
            return stats
        try:
            step(frames[(offset + i) % len(frames)], offset * 1_000_000 + i)
        except Exception as err:  # counted and reported: a fleet benchmark must not hide one
            stats.errors.append(f"{type(err).__name__}: {err}")
            return stats
        done = time.monotonic()
        i += 1
        measured = measure_from <= done < end
        if measured:
            stats.round_trips_ms.append((done - sent) * 1e3)
            stats.chunks += 1
        if plan.period_s is not None:
            due += plan.period_s
            if done > due:  # late: the next request goes now, the schedule restarts from here
                stats.late += measured
                due = done


class _OpenpiRobot:
    """openpi-client (the bench extra), one websocket connection, as openpi's examples use it."""

    def __init__(self, port: int) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.policy = WebsocketClientPolicy("127.0.0.1", port)

    def step(self, frame: Mapping[str, np.ndarray], seed: int) -> object:
        return self.policy.infer({**frame, "seed": seed})["actions"]

    def close(self) -> None:
        self.policy._ws.close()  # openpi-client 0.1.2 has no close of its own


class _SessionRobot:
    """One StreamActions session on the process's channel (seeded: its noise comes from the
    session seed and the frame index)."""

    def __init__(self, client: PolicyClient, seed: int) -> None:
        self.session = client.session(seed=seed)

    def step(self, frame: Mapping[str, np.ndarray], seed: int) -> object:
        chunk = self.session.step(frame)
        if chunk is None:
            raise RuntimeError("the session returned no chunk for a predict frame")
        return chunk.actions

    def close(self) -> None:
        self.session.close()


def connect(
    target: str, robot: int, endpoints: Endpoints, channels: dict[str, PolicyClient]
) -> _OpenpiRobot | _SessionRobot:
    """Robot ``robot``'s client for ``target``; ``channels``: the process's PolicyClients,
    made on first use and kept."""
    if target == "openpi":
        return _OpenpiRobot(endpoints.openpi_port)
    if target == "xil_door":
        return _OpenpiRobot(endpoints.door_port)
    address = {"xil_stream": endpoints.target, "xil_replicas": endpoints.replicas}[target]
    if target not in channels:
        channels[target] = PolicyClient(address, model=endpoints.model, timeout_s=60)
    return _SessionRobot(channels[target], seed=robot)


@dataclass(frozen=True)
class Job:
    target: str
    robots: tuple[int, ...]  # this process's robots (global indices)
    fleet: int  # robots in the whole window (paced phases spread over all of them)
    period_s: float | None
    warmup_s: float
    window_s: float


def run_robots(
    job: Job, start: float, robots: Sequence[Any], frames: Sequence[Frame]
) -> list[RobotStats]:
    """``job``'s robots (connected clients) as threads from ``start``; their stats in order."""
    results: dict[int, RobotStats] = {}

    def run(r: int, robot: Any) -> None:
        phase = 0.0 if job.period_s is None else job.period_s * r / job.fleet
        plan = Plan(start, job.warmup_s, job.window_s, job.period_s, phase)
        results[r] = drive(robot.step, frames, plan, offset=r)

    threads = [
        threading.Thread(target=run, args=(r, robot))
        for r, robot in zip(job.robots, robots, strict=True)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return [results[r] for r in job.robots]


def worker(index: int, endpoints: Endpoints, frames: list[Frame], jobs: Any, replies: Any) -> None:
    """A client process: for each job, connect its robots (one warm-up request each), say
    ready, wait for the start time, run the robots, send back their stats."""
    channels: dict[str, PolicyClient] = {}
    try:
        while (job := jobs.get()) is not None:
            try:
                robots = [connect(job.target, r, endpoints, channels) for r in job.robots]
                for r, robot in zip(job.robots, robots, strict=True):
                    robot.step(frames[r % len(frames)], r)
                replies.put((index, "ready"))
                start = jobs.get()
                if start is None:  # the run was stopped (another process failed)
                    break
                stats = run_robots(job, start, robots, frames)
                for robot in robots:
                    robot.close()
                replies.put((index, stats))
            except Exception:
                replies.put((index, f"error: {traceback.format_exc()}"))
    finally:
        for client in channels.values():
            client.close()


def cpu_seconds(pids: Sequence[int]) -> float:
    """User + system CPU time of processes (all their threads) so far (Linux /proc)."""
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14 and 15)
    return total / os.sysconf("SC_CLK_TCK")


@dataclass
class Window:
    robots: list[RobotStats]  # every robot's stats
    seconds: float  # the measured window
    server_cpu_s: float  # the target's server processes, over the measured window
    client_cpu_s: float  # the client processes, likewise


class Fleet:
    """``processes`` client processes (spawned: no gRPC state crosses a fork)."""

    def __init__(self, processes: int, endpoints: Endpoints, frames: list[Frame]) -> None:
        ctx = mp.get_context("spawn")
        self.replies: Any = ctx.Queue()
        self.jobs: list[Any] = [ctx.Queue() for _ in range(processes)]
        self.procs = [
            ctx.Process(
                target=worker, args=(i, endpoints, frames, self.jobs[i], self.replies), daemon=True
            )
            for i in range(processes)
        ]
        for proc in self.procs:
            proc.start()

    def _collect(self, workers: Sequence[int], timeout_s: float) -> dict[int, Any]:
        got: dict[int, Any] = {}
        deadline = time.monotonic() + timeout_s
        while len(got) < len(workers):
            try:
                index, reply = self.replies.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"client processes silent for {timeout_s:g} s") from None
            if isinstance(reply, str) and reply.startswith("error"):
                raise RuntimeError(f"client process {index}: {reply}")
            got[index] = reply
        return got

    def window(
        self,
        target: str,
        robots: int,
        period_s: float | None,
        warmup_s: float,
        window_s: float,
        server_pids: Sequence[int] = (),
    ) -> Window:
        """One window of ``robots`` robots on ``target`` (robot r in process r mod P), with
        the CPU time of ``server_pids`` and of the client processes over its measured part."""
        n = len(self.procs)
        shares = {w: tuple(range(w, robots, n)) for w in range(min(n, robots))}
        for w, mine in shares.items():
            self.jobs[w].put(Job(target, mine, robots, period_s, warmup_s, window_s))
        self._collect(list(shares), timeout_s=120)  # all connected and answered once
        start = time.monotonic() + 0.05
        for w in shares:
            self.jobs[w].put(start)
        clients = [proc.pid for proc in self.procs if proc.pid is not None]
        cpu = []
        for at in (start + warmup_s, start + warmup_s + window_s):
            time.sleep(max(0.0, at - time.monotonic()))
            cpu.append((cpu_seconds(server_pids), cpu_seconds(clients)))
        done = self._collect(list(shares), timeout_s=120)
        stats = [s for w in shares for s in done[w]]
        (server0, client0), (server1, client1) = cpu
        return Window(stats, window_s, server1 - server0, client1 - client0)

    def close(self) -> None:
        for jobs in self.jobs:
            jobs.put(None)
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


def scrape(port: int) -> dict[str, float]:
    """The sums this benchmark reads from an ``xil serve``'s /metrics: batch sizes and
    StreamActions responses."""
    from prometheus_client.parser import text_string_to_metric_families

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {"batch_sum": 0.0, "batch_count": 0.0, "stream_responses": 0.0}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "xil_batch_size_sum":
                out["batch_sum"] += sample.value
            elif sample.name == "xil_batch_size_count":
                out["batch_count"] += sample.value
            elif sample.name == "xil_responses_total" and sample.labels.get("method") == (
                "StreamActions"
            ):
                out["stream_responses"] += sample.value
    return out


def record_episode(target: str, seed: int = RECORD_SEED) -> list[Frame]:
    """One Lift episode's observation frames: the shipped model played through ``xil eval
    --execute 1 --record`` (robosuite; a frame per control step) against ``target``."""
    from clients import recording

    with tempfile.TemporaryDirectory(prefix="xil-fleet-") as tmp:
        command = [sys.executable, "-m", "xil_cli", "eval", "--server", target, "--episodes"]
        command += ["1", "--seed-start", str(seed), "--execute", "1", "--record", tmp, "--quiet"]
        subprocess.run(command, check=True, capture_output=True, timeout=300)
        (path,) = Path(tmp).glob("*.xilrec")
        frames = recording.read(path).frames
    return [{k: np.array(v) for k, v in f.observations.items()} for f in frames if f.predict]


def example_frames(model_dir: Path, count: int = 44) -> list[Frame]:
    """Without robosuite: the engine's example observations (random, in the model's range)."""
    from xil_server.runtime.engine import example_observations, load_engine

    engine = load_engine(model_dir, threads=1)
    obs = example_observations(engine.meta, engine.normalizer, count, seed=1)
    return [{k: v[i, -1] for k, v in obs.items()} for i in range(count)]


@dataclass(frozen=True)
class Served:
    endpoints: Endpoints
    metrics_ports: tuple[int, int]  # the two xil serve replicas' /metrics
    pids: dict[str, tuple[int, ...]]  # each target's server processes
    info: Any  # the model's PolicyInfo


@contextlib.contextmanager
def servers(model_dir: Path) -> Iterator[Served]:
    """openpi's server and two ``xil serve`` replicas (the first with the openpi door) of
    ``model_dir``, one runtime thread each, for the ``with`` block."""
    from benchmarks.peers import start_openpi

    with contextlib.ExitStack() as stack:
        door_port, metrics = free_port(), (free_port(), free_port())
        common = ["--model", str(model_dir), "--threads", "1"]
        door = ["--openpi-port", str(door_port)]
        first, target = start_server([*common, *door, "--metrics-port", str(metrics[0])])
        stack.callback(stop_server, first)
        second, other = start_server([*common, "--metrics-port", str(metrics[1])])
        stack.callback(stop_server, second)
        peer, peer_port = start_openpi(model_dir)
        stack.callback(stop_server, peer)
        with PolicyClient(target) as client:
            client.wait_ready()
            info = client.info
        endpoints = Endpoints(peer_port, door_port, target, f"{target},{other}", info.model)
        pids = {
            "openpi": (peer.pid,),
            "xil_door": (first.pid,),
            "xil_stream": (first.pid,),
            "xil_replicas": (first.pid, second.pid),
        }
        yield Served(endpoints, metrics, pids, info)


@dataclass
class Tally:
    """What the windows of one (target, robots, mode) add up to, over the rounds."""

    robots: list[RobotStats] = field(default_factory=list)  # every robot of every round
    seconds: float = 0.0  # measured
    server_cpu_s: float = 0.0
    client_cpu_s: float = 0.0
    batch_sum: float = 0.0  # the xil servers' xil_batch_size, over the windows
    batch_count: float = 0.0
    replica_responses: tuple[float, float] = (0.0, 0.0)  # StreamActions, per replica

    def add(
        self, window: Window, before: Sequence[dict[str, float]], after: Sequence[dict[str, float]]
    ) -> None:
        """A window, with the replicas' metrics scraped before and after it."""
        self.robots += window.robots
        self.seconds += window.seconds
        self.server_cpu_s += window.server_cpu_s
        self.client_cpu_s += window.client_cpu_s
        delta = [{k: a[k] - b[k] for k in a} for a, b in zip(after, before, strict=True)]
        self.batch_sum += sum(d["batch_sum"] for d in delta)
        self.batch_count += sum(d["batch_count"] for d in delta)
        a, b = self.replica_responses
        self.replica_responses = (
            a + delta[0]["stream_responses"],
            b + delta[1]["stream_responses"],
        )


def summarize(tallies: Mapping[Key, Tally], execute: int) -> dict[str, object]:
    """The flat result, ``robots{N}_{mode}_{target}_...``. Ratios are computed from the
    rounded figures they sit beside, so each equals its recomputation."""
    out: dict[str, object] = {}
    for (target, robots, mode), tally in tallies.items():
        key = f"robots{robots}_{mode}_{target}"
        runs = tally.robots
        chunks = sum(s.chunks for s in runs)
        p = percentiles([t for s in runs for t in s.round_trips_ms])
        out[f"{key}_actions_per_s"] = round(chunks * execute / tally.seconds, 3)
        out[f"{key}_p50_ms"], out[f"{key}_p99_ms"] = p["p50"], p["p99"]
        if mode == "paced":
            out[f"{key}_late_fraction"] = round(sum(s.late for s in runs) / max(1, chunks), 4)
        out[f"{key}_server_cores"] = round(tally.server_cpu_s / tally.seconds, 3)
        out[f"{key}_client_cores"] = round(tally.client_cpu_s / tally.seconds, 3)
        if target != BASELINE:
            count = tally.batch_count
            out[f"{key}_mean_batch"] = round(tally.batch_sum / count, 3) if count else None
        if target == "xil_replicas":
            a, b = tally.replica_responses
            out[f"{key}_busier_replica_share"] = round(max(a, b) / (a + b), 3) if a + b else None
    for target, robots, mode in tallies:
        if target == BASELINE:
            continue
        key, base = f"robots{robots}_{mode}_{target}", f"robots{robots}_{mode}_{BASELINE}"
        for metric in ("actions_per_s", "p99_ms"):
            mine, theirs = out[f"{key}_{metric}"], out[f"{base}_{metric}"]
            name = f"{key}_over_{BASELINE}_{metric.removesuffix('_ms')}_ratio"
            out[name] = round(mine / theirs, 3) if theirs else None  # type: ignore[operator]
    errors = [e for tally in tallies.values() for s in tally.robots for e in s.errors]
    out["errors"] = len(errors)
    out["first_errors"] = errors[:5]
    return out


def run(
    model_dir: Path,
    robots: Sequence[int] = (1, 4, 16),
    rounds: int = 3,
    window_s: float = 2.0,
    warmup_s: float = 0.5,
    processes: int = 4,
    execute: int = 1,
    record: bool = True,
) -> dict[str, object]:
    """Start the servers and the client processes, run the interleaved windows, summarize."""
    with servers(model_dir) as served:
        info = served.info
        rate = float(info.control_rate_hz)
        if not rate > 0:
            raise ValueError(f"{info.model} declares no control rate: pacing needs one")
        if not 1 <= execute <= info.chunk_length:
            raise ValueError(f"--execute {execute}: between 1 and the chunk's {info.chunk_length}")
        observations = "example"
        frames: list[Frame] = []
        if record:
            try:
                frames = record_episode(served.endpoints.target)
                observations = f"recorded Lift episode, seed {RECORD_SEED}, {len(frames)} frames"
            except (subprocess.SubprocessError, ValueError, OSError) as err:
                print(f"recording failed ({err}); using example observations", file=sys.stderr)
        if not frames:
            frames = example_frames(model_dir)
        tallies: dict[Key, Tally] = {}
        fleet = Fleet(processes, served.endpoints, frames)
        try:
            for target in TARGETS:  # unmeasured: every server and client path warmed up once
                fleet.window(target, max(robots), None, warmup_s, 0.0)
            group = 0
            for _ in range(rounds):
                for n in robots:
                    for mode in MODES:
                        order = TARGETS if group % 2 == 0 else TARGETS[::-1]
                        group += 1
                        period = execute / rate if mode == "paced" else None
                        for target in order:
                            before = [scrape(port) for port in served.metrics_ports]
                            pids = served.pids[target]
                            window = fleet.window(target, n, period, warmup_s, window_s, pids)
                            after = [scrape(port) for port in served.metrics_ports]
                            tallies.setdefault((target, n, mode), Tally()).add(
                                window, before, after
                            )
        finally:
            fleet.close()
    result: dict[str, object] = {
        "model": info.model,
        "observations": observations,
        "control_rate_hz": rate,
        "chunk_length": int(info.chunk_length),
        "execute": execute,
        "robots": list(robots),
        "rounds": rounds,
        "window_s": window_s,
        "warmup_s": warmup_s,
        "client_processes": processes,
    }
    return result | summarize(tallies, execute)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--robots", default="1,4,16", help="robot counts, comma-separated")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--window-s", type=float, default=2.0, help="measured, per window")
    parser.add_argument("--warmup-s", type=float, default=0.5, help="unmeasured, per window")
    parser.add_argument("--processes", type=int, default=4, help="client processes")
    parser.add_argument("--execute", type=int, default=1, help="actions executed per chunk")
    parser.add_argument("--no-record", action="store_true", help="example observations")
    parser.add_argument("--model", type=Path, default=None)
    args = parser.parse_args()
    from xil_server.serving.run import default_model_dir

    result = run(
        args.model or default_model_dir(),
        robots=[int(n) for n in args.robots.split(",")],
        rounds=args.rounds,
        window_s=args.window_s,
        warmup_s=args.warmup_s,
        processes=args.processes,
        execute=args.execute,
        record=not args.no_record,
    )
    write_result("fleet", result)


if __name__ == "__main__":
    # Through the module's import, not __main__: the client processes (spawned) unpickle
    # its functions and classes by the module's name.
    from benchmarks.fleet import main as fleet_main

    fleet_main()
