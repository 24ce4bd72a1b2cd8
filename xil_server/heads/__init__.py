"""Policy heads (representations): each owns its training loss (torch). Sampling is data:
the head's plan lives in :mod:`xil_server.samplers`, shared by every runtime.

Builders: ``(cfg)``; a head's ``loss(denoise, actions) -> scalar`` calls
``denoise(x_in (B,Ta,Da), level (B,)) -> prediction (B,Ta,Da)``.
"""

from __future__ import annotations

from xil_server.config import BCConfig, BesoConfig, DDPMConfig, RFConfig
from xil_server.heads.bc import BCHead
from xil_server.heads.beso import BesoHead
from xil_server.heads.ddpm import DDPMHead
from xil_server.heads.rf import RFHead
from xil_server.interfaces import Head
from xil_server.registry import Registry

HEADS: Registry[Head] = Registry("head")
HEADS.register(BesoConfig, BesoHead)
HEADS.register(DDPMConfig, DDPMHead)
HEADS.register(RFConfig, RFHead)
HEADS.register(BCConfig, BCHead)
