"""Mamba (selective state-space) mixer in plain PyTorch, ``(B, N, D) -> (B, N, D)``.

Mamba-1 as in Gu & Dao (2023): in_proj -> (x, z); x -> causal depthwise conv -> SiLU ->
input-dependent dt, B, C -> selective scan ``h_t = exp(dt_t A) h_{t-1} + dt_t B_t x_t``,
``y_t = C_t h_t + D x_t`` -> gated by SiLU(z) -> out_proj.

Own implementation rather than ``mambapy`` or ``mamba-ssm``: ``mamba-ssm`` needs CUDA,
``mambapy``'s parallel scan exports to ONNX with wrong results (FACTS.md), and its sequential
scan is the same dozen lines as here. The scan is a Python loop over the tokens, so the
TorchScript exporter unrolls it and the exported graph has the example's sequence length;
a model's sequence length is fixed by its config, so only the batch axis must stay dynamic.
With X-IL's sequences (tens of tokens) the loop is cheap next to the projections.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import MambaConfig
from xil_server.layers import CausalDepthwiseConv1d


def selective_scan(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """x, dt (B, N, E); a (E, S); b, c (B, N, S) -> y (B, N, E), sequentially in N."""
    decay = torch.exp(dt[..., None] * a)  # (B, N, E, S), in (0, 1]: a < 0, dt > 0
    drive = (dt * x)[..., None] * b[:, :, None, :]  # (B, N, E, S)
    # unbind once rather than index per step: each indexed slice's backward would allocate
    # and zero-fill a whole (B, N, E, S) gradient (3x slower training on CPU).
    decays, drives = decay.unbind(1), drive.unbind(1)
    # h_{-1} = 0, so h_0 = drive_0: no zeros tensor, whose shape the tracer would freeze.
    h = drives[0]
    states = [h]
    for t in range(1, len(drives)):
        h = torch.addcmul(drives[t], decays[t], h)  # decay_t * h_{t-1} + drive_t
        states.append(h)
    hs = torch.stack(states, dim=1)  # (B, N, E, S)
    return torch.einsum("bnes,bns->bne", hs, c)


class Mamba(nn.Module):
    def __init__(self, cfg: MambaConfig, dim: int) -> None:
        super().__init__()
        inner = max(1, round(cfg.expand * dim))
        self.d_state = cfg.d_state
        self.dt_rank = cfg.dt_rank or math.ceil(dim / 16)
        self.in_proj = nn.Linear(dim, 2 * inner, bias=False)
        self.conv = CausalDepthwiseConv1d(inner, cfg.d_conv)
        self.x_proj = nn.Linear(inner, self.dt_rank + 2 * cfg.d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, inner)
        # S4D-real initialisation: A = -(1..S) per channel, stored as log so A stays negative.
        a = torch.arange(1, cfg.d_state + 1, dtype=torch.float32).repeat(inner, 1)
        self.a_log = nn.Parameter(torch.log(a))
        self.d_skip = nn.Parameter(torch.ones(inner))
        self.out_proj = nn.Linear(inner, dim, bias=False)
        self._init_dt(dt_min=1e-3, dt_max=1e-1)

    @torch.no_grad()
    def _init_dt(self, dt_min: float, dt_max: float) -> None:
        """dt = softplus(dt_proj(.)) starts log-uniform in [dt_min, dt_max], as in Mamba:
        small steps remember long, large ones react fast; a spread covers both."""
        nn.init.uniform_(self.dt_proj.weight, -(self.dt_rank**-0.5), self.dt_rank**-0.5)
        u = torch.rand(self.dt_proj.bias.shape)
        dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, N, D) -> (B, N, D); output t depends on inputs 0..t only."""
        x, z = self.in_proj(u).chunk(2, dim=-1)  # 2 x (B, N, E)
        x = F.silu(self.conv(x))
        dt, b, c = self.x_proj(x).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = F.softplus(self.dt_proj(dt))  # (B, N, E), positive
        y = selective_scan(x, dt, -torch.exp(self.a_log), b, c) + x * self.d_skip
        return self.out_proj(y * F.silu(z))
