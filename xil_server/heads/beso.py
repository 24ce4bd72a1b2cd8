"""BESO (score-based diffusion with EDM preconditioning) training loss."""

from __future__ import annotations

import math

import torch

from xil_server.config import BesoConfig
from xil_server.interfaces import Denoise, Head
from xil_server.samplers import beso_noise_level, edm_preconditioning


class BesoHead(Head):
    def __init__(self, cfg: BesoConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def sample_sigma(self, n: int, device: torch.device) -> torch.Tensor:
        """Log-logistic density around sigma_data, clipped to [sigma_min, sigma_max]."""
        u = torch.rand(n, device=device).clamp(1e-5, 1 - 1e-5)
        log_sigma = math.log(self.cfg.sigma_data) + self.cfg.train_scale * (u.log() - (-u).log1p())
        return log_sigma.exp().clamp(self.cfg.sigma_min, self.cfg.sigma_max)

    def loss(self, denoise: Denoise, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, Ta, Da), normalized -> scalar.

        Training F to hit ``(a - c_skip x) / c_out`` under MSE is EDM's loss with its
        lambda(sigma) weighting folded in.
        """
        sigma = self.sample_sigma(actions.shape[0], actions.device)
        noisy = actions + sigma[:, None, None] * torch.randn_like(actions)
        c_skip, c_out, c_in = (
            c[:, None, None] for c in edm_preconditioning(sigma, self.cfg.sigma_data)
        )
        pred = denoise(c_in * noisy, beso_noise_level(sigma.log()))
        target = (actions - c_skip * noisy) / c_out
        return torch.mean((pred - target) ** 2)
