"""Record scripted demonstrations to HDF5 in the robomimic / LIBERO schema.

Layout written (only successful episodes are kept; each demo by ``xil.demos_hdf5.write_demo``)::

    data                      attrs: total, env_args (JSON), task, expert, attempted, kept,
                              cameras (JSON list), image_size (JSON {camera: [H, W]}),
                              depth (JSON list of cameras), pointcloud (JSON config or null),
                              observations (JSON {key: {shape, dtype}}: the visual keys),
                              perturb (JSON Perturbation settings, or null)
    data/demo_<i>             attrs: num_samples (T), seed
    data/demo_<i>/obs/<key>   (T, ...) every low-dim observation robosuite returns, as its
                              dtype; row t is the observation *before* action t
    data/demo_<i>/obs/<camera>_image   (T, H, W, 3) uint8, upright      } only when asked for;
    data/demo_<i>/obs/<camera>_depth   (T, H, W, 1) float32, metres     } chunked per frame,
    data/demo_<i>/obs/pointcloud       (T, N, 3|6) float32, world frame } gzip-compressed
    data/demo_<i>/actions     (T, 7) float32 in [-1, 1]: the expert's clean action for the
                              recorded observation (the label)
    data/demo_<i>/executed_actions  (T, 7) float32, only with --perturb: what was executed
                              (the label plus the perturbation), for replay
    data/demo_<i>/rewards     (T,) float64     robomimic convention
    data/demo_<i>/dones       (T,) int64       1 on the last step
    data/demo_<i>/states      (T, S) float64   flattened MuJoCo state, for replay
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from clients.sim.env import EnvOptions, env_metadata, is_success, make_env, reset
from clients.sim.experts.base import ScriptedExpert as Expert
from clients.sim.experts.perturb import Perturbation, Perturber
from clients.sim.tasks import EVAL_SEED_START, TASKS, task_spec
from xil.demos_hdf5 import Episode, atomic_path, is_low_dim, write_demo
from xil.demos_hdf5 import problem_info as problem_info  # re-exported: training.merge uses it

# Steps recorded after success is first reached, so final frames show the lifted cube.
POST_SUCCESS_STEPS = 5

EXPERTS: dict[str, Callable[[], Expert]] = {name: spec.expert for name, spec in TASKS.items()}


@dataclass
class DemoSummary:
    attempted: int
    kept: int
    total_steps: int
    seeds_kept: list[int] = field(default_factory=list)
    seconds: float = 0.0


def run_episode(
    env: Any,
    expert: Expert,
    seed: int,
    max_steps: int,
    visual_keys: tuple[str, ...] = (),
    perturb: Perturbation | None = None,
) -> Episode:
    """Roll the expert out; stop POST_SUCCESS_STEPS after the first success or at max_steps.

    Records every low-dim observation and ``visual_keys`` (images, depth, point cloud); the
    expert itself acts on the low-dim state only. With an active ``perturb`` the executed
    action is the expert's perturbed (``Perturbation.for_episode(seed)``), the recorded label
    the expert's clean action for the state reached."""
    obs = reset(env, seed)
    expert.reset(env)
    keys = [k for k, v in obs.items() if is_low_dim(v)] + list(visual_keys)
    ep = Episode(seed=seed, obs={k: [] for k in keys}, actions=[], rewards=[], states=[])
    perturber: Perturber | None = None
    if perturb is not None and perturb.active:
        perturber, ep.executed = perturb.for_episode(seed), []
    first_success: int | None = None
    for t in range(max_steps):
        action = expert.act(obs)
        for k in keys:
            ep.obs[k].append(np.array(obs[k]))
        ep.states.append(np.array(env.sim.get_state().flatten()))
        ep.actions.append(action)
        if perturber is not None and ep.executed is not None:
            action = perturber(action)
            ep.executed.append(action)
        obs, reward, _, _ = env.step(action)
        ep.rewards.append(float(reward))
        if first_success is None and is_success(env):
            first_success = t
        if first_success is not None and t - first_success >= POST_SUCCESS_STEPS:
            break
    ep.success = first_success is not None
    return ep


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


def check_demo_seeds(seed_start: int, attempts: int) -> None:
    """Demonstrations use seeds in [0, EVAL_SEED_START): evaluations use the seeds from
    EVAL_SEED_START on, so a policy is never scored on an episode it was trained on."""
    last = seed_start + attempts - 1
    if seed_start < 0 or last >= EVAL_SEED_START:
        raise ValueError(
            f"demonstration seeds {seed_start}..{last} (up to {attempts} attempts) must lie in "
            f"[0, {EVAL_SEED_START}): seeds from {EVAL_SEED_START} on are the evaluation seeds; "
            f"pass a --seed-start of at most {EVAL_SEED_START - attempts}"
        )


def max_attempts(episodes: int) -> int:
    """Attempts record_demos allows for ``episodes`` successes."""
    return 2 * episodes + 10


def record_demos(
    task: str,
    episodes: int,
    out: Path,
    *,
    seed_start: int = 0,
    max_steps: int | None = None,
    progress: bool = True,
    options: EnvOptions | None = None,
    compression: str | None = "gzip",
    perturb: Perturbation | None = None,
) -> DemoSummary:
    """Run the task's expert on seeds seed_start, seed_start+1, ... and keep successes.

    ``max_steps``: steps per episode at most (default: the task's horizon). ``options``:
    cameras, depth and point cloud to record besides the low-dim state (see
    ``clients.sim.options.EnvOptions``). ``perturb``: execute the expert's actions perturbed,
    record the clean ones (``clients.sim.experts.perturb``). Stops once ``episodes`` successes
    are kept or after ``max_attempts(episodes)`` attempts.
    """
    spec = task_spec(task)
    check_demo_seeds(seed_start, max_attempts(episodes))
    steps = spec.horizon if max_steps is None else max_steps
    out = Path(out)
    start = time.perf_counter()
    options = options or EnvOptions()
    env = make_env(task, horizon=steps, options=options)
    visual = options.observation_specs()
    expert = spec.expert()
    summary = DemoSummary(attempted=0, kept=0, total_steps=0)
    bar = _progress(episodes, progress)
    try:
        # h5py closes the file before atomic_path renames it, so `out` is always complete.
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            while summary.kept < episodes and summary.attempted < max_attempts(episodes):
                seed = seed_start + summary.attempted
                ep = run_episode(env, expert, seed, steps, tuple(visual), perturb)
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
            data.attrs["perturb"] = Perturbation.file_attr(perturb)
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


def measure_expert(
    task: str,
    episodes: int,
    *,
    seed_start: int = 0,
    max_steps: int | None = None,
    perturb: Perturbation | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the task's expert on ``episodes`` consecutive demonstration seeds without recording;
    success rate with its 95 % Wilson interval, episode lengths (steps to first success, or
    the horizon), failed seeds."""
    from clients.sim.runner import wilson_interval

    spec = task_spec(task)
    check_demo_seeds(seed_start, episodes)
    steps = spec.horizon if max_steps is None else max_steps
    start = time.perf_counter()
    env = make_env(task, horizon=steps)
    expert = spec.expert()
    lengths: list[int] = []
    failed: list[int] = []
    bar = _progress(episodes, progress)
    try:
        for seed in range(seed_start, seed_start + episodes):
            ep = run_episode(env, expert, seed, steps, (), perturb)
            success_steps = len(ep.actions) - POST_SUCCESS_STEPS
            lengths.append(success_steps if ep.success else steps)
            if not ep.success:
                failed.append(seed)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        env.close()
    successes = episodes - len(failed)
    low, high = wilson_interval(successes, episodes)
    return {
        "task": task,
        "env_name": spec.env_name,
        "expert": expert.name,
        "episodes": episodes,
        "seeds": [seed_start, seed_start + episodes - 1],
        "horizon": steps,
        "successes": successes,
        "success_rate": successes / episodes,
        "success_ci95": [low, high],
        "mean_length": float(np.mean(lengths)),
        "max_length": int(max(lengths)),
        "failed_seeds": failed,
        "perturb": None if perturb is None or not perturb.active else perturb.to_dict(),
        "seconds": round(time.perf_counter() - start, 1),
    }
