"""Demonstration files in HDF5, robomimic / LIBERO schema: the per-demo layout both recorders
write (``training.demos`` for the robosuite tasks, ``clients.libero.demos`` for a LIBERO
suite) and the atomic write ``training.merge`` shares. Needs only numpy: the caller opens the
file with h5py and hands in the group, so importing this module needs no h5py.

Per demo (``write_demo``)::

    data/demo_<i>             attrs: num_samples (T), seed
    data/demo_<i>/obs/<key>   (T, ...) one row per step, as recorded; row t is the
                              observation *before* action t. Keys of 2 or more dimensions per
                              frame (images, depth, point clouds) are chunked one frame per
                              chunk and compressed
    data/demo_<i>/actions     (T, A) float32: the label
    data/demo_<i>/executed_actions  (T, A) float32, only for an episode recorded with a
                              perturbation (``Episode.executed``): what was executed
    data/demo_<i>/rewards     (T,) float64     robomimic convention
    data/demo_<i>/dones       (T,) int64       1 on the last step
    data/demo_<i>/states      (T, S) float64   flattened MuJoCo state, for replay

The file-level attributes (``data``'s) are each recorder's own.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import h5py


@dataclass
class Episode:
    seed: int
    obs: dict[str, list[np.ndarray]]
    actions: list[np.ndarray]
    rewards: list[float]
    states: list[np.ndarray]
    success: bool = False
    executed: list[np.ndarray] | None = None  # with a perturbation: the actions executed


def is_low_dim(value: np.ndarray) -> bool:
    """Images are (H, W, C); everything else (including 0-d scalars) is low-dim."""
    return np.asarray(value).ndim <= 1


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
    if ep.executed is not None:
        grp.create_dataset("executed_actions", data=np.stack(ep.executed).astype(np.float32))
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


def problem_info(suite: str, tasks: list[dict[str, Any]]) -> str:
    """LIBERO's ``problem_info`` JSON: one task's name and instruction, or, for a file of
    several tasks, the suite and no instruction (each demo carries its own)."""
    single = tasks[0] if len(tasks) == 1 else None
    return json.dumps(
        {
            "problem_name": single["name"] if single else suite,
            "domain_name": suite,
            "language_instruction": single["language_instruction"] if single else "",
        }
    )
