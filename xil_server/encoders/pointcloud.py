"""Point-cloud encoders: batched furthest point sampling, then a DP3-style PointNet or an
attention encoder with a CLS token. One token per frame.

Input ``obs[key]`` (B, T, N, C) float32, C = 3 (xyz) or 6 (xyz + rgb).
"""

from __future__ import annotations

import torch
from torch import nn

from xil_server.architectures.blocks import XBlock
from xil_server.backbones.transformer import SelfAttention
from xil_server.config import (
    DP3EncoderConfig,
    PointAttentionEncoderConfig,
    PolicySpec,
    TransformerConfig,
)
from xil_server.interfaces import ObservationEncoder


def furthest_point_sampling(points: torch.Tensor, k: int) -> torch.Tensor:
    """points (B, N, C) -> (B, k, C): greedily the point furthest from those chosen so far
    (by xyz), starting from point 0, so the result is deterministic. k iterations of O(N)."""
    b, n, _ = points.shape
    xyz = points[..., :3]
    chosen = torch.zeros(b, k, dtype=torch.long, device=points.device)
    dist = torch.full((b, n), float("inf"), device=points.device)
    last = xyz[:, 0]
    for i in range(1, k):
        dist = torch.minimum(dist, ((xyz - last[:, None]) ** 2).sum(-1))
        index = dist.argmax(dim=1)
        chosen[:, i] = index
        last = torch.gather(xyz, 1, index[:, None, None].expand(-1, 1, 3)).squeeze(1)
    return torch.gather(points, 1, chosen[..., None].expand(-1, -1, points.shape[-1]))


class _PointEncoder(ObservationEncoder):
    """Shared plumbing: check the spec, flatten (B, T), sample, encode, restore (B, T, D)."""

    def __init__(
        self,
        cfg: DP3EncoderConfig | PointAttentionEncoderConfig,
        spec: PolicySpec,
        obs_history: int,
    ) -> None:
        super().__init__()
        shape = spec.observation(cfg.key).shape
        channels = 6 if cfg.use_rgb else 3
        if len(shape) != 2 or shape[1] < channels:
            raise ValueError(
                f"point cloud {cfg.key!r} must be (N, {channels}) per frame"
                f"{' (use_rgb needs xyz + rgb)' if cfg.use_rgb else ''}, got {shape}"
            )
        if cfg.n_samples is not None and cfg.n_samples > shape[0]:
            raise ValueError(f"n_samples ({cfg.n_samples}) exceeds the {shape[0]} points per frame")
        self.key, self.channels, self.n_samples = cfg.key, channels, cfg.n_samples
        self.n_tokens = obs_history

    def points(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, int, int]:
        cloud = obs[self.key]
        b, t = cloud.shape[:2]
        flat = cloud.reshape(b * t, *cloud.shape[2:])[..., : self.channels].float()
        if self.n_samples is not None:
            flat = furthest_point_sampling(flat, self.n_samples)
        return flat, b, t


class DP3Encoder(_PointEncoder):
    def __init__(self, cfg: DP3EncoderConfig, spec: PolicySpec, dim: int, obs_history: int) -> None:
        super().__init__(cfg, spec, obs_history)
        layers: list[nn.Module] = []
        width = self.channels
        for out in cfg.widths:
            layers += [nn.Linear(width, out), nn.LayerNorm(out), nn.ReLU()]
            width = out
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Linear(width, dim)
        # The reference X-IL code normalizes the pooled token (final_norm); off by default.
        self.final_norm: nn.Module = nn.LayerNorm(dim) if cfg.final_norm else nn.Identity()

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        points, b, t = self.points(obs)
        features = self.mlp(points).max(dim=1).values  # max-pool over points: order-free
        return self.final_norm(self.proj(features)).view(b, t, -1)


class PointAttentionEncoder(_PointEncoder):
    def __init__(
        self, cfg: PointAttentionEncoderConfig, spec: PolicySpec, dim: int, obs_history: int
    ) -> None:
        super().__init__(cfg, spec, obs_history)
        attention = TransformerConfig(n_heads=cfg.n_heads, causal=False)
        self.embed = nn.Linear(self.channels, cfg.width)
        self.cls = nn.Parameter(torch.zeros(1, 1, cfg.width))
        nn.init.normal_(self.cls, std=0.02)
        self.blocks = nn.ModuleList(
            XBlock(cfg.width, SelfAttention(attention, cfg.width), 4.0, adaln=False, dropout=0.0)
            for _ in range(cfg.n_layers)
        )
        self.norm = nn.LayerNorm(cfg.width)
        self.proj = nn.Linear(cfg.width, dim)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        points, b, t = self.points(obs)
        x = torch.cat([self.cls.expand(points.shape[0], -1, -1), self.embed(points)], dim=1)
        for block in self.blocks:
            x = block(x, None)
        return self.proj(self.norm(x[:, 0])).view(b, t, -1)  # the CLS token
