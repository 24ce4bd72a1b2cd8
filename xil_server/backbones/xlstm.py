"""xLSTM mixer: an mLSTM block (matrix memory, exponential input gate), ``(B, N, D) -> (B, N, D)``.

The block follows xLSTM's pre-up-projection mLSTM block (Beck et al., 2024): up-project to
(x, z); x -> causal depthwise conv -> SiLU -> q, k (v from x before the conv), block-diagonal
projections; the mLSTM cell; per-head norm; learnable skip from the conv output; gate by
SiLU(z); down-project. The surrounding X-Block supplies the pre-norm and the residual.

The cell runs in its parallel form: for a fixed sequence length this is exact (checked against
the recurrence in the tests) and a few matmuls instead of a Python loop. Own implementation
rather than the ``xlstm`` package: that one exports with static shapes only through
TorchScript (docs/platform-notes.md), and the block is a page of code; this one keeps the batch axis
dynamic (the sequence length is fixed per model anyway).

Two forms of the block (docs/backbones.md): the reference (training) form, with gradients on
or inside ``layers.reference_forms``, runs each projection on its own; the inference form,
with gradients off (serving, ONNX export), runs every linear map before the cell as two
matmuls whose weights are derived from the parameters and kept between calls
(:meth:`MLSTM._fuse`, ``DerivedWeights``): up-projection with v and v's gate terms folded
in, and q / k / their gate terms from the conv output, the block-diagonal maps as dense
matrices. The two agree within float32 rounding (tests/test_backbone_forms.py).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import XLSTMConfig, XLSTMLargeConfig
from xil_server.layers import (
    CausalDepthwiseConv1d,
    DerivedWeights,
    TwoForms,
    later_positions,
    sequence_length,
)


def mlstm_parallel(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    i_pre: torch.Tensor,
    f_pre: torch.Tensor,
    scaled_q: bool = False,
    eps: float = 1e-6,
) -> torch.Tensor:
    """q, k, v (B, H, N, Dh); gate pre-activations i_pre, f_pre (B, H, N) -> h (B, H, N, Dh).

    ``h_t = sum_s D_ts (q_t . k_s / sqrt(Dh)) v_s / normaliser_t`` with the gate matrix
    ``D_ts = prod_{s<r<=t} sigmoid(f_r) * exp(i_s)`` for s <= t (0 above the diagonal: causal).
    Stabilised as in xLSTM: each row's exponents are shifted by their maximum, so exp() never
    overflows however large the input gate grows. ``scaled_q``: q comes already
    multiplied by 1 / sqrt(Dh) (the fused inference form folds it into q's weights).
    """
    # Compiled (torch.compile): the mask without its cache (dynamo would trace through the
    # cache, with a warning), and the cumulative sum as a masked sum, which inductor fuses
    # with the ops around it (a cumsum is a call of its own).
    compiling = torch.compiler.is_compiling()
    mask = later_positions.__wrapped__ if compiling else later_positions
    later = mask(sequence_length(q, 2), q.device)
    log_sig = F.logsigmoid(f_pre)
    if compiling:
        log_f = log_sig[..., None, :].masked_fill(later, 0.0).sum(-1)
    else:
        log_f = torch.cumsum(log_sig, dim=-1)  # (B, H, N): log prod_{r<=t} f_r
    log_d = log_f[..., :, None] - (log_f - i_pre)[..., None, :]  # (B, H, N, N)
    log_d = log_d.masked_fill(later, float("-inf"))
    row_max = log_d.amax(dim=-1, keepdim=True)  # finite: the diagonal is never masked
    scores = q @ k.transpose(-2, -1)
    if not scaled_q:
        scores = scores / math.sqrt(q.shape[-1])
    weights = scores * torch.exp(log_d - row_max)
    # max(|sum of the row|, exp(-row_max)) is the stabilised form of max(|n_t . q_t|, 1).
    norm = torch.maximum(weights.sum(-1, keepdim=True).abs(), torch.exp(-row_max))
    return (weights / (norm + eps)) @ v


class HeadwiseLinear(nn.Module):
    """Block-diagonal Linear (E -> E in blocks of ``block``): xLSTM's q/k/v projections, far
    fewer parameters than dense ones, so the mixer's size is set by the up/down projections."""

    def __init__(self, width: int, block: int) -> None:
        super().__init__()
        self.block = block
        self.weight = nn.Parameter(torch.randn(width // block, block, block) / math.sqrt(block))
        self.bias = nn.Parameter(torch.zeros(width))

    def dense(self) -> torch.Tensor:
        """The same map as one (E, E) matrix, ``x @ dense() + bias == forward(x)``."""
        g, blk, _ = self.weight.shape
        eye = torch.eye(g, dtype=self.weight.dtype, device=self.weight.device)
        # [g, i, h, o] = weight[g, i, o] if g == h else 0 -> rows g*blk + i, columns h*blk + o.
        return (self.weight[:, :, None, :] * eye[:, None, :, None]).reshape(g * blk, g * blk)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, E) -> (B, N, E)."""
        b, n, e = x.shape
        blocks = x.reshape(b, n, e // self.block, self.block)
        if torch.compiler.is_compiling():  # a multiply and a sum that inductor fuses
            out = (blocks[..., None] * self.weight).sum(-2)
        else:
            out = torch.einsum("bngi,gio->bngo", blocks, self.weight)
        return out.reshape(b, n, e) + self.bias


def inner_width(cfg: XLSTMConfig, dim: int) -> int:
    """proj_factor * dim, rounded up so heads and q/k/v blocks divide it."""
    unit = math.lcm(cfg.n_heads, cfg.qkv_blocksize)
    return max(unit, math.ceil(cfg.proj_factor * dim / unit) * unit)


class MLSTM(TwoForms):
    def __init__(self, cfg: XLSTMConfig, dim: int) -> None:
        super().__init__()
        inner = inner_width(cfg, dim)
        self.n_heads = cfg.n_heads
        self.up = nn.Linear(dim, 2 * inner)
        self.conv = CausalDepthwiseConv1d(inner, cfg.d_conv)
        self.q = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.k = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.v = HeadwiseLinear(inner, cfg.qkv_blocksize)
        self.igate = nn.Linear(3 * inner, cfg.n_heads)
        self.fgate = nn.Linear(3 * inner, cfg.n_heads)
        self.norm = nn.GroupNorm(cfg.n_heads, inner)  # per head, as xLSTM's MultiHeadLayerNorm
        self.skip = nn.Parameter(torch.ones(inner))
        self.down = nn.Linear(inner, dim)
        self.dropout = nn.Dropout(cfg.dropout)
        self._init_gates()
        self._fused = DerivedWeights(self._fuse, self)

    @torch.no_grad()
    def _init_gates(self) -> None:
        """xLSTM's gate init: zero weights, forget bias 3..6 (remember by default), input
        bias near 0 (exp(0) = 1: every token writes about equally at first)."""
        for gate in (self.igate, self.fgate):
            nn.init.zeros_(gate.weight)
        nn.init.normal_(self.igate.bias, std=0.1)
        self.fgate.bias.copy_(torch.linspace(3.0, 6.0, self.fgate.bias.numel()))

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, E) -> (B, H, N, E/H)."""
        dh = self.skip.numel() // self.n_heads  # ints, not traced sizes (see sequence_length)
        return x.view(-1, sequence_length(x, 1), self.n_heads, dh).transpose(1, 2)

    def _fuse(self) -> tuple[torch.Tensor, ...]:
        """Every linear map before the cell as two Linears (weight (out, in), bias (out,)).

        ``u -> [x | z | v | v's gate terms]``: v = x Bv + bv and x = u Wx + bx are linear,
        so v and its share of the gate pre-activations fold into the up-projection.
        ``xc -> [q / sqrt(Dh) | k | q's and k's gate terms]``: the block-diagonal q and k as
        dense matrices (zeros add nothing), q already scaled for the cell.
        """
        e = self.skip.numel()
        scale = 1.0 / math.sqrt(e // self.n_heads)
        gate_w = torch.cat([self.igate.weight, self.fgate.weight])  # (2H, 3E): [q | k | v]
        gate_b = torch.cat([self.igate.bias, self.fgate.bias])
        gq, gk, gv = gate_w.split(e, dim=1)  # (2H, E) each
        w_x, b_x = self.up.weight[:e], self.up.bias[:e]  # (E, D), (E,): u -> x
        v_map = self.v.dense()  # (E, E), right-multiplied
        vg_map = v_map @ gv.T  # (E, 2H): x -> v's gate terms
        up_w = torch.cat([self.up.weight, (w_x.T @ v_map).T, (w_x.T @ vg_map).T])
        v_b = b_x @ v_map + self.v.bias
        up_b = torch.cat([self.up.bias, v_b, v_b @ gv.T])
        q_map, k_map = self.q.dense(), self.k.dense()
        qk_w = torch.cat([q_map.T * scale, k_map.T, (q_map @ gq.T + k_map @ gk.T).T])
        qk_b = torch.cat(
            [self.q.bias * scale, self.k.bias, self.q.bias @ gq.T + self.k.bias @ gk.T + gate_b]
        )
        return up_w, up_b, qk_w, qk_b

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, N, D) -> (B, N, D); output t depends on inputs 0..t only."""
        if self.reference or torch.is_grad_enabled():
            return self._forward_reference(u)
        if torch.compiler.is_compiling():
            return self._forward_reference(u, fused_gates=True)
        up_w, up_b, qk_w, qk_b = self._fused.get()
        e, h = self.skip.numel(), self.n_heads
        x, z, v, gv = F.linear(u, up_w, up_b).split([e, e, e, 2 * h], dim=-1)
        xc = F.silu(self.conv(x))
        q, k, gqk = F.linear(xc, qk_w, qk_b).split([e, e, 2 * h], dim=-1)
        i_pre, f_pre = (gqk + gv).transpose(1, 2).split([h, h], dim=1)  # 2 x (B, H, N)
        cell = mlstm_parallel(
            self._heads(q), self._heads(k), self._heads(v), i_pre, f_pre, scaled_q=True
        )
        return self._output(cell, xc, z)

    def _forward_reference(self, u: torch.Tensor, fused_gates: bool = False) -> torch.Tensor:
        """The training form (each projection on its own): what :meth:`forward` must equal.

        With ``fused_gates``, the form torch.compile traces (docs/backbones.md): the gate
        pre-activations as one (3E, 2H) map written as a multiply and a sum, which inductor
        fuses with the ops around it. Compiled, a matmul costs its multiply-adds more than its
        dispatch: the eager inference form's dense (E, E) q, k and v maps are about half the
        mixer's, where the block-diagonal maps and the gate map are a few multiply-adds per
        value."""
        x, z = self.up(u).chunk(2, dim=-1)  # 2 x (B, N, E)
        xc = F.silu(self.conv(x))
        q, k, v = self.q(xc), self.k(xc), self.v(x)
        qkv = torch.cat([q, k, v], dim=-1)
        if fused_gates:
            # (2H, 3E) and (2H,); folded into constants where the graph is frozen (CPU).
            gate_w = torch.cat([self.igate.weight, self.fgate.weight])
            gate_b = torch.cat([self.igate.bias, self.fgate.bias])
            gates = (qkv[..., None] * gate_w.T).sum(-2) + gate_b
            i_pre, f_pre = gates.transpose(1, 2).split([self.n_heads] * 2, dim=1)  # (B, H, N)
        else:
            i_pre = self.igate(qkv).transpose(1, 2)  # (B, H, N)
            f_pre = self.fgate(qkv).transpose(1, 2)
        h = mlstm_parallel(self._heads(q), self._heads(k), self._heads(v), i_pre, f_pre)
        return self._output(h, xc, z)

    def _output(self, cell: torch.Tensor, xc: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """cell (B, H, N, Dh), conv output xc and gate input z (B, N, E) -> (B, N, D):
        per-head norm, skip, SiLU(z) gate, down-projection."""
        e = self.skip.numel()
        dh = e // self.n_heads  # an int, not a traced size: layer_norm needs it
        # self.norm (GroupNorm, one group per head) as a layer norm over each head's Dh
        # values and the per-channel affine after: the same function, and on (B*N, E) torch's
        # GroupNorm measured slower (batch 1: 16 against 12 us; 128 with backward: 3.7 against
        # 3.0 ms), onnxruntime gets one LayerNormalization instead of an InstanceNormalization
        # between reshapes.
        normed = F.layer_norm(cell, (dh,), eps=self.norm.eps).transpose(1, 2)
        normed = normed.reshape(-1, sequence_length(cell, 2), e)
        h = torch.addcmul(self.norm.bias, normed, self.norm.weight)  # (B, N, E)
        out = self.down(torch.addcmul(h, self.skip, xc) * F.silu(z))
        return self.dropout(out) if self.training else out


class MLSTMLayer(nn.Module):
    """xLSTM 7B's mLSTM layer (``XLSTMLargeConfig``), ``(B, N, D) -> (B, N, D)``, causal.

    ``q, k = x Wq, x Wk`` (width ``qk_dim_factor * D``), ``v = x Wv`` and the output-gate
    pre-activation ``o = x Wo`` (width ``v_dim_factor * D``); input and forget gate
    pre-activations ``Linear(D, H)`` (with bias), soft-capped as ``cap * tanh(g / cap)``; the
    cell (:func:`mlstm_parallel`, q scaled by ``1 / sqrt(Dqk)``); each head's output layer-
    normed over its ``Dv / H`` values (a learned weight, bias only with ``bias``), times
    ``sigmoid(o)``; ``out_proj``. Parameter names follow the ``xlstm`` package's, so imported
    weights map one to one.
    """

    def __init__(self, cfg: XLSTMLargeConfig, dim: int) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.qk_dim = int(dim * cfg.qk_dim_factor)
        self.v_dim = int(dim * cfg.v_dim_factor)
        for name, width in (("qk", self.qk_dim), ("v", self.v_dim)):
            if width % cfg.n_heads:
                raise ValueError(
                    f"xlstm_large: the {name} width ({width} = {name}_dim_factor * dim) must "
                    f"be divisible by n_heads ({cfg.n_heads})"
                )
        self.cap = cfg.gate_soft_cap
        self.norm_eps = cfg.norm_eps
        self.cell_eps = cfg.cell_eps
        self.q = nn.Linear(dim, self.qk_dim, bias=cfg.bias)
        self.k = nn.Linear(dim, self.qk_dim, bias=cfg.bias)
        self.v = nn.Linear(dim, self.v_dim, bias=cfg.bias)
        self.ogate_preact = nn.Linear(dim, self.v_dim, bias=cfg.bias)
        self.igate_preact = nn.Linear(dim, cfg.n_heads)
        self.fgate_preact = nn.Linear(dim, cfg.n_heads)
        self.multihead_norm = nn.LayerNorm(self.v_dim, eps=cfg.norm_eps, bias=cfg.bias)
        self.out_proj = nn.Linear(self.v_dim, dim, bias=cfg.bias)
        self._init_gates()

    @torch.no_grad()
    def _init_gates(self) -> None:
        """Forget gates open at first (bias 3..6), input gates near exp(0) = 1."""
        for gate in (self.igate_preact, self.fgate_preact):
            nn.init.zeros_(gate.weight)
        nn.init.normal_(self.igate_preact.bias, std=0.1)
        self.fgate_preact.bias.copy_(torch.linspace(3.0, 6.0, self.n_heads))

    def _capped(self, g: torch.Tensor) -> torch.Tensor:
        """(B, N, H) -> (B, H, N), soft-capped."""
        if self.cap is not None:
            g = self.cap * torch.tanh(g / self.cap)
        return g.transpose(1, 2)

    def _heads(self, x: torch.Tensor, width: int) -> torch.Tensor:
        """(B, N, W) -> (B, H, N, W/H); ``width`` an int, not a traced size."""
        n = sequence_length(x, 1)
        return x.view(-1, n, self.n_heads, width // self.n_heads).transpose(1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, N, D) -> (B, N, D); output t depends on inputs 0..t only."""
        n = sequence_length(x, 1)
        cell = mlstm_parallel(
            self._heads(self.q(x), self.qk_dim),
            self._heads(self.k(x), self.qk_dim),
            self._heads(self.v(x), self.v_dim),
            self._capped(self.igate_preact(x)),
            self._capped(self.fgate_preact(x)),
            eps=self.cell_eps,
        )  # (B, H, N, Dv/H)
        dh = self.v_dim // self.n_heads  # an int, not a traced size: layer_norm needs it
        normed = F.layer_norm(cell, (dh,), eps=self.norm_eps).transpose(1, 2)
        normed = normed.reshape(-1, n, self.v_dim) * self.multihead_norm.weight
        if self.multihead_norm.bias is not None:
            normed = normed + self.multihead_norm.bias
        return self.out_proj(torch.sigmoid(self.ogate_preact(x)) * normed)
