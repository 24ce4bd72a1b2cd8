"""Multi-head self-attention mixer (causal by default, as in X-IL)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import TransformerConfig
from xil_server.layers import later_positions, sequence_length


def attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, causal: bool, dropout: float
) -> torch.Tensor:
    """q (B, H, N, Dh), k and v (B, H, M, Dh) -> (B, H, N, Dh): F.scaled_dot_product_attention.

    While tracing (ONNX export) written out as scores, a constant causal mask, softmax and
    a matmul: the exported SDPA works its scale and its mask out from the tensors' shapes
    on every call (Shape, Slice, Cast, Sqrt, Div, Trilu, Expand, Equal, Where: about a dozen
    nodes a layer), where here the scale is a number and the mask a constant of the graph,
    whose sequence length is fixed (layers.later_positions)."""
    if dropout > 0 or not torch.jit.is_tracing():
        return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout, is_causal=causal)
    scale = int(q.shape[-1]) ** -0.5  # a number in the graph (the head width is fixed)
    scores = (q * scale) @ k.transpose(-2, -1)  # (B, H, N, M)
    if causal:
        later = later_positions(sequence_length(q, 2), q.device)
        scores = scores.masked_fill(later, float("-inf"))
    return scores.softmax(-1) @ v


class SelfAttention(nn.Module):
    def __init__(self, cfg: TransformerConfig, dim: int) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.causal = cfg.causal
        self.dropout = cfg.dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, d = sequence_length(x, 1), self.proj.in_features  # ints, also while tracing
        # (B, N, 3D) -> 3 x (B, H, N, D/H)
        qkv = self.qkv(x).view(-1, n, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        out = attention(q, k, v, self.causal, self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(-1, n, d))


class CrossAttention(nn.Module):
    """Queries from the sequence, keys and values from a memory (never causal: the memory is
    the encoder output, fully known before decoding)."""

    def __init__(self, cfg: TransformerConfig, dim: int) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.dropout = cfg.dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """x (B, N, D), memory (B, M, D) -> (B, N, D)."""
        n, m, d = sequence_length(x, 1), sequence_length(memory, 1), self.proj.in_features
        h = self.n_heads
        q = self.q(x).view(-1, n, h, d // h).transpose(1, 2)  # (B, H, N, D/H)
        kv = self.kv(memory).view(-1, m, 2, h, d // h).permute(2, 0, 3, 1, 4)
        k, v = kv.unbind(0)  # (B, H, M, D/H) each
        out = attention(q, k, v, False, self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(-1, n, d))
