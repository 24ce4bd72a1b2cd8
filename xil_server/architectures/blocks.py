"""The X-Block: a backbone mixer and an MLP, each pre-normed, optionally AdaLN-conditioned.

With AdaLN (DiT-style), ``SiLU -> Linear(D, 6D)`` of the condition gives shift/scale/gate for
the mixer and the MLP: ``x = x + gate * mixer(norm(x) * (1 + scale) + shift)``. The modulation
is zero-initialised, so every block starts as the identity.
"""

from __future__ import annotations

import torch
from torch import nn


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class AdaLNModulation(nn.Module):
    """cond (B, D) -> ``n`` tensors of shape (B, 1, D); zero-initialised."""

    def __init__(self, dim: int, n: int) -> None:
        super().__init__()
        self.dim = dim
        self.n = n
        linear = nn.Linear(dim, n * dim)
        nn.init.zeros_(linear.weight)
        nn.init.zeros_(linear.bias)
        self.net = nn.Sequential(nn.SiLU(), linear)

    def forward(self, cond: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # split with constant sizes, not chunk: an exported chunk works its sizes out from the
        # tensor's shape (Shape, Gather, Div, Mul, a Slice per part) where this is one Split.
        return self.net(cond)[:, None, :].split(self.dim, dim=-1)


class XBlock(nn.Module):
    """Mixer, then (with ``cross``) cross-attention to a memory, then the MLP.

    The cross-attention sublayer is plain pre-norm, not AdaLN-modulated (as in PixArt): the
    condition already steers the mixer and the MLP, and the memory carries its own content.
    """

    def __init__(
        self,
        dim: int,
        mixer: nn.Module,
        mlp_ratio: float,
        adaln: bool,
        dropout: float,
        cross: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.adaln = AdaLNModulation(dim, 6) if adaln else None
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=not adaln)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=not adaln)
        self.mixer = mixer
        self.cross = cross
        self.norm_cross = nn.LayerNorm(dim) if cross is not None else None
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )

    def forward(
        self, x: torch.Tensor, cond: torch.Tensor | None, memory: torch.Tensor | None = None
    ) -> torch.Tensor:
        """x (B, N, D), cond (B, D) or None without AdaLN, memory (B, M, D) with ``cross``
        -> (B, N, D)."""
        if self.adaln is None:
            x = x + self.mixer(self.norm1(x))
            x = self._cross(x, memory)
            return x + self.mlp(self.norm2(x))
        if cond is None:
            raise ValueError("an AdaLN X-Block needs a condition")
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaln(cond)
        x = x + gate1 * self.mixer(modulate(self.norm1(x), shift1, scale1))
        x = self._cross(x, memory)
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))

    def _cross(self, x: torch.Tensor, memory: torch.Tensor | None) -> torch.Tensor:
        if self.cross is None or self.norm_cross is None:
            return x
        if memory is None:
            raise ValueError("a cross-attention X-Block needs a memory")
        return x + self.cross(self.norm_cross(x), memory)


class OutputLayer(nn.Module):
    """Final norm (AdaLN-modulated when conditioned) and projection to the action dim."""

    def __init__(self, dim: int, out_dim: int, adaln: bool) -> None:
        super().__init__()
        self.adaln = AdaLNModulation(dim, 2) if adaln else None
        self.norm = nn.LayerNorm(dim, elementwise_affine=not adaln)
        self.proj = nn.Linear(dim, out_dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None) -> torch.Tensor:
        x = self.norm(x)
        if self.adaln is not None and cond is not None:
            shift, scale = self.adaln(cond)
            x = modulate(x, shift, scale)
        return self.proj(x)
