"""The evaluation runner both simulator clients share (robosuite: ``clients.sim.evaluate``,
LIBERO: ``clients.libero.evaluate``): episodes over ``StreamActions``, chunk execution, worker
processes (or Ray tasks: ``clients.sim.ray_workers``) and the report's statistics. It imports no
simulator: a ``Simulator`` supplies the environments.

An ``Episode`` is one session: the environment's reset (a seed, or a LIBERO init state), the
instruction sent with the session's Reset, and the horizon. Episodes of one ``task`` share an
environment; a worker keeps the environment of the task it ran last and builds another only
when the task changes (LIBERO builds one per task, seconds each).
"""

from __future__ import annotations

import math
import multiprocessing
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing.util import Finalize
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from clients import recording
from clients.client import PolicyClient
from clients.realtime.base import RealtimeOptions
from clients.realtime.loop import realtime_rows, realtime_summary, run_realtime_episode


@dataclass
class RunOptions:
    """What every evaluation sets, whichever simulator: the server and model, how chunks
    execute, the workers, and how to reach a secured server."""

    # HOST:PORT; replicas as HOST:PORT,HOST:PORT or dns:///NAME:PORT (PolicyClient balances
    # them and moves a session whose replica dies to another one: docs/scaling.md).
    server: str = "127.0.0.1:50051"
    model: str = ""
    denoising_steps: int | None = None
    # A latency budget per chunk instead of a step count: the server picks the steps that fit
    # its load (docs/wire.md, "Latency budgets"); the report gives the steps it ran.
    deadline_ms: float | None = None
    execute: int | None = None  # actions executed per chunk; None = the whole chunk
    workers: int = 1  # episodes in parallel processes (with ``ray`` "local": Ray's CPUs)
    # xil eval --ray: episodes as Ray tasks (clients.sim.ray_workers); "local" starts a Ray
    # on this machine, loopback only; an address (HOST:PORT, ray://HOST:PORT, auto) joins a
    # cluster. None: the processes above.
    ray: str | None = None
    # xil eval --realtime: a simulated clock on which latency costs control periods, and the
    # execution strategy (clients.realtime); None: the synchronous runner below.
    realtime: RealtimeOptions | None = None
    # How to reach a secured server (PolicyClient's arguments): a bearer token, the PEM CA of
    # the server's certificate (TLS) and a client certificate and key (mutual TLS).
    token: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    record: str | None = None  # a directory: one recording per episode (clients.recording)

    def client(self) -> PolicyClient:
        """A client for the evaluated model on the configured server."""
        return PolicyClient(
            self.server,
            model=self.model,
            token=self.token,
            tls_ca=Path(self.tls_ca) if self.tls_ca else None,
            tls_cert=Path(self.tls_cert) if self.tls_cert else None,
            tls_key=Path(self.tls_key) if self.tls_key else None,
        )

    def to_report(self) -> dict[str, Any]:
        """The config as the report records it: a token is a secret, so only whether one was
        used."""
        out = asdict(self)
        out["token"] = "<set>" if self.token else None
        return out


@dataclass(frozen=True)
class Episode:
    seed: int  # the session's seed (and robosuite's reset seed)
    horizon: int  # control steps at most
    instruction: str = ""  # sent with the session's Reset; models without language ignore it
    task: str = ""  # episodes of one task share an environment
    init_state: int | None = None  # LIBERO: index into the task's official init states

    def label(self) -> dict[str, Any]:
        """The fields that identify the episode in the report."""
        out: dict[str, Any] = {"seed": self.seed}
        if self.task:
            out["task"] = self.task
        if self.init_state is not None:
            out["init_state"] = self.init_state
        return out


class Simulator(Protocol):
    """Builds and drives environments; picklable, because worker processes get a copy."""

    def make(self, task: str) -> Any: ...

    def reset(self, env: Any, episode: Episode) -> dict[str, np.ndarray]: ...

    def step(self, env: Any, action: np.ndarray) -> dict[str, np.ndarray]: ...

    def success(self, env: Any) -> bool: ...

    def close(self, env: Any) -> None: ...


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def run_episode(
    client: PolicyClient, sim: Simulator, env: Any, episode: Episode, options: RunOptions
) -> dict[str, Any]:
    """One episode on one ``StreamActions`` session.

    The server's observation window must hold consecutive control steps, as the training
    windows do (``training.dataset``: the frames at t - T + 1 .. t). So with an observation
    history above 1, the frame after every executed action goes to the server, the ones
    inside a chunk with ``predict=False`` (appended to the history, no chunk computed);
    sending only the frame that asks for the next chunk would leave the window's frames a
    chunk apart. With a history of 1 those frames would be discarded unseen: not sent.

    With ``options.realtime`` the episode runs on a simulated clock instead
    (``clients.realtime.loop``: latency costs control periods, a strategy splices chunks).
    """
    if options.realtime is not None:
        return run_realtime_episode(client, sim, env, episode, options)
    send_every_frame = client.info.obs_history > 1
    obs = sim.reset(env, episode)
    latencies: list[float] = []
    steps_run: list[int] = []
    steps, success = 0, False
    with (
        client.session(
            episode.instruction,
            steps=options.denoising_steps,
            seed=episode.seed,
            deadline_ms=options.deadline_ms,
        ) as session,
        recording.open_episode(options, client.info, episode) as recorder,
    ):
        session, sim = recorder.attach(session, sim)  # unchanged without options.record
        while steps < episode.horizon and not success:
            start = time.perf_counter()
            chunk = session.step(obs)
            latencies.append((time.perf_counter() - start) * 1e3)
            assert chunk is not None
            steps_run.append(chunk.denoising_steps)
            actions = chunk.actions[: options.execute or len(chunk.actions)]
            for i, action in enumerate(actions):
                obs = sim.step(env, action.astype(np.float64))
                steps += 1
                if sim.success(env):
                    success = True
                    break
                if steps >= episode.horizon:
                    break
                if send_every_frame and i < len(actions) - 1:  # the last one asks for a chunk
                    session.step(obs, predict=False)
        recorder.finish(success, steps)
    return {
        **episode.label(),
        "success": success,
        "length": steps,
        "latencies_ms": latencies,
        "steps_run": steps_run,
    }


class _Envs:
    """One live environment at a time: the one of the task run last."""

    def __init__(self, sim: Simulator) -> None:
        self.sim, self.task, self.env = sim, "", None

    def get(self, task: str) -> Any:
        if self.env is None or task != self.task:
            self.close()
            self.env, self.task = self.sim.make(task), task
        return self.env

    def close(self) -> None:
        if self.env is not None:
            self.sim.close(self.env)
            self.env = None


# One client and one environment cache per worker process (a pool's, or a Ray worker's),
# made by _init_worker.
_WORKER: dict[str, Any] = {}


def _init_worker(sim: Simulator, options: RunOptions) -> None:
    """The worker's client and environment cache for ``sim`` and ``options``; a Ray worker
    that served another evaluation before closes that one's first."""
    _close_worker()
    client = options.client()
    client.wait_ready()
    _WORKER.update(client=client, envs=_Envs(sim), sim=sim, options=options)


def _close_worker() -> None:
    if _WORKER:
        _WORKER["envs"].close()
        _WORKER["client"].close()
        _WORKER.clear()


def _init_pool_worker(sim: Simulator, options: RunOptions) -> None:
    _init_worker(sim, options)
    Finalize(None, _close_worker, exitpriority=10)  # runs when the pool's worker exits


def _worker_episode(episode: Episode) -> dict[str, Any]:
    env = _WORKER["envs"].get(episode.task)
    return run_episode(_WORKER["client"], _WORKER["sim"], env, episode, _WORKER["options"])


def _executor(sim: Simulator, options: RunOptions, episodes: int) -> Executor | None:
    """Where the episodes run: Ray tasks, worker processes, or (None) this process. Both
    executors run ``_init_worker`` once per process and then ``_worker_episode`` per
    episode, so an episode is the same function wherever it runs."""
    if options.ray is not None:
        from clients.sim.ray_workers import RayExecutor

        return RayExecutor(
            options.ray,
            num_cpus=options.workers,
            initializer=_init_worker,
            initargs=(sim, options),
        )
    if options.workers > 1 and episodes > 1:
        # spawn, not fork: neither a gRPC channel nor a GL context survives a fork.
        return ProcessPoolExecutor(
            max_workers=min(options.workers, episodes),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_pool_worker,
            initargs=(sim, options),
        )
    return None


def run_episodes(
    client: PolicyClient,
    sim: Simulator,
    episodes: Sequence[Episode],
    options: RunOptions,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Every episode, in ``options.workers`` processes or as Ray tasks (``options.ray``), each
    process with its own environment, client and streams, or in this one with ``client``;
    results in the order of ``episodes``."""
    recording.check_directory(options, episodes)
    results: list[dict[str, Any] | None] = [None] * len(episodes)
    finished: list[dict[str, Any]] = []

    def done(index: int, result: dict[str, Any]) -> None:
        results[index] = result
        finished.append(result)
        if progress:
            _progress(len(finished), len(episodes), sum(e["success"] for e in finished))

    pool = _executor(sim, options, len(episodes)) if episodes else None
    if pool is not None:
        with pool:
            futures = {pool.submit(_worker_episode, e): i for i, e in enumerate(episodes)}
            for future in as_completed(futures):
                done(futures[future], future.result())
    else:
        envs = _Envs(sim)
        try:
            for i, episode in enumerate(episodes):
                done(i, run_episode(client, sim, envs.get(episode.task), episode, options))
        finally:
            envs.close()
    return [r for r in results if r is not None]


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p95": math.nan, "p99": math.nan, "mean": math.nan}
    arr = np.asarray(values)
    p50, p95, p99 = np.percentile(arr, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "mean": float(arr.mean())}


def _progress(done: int, total: int, successes: int) -> None:
    line = f"episode {done}/{total}: {successes} successes"
    if sys.stdout.isatty():  # one updating line on a terminal, a line per 10 in a log
        print(f"\r{line}", end="\n" if done == total else "", flush=True)
    elif done % 10 == 0 or done == total:
        print(line, flush=True)


def summarize(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % Wilson interval, lengths and round-trip latencies."""
    successes = sum(e["success"] for e in episodes)
    latencies = [lat for e in episodes for lat in e["latencies_ms"]]
    low, high = wilson_interval(successes, len(episodes))
    lengths = [e["length"] for e in episodes]
    won = [e["length"] for e in episodes if e["success"]]
    realtime = {"realtime": realtime_summary(episodes)} if _is_realtime(episodes) else {}
    run = [n for e in episodes for n in e.get("steps_run", [])]
    steps_run = {"steps_run": steps_summary(run)} if run else {}
    return {
        "success_rate": successes / max(1, len(episodes)),
        "successes": successes,
        "episodes": len(episodes),
        "success_ci95": [low, high],
        "mean_episode_length": float(np.mean(lengths)) if lengths else math.nan,
        "mean_success_length": float(np.mean(won)) if won else math.nan,
        "latency_ms": percentiles(latencies),
        "requests": len(latencies),
        **steps_run,
        **realtime,
    }


def steps_summary(steps: list[int]) -> dict[str, float]:
    """The denoising steps the server ran, over every chunk (a latency budget varies them)."""
    return {"mean": float(np.mean(steps)), "min": min(steps), "max": max(steps)}


def _is_realtime(episodes: list[dict[str, Any]]) -> bool:
    return bool(episodes) and "idle_steps" in episodes[0]


def model_report(info: Any) -> dict[str, Any]:
    """The served model as the report records it (``info``: a PolicyInfo)."""
    return {
        "name": info.model,
        "version": info.version,
        "runtime": info.runtime,
        **dict(info.components),
    }


# Per-request lists: in the report's summary statistics, not in its per-episode rows.
_REQUEST_LISTS = ("latencies_ms", "effective_latencies_ms", "steps_run")


def per_episode(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in e.items() if k not in _REQUEST_LISTS} for e in episodes]


def episode_report(
    episodes: list[dict[str, Any]],
    info: Any,
    cfg: Any,
    observations: Any,
    start: float,
    **extra: Any,
) -> dict[str, Any]:
    """The report of one evaluation, for either simulator: the statistics, ``extra`` (a
    suite's own fields), the served model (``info``: a PolicyInfo), the observations it was
    given (``observations.to_dict()``), the configuration (``cfg.to_report()``), the wall
    time since ``start`` (perf_counter) and every episode."""
    return {
        **summarize(episodes),
        **extra,
        # None with a budget: the server chose the steps, given under steps_run
        "denoising_steps": None
        if cfg.deadline_ms is not None
        else cfg.denoising_steps or info.default_denoising_steps,
        **({"deadline_ms": cfg.deadline_ms} if cfg.deadline_ms is not None else {}),
        "model": model_report(info),
        "observations": observations.to_dict(),
        "config": cfg.to_report(),
        "seconds": time.perf_counter() - start,
        "per_episode": per_episode(episodes),
    }


def print_summary(
    report: dict[str, Any],
    scope: list[tuple[str, str]],
    more: list[tuple[str, str]] = [],  # noqa: B006 (read only)
    out: Callable[[str], None] = print,
) -> None:
    """The report's summary lines: the model, ``scope`` (what was evaluated), the success rate
    and ``more`` results, lengths, round-trip latency and wall time."""
    lat = report["latency_ms"]
    rows = [
        ("model", f"{report['model']['name']} ({report['model']['runtime']})"),
        *scope,
        ("denoising steps", steps_text(report)),
        ("success rate", success_text(report)),
        *more,
        *(realtime_rows(report) if "realtime" in report else []),
        ("mean episode length", f"{report['mean_episode_length']:.1f} steps"),
        ("round trip p50/p95/p99", f"{lat['p50']:.2f} / {lat['p95']:.2f} / {lat['p99']:.2f} ms"),
        ("requests", str(report["requests"])),
        ("wall time", f"{report['seconds']:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        out(f"{key:<{width}}  {value}")


def steps_text(report: dict[str, Any]) -> str:
    """``"4"``, or with a latency budget ``"within 30 ms: 5.2 on average (3-8)"``."""
    if report.get("deadline_ms") is None:
        return str(report["denoising_steps"])
    run = report.get("steps_run")
    chosen = f": {run['mean']:.1f} on average ({run['min']}-{run['max']})" if run else ""
    return f"within {report['deadline_ms']:g} ms{chosen}"


def success_text(stats: dict[str, Any]) -> str:
    """``"96.0 % (48/50, 95 % CI 86.5-98.9 %)"``."""
    low, high = stats["success_ci95"]
    return (
        f"{100 * stats['success_rate']:.1f} % ({stats['successes']}/{stats['episodes']}, "
        f"95 % CI {100 * low:.1f}-{100 * high:.1f} %)"
    )
