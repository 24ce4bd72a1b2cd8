"""Low-dimensional state encoder: one token per frame."""

from __future__ import annotations

import math

import torch

from xil_server.config import PolicySpec, StateEncoderConfig
from xil_server.interfaces import ObservationEncoder
from xil_server.layers import mlp


class StateEncoder(ObservationEncoder):
    """Concatenate the configured keys of each frame, then an MLP: (B, T, sum_k d_k) -> (B, T, D)."""

    def __init__(
        self, cfg: StateEncoderConfig, spec: PolicySpec, dim: int, obs_history: int
    ) -> None:
        super().__init__()
        self.keys = list(cfg.keys)
        sizes = [math.prod(spec.observation(k).shape) for k in self.keys]
        self.n_tokens = obs_history
        self.net = mlp(sum(sizes), cfg.hidden_dim, dim, cfg.n_layers, cfg.dropout)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        # 0-d observations (shape ()) arrive as (B, T): flatten everything past (B, T).
        parts = [obs[k].reshape(obs[k].shape[0], obs[k].shape[1], -1).float() for k in self.keys]
        return self.net(torch.cat(parts, dim=-1))
