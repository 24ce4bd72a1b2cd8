"""The reference's LiberoDataset, plus the point clouds of this project's demos.

Runs inside .venv-xil-ref only (the reference repository on the path). LIBERO's HDF5 files have
no point clouds, and the reference reads point clouds only from RoboCasa's files (its
``RobocasaDataset``: ``obs["point_cloud"]`` of one frame, (1, N, 3), beside the instruction).
This class keeps everything of the reference's LIBERO loader (its files, task embeddings,
slices, actions, masks: what its trainer and MinMaxScaler read) and hands the agent
``obs = {"point_cloud": (1, N, 3), "lang_emb": ..., "robot_states": ...}`` instead of the
camera images, so the agent takes its own point-cloud branch (``BaseAgent.compute_input_embeddings``).

Hydra: ``trainset._target_=pc_dataset.PointCloudLiberoDataset`` (train.py puts this folder on
the path).
"""

from __future__ import annotations

import os
from typing import Any

import h5py
import numpy as np
import torch
from environments.dataset.libero_dataset import LiberoDataset


class PointCloudLiberoDataset(LiberoDataset):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # The same files in the same order as LiberoDataset reads them (os.listdir, demos by
        # index, traj_per_task of them), so self.point_clouds[i] belongs to its slice i.
        start = kwargs.get("start_idx", 0)
        per_task = kwargs.get("traj_per_task", 1)
        self.point_clouds: list[np.ndarray] = []
        for file in os.listdir(self.data_dir):
            if not file.endswith(".hdf5"):
                continue
            with h5py.File(os.path.join(self.data_dir, file), "r") as f:
                names = list(f["data"].keys())
                order = np.argsort([int(n[5:]) for n in names])
                for i in order[start : start + per_task]:
                    self.point_clouds.append(f["data"][names[i]]["obs"]["point_cloud"][:])
        if len(self.point_clouds) != self.num_data:
            raise ValueError(f"{len(self.point_clouds)} point-cloud demos, {self.num_data} demos")

    def __getitem__(self, idx: int) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        obs, act, mask = super().__getitem__(idx)
        i, start, _ = self.slices[idx]
        cloud = self.point_clouds[i][start : start + 1]
        return (
            {
                "point_cloud": torch.from_numpy(cloud).float(),
                "lang_emb": obs["lang_emb"],
                # read only by an agent with if_robot_states (its state_emb token)
                "robot_states": obs["robot_states"],
            },
            act,
            mask,
        )
