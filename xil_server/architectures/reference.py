"""The reference X-IL code's decoder-only layout, as an architecture of this axis, so a run
trained there and imported (:mod:`xil_server.importers.xil_reference`) computes what it
computed there. Written from reading that code, in this project's two phases.

What differs from :class:`~xil_server.architectures.decoder_only.DecoderOnly`:

- tokens ``[time, goal..., Linear(obs)..., Linear(noisy actions)]``: the obs tokens pass one
  more Linear (``tok_emb``) inside the architecture; goal tokens come already embedded (the
  importer folds the reference's goal Linear into the task-embedding table); one learned
  position embedding covers goal, obs and action tokens, none the time token;
- blocks: RMSNorm computed as ``x / max(||x|| / sqrt(D), eps) * g``, attention with separate
  q/k/v Linears and q, k RMS-normed per head, a SwiGLU MLP (``Linear(D, 8D)`` split into
  value and gate, ``value * silu(gate)``, ``Linear(4D, D)``), no AdaLN; a final RMSNorm;
- time embeddings per head (``time_embedding``), behaviour cloning without any (learned
  action queries in place of the noisy actions, no time token).

:class:`ReferenceEncoderDecoder` is the reference's encoder-decoder with a context token
(``Noise_EncDec``, forward_type context_token): the same blocks as encoder over
``[time, goal..., Linear(obs)..., context token]``, and a decoder of AdaLN blocks over the
noisy action tokens conditioned on the context token's output (config
``reference_encoder_decoder``); with ``forward_type: cross_attn`` (``Noise_EncDec`` in that
form, BC's ``EncDec``) no context token, and decoder blocks that cross-attend to every encoder
output (:class:`CrossReferenceBlock`).

With the ``xlstm_large`` backbone the decoder-only stack is the reference's
``xLSTMBlockStack`` (:class:`ReferenceXLSTMStack`: xLSTM 7B's mLSTM blocks, their own RMSNorm
and feed-forward).

Parameter names follow the reference's, under ``architecture.``, so the importer's weight
mapping is a rename of prefixes (``time_emb.net`` gathers the three time embeddings).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.backbones import BACKBONES
from xil_server.backbones.transformer import attention
from xil_server.config import (
    BackboneConfig,
    ReferenceDecoderOnlyConfig,
    ReferenceEncoderDecoderConfig,
    TransformerConfig,
    XLSTMLargeConfig,
)
from xil_server.interfaces import Architecture
from xil_server.layers import sequence_length

_Reference = ReferenceDecoderOnlyConfig | ReferenceEncoderDecoderConfig


class ClampedRMSNorm(nn.Module):
    """``x / max(||x||_2 / sqrt(D), eps) * g`` over the last axis."""

    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.scale = dim**-0.5
        self.eps = eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True) * self.scale
        return x / norm.clamp(min=self.eps) * self.g


class QKNormAttention(nn.Module):
    """(B, N, D) -> (B, N, D); separate ``key``/``query``/``value`` Linears (with bias),
    optional per-head RMS norm of q and k, output Linear ``c_proj``."""

    def __init__(self, dim: int, n_heads: int, causal: bool, bias: bool, qk_norm: bool) -> None:
        super().__init__()
        self.n_heads = n_heads
        self.causal = causal
        self.key = nn.Linear(dim, dim)
        self.query = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.c_proj = nn.Linear(dim, dim, bias=bias)
        head = dim // n_heads
        self.q_norm: nn.Module = ClampedRMSNorm(head, 1e-6) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = ClampedRMSNorm(head, 1e-6) if qk_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, d, h = sequence_length(x, 1), self.c_proj.in_features, self.n_heads

        def heads(t: torch.Tensor) -> torch.Tensor:  # (B, N, D) -> (B, H, N, D/H)
            return t.view(-1, n, h, d // h).transpose(1, 2)

        q = self.q_norm(heads(self.query(x)))
        k = self.k_norm(heads(self.key(x)))
        out = attention(q, k, heads(self.value(x)), self.causal, 0.0)
        return self.c_proj(out.transpose(1, 2).reshape(-1, n, d))


class CrossAttention(QKNormAttention):
    """x (B, L, D) attends to context (B, S, D): q from x, k and v from the context. Causal
    as the reference's (``scaled_dot_product_attention(is_causal=True)`` over L x S: the mask
    aligned top-left, query i sees context tokens 0..i), or not at all."""

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        n, m = sequence_length(x, 1), sequence_length(context, 1)
        d, h = self.c_proj.in_features, self.n_heads

        def heads(t: torch.Tensor, length: int) -> torch.Tensor:  # (B, N, D) -> (B, H, N, D/H)
            return t.view(-1, length, h, d // h).transpose(1, 2)

        q = self.q_norm(heads(self.query(x), n))
        k = self.k_norm(heads(self.key(context), m))
        v = heads(self.value(context), m)
        scores = (q * (d // h) ** -0.5) @ k.transpose(-2, -1)  # (B, H, L, S)
        if self.causal:
            later = torch.ones(n, m, dtype=torch.bool, device=x.device).triu(1)
            scores = scores.masked_fill(later, float("-inf"))
        out = scores.softmax(-1) @ v
        return self.c_proj(out.transpose(1, 2).reshape(-1, n, d))


class SwiGLU(nn.Module):
    """``Linear(D, 2H)`` -> first half (value) * SiLU(second half, gate)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.project = nn.Linear(dim, 2 * hidden)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        value, gate = self.project(x).tensor_split(2, dim=-1)
        return value * self.act(gate)


class ReferenceMLP(nn.Module):
    def __init__(self, dim: int, bias: bool) -> None:
        super().__init__()
        self.mlp = nn.Sequential(SwiGLU(dim, 4 * dim), nn.Linear(4 * dim, dim, bias=bias))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x)


class ReferenceBlock(nn.Module):
    """RMSNorm -> mixer -> residual, RMSNorm -> SwiGLU MLP -> residual. The mixer is the
    reference's attention for the transformer backbone, else the backbone's mixer (the
    reference's xLSTM stack is :class:`ReferenceXLSTMStack`, not this block; its Mamba is not
    imported)."""

    def __init__(self, cfg: _Reference, backbone: BackboneConfig, dim: int) -> None:
        super().__init__()
        self.ln_1 = ClampedRMSNorm(dim, 1e-6)
        self.attn = (
            QKNormAttention(dim, backbone.n_heads, backbone.causal, cfg.bias, cfg.qk_norm)
            if isinstance(backbone, TransformerConfig)
            else BACKBONES.build(backbone, dim)
        )
        self.ln_2 = ClampedRMSNorm(dim, 1e-6)
        self.mlp = ReferenceMLP(dim, cfg.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class AdaLN(nn.Module):
    """Condition (B, 1, D) -> six (B, 1, D): shift, scale, gate of the mixer, then of the MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.modulation(c).chunk(6, dim=-1))


class ConditionedReferenceBlock(ReferenceBlock):
    """The reference's AdaLN block: ``x + gate * f(shift + norm(x) * scale)`` for the mixer
    and the MLP (its modulation is ``shift + x * scale``, without DiT's ``1 +``)."""

    def __init__(self, cfg: _Reference, backbone: BackboneConfig, dim: int) -> None:
        super().__init__(cfg, backbone, dim)
        self.adaLN_zero = AdaLN(dim)

    def conditioned(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.adaLN_zero(c)
        x = x + gate_a * self.attn(shift_a + self.ln_1(x) * scale_a)
        return x + gate_m * self.mlp(shift_m + self.ln_2(x) * scale_m)


class RMSNorm(nn.Module):
    """xLSTM's RMSNorm: ``x * rsqrt(mean(x^2) + eps) * weight`` over the last axis (the eps
    inside the root, unlike :class:`ClampedRMSNorm`)."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(dim=-1, keepdim=True) + self.eps) * self.weight


def round_up(x: float, multiple: int) -> int:
    """xLSTM's rounding of the feed-forward width: ``(x + m - 1) // m * m``."""
    return int((x + multiple - 1) // multiple * multiple)


class XLSTMFeedForward(nn.Module):
    """xLSTM 7B's SwiGLU: ``proj_down(silu(proj_up_gate(x)) * proj_up(x))``, hidden width
    ``2.6667 D`` rounded as xLSTM rounds it (to 64), no biases."""

    def __init__(self, dim: int, factor: float = 2.6667, multiple: int = 64) -> None:
        super().__init__()
        hidden = round_up(dim * factor, multiple)
        self.proj_up_gate = nn.Linear(dim, hidden, bias=False)
        self.proj_up = nn.Linear(dim, hidden, bias=False)
        self.proj_down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj_down(F.silu(self.proj_up_gate(x)) * self.proj_up(x))


class ReferenceMLSTMBlock(nn.Module):
    """The reference's xLSTM block (xLSTM 7B's mLSTM block): ``x + mLSTM(RMSNorm(x))``, then
    ``x + FFN(RMSNorm(x))``; the mixer is :class:`~xil_server.backbones.xlstm.MLSTMLayer`."""

    def __init__(self, backbone: XLSTMLargeConfig, dim: int) -> None:
        super().__init__()
        self.norm_mlstm = RMSNorm(dim, backbone.norm_eps)
        self.mlstm_layer = BACKBONES.build(backbone, dim)
        self.norm_ffn = RMSNorm(dim, backbone.norm_eps)
        self.ffn = XLSTMFeedForward(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.mlstm_layer(self.norm_mlstm(x))
        return x + self.ffn(self.norm_ffn(x))


class ReferenceXLSTMStack(nn.Module):
    """The reference's ``xLSTMBlockStack`` (no AdaLN, no in-context conditioning): mLSTM
    blocks and a final RMSNorm (``out_norm``), (B, N, D) -> (B, N, D)."""

    def __init__(self, backbone: XLSTMLargeConfig, dim: int, n_layers: int) -> None:
        super().__init__()
        self.blocks = nn.Sequential(*(ReferenceMLSTMBlock(backbone, dim) for _ in range(n_layers)))
        self.out_norm = RMSNorm(dim, backbone.norm_eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out_norm(self.blocks(x))


def reference_stack(
    cfg: _Reference, backbone: BackboneConfig, dim: int, n_layers: int
) -> nn.Module:
    """The reference's stack for this backbone: its xLSTM stack for ``xlstm_large``, else the
    RMSNorm blocks around the mixer (:class:`ReferenceStack`)."""
    if isinstance(backbone, XLSTMLargeConfig):
        return ReferenceXLSTMStack(backbone, dim, n_layers)
    return ReferenceStack(cfg, backbone, dim, n_layers)


class CrossReferenceBlock(ReferenceBlock):
    """The reference's decoder block with cross attention (``use_cross_attention``):
    ``x + attn(ln_1(x))``, ``x + cross_att(ln3(x), context)``, ``x + mlp(ln_2(x))``."""

    def __init__(self, cfg: _Reference, backbone: BackboneConfig, dim: int) -> None:
        super().__init__(cfg, backbone, dim)
        if not isinstance(backbone, TransformerConfig):
            raise ValueError("reference_encoder_decoder: forward_type 'cross_attn' needs the "
                             "transformer backbone (its cross attention)")  # fmt: skip
        self.cross_att = CrossAttention(dim, backbone.n_heads, backbone.causal, cfg.bias,
                                        cfg.qk_norm)  # fmt: skip
        self.ln3 = ClampedRMSNorm(dim, 1e-6)

    def conditioned(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """x (B, L, D) attending to the encoder's outputs ``context`` (B, S, D)."""
        x = x + self.attn(self.ln_1(x))
        x = x + self.cross_att(self.ln3(x), context)
        return x + self.mlp(self.ln_2(x))


class ReferenceStack(nn.Module):
    """The blocks and a final RMSNorm: (B, N, D) -> (B, N, D)."""

    def __init__(self, cfg: _Reference, backbone: BackboneConfig, dim: int, n_layers: int):
        super().__init__()
        self.blocks = nn.Sequential(*(ReferenceBlock(cfg, backbone, dim) for _ in range(n_layers)))
        self.ln = ClampedRMSNorm(dim, 1e-6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ln(self.blocks(x))


class ConditionedReferenceStack(nn.Module):
    """Blocks that read a second input and a final RMSNorm: x (B, N, D) and the AdaLN
    condition (B, 1, D) (:class:`ConditionedReferenceBlock`), or the encoder's outputs
    (B, S, D) to attend to (``block`` :class:`CrossReferenceBlock`) -> (B, N, D)."""

    def __init__(
        self,
        cfg: _Reference,
        backbone: BackboneConfig,
        dim: int,
        n_layers: int,
        block: type[ConditionedReferenceBlock | CrossReferenceBlock] = ConditionedReferenceBlock,
    ):
        super().__init__()
        self.blocks = nn.ModuleList(block(cfg, backbone, dim) for _ in range(n_layers))
        self.ln = ClampedRMSNorm(dim, 1e-6)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block.conditioned(x, c)  # type: ignore[operator]
        return self.ln(x)


class Sinusoid(nn.Module):
    """(B,) -> (B, D): ``[sin(x f), cos(x f)]``, f = 10000^(-i / (D/2 - 1))."""

    freqs: torch.Tensor

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        step = math.log(10000) / (half - 1)
        self.register_buffer("freqs", torch.exp(torch.arange(half) * -step), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = x[:, None] * self.freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Frequencies(nn.Module):
    """(B,) -> (B, F): ``[cos(t f), sin(t f)]``, f = 1000 * 10000^(-i / (F/2)) (DiT's, times
    1000 for t in [0, 1])."""

    freqs: torch.Tensor

    def __init__(self, n: int = 256) -> None:
        super().__init__()
        half = n // 2
        freqs = 1000 * torch.exp(-math.log(10000) * torch.arange(half) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        angles = t[:, None] * self.freqs[None, :]
        return torch.cat([angles.cos(), angles.sin()], dim=-1)


class TimeEmbedding(nn.Module):
    """Noise level (B,) -> (B, 1, D), the reference's BESO / DDPM / RF embeddings."""

    def __init__(self, kind: str, dim: int, level_scale: float) -> None:
        super().__init__()
        self.level_scale = level_scale
        if kind == "rf":
            self.net = nn.Sequential(
                Frequencies(256), nn.Linear(256, dim), nn.SiLU(), nn.Linear(dim, dim)
            )
        else:  # beso, ddpm
            self.net = nn.Sequential(
                Sinusoid(dim), nn.Linear(dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, dim)
            )

    def forward(self, level: torch.Tensor) -> torch.Tensor:
        x = level.float() if self.level_scale == 1.0 else level.float() * self.level_scale
        return self.net(x)[:, None, :]


class _ReferenceTokens(Architecture):
    """What both reference layouts share: the obs Linear (``tok_emb``) applied in ``encode``,
    goal tokens passed as embedded, one learned position embedding over goal, obs and action
    tokens (or none), and the action head (``action_pred``)."""

    def __init__(
        self,
        cfg: _Reference,
        *,
        dim: int,
        n_obs_tokens: int,
        chunk: int,
        action_dim: int,
        pos_emb: bool,
    ) -> None:
        super().__init__()
        if cfg.goal_tokens >= n_obs_tokens:
            raise ValueError(
                f"goal_tokens ({cfg.goal_tokens}) must leave observation tokens "
                f"(the encoders give {n_obs_tokens})"
            )
        self.chunk = chunk
        self.goal_tokens = cfg.goal_tokens
        self.tok_emb = nn.Linear(dim, dim)
        self.pos_emb = nn.Parameter(torch.zeros(1, n_obs_tokens + chunk, dim)) if pos_emb else None
        if self.pos_emb is not None:
            nn.init.normal_(self.pos_emb, std=0.02)
        self.action_pred: nn.Module = (
            nn.Linear(dim, action_dim)
            if cfg.linear_output
            else nn.Sequential(nn.Linear(dim, 100), nn.GELU(), nn.Linear(100, action_dim))
        )

    def encode(self, obs_tokens: torch.Tensor) -> torch.Tensor:
        """[goal..., obs...] (B, N, D) -> [goal..., tok_emb(obs)...] + positions (B, N, D)."""
        g = self.goal_tokens
        tokens = torch.cat([obs_tokens[:, :g], self.tok_emb(obs_tokens[:, g:])], dim=1)
        if self.pos_emb is None:
            return tokens
        return tokens + self.pos_emb[:, : sequence_length(tokens, 1)]


class ReferenceDecoderOnly(_ReferenceTokens):
    def __init__(
        self,
        cfg: ReferenceDecoderOnlyConfig,
        backbone: BackboneConfig,
        *,
        dim: int,
        n_obs_tokens: int,
        chunk: int,
        action_dim: int,
    ) -> None:
        super().__init__(
            cfg,
            dim=dim,
            n_obs_tokens=n_obs_tokens,
            chunk=chunk,
            action_dim=action_dim,
            pos_emb=cfg.pos_emb,
        )
        self.bc = cfg.time_embedding == "none"
        self.time_emb = None if self.bc else TimeEmbedding(cfg.time_embedding, dim, cfg.level_scale)
        self.action_emb = None if self.bc else nn.Linear(action_dim, dim)
        self.query_embed = nn.Embedding(chunk, dim) if self.bc else None
        self.encoder = reference_stack(cfg, backbone, dim, cfg.n_layers)

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context (B, N, D), noisy actions (B, Ta, Da), level (B,) -> (B, Ta, Da)."""
        if self.query_embed is not None:  # behaviour cloning: x and level are not read
            queries = self.query_embed.weight[None].expand(context.shape[0], -1, -1)
            # + an empty sum (exactly 0, never NaN): keeps x and level inputs of the exported
            # denoise graph, which every runtime feeds.
            queries = queries + (x[:, :0].sum() + level[:0].sum())
            seq = torch.cat([context, queries], dim=1)
        else:
            assert self.time_emb is not None and self.action_emb is not None
            actions = self.action_emb(x)
            if self.pos_emb is not None:
                n = sequence_length(context, 1)
                actions = actions + self.pos_emb[:, n : n + self.chunk]
            seq = torch.cat([self.time_emb(level), context, actions], dim=1)
        return self.action_pred(self.encoder(seq)[:, -self.chunk :])


class ReferenceEncoderDecoder(_ReferenceTokens):
    """The reference's ``Noise_EncDec`` with a context token and an AdaLN decoder. The encoder
    reads the time token, so it runs in ``denoise`` (once per step, as there); ``encode``
    embeds the goal and obs tokens once per request."""

    def __init__(
        self,
        cfg: ReferenceEncoderDecoderConfig,
        backbone: BackboneConfig,
        *,
        dim: int,
        n_obs_tokens: int,
        chunk: int,
        action_dim: int,
    ) -> None:
        super().__init__(
            cfg,
            dim=dim,
            n_obs_tokens=n_obs_tokens,
            chunk=chunk,
            action_dim=action_dim,
            pos_emb=True,
        )
        self.bc = cfg.time_embedding == "none"
        self.cross = cfg.forward_type == "cross_attn"
        self.time_emb = None if self.bc else TimeEmbedding(cfg.time_embedding, dim, cfg.level_scale)
        self.action_emb = None if self.bc else nn.Linear(action_dim, dim)
        self.query_embed = nn.Embedding(chunk, dim) if self.bc else None
        self.context_embed = None if self.cross else nn.Embedding(1, dim)
        self.encoder = ReferenceStack(cfg, backbone, dim, cfg.encoder_layers)
        block = CrossReferenceBlock if self.cross else ConditionedReferenceBlock
        self.decoder = ConditionedReferenceStack(cfg, backbone, dim, cfg.decoder_layers, block)

    def denoise(self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        """context (B, N, D), noisy actions (B, Ta, Da), level (B,) -> (B, Ta, Da)."""
        if self.cross:
            return self._cross_attn(context, x, level)
        assert self.time_emb is not None and self.action_emb is not None
        assert self.context_embed is not None
        n = sequence_length(context, 1)
        token = self.context_embed.weight[None].expand(context.shape[0], -1, -1)
        seq = torch.cat([self.time_emb(level), context, token], dim=1)
        condition = self.encoder(seq)[:, -1:]  # the context token's output, (B, 1, D)
        assert self.pos_emb is not None
        actions = self.action_emb(x) + self.pos_emb[:, n : n + self.chunk]
        return self.action_pred(self.decoder(actions, condition)[:, -self.chunk :])

    def _cross_attn(
        self, context: torch.Tensor, x: torch.Tensor, level: torch.Tensor
    ) -> torch.Tensor:
        """forward_type cross_attn: the decoder attends to every encoder output. Diffusion
        (``Noise_EncDec``): the encoder over ``[time, goal..., obs...]``, the decoder over the
        noisy action tokens (with their positions). BC (``EncDec``): the encoder over
        ``[goal..., obs...]``, the decoder over the learned queries (no positions)."""
        if self.query_embed is not None:
            queries = self.query_embed.weight[None].expand(context.shape[0], -1, -1)
            # + an empty sum (exactly 0): keeps x and level inputs of the exported graph
            tokens = queries + (x[:, :0].sum() + level[:0].sum())
            encoded = self.encoder(context)
        else:
            assert self.time_emb is not None and self.action_emb is not None
            assert self.pos_emb is not None
            n = sequence_length(context, 1)
            tokens = self.action_emb(x) + self.pos_emb[:, n : n + self.chunk]
            encoded = self.encoder(torch.cat([self.time_emb(level), context], dim=1))
        return self.action_pred(self.decoder(tokens, encoded)[:, -self.chunk :])
