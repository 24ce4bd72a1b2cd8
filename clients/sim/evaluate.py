"""Evaluate a served policy in robosuite: each episode is one ``StreamActions`` session.

Per episode: reset the environment with the episode's seed, then repeatedly send the current
observation (and, for a model with an observation history, every frame in between: see
``run_episode``), execute ``execute`` actions of the returned chunk (default: all of it, as X-IL
does), and stop at success or at the horizon. The report holds the success rate with a 95 %
Wilson interval, episode lengths and the client-measured round-trip latency of every request.

The environment observes exactly what the served model declares (``GetPolicyInfo``): its
low-dim keys, the cameras of its ``<camera>_image`` / ``<camera>_depth`` keys at their sizes,
a ``pointcloud`` of its N points (``clients.sim.env.env_options_for``). With ``workers`` > 1
the episodes run in that many processes, each with its own environment, client and streams;
the per-episode results are merged into one report, ordered by seed as with one worker.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from multiprocessing.util import Finalize
from pathlib import Path
from typing import Any

import numpy as np

from clients.client import PolicyClient
from clients.sim.env import EnvOptions, env_options_for, is_success, make_env, reset
from clients.sim.pointcloud import PointCloudConfig


@dataclass
class EvalConfig:
    server: str = "127.0.0.1:50051"
    task: str = "Lift"
    episodes: int = 50
    seed_start: int = 100_000
    denoising_steps: int | None = None
    execute: int | None = None  # actions executed per chunk; None = the whole chunk
    horizon: int = 200
    model: str = ""
    workers: int = 1  # episodes in parallel processes
    instruction: str = ""  # sent with each episode's reset; models without language ignore it
    # Depth cameras of a point cloud the model declares; None: the server's metadata
    # "pointcloud" (a PointCloudConfig as JSON) if it has one, else PointCloudConfig's default.
    pointcloud_cameras: list[str] | None = None
    # How to reach a secured server (PolicyClient's arguments): a bearer token, the PEM CA of
    # the server's certificate (TLS) and a client certificate and key (mutual TLS).
    token: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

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


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def run_episode(client: PolicyClient, env: Any, seed: int, cfg: EvalConfig) -> dict[str, Any]:
    """One episode on one ``StreamActions`` session.

    The server's observation window must hold consecutive control steps, as the training
    windows do (``training.dataset``: the frames at t - T + 1 .. t). So with an observation
    history above 1, the frame after every executed action goes to the server, the ones
    inside a chunk with ``predict=False`` (appended to the history, no chunk computed);
    sending only the frame that asks for the next chunk would leave the window's frames a
    chunk apart. With a history of 1 those frames would be discarded unseen: not sent.
    """
    send_every_frame = client.info.obs_history > 1
    obs = reset(env, seed)
    latencies: list[float] = []
    steps, success = 0, False
    with client.session(cfg.instruction, steps=cfg.denoising_steps, seed=seed) as session:
        while steps < cfg.horizon and not success:
            start = time.perf_counter()
            chunk = session.step(obs)
            latencies.append((time.perf_counter() - start) * 1e3)
            assert chunk is not None
            actions = chunk.actions[: cfg.execute or len(chunk.actions)]
            for i, action in enumerate(actions):
                obs, _, _, _ = env.step(action.astype(np.float64))
                steps += 1
                if is_success(env):
                    success = True
                    break
                if steps >= cfg.horizon:
                    break
                if send_every_frame and i < len(actions) - 1:  # the last one asks for a chunk
                    session.step(obs, predict=False)
    return {"seed": seed, "success": success, "length": steps, "latencies_ms": latencies}


def env_options(info: Any, cfg: EvalConfig) -> EnvOptions:
    """The environment options for the model described by ``info`` (a PolicyInfo)."""
    base: PointCloudConfig | None = None
    raw = info.metadata.get("pointcloud", "")
    if raw:
        base = PointCloudConfig.from_dict(json.loads(raw))
    if cfg.pointcloud_cameras:
        base = replace(base or PointCloudConfig(), cameras=tuple(cfg.pointcloud_cameras))
    return env_options_for(list(info.observations), cfg.task, pointcloud=base)


# One environment and one client per worker process, made by _init_worker.
_WORKER: dict[str, Any] = {}


def _init_worker(cfg: EvalConfig, options: EnvOptions) -> None:
    client = cfg.client()
    client.wait_ready()
    env = make_env(cfg.task, horizon=cfg.horizon, options=options)
    _WORKER.update(client=client, env=env, cfg=cfg)

    def close() -> None:
        env.close()
        client.close()

    Finalize(None, close, exitpriority=10)  # runs when the pool's worker exits


def _worker_episode(seed: int) -> dict[str, Any]:
    return run_episode(_WORKER["client"], _WORKER["env"], seed, _WORKER["cfg"])


def _run_parallel(
    cfg: EvalConfig, options: EnvOptions, seeds: list[int], progress: bool
) -> list[dict[str, Any]]:
    # spawn, not fork: neither a gRPC channel nor a GL context survives a fork.
    ctx = multiprocessing.get_context("spawn")
    episodes: list[dict[str, Any]] = []
    with ProcessPoolExecutor(
        max_workers=min(cfg.workers, len(seeds)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(cfg, options),
    ) as pool:
        futures = [pool.submit(_worker_episode, seed) for seed in seeds]
        for future in as_completed(futures):
            episodes.append(future.result())
            if progress:
                _progress(len(episodes), len(seeds), sum(e["success"] for e in episodes))
    return sorted(episodes, key=lambda e: seeds.index(e["seed"]))


def _percentiles(values: list[float]) -> dict[str, float]:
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


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict[str, Any]:
    start = time.perf_counter()
    with cfg.client() as client:
        client.wait_ready()
        info = client.info
        if info.metadata.get("task") and info.metadata["task"] != cfg.task:
            raise ValueError(
                f"the served model was trained on {info.metadata['task']!r}, not {cfg.task!r}"
            )
        options = env_options(info, cfg)
        seeds = [cfg.seed_start + i for i in range(cfg.episodes)]
        if cfg.workers > 1 and len(seeds) > 1:
            episodes = _run_parallel(cfg, options, seeds, progress)
        else:
            env = make_env(cfg.task, horizon=cfg.horizon, options=options)
            episodes = []
            try:
                for i, seed in enumerate(seeds):
                    episodes.append(run_episode(client, env, seed, cfg))
                    if progress:
                        _progress(i + 1, cfg.episodes, sum(e["success"] for e in episodes))
            finally:
                env.close()
    successes = sum(e["success"] for e in episodes)
    latencies = [lat for e in episodes for lat in e["latencies_ms"]]
    low, high = wilson_interval(successes, len(episodes))
    lengths = [e["length"] for e in episodes]
    return {
        "success_rate": successes / max(1, len(episodes)),
        "successes": successes,
        "episodes": len(episodes),
        "success_ci95": [low, high],
        "mean_episode_length": float(np.mean(lengths)) if lengths else math.nan,
        "mean_success_length": float(np.mean([e["length"] for e in episodes if e["success"]]))
        if successes
        else math.nan,
        "latency_ms": _percentiles(latencies),
        "requests": len(latencies),
        "denoising_steps": cfg.denoising_steps or info.default_denoising_steps,
        "model": {
            "name": info.model,
            "version": info.version,
            "runtime": info.runtime,
            **dict(info.components),
        },
        "observations": options.to_dict(),
        "config": cfg.to_report(),
        "seconds": time.perf_counter() - start,
        "per_episode": [{k: v for k, v in e.items() if k != "latencies_ms"} for e in episodes],
    }


def print_summary(report: dict[str, Any]) -> None:
    lat = report["latency_ms"]
    low, high = report["success_ci95"]
    rows = [
        ("model", f"{report['model']['name']} ({report['model']['runtime']})"),
        ("task", report["config"]["task"]),
        (
            "episodes",
            f"{report['episodes']} (seeds {report['config']['seed_start']}.."
            f"{report['config']['seed_start'] + report['episodes'] - 1})",
        ),
        ("denoising steps", str(report["denoising_steps"])),
        (
            "success rate",
            f"{100 * report['success_rate']:.1f} % ({report['successes']}/"
            f"{report['episodes']}, 95 % CI {100 * low:.1f}-{100 * high:.1f} %)",
        ),
        ("mean episode length", f"{report['mean_episode_length']:.1f} steps"),
        ("round trip p50/p95/p99", f"{lat['p50']:.2f} / {lat['p95']:.2f} / {lat['p99']:.2f} ms"),
        ("requests", str(report["requests"])),
        ("wall time", f"{report['seconds']:.1f} s"),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
