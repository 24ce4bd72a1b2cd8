"""This project's demonstrations in the reference X-IL code's LIBERO layout (main venv).

Records robosuite Lift demos with this project's scripted expert and recorder
(``xil demos``: two cameras), then writes them as the reference's LiberoDataset reads them:
``OUT/libero_object/<task>_demo.hdf5`` with ``data/demo_<i>/{actions, obs/agentview_rgb,
obs/eye_in_hand_rgb, obs/joint_states, obs/gripper_states}`` and ``num_samples``, plus
``obs/point_cloud`` (N, 3) world-frame points when the demos have them (``--pointcloud N``:
LIBERO's files have none; ``scripts/reference_xil/pc_dataset.py`` reads them beside the
reference's own loader). The recorder's point-cloud settings go to ``OUT/observation_settings.json``
so an imported model's clients rebuild the same clouds. The
reference finds a file's language embedding by its name in its suite's task_embeddings pickle,
so the file takes a libero_object task's name (the demos are Lift's, the instruction a label).

The reference's MinMaxScaler divides by max - min, so an action dimension the expert keeps
constant (Lift's rotations about x and y) would make its training loss NaN: such dimensions
get seeded noise of 1e-3 here.

    .venv/bin/python -m scripts.reference_xil.demos --out DIR [--episodes 3] [--size 32]
        [--pointcloud N]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
SUITE = "libero_object"
KEYS = {
    "agentview_rgb": "agentview_image",
    "eye_in_hand_rgb": "robot0_eye_in_hand_image",
    "joint_states": "robot0_joint_pos",
    "gripper_states": "robot0_gripper_qpos",
}
POINT_CLOUD = ("point_cloud", "pointcloud")  # reference layout key, this project's key


def convert(source: Path, out_dir: Path, seed: int = 0) -> Path:
    """This project's demo file -> the reference layout; returns the written file."""
    rng = np.random.default_rng(seed)
    target = out_dir / SUITE / f"{TASK}_demo.hdf5"
    target.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(source, "r") as src, h5py.File(target, "w") as dst:
        names = sorted(src["data"], key=lambda n: int(n.split("_")[1]))
        actions = {n: src["data"][n]["actions"][:].astype(np.float32) for n in names}
        stacked = np.concatenate(list(actions.values()))
        constant = stacked.max(0) == stacked.min(0)
        data = dst.create_group("data")
        for i, name in enumerate(names):
            demo = src["data"][name]
            a = actions[name]
            a[:, constant] += rng.normal(0.0, 1e-3, (len(a), int(constant.sum()))).astype(a.dtype)
            grp = data.create_group(f"demo_{i}")
            grp.attrs["num_samples"] = len(a)
            grp.create_dataset("actions", data=a)
            obs = grp.create_group("obs")
            for ref_key, key in KEYS.items():
                obs.create_dataset(ref_key, data=demo["obs"][key][:])
            if POINT_CLOUD[1] in demo["obs"]:
                obs.create_dataset(POINT_CLOUD[0], data=demo["obs"][POINT_CLOUD[1]][:])
        settings = {k: json.loads(v) for k, v in src["data"].attrs.items() if k == "pointcloud"}
    (out_dir / "observation_settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    return target


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--pointcloud", type=int, default=0, help="also N-point clouds")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    source = args.out / "lift.hdf5"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    subprocess.run(
        [sys.executable, "-m", "xil_cli", "demos", "--task", "Lift", "--quiet",
         "--episodes", str(args.episodes), "--cameras", "agentview,robot0_eye_in_hand",
         "--image-size", str(args.size), "--out", str(source),
         *(["--pointcloud", str(args.pointcloud)] if args.pointcloud else [])],
        check=True, env=env,
    )  # fmt: skip
    print(f"reference layout: {convert(source, args.out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
