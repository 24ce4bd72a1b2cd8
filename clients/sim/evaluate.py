"""Evaluate a served policy in robosuite: each episode is one ``StreamActions`` session, run by
the runner the LIBERO client shares (``clients.sim.runner``).

Per episode: reset the environment with the episode's seed, then repeatedly send the current
observation (and, for a model with an observation history, every frame in between: see
``run_episode``), execute ``execute`` actions of the returned chunk (default: all of it, as X-IL
does), and stop at success or at the horizon. The report holds the success rate with a 95 %
Wilson interval, episode lengths and the client-measured round-trip latency of every request.

The environment observes exactly what the served model declares (``GetPolicyInfo``): its
low-dim keys, the cameras of its ``<camera>_image`` / ``<camera>_depth`` keys at their sizes,
a ``pointcloud`` of its N points (``clients.sim.env.env_options_for``). With ``workers`` > 1
the episodes run in that many processes, each with its own environment, client and streams,
and with ``ray`` as Ray tasks the same way (``clients.sim.ray_workers``); the per-episode
results are merged into one report, ordered by seed as with one worker.

With ``realtime`` (``xil eval --realtime``, docs/realtime.md) the episodes run on a simulated
clock on which latency costs control periods, under an execution strategy
(``clients.realtime``); the report adds completion time, idle steps and smoothness.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from clients.client import PolicyClient
from clients.sim.env import EnvOptions, env_options_for, is_success, make_env, reset
from clients.sim.pointcloud import PointCloudConfig
from clients.sim.runner import (
    Episode,
    RunOptions,
    episode_report,
    run_episodes,
)
from clients.sim.runner import print_summary as print_report
from clients.sim.runner import run_episode as run_session


@dataclass
class EvalConfig(RunOptions):
    task: str = "Lift"
    episodes: int = 50
    seed_start: int = 100_000
    horizon: int = 200
    instruction: str = ""  # sent with each episode's reset; models without language ignore it
    # Depth cameras of a point cloud the model declares; None: the server's metadata
    # "pointcloud" (a PointCloudConfig as JSON) if it has one, else PointCloudConfig's default.
    pointcloud_cameras: list[str] | None = None
    # Camera frames on the wire (xil eval --jpeg-quality Q / --png): "" raw, "png", "jpeg:Q".
    image_encoding: str = ""

    def client(self) -> PolicyClient:
        return super().client().with_images(self.image_encoding)

    def episode_list(self) -> list[Episode]:
        return [
            Episode(seed=self.seed_start + i, horizon=self.horizon, instruction=self.instruction)
            for i in range(self.episodes)
        ]


@dataclass(frozen=True)
class RobosuiteSim:
    """The runner's Simulator for one robosuite task: every episode resets with its seed."""

    task: str
    horizon: int
    options: EnvOptions

    def make(self, task: str) -> Any:
        return make_env(self.task, horizon=self.horizon, options=self.options)

    def reset(self, env: Any, episode: Episode) -> dict[str, np.ndarray]:
        return reset(env, episode.seed)

    def step(self, env: Any, action: np.ndarray) -> dict[str, np.ndarray]:
        return env.step(action)[0]

    def success(self, env: Any) -> bool:
        return is_success(env)

    def close(self, env: Any) -> None:
        env.close()


def run_episode(client: PolicyClient, env: Any, seed: int, cfg: EvalConfig) -> dict[str, Any]:
    """One robosuite episode reset with ``seed`` on ``env`` (see ``clients.sim.runner``)."""
    sim = RobosuiteSim(cfg.task, cfg.horizon, EnvOptions())  # env is built already
    episode = Episode(seed=seed, horizon=cfg.horizon, instruction=cfg.instruction)
    return run_session(client, sim, env, episode, cfg)


def env_options(info: Any, cfg: EvalConfig) -> EnvOptions:
    """The environment options for the model described by ``info`` (a PolicyInfo)."""
    base: PointCloudConfig | None = None
    raw = info.metadata.get("pointcloud", "")
    if raw:
        base = PointCloudConfig.from_dict(json.loads(raw))
    if cfg.pointcloud_cameras:
        base = replace(base or PointCloudConfig(), cameras=tuple(cfg.pointcloud_cameras))
    return env_options_for(list(info.observations), cfg.task, pointcloud=base)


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
        sim = RobosuiteSim(cfg.task, cfg.horizon, options)
        episodes = run_episodes(client, sim, cfg.episode_list(), cfg, progress)
    return episode_report(episodes, info, cfg, options, start)


def print_summary(report: dict[str, Any]) -> None:
    first = report["config"]["seed_start"]
    seeds = f"{report['episodes']} (seeds {first}..{first + report['episodes'] - 1})"
    print_report(report, [("task", report["config"]["task"]), ("episodes", seeds)])
