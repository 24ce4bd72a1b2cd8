"""Record scripted demonstrations to HDF5 in the robomimic / LIBERO schema.

Layout written (only successful episodes are kept)::

    data                      attrs: total, env_args (JSON), task, expert, attempted, kept
    data/demo_<i>             attrs: num_samples (T), seed
    data/demo_<i>/obs/<key>   (T, ...) every low-dim observation robosuite returns, as its
                              dtype; row t is the observation *before* action t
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

from clients.sim.env import env_metadata, is_success, make_env, reset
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


def run_episode(env: Any, expert: Expert, seed: int, max_steps: int) -> Episode:
    """Roll the expert out; stop POST_SUCCESS_STEPS after the first success or at max_steps."""
    obs = reset(env, seed)
    expert.reset()
    keys = [k for k, v in obs.items() if is_low_dim(v)]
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


def write_demo(data: h5py.Group, index: int, ep: Episode) -> int:
    """Write one episode as ``data/demo_<index>``; returns its number of samples."""
    n = len(ep.actions)
    grp = data.create_group(f"demo_{index}")
    obs_grp = grp.create_group("obs")
    for key, rows in ep.obs.items():
        obs_grp.create_dataset(key, data=np.stack(rows))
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
) -> DemoSummary:
    """Run the task's expert on seeds seed_start, seed_start+1, ... and keep successes.

    Stops once ``episodes`` successes are kept or after ``2 * episodes + 10`` attempts.
    """
    if task not in EXPERTS:
        raise ValueError(
            f"no scripted expert for {task!r}; available: {', '.join(sorted(EXPERTS))}"
        )
    out = Path(out)
    start = time.perf_counter()
    env = make_env(task, horizon=max_steps)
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
                ep = run_episode(env, expert, seed, max_steps)
                summary.attempted += 1
                if ep.success:
                    summary.total_steps += write_demo(data, summary.kept, ep)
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
