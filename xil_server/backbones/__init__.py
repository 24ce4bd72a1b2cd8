"""Backbones: the sequence mixer (X-Layer) inside each X-Block, ``(B, N, D) -> (B, N, D)``.

Builders: ``(cfg, dim)``. Every mixer is causal by default (X-IL): output t sees inputs 0..t.

The paper compares backbones at matched parameter counts. :func:`mixer_parameters` counts one
mixer's parameters; :func:`match_parameters` sets a backbone's width knob (Mamba ``expand``,
xLSTM ``proj_factor``) so its mixer is as close as possible to a target count, e.g. the
Transformer's: ``match_parameters(MambaConfig(), 256, mixer_parameters(TransformerConfig(), 256))``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from xil_server.backbones.mamba import Mamba
from xil_server.backbones.transformer import SelfAttention
from xil_server.backbones.xlstm import MLSTM, MLSTMLayer
from xil_server.config import MambaConfig, TransformerConfig, XLSTMConfig, XLSTMLargeConfig
from xil_server.registry import Registry

BACKBONES: Registry[nn.Module] = Registry("backbone")
BACKBONES.register(TransformerConfig, SelfAttention)
BACKBONES.register(MambaConfig, Mamba)
BACKBONES.register(XLSTMConfig, MLSTM)
BACKBONES.register(XLSTMLargeConfig, MLSTMLayer)

# The one field per backbone that scales its parameter count; the Transformer has none
# (4 D^2 + 4 D at any head count).
WIDTH_FIELDS: dict[type, str] = {MambaConfig: "expand", XLSTMConfig: "proj_factor"}


def mixer_parameters(cfg: Any, dim: int) -> int:
    """Parameters of one mixer of this backbone at width ``dim`` (built on the meta device:
    no memory is allocated and nothing is initialised for real)."""
    with torch.device("meta"):
        mixer = BACKBONES.build(cfg, dim)
    return sum(p.numel() for p in mixer.parameters())


def match_parameters(cfg: Any, dim: int, target: int, step: float = 0.125) -> Any:
    """A copy of ``cfg`` whose width knob (a multiple of ``step``) brings one mixer closest
    to ``target`` parameters."""
    field = WIDTH_FIELDS.get(type(cfg))
    if field is None:
        known = ", ".join(c.__name__ for c in WIDTH_FIELDS)
        raise ValueError(
            f"{type(cfg).__name__} has no width knob; match the other backbones ({known}) "
            "to its mixer_parameters instead"
        )
    # Parameters grow monotonically with the knob: walk up until the target is passed.
    best, best_err, value = cfg, None, step
    while True:
        candidate = type(cfg).model_validate({**cfg.model_dump(), field: value})
        err = mixer_parameters(candidate, dim) - target
        if best_err is None or abs(err) < abs(best_err):
            best, best_err = candidate, err
        if err >= 0:
            return best
        value += step
