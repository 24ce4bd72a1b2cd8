"""Observation encoders: ``dict[str, Tensor(B, T, ...)] -> tokens (B, N, D)``.

Each encoder declares ``n_tokens`` from its config and the spec, so the architecture is
sized without a dummy forward pass. Builders: ``(cfg, spec, dim, obs_history)``.
Language encoders (``task_embedding``, ``clip``) turn the request's instruction into one token
(:mod:`xil_server.encoders.language`).
"""

from __future__ import annotations

from xil_server.config import (
    ClipTextConfig,
    DP3EncoderConfig,
    PointAttentionEncoderConfig,
    ResNetEncoderConfig,
    StateEncoderConfig,
    TaskEmbeddingConfig,
)
from xil_server.encoders.language import ClipText, LanguageEncoder, TaskEmbedding
from xil_server.encoders.pointcloud import DP3Encoder, PointAttentionEncoder
from xil_server.encoders.resnet import ResNetEncoder
from xil_server.encoders.state import StateEncoder
from xil_server.interfaces import ObservationEncoder
from xil_server.registry import Registry

ENCODERS: Registry[ObservationEncoder] = Registry("encoder")
ENCODERS.register(StateEncoderConfig, StateEncoder)
ENCODERS.register(ResNetEncoderConfig, ResNetEncoder)
ENCODERS.register(DP3EncoderConfig, DP3Encoder)
ENCODERS.register(PointAttentionEncoderConfig, PointAttentionEncoder)
ENCODERS.register(TaskEmbeddingConfig, TaskEmbedding)
ENCODERS.register(ClipTextConfig, ClipText)

__all__ = ["ENCODERS", "LanguageEncoder"]
