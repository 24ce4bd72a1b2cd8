"""The contracts of the four axes, as torch base classes (shapes at the boundaries)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import torch
from torch import nn

Denoise = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class ObservationEncoder(nn.Module, ABC):
    """``dict[key, (B, T, *frame)] -> tokens (B, n_tokens, D)``; ``n_tokens`` is known from the
    config, so the architecture is sized without a dummy forward pass."""

    n_tokens: int

    @abstractmethod
    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor: ...

    def load_pretrained(self) -> None:
        """Load external pretrained weights the config names (e.g. CLIP's). Called when a
        policy is first built, not when a checkpoint's own weights replace them anyway."""


class Architecture(nn.Module, ABC):
    """The denoiser network, in two phases so no work repeats per denoising step."""

    @abstractmethod
    def encode(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """obs tokens (B, N, D) -> context (B, M, D), once per request."""

    @abstractmethod
    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context, noisy actions (B, Ta, Da), noise level (B,) -> prediction (B, Ta, Da)."""


class Head(nn.Module, ABC):
    """A policy representation's training loss; its sampler is a plan in ``samplers``."""

    @abstractmethod
    def loss(self, denoise: Denoise, actions: torch.Tensor) -> torch.Tensor:
        """``denoise(x_in, level)`` and normalized actions (B, Ta, Da) -> scalar loss."""
