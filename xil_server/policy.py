"""Policy = encoders + architecture + head (torch). Normalization stays outside, in numpy
(:mod:`xil_server.normalization`), so both runtimes share it.

Two phases, which are also the two ONNX graphs:
``encode(obs) -> context`` once per request, ``denoise(context, x, level) -> pred`` per step.
A language-conditioned policy has a third, smaller one before them, once per distinct
instruction: ``embed_instructions(texts) -> obs[LANGUAGE_KEY]`` (B, D).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from xil_server.architectures import ARCHITECTURES
from xil_server.config import PolicyConfig, PolicySpec
from xil_server.encoders import ENCODERS, LanguageEncoder
from xil_server.heads import HEADS
from xil_server.language import LANGUAGE_KEY


class Policy(nn.Module):
    def __init__(self, config: PolicyConfig, spec: PolicySpec, pretrained: bool = True) -> None:
        """``pretrained``: load the external weights the config names (CLIP's); False when a
        checkpoint's weights replace them anyway, so serving never needs those files."""
        super().__init__()
        self.config = config
        self.spec = spec
        if any(o.name == LANGUAGE_KEY for o in spec.observations):
            raise ValueError(f"observation name {LANGUAGE_KEY!r} is reserved: rename it")
        encoders = [
            ENCODERS.build(e, spec, config.dim, config.obs_history) for e in config.encoders
        ]
        if pretrained:
            for encoder in encoders:
                encoder.load_pretrained()
        self.encoders = nn.ModuleList(encoders)
        # An index, not a second reference: a submodule attribute would put its weights in
        # the state_dict twice. The config allows at most one language encoder.
        self._language = next(
            (i for i, e in enumerate(encoders) if isinstance(e, LanguageEncoder)), None
        )
        n_tokens = sum(enc.n_tokens for enc in encoders)
        self.architecture = ARCHITECTURES.build(
            config.architecture,
            config.backbone,
            dim=config.dim,
            n_obs_tokens=n_tokens,
            chunk=config.chunk,
            action_dim=spec.action_dim,
        )
        self.head = HEADS.build(config.head)

    @property
    def language(self) -> LanguageEncoder | None:
        """The language encoder (also one of ``encoders``), None without language goals."""
        if self._language is None:
            return None
        encoder = self.encoders[self._language]
        assert isinstance(encoder, LanguageEncoder)
        return encoder

    def with_language(
        self, obs: dict[str, torch.Tensor], instructions: Sequence[str] | None
    ) -> dict[str, torch.Tensor]:
        """Add obs[LANGUAGE_KEY] (B, D) for a language-conditioned policy; others ignore
        ``instructions``."""
        if self.language is None or instructions is None:
            return obs
        return {**obs, LANGUAGE_KEY: self.language.embed_instructions(instructions)}

    def encode(
        self, obs: dict[str, torch.Tensor], instructions: Sequence[str] | None = None
    ) -> torch.Tensor:
        """obs[key] (B, T, *frame_shape), normalized, and for a language-conditioned policy
        either B ``instructions`` or obs[LANGUAGE_KEY] (B, D) -> context (B, N, D)."""
        obs = self.with_language(obs, instructions)
        if self.language is not None and LANGUAGE_KEY not in obs:
            raise ValueError(
                "this policy is language-conditioned: pass instructions, or "
                f"obs[{LANGUAGE_KEY!r}] = policy.language.embed_instructions(instructions)"
            )
        tokens = torch.cat([encoder(obs) for encoder in self.encoders], dim=1)
        return self.architecture.encode(tokens)

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context, x (B, Ta, Da), level (B,) -> prediction (B, Ta, Da)."""
        return self.architecture.denoise(context, x, level)

    def loss(
        self,
        obs: dict[str, torch.Tensor],
        actions: torch.Tensor,
        instructions: Sequence[str] | None = None,
    ) -> torch.Tensor:
        """Training loss on normalized obs and actions (B, Ta, Da) (+ B instructions)."""
        context = self.encode(obs, instructions)
        return self.head.loss(lambda x, level: self.denoise(context, x, level), actions)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
