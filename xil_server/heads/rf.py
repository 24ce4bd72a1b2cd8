"""Rectified flow (flow matching) training loss."""

from __future__ import annotations

import torch

from xil_server.config import RFConfig
from xil_server.interfaces import Denoise, Head


class RFHead(Head):
    def __init__(self, cfg: RFConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def loss(self, denoise: Denoise, actions: torch.Tensor) -> torch.Tensor:
        """t ~ U(0, 1), x_t = (1 - t) a + t eps; regress the velocity eps - a."""
        t = torch.rand(actions.shape[0], device=actions.device)
        eps = torch.randn_like(actions)
        tt = t[:, None, None]
        pred = denoise((1 - tt) * actions + tt * eps, t)
        return torch.mean((pred - (eps - actions)) ** 2)
