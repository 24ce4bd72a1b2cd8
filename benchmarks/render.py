"""Per-step cost of camera observations: MuJoCo's default rendering against the fast settings.

Times ``env.step`` (zero action) state-only and with two cameras (agentview,
robot0_eye_in_hand) at 84 and 128 px, with MuJoCo's default rendering and with the fast
settings of ``clients.sim.rendering`` (no floor reflection, no multisampling). The candidates
of one row group are timed in alternating blocks (``--steps`` steps of one environment, then
the next; ``--rounds`` rounds), so a slow spell of the machine hits them alike; one
environment exists at a time, because two offscreen GL contexts in one process do not both
render. Then depth and a 512-point cloud with the fast
settings, and the point-cloud builder alone (random and farthest-point sampling). Prints a
table and, last, one JSON line (also written to results/benchmarks/render.json).

    python -m benchmarks.render [--steps 20] [--rounds 3]
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from benchmarks.common import time_round, write_result
from clients.sim.env import make_env, reset
from clients.sim.pointcloud import PointCloudBuilder, PointCloudConfig
from clients.sim.rendering import gl_backend

CAMERAS = ("agentview", "robot0_eye_in_hand")
CLOUD = PointCloudConfig(num_points=512)


def _block(kwargs: dict[str, Any], steps: int, warmup: int = 3) -> list[float]:
    """Build one environment, time ``steps`` zero-action steps (ms each), close it."""
    env = make_env("Lift", **kwargs)
    try:
        reset(env, 0)
        action = np.zeros(7)
        for _ in range(warmup):
            env.step(action)
        times: list[float] = []
        for _ in range(steps):
            t0 = time.perf_counter()
            env.step(action)
            times.append((time.perf_counter() - t0) * 1e3)
        return times
    finally:
        env.close()


def step_p50(envs: Mapping[str, dict[str, Any]], steps: int, rounds: int) -> dict[str, float]:
    """p50 ms of ``env.step`` for each of ``envs`` (name -> make_env kwargs). One environment
    at a time (two offscreen GL contexts in one process do not both render), in blocks of
    ``steps`` that alternate between the candidates for ``rounds`` rounds."""
    times: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(rounds):
        for name, kwargs in envs.items():
            times[name] += _block(kwargs, steps)
    return {name: float(np.median(t)) for name, t in times.items()}


def builder_p50(runs: int = 50) -> dict[str, float]:
    """p50 ms of building a point cloud from one reset's depth images, per sampling."""
    env = make_env("Lift", cameras=CLOUD.cameras, image_size=84, depth=True)
    try:
        obs = reset(env, 0)
        depths = {c: obs[f"{c}_depth"] for c in CLOUD.cameras}
        model, data = env.sim.model._model, env.sim.data._data
        calls: dict[str, Callable[[], object]] = {}
        for sampling in ("random", "fps"):
            builder = PointCloudBuilder(model, PointCloudConfig(sampling=sampling))
            calls[sampling] = functools.partial(builder, data, depths)
        time_round(calls, {})
        times: dict[str, list[float]] = {}
        for _ in range(runs):
            time_round(calls, times)
    finally:
        env.close()
    return {name: float(np.median(t)) for name, t in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=20, help="timed steps per block")
    parser.add_argument("--rounds", type=int, default=3, help="blocks per environment")
    args = parser.parse_args(argv)
    print(f"MUJOCO_GL={gl_backend()}, {args.rounds} x {args.steps} steps each, p50 ms per step")
    result: dict[str, object] = {"gl": gl_backend(), "steps": args.steps, "rounds": args.rounds}
    for size in (84, 128):
        cams = {"cameras": CAMERAS, "image_size": size}
        p50 = step_p50(
            {
                "state": {},
                "default": {**cams, "fast_render": False},
                "fast": {**cams, "fast_render": True},
            },
            args.steps,
            args.rounds,
        )
        ratio = p50["fast"] / p50["default"]
        for name, ms in p50.items():
            result[f"{size}px_{name}_step_p50_ms"] = round(ms, 3)
        result[f"{size}px_fast_over_default_ratio"] = round(ratio, 3)
        print(f"2 cameras {size} px: state only {p50['state']:.1f}, default {p50['default']:.1f}, "
              f"fast {p50['fast']:.1f} (fast / default {ratio:.3f})")  # fmt: skip
    extra = step_p50(
        {
            "depth": {"cameras": CAMERAS, "image_size": 84, "depth": True},
            "pointcloud": {"pointcloud": CLOUD},
        },
        args.steps,
        args.rounds,
    )
    for name, ms in extra.items():
        result[f"84px_fast_{name}_step_p50_ms"] = round(ms, 3)
        print(f"2 cameras 84 px fast + {name}: {ms:.1f}")
    builder = builder_p50()
    for name, ms in builder.items():
        result[f"builder_{name}_p50_ms"] = round(ms, 3)
        print(f"point-cloud builder alone, {name} sampling: {ms:.2f}")
    result["builder_fps_over_random_ratio"] = round(builder["fps"] / builder["random"], 3)
    write_result("render", result)


if __name__ == "__main__":
    main()
