"""Low-dimensional state encoder: one token per frame, or one per slot per frame."""

from __future__ import annotations

import math

import torch
from torch import nn

from xil_server.config import PolicySpec, StateEncoderConfig
from xil_server.interfaces import ObservationEncoder
from xil_server.layers import mlp


class StateEncoder(ObservationEncoder):
    """Concatenate the configured keys of each frame, then an MLP: (B, T, sum_k d_k) -> (B, T, D).

    With ``slot_width`` W the concatenated vector is S = sum_k d_k / W slots (objects): the same
    MLP maps each slot's W values, a learned embedding says which slot it is, and the tokens
    are (B, T * S, D). A policy then selects an object by attention rather than by an MLP that
    must untangle every object from one vector."""

    def __init__(
        self, cfg: StateEncoderConfig, spec: PolicySpec, dim: int, obs_history: int
    ) -> None:
        super().__init__()
        self.keys = list(cfg.keys)
        total = sum(math.prod(spec.observation(k).shape) for k in self.keys)
        self.slot_width = cfg.slot_width
        width = total if cfg.slot_width is None else cfg.slot_width
        if total % width:
            raise ValueError(
                f"state encoder over {', '.join(self.keys)}: {total} values are not whole "
                f"slots of slot_width {width}"
            )
        self.n_slots = total // width
        self.n_tokens = obs_history * self.n_slots
        self.net = mlp(width, cfg.hidden_dim, dim, cfg.n_layers, cfg.dropout)
        self.slot_embedding = (
            None
            if cfg.slot_width is None
            else nn.Parameter(torch.randn(self.n_slots, dim) * 0.02)  # (S, D)
        )

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        # 0-d observations (shape ()) arrive as (B, T): flatten everything past (B, T).
        parts = [obs[k].reshape(obs[k].shape[0], obs[k].shape[1], -1).float() for k in self.keys]
        x = torch.cat(parts, dim=-1)  # (B, T, sum_k d_k)
        if self.slot_embedding is None:
            return self.net(x)
        slots = x.unflatten(-1, (self.n_slots, -1))  # (B, T, S, W)
        return (self.net(slots) + self.slot_embedding).flatten(1, 2)  # (B, T * S, D)
