"""Shared by the benchmarks: an ``xil serve`` subprocess and its memory, random models, and
side-by-side timing."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from xil.provenance import git_commit
from xil_server.checkpoint import FORMAT_VERSION, CheckpointMeta, save_checkpoint
from xil_server.config import ObservationSpec, PolicyConfig, PolicySpec
from xil_server.normalization import Normalizer
from xil_server.serving.process import spawn_server

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "results" / "benchmarks"


def start_server(args: list[str]) -> tuple[subprocess.Popen[bytes], str]:
    """``xil serve ARGS --port 0`` in its own process; returns it and its target when serving."""
    return spawn_server(["--port", "0", *args], stdout=subprocess.DEVNULL)


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()


def rss_mb(pid: int) -> float:
    """Resident memory of a process (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan")}
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"p50": round(float(p50), 3), "p95": round(float(p95), 3), "p99": round(float(p99), 3)}


STATE = {"robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2, "cube_pos": 3}


def write_random_demos(
    file: Path, sizes: Mapping[str, int], demos: int, steps: int, obs_dtype: type = np.float32
) -> Path:
    """``demos`` random demos of ``steps`` steps in the HDF5 layout training reads: 7-d
    actions in [-1, 1] and one standard-normal observation per key of ``sizes`` (its width),
    from a seeded generator (the same file each time)."""
    import h5py  # the train and sim extras have it; the rest of this module needs none

    rng = np.random.default_rng(0)
    with h5py.File(file, "w") as f:
        data = f.create_group("data")
        for i in range(demos):
            demo = data.create_group(f"demo_{i}")
            actions = rng.uniform(-1, 1, (steps, 7)).astype(np.float32)
            demo.create_dataset("actions", data=actions)
            obs = demo.create_group("obs")
            for key, width in sizes.items():
                obs.create_dataset(key, data=rng.standard_normal((steps, width)).astype(obs_dtype))
    return file


def save_random_model(out: Path, config: PolicyConfig, spec: PolicySpec) -> Path:
    """A checkpoint with fresh (seeded) weights: latency does not depend on them. The
    normalizer is fitted to random data for the float observations (STATE keys)."""
    import torch

    from xil_server.policy import Policy

    torch.manual_seed(0)
    policy = Policy(config, spec)
    rng = np.random.default_rng(0)
    stats = {k: rng.normal(size=(64, d)).astype(np.float32) for k, d in STATE.items()}
    normalizer = Normalizer.fit(stats, rng.uniform(-1, 1, (64, 7)), config.normalization)
    meta = CheckpointMeta(format_version=FORMAT_VERSION, name=out.name, policy=config, spec=spec)
    weights = {k: v.numpy() for k, v in policy.state_dict().items()}
    return save_checkpoint(out, meta, weights, normalizer)


def state_spec(*extra: ObservationSpec) -> PolicySpec:
    """The STATE observations (plus ``extra``) and a 7-d action."""
    observations = tuple(ObservationSpec(name=k, shape=(d,)) for k, d in STATE.items())
    return PolicySpec(observations=(*observations, *extra), action_dim=7, task="Lift")


def paper_sized_model(out: Path, backbone: dict[str, object] | None = None) -> Path:
    """Embedding 256, 8 decoder-only layers, two 128 px cameras through ResNet-18 + state;
    ``backbone``: the layers' config (default a Transformer with 8 heads)."""
    cams = ("agentview_image", "robot0_eye_in_hand_image")
    spec = state_spec(*(ObservationSpec(name=c, shape=(128, 128, 3), dtype="uint8") for c in cams))
    config = PolicyConfig.model_validate(
        {
            "dim": 256,
            "encoders": [
                {"type": "resnet", "keys": list(cams), "depth": 18},
                {"type": "state", "keys": list(STATE)},
            ],
            "backbone": backbone or {"type": "transformer", "n_heads": 8},
            "architecture": {"type": "decoder_only", "n_layers": 8},
        }
    )
    return save_random_model(out, config, spec)


def time_round(calls: Mapping[str, Callable[[], object]], times: dict[str, list[float]]) -> None:
    """Call each of ``calls`` once, in order, appending its wall time (ms) to ``times[name]``.
    Timing the candidates round by round, not one block each, lets a noisy machine's slow
    spells hit all of them alike, so their ratios hold."""
    for name, call in calls.items():
        t0 = time.perf_counter()
        call()
        times.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)


def write_result(name: str, result: dict[str, object], out_dir: Path | None = None) -> Path:
    """Print ``result`` as the benchmark's last line (one JSON object) and write it, with the
    machine, date and commit it was measured on, to ``results/benchmarks/<name>.json``: the
    file the README quotes."""
    record = {
        "benchmark": name,
        **result,
        "machine": {
            "host": platform.node(),
            "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": git_commit() or "unknown",
    }
    directory = out_dir or RESULTS_DIR
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"{name}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record))
    return path
