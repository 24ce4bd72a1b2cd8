"""DDPM training loss over all ``train_timesteps`` noise levels (v or epsilon target)."""

from __future__ import annotations

import torch

from xil_server.config import DDPMConfig
from xil_server.interfaces import Denoise, Head
from xil_server.samplers import ddpm_alphas_cumprod


class DDPMHead(Head):
    alphas_cumprod: torch.Tensor

    def __init__(self, cfg: DDPMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        abar = torch.from_numpy(ddpm_alphas_cumprod(cfg)).float()
        self.register_buffer("alphas_cumprod", abar, persistent=False)

    def loss(self, denoise: Denoise, actions: torch.Tensor) -> torch.Tensor:
        """actions (B, Ta, Da) -> MSE against the true v (or noise, with epsilon)."""
        t = torch.randint(0, self.cfg.train_timesteps, (actions.shape[0],), device=actions.device)
        abar = self.alphas_cumprod[t][:, None, None]
        eps = torch.randn_like(actions)
        noisy = abar.sqrt() * actions + (1 - abar).sqrt() * eps
        # The network sees t / T, the same level the sampling plan feeds it.
        pred = denoise(noisy, t.float() / self.cfg.train_timesteps)
        if self.cfg.prediction == "v":
            target = abar.sqrt() * eps - (1 - abar).sqrt() * actions
        else:
            target = eps
        return torch.mean((pred - target) ** 2)
