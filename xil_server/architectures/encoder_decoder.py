"""Encoder-decoder: the encoder runs once per request, only the decoder runs per step.

Encoder: plain pre-norm X-Blocks over ``[obs tokens..., learned context token]``. The context
token goes LAST, not first: every backbone is causal by default (Mamba and xLSTM always are),
and only the last position sees every observation token.

Decoder: AdaLN X-Blocks over the noisy action tokens, conditioned on (context token + noise
level embedding); with ``cross_attention`` (Transformer backbone only) each decoder block also
attends to every encoder output. Both stacks use the configured backbone as their mixer.

The context handed from ``encode`` to ``denoise`` (and between the two ONNX graphs) is only
what the decoder reads: the context token (B, 1, D), or with cross-attention every encoder
output (B, N + 1, D), context token last.
"""

from __future__ import annotations

import torch
from torch import nn

from xil_server.architectures.blocks import OutputLayer, XBlock
from xil_server.backbones import BACKBONES
from xil_server.backbones.transformer import CrossAttention
from xil_server.config import BackboneConfig, EncoderDecoderConfig, TransformerConfig
from xil_server.interfaces import Architecture
from xil_server.layers import NoiseLevelEmbedding


def _cross_attention_backbone(
    cfg: EncoderDecoderConfig, backbone: BackboneConfig
) -> TransformerConfig | None:
    """The attention config for the decoder's cross-attention, None without it."""
    if not cfg.cross_attention:
        return None
    if not isinstance(backbone, TransformerConfig):
        raise ValueError(
            f"architecture.cross_attention needs the transformer backbone, not "
            f"{backbone.type!r}: pass backbone.type='transformer', or "
            f"architecture.cross_attention=false to keep {backbone.type!r} (its decoder is then "
            "conditioned on the context token through AdaLN)"
        )
    return backbone


class EncoderDecoder(Architecture):
    def __init__(
        self,
        cfg: EncoderDecoderConfig,
        backbone: BackboneConfig,
        *,
        dim: int,
        n_obs_tokens: int,
        chunk: int,
        action_dim: int,
    ) -> None:
        super().__init__()
        cross = _cross_attention_backbone(cfg, backbone)  # validate before building anything
        self.cross_attention = cross is not None
        self.obs_pos = nn.Parameter(torch.randn(1, n_obs_tokens, dim) * 0.02)
        self.context_token = nn.Parameter(torch.randn(1, 1, dim) * 0.02)
        self.encoder = nn.ModuleList(
            XBlock(dim, BACKBONES.build(backbone, dim), cfg.mlp_ratio, False, cfg.dropout)
            for _ in range(cfg.n_encoder_layers)
        )
        self.encoder_norm = nn.LayerNorm(dim)
        self.level_embed = NoiseLevelEmbedding(dim)
        self.action_in = nn.Linear(action_dim, dim)
        self.action_pos = nn.Parameter(torch.randn(1, chunk, dim) * 0.02)
        self.decoder = nn.ModuleList(
            XBlock(
                dim,
                BACKBONES.build(backbone, dim),
                cfg.mlp_ratio,
                True,
                cfg.dropout,
                cross=CrossAttention(cross, dim) if cross is not None else None,
            )
            for _ in range(cfg.n_decoder_layers)
        )
        self.out = OutputLayer(dim, action_dim, adaln=True)

    def encode(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> context (B, 1, D), or (B, N + 1, D) with cross-attention."""
        token = self.context_token.expand(obs_tokens.shape[0], -1, -1)
        seq = torch.cat([obs_tokens + self.obs_pos, token], dim=1)  # (B, N + 1, D)
        for block in self.encoder:
            seq = block(seq, None)
        seq = self.encoder_norm(seq)
        return seq if self.cross_attention else seq[:, -1:]

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context from ``encode``, noisy actions (B, Ta, Da), level (B,) -> (B, Ta, Da)."""
        cond = context[:, -1] + self.level_embed(level)  # (B, D)
        memory = context if self.cross_attention else None
        seq = self.action_in(x) + self.action_pos  # (B, Ta, D)
        for block in self.decoder:
            seq = block(seq, cond, memory)
        return self.out(seq, cond)
