"""Scripted demonstrations on a LIBERO suite (``xil demos --suite``), in LIBERO's HDF5 schema.

Every episode starts from an init state that LIBERO's own placement sampler draws: the
environment is seeded (``env.seed(seed)`` seeds numpy's global generator, which robosuite's
placement samplers draw from) and reset, the arm's joints drawn around its home pose as the
official init states have them (``ls.ROBOT_INIT_NOISE``). The seed and the resulting flattened
MuJoCo state are recorded per demo. In a scene with fixtures (LIBERO-Spatial's cabinet and
stove) every reset rebuilds the model, which places them; such a reset also depends on the
placement before it, so there the seed gives the recorded state again only up to the
placement's spread, and the recorded state is the exact record. A sampled state that
matches one of the task's official evaluation init states (``same_state``) is refused, so
demos never start where the benchmark evaluates. Then, as in an evaluation, ``SETTLE_STEPS``
zero actions let the objects settle, and the suite's expert
(``clients.libero.expert.expert_for``) runs until LIBERO's success check holds. Only
successful episodes are kept.

Layout written (``xil.demos_hdf5.write_demo`` per demo, plus LIBERO's attributes)::

    data                      attrs: problem_info (JSON: problem_name, domain_name,
                              language_instruction; "" when the file holds several tasks),
                              env_args (JSON), suite, tasks (JSON [{task, name,
                              language_instruction}]), expert, attempted, kept, total,
                              cameras (JSON list), image_size (JSON {camera: [H, W]}),
                              depth ([]), pointcloud (null), perturb (JSON
                              Perturbation settings, or null)
    data/demo_<i>             attrs: num_samples, seed, task, task_name,
                              language_instruction, init_state (the flattened MuJoCo state
                              the seed's reset gave, before settling)
    data/demo_<i>/obs/<key>   every low-dim observation (proprio, every object's pose,
                              object-state, object-slots), row t before action t
    data/demo_<i>/obs/<camera>_image   (T, H, W, 3) uint8, upright (unless state only)
    data/demo_<i>/actions     (T, 7) float32 OSC_POSE deltas + gripper: the expert's
    data/demo_<i>/executed_actions   (T, 7) float32, only with --perturb: what was executed
    data/demo_<i>/rewards, dones, states   (T,), (T,), (T, S): LIBERO's 0/1 reward,
                              1 on the last step, the flattened MuJoCo state per row
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from clients.libero import suite as ls
from clients.libero.evaluate import LiberoSim, Observations, SuiteConfig, _TaskEnv
from clients.libero.expert import SETUPS, PickPlaceExpert, expert_for, rollout, soft_reset
from clients.sim.experts.perturb import Perturbation
from clients.sim.runner import Episode as RunEpisode
from xil.demos_hdf5 import Episode, atomic_path, is_low_dim, problem_info, write_demo

IMAGE_SIZE = 128  # LIBERO's datasets record both cameras at 128 x 128
# Two states are the same init state when every qpos / qvel entry (the flattened state minus
# its first entry, the time) agrees within this: far below the centimetres by which LIBERO's
# placement sampler scatters the objects.
STATE_TOLERANCE = 1e-4
SEEDS_PER_TASK = 1000  # task i's attempts use seeds seed_start + 1000 * i + 0, 1, ...


def same_state(state: np.ndarray, states: np.ndarray, tol: float = STATE_TOLERANCE) -> np.ndarray:
    """(K,) bool: which of ``states`` (K, S) equal ``state`` (S,) up to ``tol`` in every
    entry but the time (entry 0)."""
    state, states = np.asarray(state), np.atleast_2d(states)
    if states.shape[1] != state.shape[0]:
        raise ValueError(f"state has {state.shape[0]} entries, the others {states.shape[1]}")
    return np.all(np.abs(states[:, 1:] - state[1:]) <= tol, axis=1)


class OfficialStateError(RuntimeError):
    """A seed's sampled init state is one of the official evaluation init states."""


@dataclass
class SeededEnv(_TaskEnv):
    initial: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the last reset's state


@dataclass(frozen=True)
class SeededSim(LiberoSim):
    """LiberoSim, but an episode starts from the state LIBERO's sampler draws for its seed."""

    # the arm's start as the official init states have it: a sampled start must draw it, where
    # an official init state sets it
    robot_noise: float = ls.ROBOT_INIT_NOISE

    def make(self, task: str) -> SeededEnv:
        env, spec = self.build(task)
        if not env.env.fixtures_dict:
            # A reset without the rebuild samples the fixtures' placement anew but cannot move
            # them (their bodies are static, placed when the model is built), so an object
            # placed relative to a fixture lands off it: libero_spatial task 7's bowl "on the
            # stove" started 41 cm from the stove. Only scenes without fixtures (LIBERO-Object's)
            # skip the rebuild.
            soft_reset(env)
        return SeededEnv(env, spec.init_states(), spec.objects)

    def reset(self, env: _TaskEnv, episode: RunEpisode) -> dict[str, np.ndarray]:
        assert isinstance(env, SeededEnv)
        env.env.seed(episode.seed)
        env.env.reset()
        env.initial = np.array(env.env.get_sim_state())
        official = np.flatnonzero(same_state(env.initial, env.states))
        if len(official):
            raise OfficialStateError(
                f"seed {episode.seed} gave official init state {official[0]} of task "
                f"{episode.task}: demos must not start from evaluation states"
            )
        obs: dict[str, Any] = {}
        for _ in range(ls.SETTLE_STEPS):
            obs = env.env.step(np.zeros(ls.ACTION_DIM))[0]
        return self.first(env, obs)


@dataclass
class SuiteDemoSummary:
    attempted: int = 0
    kept: int = 0
    total_steps: int = 0
    per_task: dict[int, dict[str, int]] = field(default_factory=dict)  # attempted, kept
    seconds: float = 0.0


def record_episode(
    sim: SeededSim,
    env: SeededEnv,
    episode: RunEpisode,
    expert: PickPlaceExpert,
    images: bool,
    perturb: Perturbation | None = None,
) -> tuple[Episode, dict[str, Any]]:
    """One expert episode from ``episode.seed``'s sampled state, every frame recorded. With an
    active ``perturb`` the environment steps with the expert's action perturbed
    (``Perturbation.for_episode(seed)``), and the expert's clean action is the label."""
    demo = Episode(seed=episode.seed, obs={}, actions=[], rewards=[], states=[])
    execute = None
    if perturb is not None and perturb.active:
        perturber = perturb.for_episode(episode.seed)
        executed: list[np.ndarray] = []
        demo.executed = executed

        def execute(action: np.ndarray) -> np.ndarray:
            executed.append(perturber(action))
            return executed[-1]

    def record(obs: dict[str, np.ndarray], action: np.ndarray) -> None:
        for key, value in obs.items():
            if is_low_dim(value) or (images and key.endswith(ls.IMAGE_SUFFIX)):
                demo.obs.setdefault(key, []).append(np.array(value))
        demo.states.append(np.array(env.env.get_sim_state()))
        demo.actions.append(np.asarray(action, dtype=np.float32))
        demo.rewards.append(0.0)

    result = rollout(sim, env, episode, expert, record, execute)
    demo.success = bool(result["success"])
    if demo.success:
        demo.rewards[-1] = 1.0  # LIBERO's sparse reward: 1 once the goal holds
    return demo, result


def record_suite_demos(
    suite: str,
    tasks: str,
    episodes_per_task: int,
    out: Path,
    *,
    seed_start: int = 0,
    images: bool = True,
    image_size: int = IMAGE_SIZE,
    progress: bool = True,
    perturb: Perturbation | None = None,
) -> SuiteDemoSummary:
    """``episodes_per_task`` successful expert demos per task of ``tasks`` ("0-9"; "" all),
    written to ``out``; at most ``2 * episodes_per_task + 10`` attempts per task. ``perturb``:
    DART-style, as ``xil demos --perturb`` for robosuite (``record_episode``)."""
    if suite not in SETUPS:
        raise ValueError(f"no scripted expert for {suite!r}; available: {', '.join(SETUPS)}")
    if episodes_per_task < 1:
        raise ValueError(f"--episodes-per-task must be at least 1, not {episodes_per_task}")
    start = time.perf_counter()
    chosen = SuiteConfig(suite=suite, tasks=tasks).task_list()
    cameras = ls.CAMERAS if images else ()
    observations = Observations((), cameras, tuple((image_size, image_size) for _ in cameras))
    sim = SeededSim(suite, observations, ls.HORIZONS[suite])
    max_attempts = min(2 * episodes_per_task + 10, SEEDS_PER_TASK)
    summary = SuiteDemoSummary()
    with atomic_path(Path(out)) as tmp, h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for task in chosen:
            counts = summary.per_task.setdefault(task.index, {"attempted": 0, "kept": 0})
            expert = expert_for(suite, task)
            env = sim.make(str(task.index))
            try:
                while counts["kept"] < episodes_per_task and counts["attempted"] < max_attempts:
                    seed = seed_start + SEEDS_PER_TASK * task.index + counts["attempted"]
                    episode = RunEpisode(
                        seed=seed, horizon=sim.horizon, instruction=task.instruction,
                        task=str(task.index),
                    )  # fmt: skip
                    counts["attempted"] += 1
                    summary.attempted += 1
                    try:
                        demo, result = record_episode(sim, env, episode, expert, images, perturb)
                    except OfficialStateError as err:
                        print(f"skipped: {err}", flush=True)
                        continue
                    if demo.success:
                        _write(data, summary.kept, demo, task, env.initial)
                        counts["kept"] += 1
                        summary.kept += 1
                        summary.total_steps += len(demo.actions)
                    if progress:
                        print(
                            f"task {task.index} seed {seed}: "
                            f"{'kept' if demo.success else 'failed'} ({result['length']} steps)",
                            flush=True,
                        )
            finally:
                sim.close(env)
        _file_attrs(data, suite, chosen, observations, summary)
        data.attrs["perturb"] = Perturbation.file_attr(perturb)
    summary.seconds = time.perf_counter() - start
    return summary


def _write(data: h5py.Group, index: int, demo: Episode, task: ls.Task, initial: np.ndarray) -> None:
    write_demo(data, index, demo)
    attrs = data[f"demo_{index}"].attrs
    attrs["task"] = task.index
    attrs["task_name"] = task.name
    attrs["language_instruction"] = task.instruction
    attrs["init_state"] = initial


def _file_attrs(
    data: h5py.Group,
    suite: str,
    tasks: list[ls.Task],
    observations: Observations,
    summary: SuiteDemoSummary,
) -> None:
    rows = [{"task": t.index, "name": t.name, "language_instruction": t.instruction} for t in tasks]
    data.attrs["problem_info"] = problem_info(suite, rows)
    data.attrs["tasks"] = json.dumps(rows)
    data.attrs["env_args"] = json.dumps(
        {
            "env_name": suite,
            "type": "libero",
            "env_kwargs": {
                "controller": "OSC_POSE",
                "bddl_files": {t.index: str(t.bddl.name) for t in tasks},
                "camera_names": list(observations.cameras),
                "camera_sizes": [list(size) for size in observations.sizes],
            },
        }
    )
    data.attrs["suite"] = suite
    data.attrs["expert"] = "PickPlaceExpert"
    data.attrs["attempted"] = summary.attempted
    data.attrs["kept"] = summary.kept
    data.attrs["total"] = summary.total_steps
    spec = observations.to_dict()
    data.attrs["cameras"] = json.dumps(spec["cameras"])
    data.attrs["image_size"] = json.dumps(spec["image_sizes"])
    data.attrs["depth"] = json.dumps([])
    data.attrs["pointcloud"] = json.dumps(None)
