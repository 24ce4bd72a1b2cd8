"""Evaluate a served policy on a LIBERO suite (``xil eval --suite``), with the runner the
robosuite client uses (``clients.sim.runner``): same sessions, chunk execution, workers and
report, plus a per-task table and the suite average.

Each episode starts from one of the task's official init states (all 50 by default, as the
benchmark prescribes), lets the objects settle for ``SETTLE_STEPS`` zero actions, sends the
task's language instruction with the session's Reset, and runs for the suite's horizon or until
LIBERO's success check holds. The session seed of task i, init state j is ``1000 * i + j``, so
a sampling head draws the same noise for the same episode in every run.

Before the first episode the served model's observations (``GetPolicyInfo``) are checked
against what every selected task produces: a model asking for a key the suite cannot produce
is refused with the keys named. Cameras are rendered at the sizes the model declares.

``--realtime`` and ``--strategy`` work here as in robosuite (docs/realtime.md): the runner
runs the same ``clients.realtime`` strategies, which need numpy + grpcio only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from clients.client import PolicyClient
from clients.libero import suite as ls
from clients.sim.runner import (
    Episode,
    RunOptions,
    episode_report,
    print_summary,
    run_episodes,
    summarize,
)


@dataclass
class SuiteConfig(RunOptions):
    suite: str = "libero_object"
    tasks: str = ""  # e.g. "0,3-5"; "" = every task of the suite
    init_states: str = ""  # e.g. "0-9"; "" = all official init states
    horizon: int | None = None  # None: the suite's (ls.HORIZONS)
    # Camera frames on the wire (xil eval --jpeg-quality Q / --png): "" raw, "png", "jpeg:Q".
    image_encoding: str = ""
    # --layout-shift: "" the official layouts; "permute[:SEED]" or "jitter:R[:SEED]"
    # (clients.libero.shift), each episode's official init state with its objects moved.
    layout_shift: str = ""

    def client(self) -> PolicyClient:
        return super().client().with_images(self.image_encoding)

    def task_list(self) -> list[ls.Task]:
        ls.check_suite(self.suite)
        n = ls.num_tasks(self.suite)
        indices = ls.parse_ranges(self.tasks, n, "--tasks") if self.tasks else list(range(n))
        return [ls.task(self.suite, i) for i in indices]

    def episode_list(self, tasks: list[ls.Task]) -> list[Episode]:
        horizon = self.horizon or ls.HORIZONS[self.suite]
        episodes = []
        for task in tasks:
            count = len(task.init_states())
            states = (
                ls.parse_ranges(self.init_states, count, "--init-states")
                if self.init_states
                else range(count)
            )
            episodes += [
                Episode(
                    seed=1000 * task.index + j,
                    horizon=horizon,
                    instruction=task.instruction,
                    task=str(task.index),
                    init_state=j,
                )
                for j in states
            ]
        return episodes


@dataclass(frozen=True)
class Observations:
    """What the environments must produce for the served model."""

    keys: tuple[str, ...]
    cameras: tuple[str, ...]
    sizes: tuple[tuple[int, int], ...]  # (height, width) per camera

    def to_dict(self) -> dict[str, Any]:
        return {
            "keys": list(self.keys),
            "cameras": list(self.cameras),
            "image_sizes": {c: list(s) for c, s in zip(self.cameras, self.sizes, strict=True)},
        }


def observations_for(info: Any, suite: str, tasks: list[ls.Task]) -> Observations:
    """Refuse a model the selected tasks cannot serve (``info``: a PolicyInfo), naming the
    keys; else the cameras and sizes to render."""
    if info.action_dim != ls.ACTION_DIM:
        raise ValueError(
            f"the served model acts in {info.action_dim} dims; LIBERO's controller takes "
            f"{ls.ACTION_DIM} (OSC_POSE deltas + gripper)"
        )
    allowed = {suite, *(t.name for t in tasks)}
    if info.metadata.get("task") and info.metadata["task"] not in allowed:
        raise ValueError(f"the served model was trained on {info.metadata['task']!r}, not {suite}")
    names = [spec.name for spec in info.observations]
    for task in tasks:
        missing = [n for n in names if n not in task.observation_keys()]
        if missing:
            raise ValueError(
                f"the served model asks for observations that {suite} task {task.index} "
                f"({task.name}) cannot produce: {', '.join(missing)}; it produces: "
                f"{', '.join(sorted(task.observation_keys()))}"
            )
    cameras, sizes = [], []
    for spec in info.observations:
        if spec.name.endswith(ls.IMAGE_SUFFIX):
            if len(spec.shape) != 3 or spec.shape[2] != 3:
                raise ValueError(
                    f"observation {spec.name!r}: shape {tuple(spec.shape)}, (H, W, 3) expected"
                )
            cameras.append(spec.name.removesuffix(ls.IMAGE_SUFFIX))
            sizes.append((int(spec.shape[0]), int(spec.shape[1])))
    return Observations(tuple(names), tuple(cameras), tuple(sizes))


@dataclass
class _TaskEnv:
    env: Any
    states: np.ndarray  # the task's official init states
    objects: tuple[str, ...] = ()  # the task's movable objects (ls.Task.objects)
    slots: tuple[str | None, ...] = ()  # who fills each ``object-slots`` slot this episode
    layouts: Any = None  # clients.libero.shift.Layouts with a layout shift


@dataclass(frozen=True)
class LiberoSim:
    """The runner's Simulator for a LIBERO suite: one environment per task, each episode
    reset to its official init state."""

    suite: str
    observations: Observations
    horizon: int
    robot_noise: float = 0.0  # ls.make_env's; 0 here: an official init state sets the arm
    layout_shift: str = ""  # SuiteConfig's: the official init state's objects moved

    def build(self, task: str) -> tuple[Any, ls.Task]:
        """Task ``task``'s LIBERO environment, rendering what ``observations`` asks for."""
        spec = ls.task(self.suite, int(task))
        obs = self.observations
        return ls.make_env(spec, obs.cameras, obs.sizes, self.horizon, self.robot_noise), spec

    def make(self, task: str) -> _TaskEnv:
        env, spec = self.build(task)
        env.seed(0)  # as LIBERO's evaluation does; the init state fixes the scene anyway
        made = _TaskEnv(env, spec.init_states(), spec.objects)
        if self.layout_shift:
            from clients.libero.shift import Layouts, LayoutShift

            made.layouts = Layouts(env, self.suite, spec, LayoutShift.parse(self.layout_shift))
        return made

    def init_state(self, env: _TaskEnv, episode: Episode) -> np.ndarray:
        """The flattened MuJoCo state the episode starts from: its official init state, or
        that state with the objects moved by the layout shift."""
        assert episode.init_state is not None
        official = env.states[episode.init_state]
        if env.layouts is None:
            return np.asarray(official)
        return np.asarray(env.layouts.state(episode.init_state, official)[0])

    def reset(self, env: _TaskEnv, episode: Episode) -> dict[str, np.ndarray]:
        state = self.init_state(env, episode)  # before reset: a shift searches in the sim
        env.env.reset()
        obs = env.env.set_init_state(state)
        for _ in range(ls.SETTLE_STEPS):
            obs = env.env.step(np.zeros(ls.ACTION_DIM))[0]
        return self.first(env, obs)

    def first(self, env: _TaskEnv, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """The episode's first observation; it fixes who fills each object slot."""
        env.slots = ls.slot_instances(ls.object_layout(self.suite), env.objects, obs)
        return self.observe(env, obs)

    def observe(self, env: _TaskEnv, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        """LIBERO's observation as the client sends it: upright images, plus ``object-slots``."""
        out = ls.upright(obs)
        out[ls.OBJECT_SLOTS] = ls.object_slots(env.slots, obs)
        return out

    def step(self, env: _TaskEnv, action: np.ndarray) -> dict[str, np.ndarray]:
        return self.observe(env, env.env.step(action)[0])

    def success(self, env: _TaskEnv) -> bool:
        return bool(env.env.check_success())

    def close(self, env: _TaskEnv) -> None:
        env.env.close()


def per_task(tasks: list[ls.Task], episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per task: its statistics (``clients.sim.runner.summarize``)."""
    rows = []
    for task in tasks:
        mine = [e for e in episodes if e["task"] == str(task.index)]
        rows.append(
            {"task": task.index, "name": task.name, "instruction": task.instruction}
            | summarize(mine)
        )
    return rows


def evaluate_suite(cfg: SuiteConfig, progress: bool = True) -> dict[str, Any]:
    start = time.perf_counter()
    tasks = cfg.task_list()
    episodes = cfg.episode_list(tasks)
    if cfg.layout_shift:
        from clients.libero.shift import LayoutShift

        cfg.layout_shift = LayoutShift.parse(cfg.layout_shift).spec  # refused before any env
    with cfg.client() as client:
        client.wait_ready()
        info = client.info
        observations = observations_for(info, cfg.suite, tasks)
        horizon = cfg.horizon or ls.HORIZONS[cfg.suite]
        sim = LiberoSim(cfg.suite, observations, horizon, layout_shift=cfg.layout_shift)
        results = run_episodes(client, sim, episodes, cfg, progress)
    rows = per_task(tasks, results)
    for result in results:
        result["task"] = int(result["task"])  # the runner's task key is a string
    return episode_report(
        results,
        info,
        cfg,
        observations,
        start,
        suite=cfg.suite,
        layout_shift=cfg.layout_shift or None,
        suite_average=float(np.mean([r["success_rate"] for r in rows])),
        horizon=horizon,
        per_task=rows,
    )


def task_table(report: dict[str, Any], latency: bool = True, average: str = "") -> list[str]:
    """The per-task table as Markdown, then the suite average, the way the paper's read;
    ``latency``: a column of each task's p50 round trip; ``average``: the last row's label
    (default "**<suite> average**")."""
    head = ["task", "instruction", "success", "95 % CI", "mean length"]
    head += ["latency p50 ms"] if latency else []
    lines = ["| " + " | ".join(head) + " |", "| ---: | --- |" + " ---: |" * (len(head) - 2)]
    for row in report["per_task"]:
        low, high = row["success_ci95"]
        cells = [
            str(row["task"]),
            row["instruction"],
            f"{100 * row['success_rate']:.1f} % ({row['successes']}/{row['episodes']})",
            f"{100 * low:.1f}-{100 * high:.1f} %",
            f"{row['mean_episode_length']:.1f}",
        ]
        cells += [f"{row['latency_ms']['p50']:.2f}"] if latency else []
        lines.append("| " + " | ".join(cells) + " |")
    label = average or f"**{report['suite']} average**"
    empty = " |" * (len(head) - 3)
    lines.append(f"| | {label} | {100 * report['suite_average']:.1f} % |{empty}")
    return lines


def print_suite_summary(report: dict[str, Any]) -> None:
    print_summary(
        report,
        [
            ("suite", f"{report['suite']} (horizon {report['horizon']})"),
            ("episodes", str(report["episodes"])),
            ("layouts", report.get("layout_shift") or "official"),
        ],
        [("suite average", f"{100 * report['suite_average']:.1f} % (mean over tasks)")],
    )
    print("\n".join(task_table(report)))
