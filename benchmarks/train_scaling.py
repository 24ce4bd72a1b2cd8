"""Training throughput in 1 and 2 processes (``xil train --nproc``, DDP over gloo on CPU).

Trains the shipped Lift state config (BESO, decoder-only Transformer, dim 128, 4 layers,
batch 256, chunk 10) on synthetic demonstrations of the same observations (100 demos of 50
steps: throughput does not depend on the values) through the real command, ``xil train``, once
per process count per round; the order alternates round by round (1, 2 then 2, 1), so a slow
spell of the machine hits both alike. One process runs one torch thread per core; N processes
run cores / N threads each (what ``--nproc`` sets). Every step is logged (metrics.jsonl's
``elapsed_s``, in 10 ms); a run's samples/s is the global batch over its interquartile mean
step time after ``--warmup`` steps: start-up, the first steps, the final checkpoint and a slow
spell of a few steps are left out, and averaging the middle half of the steps, not taking
their median, smooths the 10 ms rounding. The figure per process count is the median over
rounds. Prints a table and, last, one JSON line (also written to
results/benchmarks/train_scaling.json).

    python -m benchmarks.train_scaling [--rounds 3] [--steps 30] [--warmup 5] [--nproc 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, write_random_demos, write_result
from training.distributed import available_cores

CONFIG = ROOT / "configs" / "lift_state_beso.json"
NAMES = {1: "one", 2: "two", 3: "three", 4: "four"}
# The Lift state observations the config reads (21-d in all).
SIZES = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}
SIZES |= {"robot0_gripper_qvel": 2, "cube_pos": 3, "cube_quat": 4, "gripper_to_cube_pos": 3}


def write_demos(file: Path, demos: int = 100, length: int = 50) -> Path:
    """Random demonstrations with the config's observation keys and sizes, 7-d actions."""
    keys = json.loads(CONFIG.read_text())["policy"]["encoders"][0]["keys"]
    return write_random_demos(file, {k: SIZES[k] for k in keys}, demos, length, np.float64)


def train(data: Path, out: Path, nproc: int, steps: int, warmup: int) -> float:
    """One ``xil train`` run in ``nproc`` processes; its samples/s."""
    cores = available_cores()
    args = ["--set", f"steps={steps}", "--set", "log_every=1"]
    args += ["--set", f"checkpoint_every={steps}"]
    if nproc == 1:
        args += ["--set", f"threads={cores}"]
    command = [sys.executable, "-m", "xil_cli", "train", "--config", str(CONFIG)]
    command += ["--data", str(data), "--out", str(out), "--nproc", str(nproc), "--quiet", *args]
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "OMP_NUM_THREADS")}
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"xil train --nproc {nproc} failed:\n{done.stdout}\n{done.stderr}")
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    batch = int(json.loads((out / "train_config.json").read_text())["batch_size"])
    elapsed = np.array([m["elapsed_s"] for m in lines])  # after each step, from the first's start
    return batch / interquartile_mean(np.diff(elapsed[warmup - 1 :]))


def interquartile_mean(values: np.ndarray) -> float:
    low, high = np.percentile(values, [25, 75])
    return float(np.mean(values[(values >= low) & (values <= high)]))


def run(rounds: int, steps: int, warmup: int, nproc: int) -> dict[str, object]:
    counts = [1, nproc]
    samples: dict[int, list[float]] = {n: [] for n in counts}
    with tempfile.TemporaryDirectory() as tmp:
        data = write_demos(Path(tmp) / "demos.hdf5")
        for r in range(rounds):
            for n in counts if r % 2 == 0 else counts[::-1]:
                rate = train(data, Path(tmp) / f"run_{r}_{n}", n, steps, warmup)
                samples[n].append(rate)
                print(f"round {r + 1}: {n} process(es): {rate:8.1f} samples/s", flush=True)
    median = {n: float(np.median(v)) for n, v in samples.items()}
    one, many = NAMES[1], NAMES.get(nproc, f"n{nproc}")
    cores = available_cores()
    print(f"\n{'processes':>10} {'threads each':>13} {'samples/s (median)':>19}")
    for n in counts:
        print(f"{n:>10} {cores if n == 1 else max(1, cores // n):>13} {median[n]:>19.1f}")
    return {
        "config": "configs/lift_state_beso.json (synthetic demos)",
        "steps": steps,
        "warmup_steps": warmup,
        "rounds": rounds,
        "cores": cores,
        f"{one}_process_samples_per_s": round(median[1], 1),
        f"{many}_processes_samples_per_s": round(median[nproc], 1),
        f"{one}_process_runs": [round(x, 1) for x in samples[1]],
        f"{many}_processes_runs": [round(x, 1) for x in samples[nproc]],
        f"{many}_over_{one}_samples_per_s_ratio": round(median[nproc] / median[1], 3),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="runs of each process count")
    p.add_argument("--steps", type=int, default=30, help="training steps per run")
    p.add_argument("--warmup", type=int, default=5, help="steps left out of the timing")
    p.add_argument("--nproc", type=int, default=2, help="the process count against one")
    a = p.parse_args()
    if a.nproc < 2 or a.warmup < 1 or a.steps < a.warmup + 5:
        raise SystemExit("--nproc must be at least 2, --warmup at least 1, --steps >= warmup + 5")
    write_result("train_scaling", run(a.rounds, a.steps, a.warmup, a.nproc))


if __name__ == "__main__":
    main()
