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


class CausalDepthwiseConv1d(nn.Conv1d):
    """Depthwise conv over time that sees only the current and earlier tokens,
    ``(B, N, C) -> (B, N, C)``; nn.Conv1d's parameters and initialisation.

    Computed as ``kernel_size`` shifted multiply-adds instead of the convolution kernel: at
    X-IL's tens of tokens that is about twice as fast on CPU (35 vs 67 us for 256 channels,
    12 tokens, batch 1) and exports to plain ONNX Pad/Slice/Mul/Add.
    """

    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__(channels, channels, kernel_size, groups=channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, n = self.kernel_size[0], x.shape[1]
        padded = nn.functional.pad(x, (0, 0, k - 1, 0))  # k - 1 zeros before the first token
        w = self.weight[:, 0, :]  # (C, K); w[:, -1] multiplies the current token
        out = padded[:, :n] * w[:, 0]
        for j in range(1, k):
            out = out + padded[:, j : j + n] * w[:, j]
        return out if self.bias is None else out + self.bias
