"""Small torch layers shared by the axes."""

from __future__ import annotations

import math

import torch
from torch import nn


class NoiseLevelEmbedding(nn.Module):
    """Scalar noise level (B,) -> (B, D): sinusoidal features, then an MLP.

    Heads keep their levels in a small range (about [-2, 2]), so frequencies 1..1000 resolve them.
    """

    freqs: torch.Tensor

    def __init__(self, dim: int, n_freq: int = 64) -> None:
        super().__init__()
        self.register_buffer(
            "freqs", torch.exp(torch.linspace(0.0, math.log(1000.0), n_freq)), persistent=False
        )
        self.mlp = nn.Sequential(nn.Linear(2 * n_freq, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, level: torch.Tensor) -> torch.Tensor:
        angles = level.float()[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


def mlp(
    in_dim: int, hidden: int, out_dim: int, n_layers: int, dropout: float = 0.0
) -> nn.Sequential:
    """``n_layers`` Linear layers with GELU between them."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(n_layers - 1):
        layers += [nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout)]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)
