"""Policy = encoders + architecture + head (torch). Normalization stays outside, in numpy
(:mod:`xil_server.normalization`), so both runtimes share it.

Two phases, which are also the two ONNX graphs:
``encode(obs) -> context`` once per request, ``denoise(context, x, level) -> pred`` per step.
"""

from __future__ import annotations

import torch
from torch import nn

from xil_server.architectures import ARCHITECTURES
from xil_server.config import PolicyConfig, PolicySpec
from xil_server.encoders import ENCODERS
from xil_server.heads import HEADS


class Policy(nn.Module):
    def __init__(self, config: PolicyConfig, spec: PolicySpec) -> None:
        super().__init__()
        self.config = config
        self.spec = spec
        encoders = [
            ENCODERS.build(e, spec, config.dim, config.obs_history) for e in config.encoders
        ]
        self.encoders = nn.ModuleList(encoders)
        n_tokens = sum(enc.n_tokens for enc in encoders)
        self.architecture = ARCHITECTURES.build(
            config.architecture,
            config.backbone,
            dim=config.dim,
            n_obs_tokens=n_tokens,
            chunk=config.chunk,
            action_dim=spec.action_dim,
        )
        self.head = HEADS.build(config.head)

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs[key] (B, T, *frame_shape), normalized -> context (B, N, D)."""
        tokens = torch.cat([encoder(obs) for encoder in self.encoders], dim=1)
        return self.architecture.encode(tokens)

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context, x (B, Ta, Da), level (B,) -> prediction (B, Ta, Da)."""
        return self.architecture.denoise(context, x, level)

    def loss(self, obs: dict[str, torch.Tensor], actions: torch.Tensor) -> torch.Tensor:
        """Training loss on normalized obs and actions (B, Ta, Da)."""
        context = self.encode(obs)
        return self.head.loss(lambda x, level: self.denoise(context, x, level), actions)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
