"""Mamba (selective state-space) mixer in plain PyTorch, ``(B, N, D) -> (B, N, D)``.

Mamba-1 as in Gu & Dao (2023): in_proj -> (x, z); x -> causal depthwise conv -> SiLU ->
input-dependent dt, B, C -> selective scan ``h_t = exp(dt_t A) h_{t-1} + dt_t B_t x_t``,
``y_t = C_t h_t + D x_t`` -> gated by SiLU(z) -> out_proj.

Own implementation rather than ``mambapy`` or ``mamba-ssm``: ``mamba-ssm`` needs CUDA,
``mambapy``'s parallel scan exports to ONNX with wrong results (docs/platform-notes.md), and its sequential
scan is the same dozen lines as here. The scan is a Python loop over the tokens, so the
TorchScript exporter unrolls it and the exported graph has the example's sequence length;
a model's sequence length is fixed by its config, so only the batch axis must stay dynamic.

Two forms of the mixer (docs/backbones.md): the reference (training) form, with gradients on
or inside ``layers.reference_forms``, and the inference form, with gradients off (serving,
ONNX export). The inference form keeps derived weights between calls (``DerivedWeights``:
A = -exp(a_log), and x_proj with dt_proj as one matmul; an exported graph keeps the two
apart and writes the softplus out, faster in onnxruntime: docs/backbones.md, "Exported")
and runs :func:`inference_scan`:
still a loop over the tokens, with the states written in place, because at X-IL's lengths
the masked closed form (every pair s <= t at once, an (N, N) exponential per channel and
state) measured several times slower on CPU than the loop (benchmarks/backbones.py,
``scan_*`` keys in results/benchmarks/backbones.json). The two forms agree within float32
rounding (tests/test_backbone_forms.py). Training runs the scan through
:class:`_ScanFunction`, a hand-written backward over blocks of batch rows.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from xil_server.config import MambaConfig
from xil_server.layers import CausalDepthwiseConv1d, DerivedWeights, TwoForms


def selective_scan(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """x, dt (B, N, E); a (E, S); b, c (B, N, S) -> y (B, N, E), sequentially in N.

    Training goes through :class:`_ScanFunction` (a hand-written backward); inference and
    ONNX export run the plain loop, which the exporter unrolls. Both compute the same
    recurrence.
    """
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x, dt, a, b, c)):
        return _ScanFunction.apply(x, dt, a, b, c)
    decay = torch.exp(dt[..., None] * a)  # (B, N, E, S), in (0, 1]: a < 0, dt > 0
    drive = (dt * x)[..., None] * b[:, :, None, :]  # (B, N, E, S)
    decays, drives = decay.unbind(1), drive.unbind(1)
    # h_{-1} = 0, so h_0 = drive_0: no zeros tensor, whose shape the tracer would freeze.
    h = drives[0]
    states = [h]
    for t in range(1, len(drives)):
        h = torch.addcmul(drives[t], decays[t], h)  # decay_t * h_{t-1} + drive_t
        states.append(h)
    hs = torch.stack(states, dim=1)  # (B, N, E, S)
    return (hs * c[:, :, None, :]).sum(-1)


def inference_scan(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """:func:`selective_scan`'s inference form, same arguments and result.

    Eager, the states are written in place into the drive tensor (:func:`_scan_in_place`:
    one ``addcmul_`` per token on views made once, no per-token tensors and no join). The
    tracer drops in-place writes into views, so while exporting the tokens are split off
    with their axis kept and joined once (one Split and one Concat in the graph), and the
    two (B, N, E, S) products are outer products by matmul, ``(E, 1) @ (1, S)`` (exact: one
    product per element): onnxruntime's Mul broadcasting both inputs took 55 us for both at
    the matched Mamba's shapes, its MatMul 23 us, where torch's broadcasting Mul is the
    faster (25 against 34 us). The sum over the state is a matmul ``(E, S) @ (S, 1)`` per
    token in both, its unit axis squeezed (an index exports to a Gather over the last axis,
    which cost about 10 us more per layer in onnxruntime at batch 1).
    """
    if torch.jit.is_tracing():
        ones = torch.ones(1, a.shape[1], dtype=a.dtype, device=a.device)
        decay = torch.exp((dt[..., None] @ ones) * a)  # (B, N, E, S)
        drive = (dt * x)[..., None] @ b[:, :, None, :]  # (B, N, E, S)
        decays, drives = decay.split(1, dim=1), drive.split(1, dim=1)  # N x (B, 1, E, S)
        h = drives[0]  # h_{-1} = 0: no zeros tensor, whose shape the tracer would freeze
        states = [h]
        for t in range(1, len(drives)):
            h = torch.addcmul(drives[t], decays[t], h)
            states.append(h)
        hs = torch.cat(states, dim=1)
    else:
        _, hs = _decays_and_states(x, dt, a, b)
    return (hs @ c[..., None]).squeeze(-1)  # Squeeze in the graph (an index is a Gather)


def softplus(x: torch.Tensor) -> torch.Tensor:
    """F.softplus, written out while tracing as ``relu(x) + log(1 + exp(-|x|))``.

    onnxruntime's Softplus kernel computes one element at a time, where its Exp and Log are
    vectorised: for the matched Mamba's (1, 12, 144) step sizes the one node cost about 15 us
    more than the six (one thread; docs/backbones.md). The two differ by float32 rounding
    (``1 + exp(-|x|)`` is rounded before the log): at most 1.2e-7 times max(1, softplus(x))
    from x = -40 to 40 (tests/test_backbone_forms.py); exp(-|x|) never overflows.
    """
    if torch.jit.is_tracing():
        return F.relu(x) + torch.log(1 + torch.exp(-x.abs()))
    return F.softplus(x)


def _scan_in_place(decay: torch.Tensor, hs: torch.Tensor) -> torch.Tensor:
    """decay, drives (B, N, E, S) -> the states h_t = decay_t h_{t-1} + drive_t, written over
    the drives (h_{-1} = 0, so h_0 is drive_0). The per-token views come from one unbind."""
    states, decays = hs.unbind(1), decay.unbind(1)
    for t in range(1, len(states)):
        states[t].addcmul_(decays[t], states[t - 1])
    return hs


class _ScanFunction(torch.autograd.Function):
    """The selective scan with its backward written out, for training.

    Autograd through the loop keeps every intermediate and allocates a gradient per step.
    Here nothing of size (B, N, E, S) is kept: forward and backward run over ``ROWS`` batch
    rows at a time, so their (ROWS, N, E, S) temporaries stay in the core's cache, and the
    backward recomputes the decays and states of its rows. Backward, with g_t = dL/dh_t
    summed over every later use of h_t: ``g_t = c_t dy_t + decay_{t+1} g_{t+1}``;
    ``d decay_t = g_t h_{t-1}``; ``d drive_t = g_t``. Sums over E or S are matmuls.
    """

    ROWS = 8  # batch 128, the matched Mamba's (12, 144, 16): 8 rows measured fastest

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        dt: torch.Tensor,
        a: torch.Tensor,
        b: torch.Tensor,
        c: torch.Tensor,
    ) -> torch.Tensor:
        # One dtype for all (under bf16 autocast the projections give bf16 and A is float32)
        # and autocast off: the backward runs outside autocast, and its matmuls take one
        # dtype. Autograd casts each returned gradient to its input's dtype.
        dtype = functools.reduce(torch.promote_types, [t.dtype for t in (x, dt, a, b, c)])
        x, dt, a, b, c = (t.to(dtype) for t in (x, dt, a, b, c))
        ctx.save_for_backward(x, dt, a, b, c)
        ys = []
        with torch.autocast(x.device.type, enabled=False):
            for r in _row_blocks(x.shape[0], _ScanFunction.ROWS):
                _, hs = _decays_and_states(x[r], dt[r], a, b[r])
                ys.append((hs @ c[r, :, :, None])[..., 0])
        return torch.cat(ys)

    @staticmethod
    def backward(ctx: Any, dy: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x, dt, a, b, c = ctx.saved_tensors
        dy = dy.to(x.dtype)
        dx, ddt, db, dc = (torch.empty_like(t) for t in (x, dt, b, c))
        da = torch.zeros_like(a)
        for r in _row_blocks(x.shape[0], _ScanFunction.ROWS):
            xr, dtr, br, dyr = x[r], dt[r], b[r], dy[r]
            decay, hs = _decays_and_states(xr, dtr, a, br)
            g = dyr[..., None] * c[r, :, None, :]  # (R, N, E, S): direct use of h_t in y_t
            grads, decays = g.unbind(1), decay.unbind(1)
            for t in range(len(grads) - 2, -1, -1):
                grads[t].addcmul_(decays[t + 1], grads[t + 1])
            dc[r] = (dyr[:, :, None, :] @ hs)[:, :, 0, :]  # sum over E of dy h
            # drive = (dt x) b -> d(dt x) = sum_S g b; db = sum_E g (dt x).
            dtx = (g @ br[..., None])[..., 0]
            db[r] = ((dtr * xr)[:, :, None, :] @ g)[:, :, 0, :]
            # d decay_t = g_t h_{t-1} (t >= 1); decay = exp(dt a) -> d(dt a) = d decay * decay.
            dlog = g[:, 1:] * hs[:, :-1]
            dlog.mul_(decay[:, 1:])
            da += (dlog * dtr[:, 1:, :, None]).sum((0, 1))
            ddt[r] = dtx * xr
            ddt[r, 1:] += dlog.mul_(a).sum(-1)
            dx[r] = dtx * dtr
        return dx, ddt, da, db, dc


def _row_blocks(batch: int, rows: int) -> list[slice]:
    return [slice(start, start + rows) for start in range(0, batch, rows)]


def _decays_and_states(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """x, dt (B, N, E); a (E, S); b (B, N, S) -> decays exp(dt A) and states h, (B, N, E, S)."""
    decay = torch.exp(dt[..., None] * a)  # in (0, 1]: a < 0, dt > 0
    return decay, _scan_in_place(decay, (dt * x)[..., None] * b[:, :, None, :])


class Mamba(TwoForms):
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
        self._fused = DerivedWeights(self._fuse, self)

    @torch.no_grad()
    def _init_dt(self, dt_min: float, dt_max: float) -> None:
        """dt = softplus(dt_proj(.)) starts log-uniform in [dt_min, dt_max], as in Mamba:
        small steps remember long, large ones react fast; a spread covers both."""
        nn.init.uniform_(self.dt_proj.weight, -(self.dt_rank**-0.5), self.dt_rank**-0.5)
        u = torch.rand(self.dt_proj.bias.shape)
        dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus

    def _fuse(self) -> tuple[torch.Tensor, ...]:
        """Derived from the parameters once, not every call: A = -exp(a_log) (E, S), and
        x_proj and dt_proj as one Linear ``x -> [dt before softplus | B | C]`` (weight
        (E + 2S, E), bias): dt_proj(x_proj(x)[:r]) is linear in x, its (E, r) @ (r, E) product
        one (E, E) matrix, which costs nothing extra for the few tokens of an inference call
        and saves a matmul."""
        r = self.dt_rank
        weight = torch.cat([self.dt_proj.weight @ self.x_proj.weight[:r], self.x_proj.weight[r:]])
        bias = torch.cat([self.dt_proj.bias, self.dt_proj.bias.new_zeros(2 * self.d_state)])
        return -torch.exp(self.a_log), weight, bias

    def _project_apart(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """x (B, N, E) -> A (E, S), dt before the softplus (B, N, E), B and C (B, N, S):
        through x_proj's rank-r bottleneck and dt_proj."""
        dt, b, c = self.x_proj(x).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        return -torch.exp(self.a_log), self.dt_proj(dt), b, c

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """u (B, N, D) -> (B, N, D); output t depends on inputs 0..t only."""
        e = self.d_skip.numel()
        x, z = self.in_proj(u).split([e, e], dim=-1)  # 2 x (B, N, E); split: no size maths in ONNX
        x = F.silu(self.conv(x))
        # x_proj and dt_proj apart: the training form, and where a matmul's arithmetic counts
        # more than the number of ops: compiled (torch.compile) and exported (onnxruntime: the
        # fused (E, E) step map's extra multiply-adds cost about 5 us a layer more than the
        # extra MatMul node saves at batch 1; docs/backbones.md). Eager inference fuses them.
        if self.reference or torch.is_grad_enabled() or torch.compiler.is_compiling():
            a, dt, b, c = self._project_apart(x)
            y = selective_scan(x, F.softplus(dt), a, b, c) + x * self.d_skip
            return self.out_proj(y * F.silu(z))
        if torch.jit.is_tracing():
            a, dt, b, c = self._project_apart(x)
        else:
            a, weight, bias = self._fused.get()
            dt, b, c = F.linear(x, weight, bias).split([e, self.d_state, self.d_state], dim=-1)
        y = torch.addcmul(inference_scan(x, softplus(dt), a, b, c), x, self.d_skip)
        return self.out_proj(y * F.silu(z))
