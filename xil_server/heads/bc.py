"""Behaviour cloning: deterministic regression of the action chunk."""

from __future__ import annotations

import torch

from xil_server.config import BCConfig
from xil_server.interfaces import Denoise, Head


class BCHead(Head):
    def __init__(self, cfg: BCConfig) -> None:
        super().__init__()
        self.cfg = cfg

    def loss(self, denoise: Denoise, actions: torch.Tensor) -> torch.Tensor:
        """The network gets a zero input at level 0, exactly as ``samplers.bc_plan`` calls it."""
        zeros = torch.zeros_like(actions)
        pred = denoise(zeros, torch.zeros(actions.shape[0], device=actions.device))
        return torch.mean((pred - actions) ** 2)
