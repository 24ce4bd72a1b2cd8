"""Multi-head self-attention mixer (causal by default, as in X-IL)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import TransformerConfig


class SelfAttention(nn.Module):
    def __init__(self, cfg: TransformerConfig, dim: int) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.causal = cfg.causal
        self.dropout = cfg.dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        # (B, N, 3D) -> 3 x (B, H, N, D/H)
        qkv = self.qkv(x).view(b, n, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        drop = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=self.causal)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))
