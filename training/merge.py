"""``xil merge-demos``: demo files recorded in parallel -> one file, as one command would
have written it (e.g. ``xil demos --suite libero_spatial --tasks 0-4`` and ``--tasks 5-9`` in
two processes, one core each).

The demos are copied as they are (h5py's ``copy`` keeps every dataset's chunking,
compression and attributes) and renumbered ``demo_0..`` in the order of the inputs. The file
attributes: the counts (``attempted``, ``kept``, ``total``) add up; a LIBERO file's task list,
BDDL files and problem info become those of all its tasks; every other attribute (suite,
expert, cameras, image size, perturbation, ...) must be the same in every input. Two inputs
with a demo of the same task and seed are refused: that is one recording twice. Nothing is
written unless the whole merge succeeds (``atomic_path``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from training.demos import atomic_path, problem_info

COUNTS = ("attempted", "kept", "total")
# LIBERO files (clients.libero.demos): attributes that describe the tasks the file holds.
TASK_ATTRS = ("tasks", "problem_info", "env_args")


class MergeError(ValueError):
    """Inputs that cannot make one file; the message names the file and the attribute."""


def merge_demos(inputs: list[Path], out: Path) -> dict[str, int]:
    """Write ``inputs``' demos to ``out``; returns the merged counts."""
    if len(inputs) < 2:
        raise MergeError(f"merge needs at least two demo files, got {len(inputs)}")
    if out.resolve() in {p.resolve() for p in inputs}:
        raise MergeError(f"--out {out} is one of the inputs")
    files = [h5py.File(p, "r") for p in inputs]
    try:
        datas = [_data(f, p) for f, p in zip(files, inputs, strict=True)]
        attrs = _merged_attrs(datas, inputs)
        _check_seeds(datas, inputs)
        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            n = 0
            for src in datas:
                for name in _demo_names(src):
                    src.copy(src[name], data, name=f"demo_{n}")
                    n += 1
            for key, value in attrs.items():
                data.attrs[key] = value
    finally:
        for f in files:
            f.close()
    return {key: int(attrs[key]) for key in COUNTS if key in attrs} | {"demos": n}


def _data(f: h5py.File, path: Path) -> h5py.Group:
    if "data" not in f:
        raise MergeError(f"{path} has no data group: not a robomimic / LIBERO demo file")
    return f["data"]


def _demo_names(data: h5py.Group) -> list[str]:
    return sorted((k for k in data if k.startswith("demo_")), key=lambda k: int(k[5:]))


def _merged_attrs(datas: list[h5py.Group], paths: list[Path]) -> dict[str, Any]:
    first = dict(datas[0].attrs)
    for data, path in zip(datas[1:], paths[1:], strict=True):
        if set(data.attrs) != set(first):
            diff = sorted(set(data.attrs) ^ set(first))
            raise MergeError(f"{path} and {paths[0]} have different attributes: {diff}")
    merged: dict[str, Any] = {}
    libero = "tasks" in first and "suite" in first
    for key, value in first.items():
        if key in COUNTS:
            merged[key] = sum(int(d.attrs[key]) for d in datas)
        elif libero and key in TASK_ATTRS:
            continue  # below, from every file's task list
        else:
            for data, path in zip(datas[1:], paths[1:], strict=True):
                if not np.array_equal(data.attrs[key], value):
                    raise MergeError(
                        f"attribute {key!r} differs: {data.attrs[key]!r} in {path}, "
                        f"{value!r} in {paths[0]}; only files recorded with the same "
                        "settings merge"
                    )
            merged[key] = value
    if libero:
        merged |= _libero_task_attrs(datas, paths, str(first["suite"]))
    return merged


def _libero_task_attrs(datas: list[h5py.Group], paths: list[Path], suite: str) -> dict[str, str]:
    tasks: dict[int, dict[str, Any]] = {}
    for data, path in zip(datas, paths, strict=True):
        for task in json.loads(data.attrs["tasks"]):
            if tasks.setdefault(task["task"], task) != task:
                raise MergeError(f"task {task['task']} of {path} is another task's elsewhere")
    env_args = [json.loads(data.attrs["env_args"]) for data in datas]
    base = _beyond_tasks(env_args[0])
    bddl: dict[str, str] = {}
    for args, path in zip(env_args, paths, strict=True):
        bddl |= args["env_kwargs"]["bddl_files"]
        if _beyond_tasks(args) != base:
            raise MergeError(f"env_args of {path} differ from {paths[0]}'s beyond the tasks")
    # in place, so the keys keep the order the recorder writes them in
    env_args[0]["env_kwargs"]["bddl_files"] = dict(sorted(bddl.items(), key=lambda kv: int(kv[0])))
    ordered = [tasks[i] for i in sorted(tasks)]
    return {
        "tasks": json.dumps(ordered),
        "problem_info": problem_info(suite, ordered),
        "env_args": json.dumps(env_args[0]),
    }


def _beyond_tasks(env_args: dict[str, Any]) -> dict[str, Any]:
    kwargs = {k: v for k, v in env_args["env_kwargs"].items() if k != "bddl_files"}
    return {**env_args, "env_kwargs": kwargs}


def _check_seeds(datas: list[h5py.Group], paths: list[Path]) -> None:
    seen: dict[tuple[int, int], Path] = {}
    for data, path in zip(datas, paths, strict=True):
        for name in _demo_names(data):
            attrs = data[name].attrs
            key = (int(attrs.get("task", -1)), int(attrs["seed"]))
            if key in seen:
                where = f"task {key[0]}, " if key[0] >= 0 else ""
                raise MergeError(
                    f"{path} and {seen[key]} both hold the demo of {where}seed {key[1]}: "
                    "the same recording twice (record the parts with other --tasks or "
                    "--seed-start)"
                )
            seen[key] = path
