"""xLSTM mixer: an mLSTM block (matrix memory, exponential input gate), ``(B, N, D) -> (B, N, D)``.

The block follows xLSTM's pre-up-projection mLSTM block (Beck et al., 2024): up-project to
(x, z); x -> causal depthwise conv -> SiLU -> q, k (v from x before the conv), block-diagonal
projections; the mLSTM cell; per-head norm; learnable skip from the conv output; gate by
SiLU(z); down-project. The surrounding X-Block supplies the pre-norm and the residual.

The cell runs in its parallel form: for a fixed sequence length this is exact (checked against
the recurrence in the tests) and a few matmuls instead of a Python loop. Own implementation
rather than the ``xlstm`` package: that one exports with static shapes only through
TorchScript (docs/platform-notes.md), and the block is a page of code; this one keeps the batch axis
dynamic (the sequence length is fixed per model anyway).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import XLSTMConfig
from xil_server.layers import CausalDepthwiseConv1d


def mlstm_parallel(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    i_pre: torch.Tensor,
    f_pre: torch.Tensor,
    eps: float = 1e-6,
) -> torch.Tensor:
    """q, k, v (B, H, N, Dh); gate pre-activations i_pre, f_pre (B, H, N) -> h (B, H, N, Dh).

    ``h_t = sum_s D_ts (q_t . k_s / sqrt(Dh)) v_s / normaliser_t`` with the gate matrix
    ``D_ts = prod_{s<r<=t} sigmoid(f_r) * exp(i_s)`` for s <= t (0 above the diagonal: causal).
    Stabilised as in xLSTM: each row's exponents are shifted by their maximum, so exp() never
    overflows however large the input gate grows.
    """
    n = q.shape[2]
    log_f = torch.cumsum(F.logsigmoid(f_pre), dim=-1)  # (B, H, N): log prod_{r<=t} f_r
    log_d = log_f[..., :, None] - log_f[..., None, :] + i_pre[..., None, :]  # (B, H, N, N)
    causal = torch.ones(n, n, dtype=torch.bool, device=q.device).tril()
    log_d = log_d.masked_fill(~causal, float("-inf"))
    row_max = log_d.amax(dim=-1, keepdim=True)  # finite: the diagonal is never masked
    weights = (q @ k.transpose(-2, -1)) / math.sqrt(q.shape[-1]) * torch.exp(log_d - row_max)
    # max(|sum of the row|, exp(-row_max)) is the stabilised form of max(|n_t . q_t|, 1).
    norm = torch.maximum(weights.sum(-1, keepdim=True).abs(), torch.exp(-row_max))
    return (weights / (norm + eps)) @ v


class HeadwiseLinear(nn.Module):
    """Block-diagonal Linear (E -> E in blocks of ``block``): xLSTM's q/k/v projections, far
    fewer parameters than dense ones, so the mixer's size is set by the up/down projections."""

    def __init__(self, width: int, block: int) -> None:
        super().__init__()
        self.block = block
        self.weight = nn.Parameter(torch.randn(width // block, block, block) / math.sqrt(block))
        self.bias = nn.Parameter(torch.zeros(width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, E) -> (B, N, E)."""
        b, n, e = x.shape
        blocks = x.reshape(b, n, e // self.block, self.block)
        return torch.einsum("bngi,gio->bngo", blocks, self.weight).reshape(b, n, e) + self.bias


def inner_width(cfg: XLSTMConfig, dim: int) -> int:
    """proj_factor * dim, rounded up so heads and q/k/v blocks divide it."""
    unit = math.lcm(cfg.n_heads, cfg.qkv_blocksize)
    return max(unit, math.ceil(cfg.proj_factor * dim / unit) * unit)


class MLSTM(nn.Module):
    def __init__(self, cfg: XLSTMConfig, dim: int) -> None:
        super().__init__()
        inner = inner_width(cfg, dim)
        self.n_heads = cfg.n_heads
        self.up = nn.Linear(dim, 2 * inner)
        self.conv = CausalDepthwiseConv1d(inner, cfg.d_conv)
        self.q = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.k = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.v = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.igate = nn.Linear(3 * inner, cfg.n_heads)
        self.fgate = nn.Linear(3 * inner, cfg.n_heads)
        self.norm = nn.GroupNorm(cfg.n_heads, inner)  # per head, as xLSTM's MultiHeadLayerNorm
        self.skip = nn.Parameter(torch.ones(inner))
        self.down = nn.Linear(inner, dim)
        self.dropout = nn.Dropout(cfg.dropout)
        self._init_gates()

    @torch.no_grad()
    def _init_gates(self) -> None:
        """xLSTM's gate init: zero weights, forget bias 3..6 (remember by default), input
        bias near 0 (exp(0) = 1: every token writes about equally at first)."""
        for gate in (self.igate, self.fgate):
            nn.init.zeros_(gate.weight)
        nn.init.normal_(self.igate.bias, std=0.1)
        self.fgate.bias.copy_(torch.linspace(3.0, 6.0, self.fgate.bias.numel()))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, E) -> (B, H, N, E/H)."""
        b, n, e = x.shape
        return x.view(b, n, self.n_heads, e // self.n_heads).transpose(1, 2)

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, N, D) -> (B, N, D); output t depends on inputs 0..t only."""
        b, n, _ = u.shape
        x, z = self.up(u).chunk(2, dim=-1)  # 2 x (B, N, E)
        xc = F.silu(self.conv(x))
        q, k, v = self.q(xc), self.k(xc), self.v(x)
        qkv = torch.cat([q, k, v], dim=-1)
        i_pre = self.igate(qkv).transpose(1, 2)  # (B, H, N)
        f_pre = self.fgate(qkv).transpose(1, 2)
        h = mlstm_parallel(self._heads(q), self._heads(k), self._heads(v), i_pre, f_pre)
        h = self.norm(h.transpose(1, 2).reshape(b * n, -1)).view(b, n, -1)  # (B, N, E)
        h = (h + self.skip * xc) * F.silu(z)
        return self.dropout(self.down(h))
