"""RGB encoder: a ResNet-18/34 trunk per camera (shared or separate), one token per camera
per frame.

Plain torch (torchvision does not import beside the CPU torch build here), with
torchvision's parameter names (``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer1.0.downsample.0``,
...), so a torchvision ResNet state_dict loads into the trunk. With ``norm: group`` the norm
layers are GroupNorm (as in X-IL); their affine weights keep the ``bn*`` names.

FiLM-ResNet (``film: true``): after each stage, ``x * (1 + gamma) + beta`` with (gamma, beta)
a Linear of the language embedding, zero-initialised so it starts as the plain ResNet. The
FiLM layers live beside the trunk, not in it, so the trunk keeps torchvision's names.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import PolicySpec, ResNetEncoderConfig
from xil_server.interfaces import ObservationEncoder
from xil_server.language import LANGUAGE_KEY

_BLOCKS = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}
_WIDTHS = (64, 128, 256, 512)  # channels after each stage
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def norm_layer(kind: str, channels: int) -> nn.Module:
    if kind == "group":
        return nn.GroupNorm(min(32, channels // 4), channels)
    if kind == "group16":  # groups of 16 channels, as the reference X-IL code's ResNet
        return nn.GroupNorm(channels // 16, channels)
    return nn.BatchNorm2d(channels)


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = norm_layer(norm, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = norm_layer(norm, c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample: nn.Module | None = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm_layer(norm, c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class ResNetTrunk(nn.Module):
    """(N, 3, H, W) float -> (N, 512) after global average pooling."""

    out_dim = 512

    def __init__(self, depth: int, norm: str) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = norm_layer(norm, 64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = 64
        for i, (width, n) in enumerate(zip(_WIDTHS, _BLOCKS[depth], strict=True)):
            blocks = [BasicBlock(c_in if j == 0 else width, width, 2 if (j == 0 and i) else 1, norm)
                      for j in range(n)]  # fmt: skip
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            c_in = width

    def forward(
        self, x: torch.Tensor, film: FiLM | None = None, cond: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``film`` with its condition ``cond`` (N, D) modulates each stage's output."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        for i in range(4):  # layer1..layer4: torchvision's names, set in __init__
            x = getattr(self, f"layer{i + 1}")(x)
            if film is not None and cond is not None:
                x = film(i, x, cond)
        return x.mean(dim=(2, 3))


class FiLM(nn.Module):
    """Per stage, Linear(D, 2C) of the condition -> (gamma, beta); zero-initialised."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        layers = [nn.Linear(dim, 2 * c) for c in _WIDTHS]
        for layer in layers:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.layers = nn.ModuleList(layers)

    def forward(self, stage: int, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (N, C, H, W), cond (N, D) -> x * (1 + gamma) + beta, (N, C, H, W)."""
        gamma, beta = self.layers[stage](cond)[:, :, None, None].chunk(2, dim=1)
        return x * (1 + gamma) + beta


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """x (N, C, H, W) -> (N, C, H, W): each image padded by ``pad`` (edge values) and cropped
    back at its own random offset in [0, 2 pad]^2 -- a random crop that keeps the size, so
    the trunk and the exported graph see the same shapes with and without it."""
    n, _, h, w = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (n, 1, 1), device=x.device)
    dx = torch.randint(0, 2 * pad + 1, (n, 1, 1), device=x.device)
    rows = (torch.arange(h, device=x.device).view(1, h, 1) + dy).expand(n, h, w)
    cols = (torch.arange(w, device=x.device).view(1, 1, w) + dx).expand(n, h, w)
    flat = (rows * (w + 2 * pad) + cols).flatten(1)  # (N, H*W) indices into the padded image
    out = padded.flatten(2).gather(2, flat[:, None, :].expand(-1, x.shape[1], -1))
    return out.view_as(x)


class ResNetEncoder(ObservationEncoder):
    """obs[camera] (B, T, H, W, 3) uint8 -> (B, T * n_cameras, D), frame-major."""

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(
        self, cfg: ResNetEncoderConfig, spec: PolicySpec, dim: int, obs_history: int
    ) -> None:
        super().__init__()
        self.keys = list(cfg.keys)
        self.crop_pad = cfg.crop_pad
        for key in self.keys:
            shape = spec.observation(key).shape
            if len(shape) != 3 or shape[-1] != 3:
                raise ValueError(f"camera {key!r} must be (H, W, 3) per frame, got {shape}")
        self.n_tokens = obs_history * len(self.keys)
        n_trunks = 1 if cfg.shared else len(self.keys)
        self.trunks = nn.ModuleList(ResNetTrunk(cfg.depth, cfg.norm) for _ in range(n_trunks))
        # One FiLM per trunk: a camera's trunk learns its own response to the instruction.
        self.films = nn.ModuleList(FiLM(dim) for _ in range(n_trunks)) if cfg.film else None
        # One Linear for every camera, or (per_camera_projection) one per camera.
        self.proj = nn.Linear(ResNetTrunk.out_dim, dim) if not cfg.per_camera_projection else None
        self.projs = (
            nn.ModuleList(nn.Linear(ResNetTrunk.out_dim, dim) for _ in self.keys)
            if cfg.per_camera_projection
            else None
        )
        self.register_buffer(
            "mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = []
        for i, key in enumerate(self.keys):
            image = obs[key]
            b, t = image.shape[:2]
            x = image.reshape(b * t, *image.shape[2:]).permute(0, 3, 1, 2).float() / 255.0
            if self.training and self.crop_pad:
                x = random_shift(x, self.crop_pad)
            j = 0 if len(self.trunks) == 1 else i
            film, cond = None, None
            if self.films is not None:  # the language embedding (B, D), once per frame
                film, cond = self.films[j], obs[LANGUAGE_KEY].float().repeat_interleave(t, dim=0)
            features = self.trunks[j]((x - self.mean) / self.std, film, cond)
            proj = self.proj if self.projs is None else self.projs[i]
            assert proj is not None
            tokens.append(proj(features).view(b, t, -1))
        # (B, T, n_cameras, D) -> (B, T * n_cameras, D)
        return torch.stack(tokens, dim=2).flatten(1, 2)
