"""Architectures (the denoiser network), in two phases so no work repeats per step:
``context = encode(obs_tokens)`` once per request, ``denoise(context, x, level)`` once per step.

Builders: ``(cfg, backbone_cfg, *, dim, n_obs_tokens, chunk, action_dim)``.
"""

from __future__ import annotations

from xil_server.architectures.decoder_only import DecoderOnly
from xil_server.architectures.encoder_decoder import EncoderDecoder
from xil_server.architectures.reference import ReferenceDecoderOnly, ReferenceEncoderDecoder
from xil_server.config import (
    DecoderOnlyConfig,
    EncoderDecoderConfig,
    ReferenceDecoderOnlyConfig,
    ReferenceEncoderDecoderConfig,
)
from xil_server.interfaces import Architecture
from xil_server.registry import Registry

ARCHITECTURES: Registry[Architecture] = Registry("architecture")
ARCHITECTURES.register(DecoderOnlyConfig, DecoderOnly)
ARCHITECTURES.register(EncoderDecoderConfig, EncoderDecoder)
ARCHITECTURES.register(ReferenceDecoderOnlyConfig, ReferenceDecoderOnly)
ARCHITECTURES.register(ReferenceEncoderDecoderConfig, ReferenceEncoderDecoder)
