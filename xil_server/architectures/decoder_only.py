"""Decoder-only: one stack over ``[noise level, obs tokens..., noisy action tokens]``.

Unlike the reference code's decoder-only configs, the X-Blocks really are AdaLN-conditioned on
the noise level (``adaln: true``); the level token is also in the sequence, so the
``adaln: false`` variant is still conditioned.
"""

from __future__ import annotations

import torch
from torch import nn

from xil_server.architectures.blocks import OutputLayer, XBlock
from xil_server.backbones import BACKBONES
from xil_server.config import BackboneConfig, DecoderOnlyConfig
from xil_server.interfaces import Architecture
from xil_server.layers import NoiseLevelEmbedding


class DecoderOnly(Architecture):
    def __init__(
        self,
        cfg: DecoderOnlyConfig,
        backbone: BackboneConfig,
        *,
        dim: int,
        n_obs_tokens: int,
        chunk: int,
        action_dim: int,
    ) -> None:
        super().__init__()
        self.chunk = chunk
        self.level_embed = NoiseLevelEmbedding(dim)
        self.action_in = nn.Linear(action_dim, dim)
        self.obs_pos = nn.Parameter(torch.zeros(1, n_obs_tokens, dim))
        self.action_pos = nn.Parameter(torch.zeros(1, chunk, dim))
        nn.init.normal_(self.obs_pos, std=0.02)
        nn.init.normal_(self.action_pos, std=0.02)
        self.blocks = nn.ModuleList(
            XBlock(dim, BACKBONES.build(backbone, dim), cfg.mlp_ratio, cfg.adaln, cfg.dropout)
            for _ in range(cfg.n_layers)
        )
        self.out = OutputLayer(dim, action_dim, cfg.adaln)
        self.adaln = cfg.adaln

    def encode(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> context (B, N, D): decoder-only carries the tokens in the context."""
        return obs_tokens + self.obs_pos

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context (B, N, D), noisy actions (B, Ta, Da), level (B,) -> prediction (B, Ta, Da)."""
        cond = self.level_embed(level)
        seq = torch.cat([cond[:, None], context, self.action_in(x) + self.action_pos], dim=1)
        c = cond if self.adaln else None
        for block in self.blocks:
            seq = block(seq, c)
        return self.out(seq[:, -self.chunk :], c)
