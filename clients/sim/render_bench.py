"""Per-step cost of camera observations: ``python -m clients.sim.render_bench``.

Times ``env.step`` (zero action) state-only and with two cameras (agentview,
robot0_eye_in_hand) at 84 and 128 px, with MuJoCo's default rendering and with the fast
settings of ``clients.sim.rendering``; then depth, the point cloud, and its builder alone.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from clients.sim.env import make_env, reset
from clients.sim.pointcloud import PointCloudBuilder, PointCloudConfig
from clients.sim.rendering import gl_backend

CAMERAS = ("agentview", "robot0_eye_in_hand")


def step_ms(env: Any, steps: int, warmup: int = 3) -> float:
    reset(env, 0)
    action = np.zeros(7)
    for _ in range(warmup):
        env.step(action)
    start = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    return (time.perf_counter() - start) / steps * 1e3


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=40)
    args = parser.parse_args(argv)
    print(f"MUJOCO_GL={gl_backend()}, {args.steps} steps each, ms per env.step")

    def row(label: str, **kwargs: Any) -> float:
        env = make_env("Lift", **kwargs)
        ms = step_ms(env, args.steps)
        env.close()
        print(f"{label:<48} {ms:7.1f}", flush=True)
        return ms

    row("state only")
    for size in (84, 128):
        for fast in (False, True):
            name = "fast" if fast else "default"
            row(f"2 cameras {size} px, {name}", cameras=CAMERAS, image_size=size, fast_render=fast)
    row("2 cameras 84 px + depth, fast", cameras=CAMERAS, image_size=84, depth=True)
    cloud = PointCloudConfig(num_points=512)
    row("point cloud 512 (agentview+sideview 84 px), fast", pointcloud=cloud)
    row(
        "2 cameras 84 px + depth + point cloud 512, fast",
        cameras=CAMERAS,
        image_size=84,
        depth=True,
        pointcloud=cloud,
    )

    # The builder alone, on the depth images of one reset.
    env = make_env("Lift", cameras=cloud.cameras, image_size=84, depth=True)
    obs = reset(env, 0)
    depths = {c: obs[f"{c}_depth"] for c in cloud.cameras}
    images = {c: obs[f"{c}_image"] for c in cloud.cameras}
    data = env.sim.data._data
    for sampling in ("random", "fps"):
        for rgb in (False, True):
            builder = PointCloudBuilder(
                env.sim.model._model, PointCloudConfig(sampling=sampling, rgb=rgb)
            )
            builder(data, depths, images)
            start = time.perf_counter()
            for _ in range(50):
                builder(data, depths, images)
            ms = (time.perf_counter() - start) / 50 * 1e3
            print(f"{f'builder only, {sampling}, rgb={rgb}':<48} {ms:7.2f}")
    env.close()


if __name__ == "__main__":
    main()
