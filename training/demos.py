"""Record scripted demonstrations to HDF5 in the robomimic / LIBERO schema.

Layout written (only successful episodes are kept)::

    data                      attrs: total, env_args (JSON), task, expert, attempted, kept,
                              cameras (JSON list), image_size (JSON {camera: [H, W]}),
                              depth (JSON list of cameras), pointcloud (JSON config or null),
                              observations (JSON {key: {shape, dtype}}: the visual keys)
    data/demo_<i>             attrs: num_samples (T), seed
    data/demo_<i>/obs/<key>   (T, ...) every low-dim observation robosuite returns, as its
                              dtype; row t is the observation *before* action t
    data/demo_<i>/obs/<camera>_image   (T, H, W, 3) uint8, upright      } only when asked for;
    data/demo_<i>/obs/<camera>_depth   (T, H, W, 1) float32, metres     } chunked per frame,
    data/demo_<i>/obs/pointcloud       (T, N, 3|6) float32, world frame } gzip-compressed
    data/demo_<i>/actions     (T, 7) float32 in [-1, 1]
    data/demo_<i>/rewards     (T,) float64     robomimic convention
    data/demo_<i>/dones       (T,) int64       1 on the last step
    data/demo_<i>/states      (T, S) float64   flattened MuJoCo state, for replay
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import h5py
import numpy as np

from clients.sim.env import EnvOptions, env_metadata, is_success, make_env, reset
from clients.sim.expert import LiftExpert

# Steps recorded after success is first reached, so final frames show the lifted cube.
POST_SUCCESS_STEPS = 5


class Expert(Protocol):
    name: str

    def reset(self) -> None: ...

    def act(self, obs: Mapping[str, np.ndarray]) -> np.ndarray: ...


EXPERTS: dict[str, Callable[[], Expert]] = {"Lift": LiftExpert}


@dataclass
class DemoSummary:
    attempted: int
    kept: int
    total_steps: int
    seeds_kept: list[int] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class Episode:
    seed: int
    obs: dict[str, list[np.ndarray]]
    actions: list[np.ndarray]
    rewards: list[float]
    states: list[np.ndarray]
    success: bool = False


def is_low_dim(value: np.ndarray) -> bool:
    """Images are (H, W, C); everything else (including 0-d scalars) is low-dim."""
    return np.asarray(value).ndim <= 1


def run_episode(
    env: Any, expert: Expert, seed: int, max_steps: int, visual_keys: tuple[str, ...] = ()
) -> Episode:
    """Roll the expert out; stop POST_SUCCESS_STEPS after the first success or at max_steps.

    Records every low-dim observation and ``visual_keys`` (images, depth, point cloud); the
    expert itself acts on the low-dim state only."""
    obs = reset(env, seed)
    expert.reset()
    keys = [k for k, v in obs.items() if is_low_dim(v)] + list(visual_keys)
    ep = Episode(seed=seed, obs={k: [] for k in keys}, actions=[], rewards=[], states=[])
    first_success: int | None = None
    for t in range(max_steps):
        action = expert.act(obs)
        for k in keys:
            ep.obs[k].append(np.array(obs[k]))
        ep.states.append(np.array(env.sim.get_state().flatten()))
        ep.actions.append(action)
        obs, reward, _, _ = env.step(action)
        ep.rewards.append(float(reward))
        if first_success is None and is_success(env):
            first_success = t
        if first_success is not None and t - first_success >= POST_SUCCESS_STEPS:
            break
    ep.success = first_success is not None
    return ep


def write_demo(data: h5py.Group, index: int, ep: Episode, compression: str | None = "gzip") -> int:
    """Write one episode as ``data/demo_<index>``; returns its number of samples.

    Images, depth and point clouds (2-d or more per frame) are chunked one frame per chunk and
    compressed (``compression``: "gzip", portable to any HDF5 reader; "lzf", faster, h5py only;
    None)."""
    n = len(ep.actions)
    grp = data.create_group(f"demo_{index}")
    obs_grp = grp.create_group("obs")
    for key, rows in ep.obs.items():
        arr = np.stack(rows)
        if arr.ndim >= 3 and compression is not None:
            obs_grp.create_dataset(
                key,
                data=arr,
                chunks=(1, *arr.shape[1:]),
                compression=compression,
                compression_opts=4 if compression == "gzip" else None,
                shuffle=arr.dtype.kind == "f",  # byte shuffling helps floats compress
            )
        else:
            obs_grp.create_dataset(key, data=arr)
    grp.create_dataset("actions", data=np.stack(ep.actions).astype(np.float32))
    grp.create_dataset("rewards", data=np.asarray(ep.rewards, dtype=np.float64))
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    grp.create_dataset("dones", data=dones)
    grp.create_dataset("states", data=np.stack(ep.states))
    grp.attrs["num_samples"] = n
    grp.attrs["seed"] = ep.seed
    return n


@contextmanager
def atomic_path(out: Path) -> Iterator[Path]:
    """Yield a temporary path next to ``out``; rename it onto ``out`` only on success."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, out)  # atomic on POSIX: readers see the old file or the new one
    finally:
        tmp.unlink(missing_ok=True)


def write_observation_attrs(data: h5py.Group, options: EnvOptions) -> None:
    """The camera / depth / point-cloud settings, as JSON attributes of ``data``."""
    spec = options.to_dict()
    data.attrs["cameras"] = json.dumps(spec["cameras"])
    data.attrs["image_size"] = json.dumps(spec["image_sizes"])
    data.attrs["depth"] = json.dumps(spec["depth"])
    data.attrs["pointcloud"] = json.dumps(spec["pointcloud"])
    data.attrs["observations"] = json.dumps(
        {k: {"shape": list(s), "dtype": d} for k, (s, d) in options.observation_specs().items()}
    )


def _progress(total: int, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="demo", desc="recording")


def record_demos(
    task: str,
    episodes: int,
    out: Path,
    *,
    seed_start: int = 0,
    max_steps: int = 200,
    progress: bool = True,
    options: EnvOptions | None = None,
    compression: str | None = "gzip",
) -> DemoSummary:
    """Run the task's expert on seeds seed_start, seed_start+1, ... and keep successes.

    ``options``: cameras, depth and point cloud to record besides the low-dim state (see
    ``clients.sim.env.EnvOptions``). Stops once ``episodes`` successes are kept or after
    ``2 * episodes + 10`` attempts.
    """
    if task not in EXPERTS:
        raise ValueError(
            f"no scripted expert for {task!r}; available: {', '.join(sorted(EXPERTS))}"
        )
    out = Path(out)
    start = time.perf_counter()
    options = options or EnvOptions()
    env = make_env(task, horizon=max_steps, options=options)
    visual = options.observation_specs()
    expert = EXPERTS[task]()
    summary = DemoSummary(attempted=0, kept=0, total_steps=0)
    max_attempts = 2 * episodes + 10
    bar = _progress(episodes, progress)
    try:
        # h5py closes the file before atomic_path renames it, so `out` is always complete.
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            while summary.kept < episodes and summary.attempted < max_attempts:
                seed = seed_start + summary.attempted
                ep = run_episode(env, expert, seed, max_steps, tuple(visual))
                summary.attempted += 1
                if ep.success:
                    summary.total_steps += write_demo(data, summary.kept, ep, compression)
                    summary.kept += 1
                    summary.seeds_kept.append(seed)
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix(attempted=summary.attempted)
            data.attrs["total"] = summary.total_steps
            data.attrs["env_args"] = json.dumps(env_metadata(env))
            data.attrs["task"] = task
            data.attrs["expert"] = expert.name
            data.attrs["attempted"] = summary.attempted
            data.attrs["kept"] = summary.kept
            write_observation_attrs(data, options)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    if summary.kept < episodes:
        warnings.warn(
            f"kept {summary.kept} of {episodes} requested demos after {summary.attempted} attempts",
            stacklevel=2,
        )
    summary.seconds = time.perf_counter() - start
    return summary
