"""Backbones: the sequence mixer (X-Layer) inside each X-Block, ``(B, N, D) -> (B, N, D)``.

Builders: ``(cfg, dim)``.
"""

from __future__ import annotations

from torch import nn

from xil_server.backbones.transformer import SelfAttention
from xil_server.config import TransformerConfig
from xil_server.registry import Registry

BACKBONES: Registry[nn.Module] = Registry("backbone")
BACKBONES.register(TransformerConfig, SelfAttention)
