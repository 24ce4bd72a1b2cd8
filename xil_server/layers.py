"""Small torch layers shared by the axes."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn


class NoiseLevelEmbedding(nn.Module):
    """Scalar noise level (B,) -> (B, D): sinusoidal features, then an MLP.

    Heads keep their levels in a small range (about [-2, 2]), so frequencies 1..1000 resolve them.
    """

    freqs: torch.Tensor

    def __init__(self, dim: int, n_freq: int = 64) -> None:
        super().__init__()
        self.register_buffer(
            "freqs", torch.exp(torch.linspace(0.0, math.log(1000.0), n_freq)), persistent=False
        )
        self.mlp = nn.Sequential(nn.Linear(2 * n_freq, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, level: torch.Tensor) -> torch.Tensor:
        angles = level.float()[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


def mlp(
    in_dim: int, hidden: int, out_dim: int, n_layers: int, dropout: float = 0.0
) -> nn.Sequential:
    """``n_layers`` Linear layers with GELU between them."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(n_layers - 1):
        layers += [nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout)]
        width = hidden
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


class CausalDepthwiseConv1d(nn.Conv1d):
    """Depthwise conv over time that sees only the current and earlier tokens,
    ``(B, N, C) -> (B, N, C)``; nn.Conv1d's parameters and initialisation.

    Computed without the convolution kernel, whose setup outweighs the work at X-IL's tens
    of tokens on CPU, in one of two forms measured on this machine's CPU (one thread,
    12 tokens, 144 channels, kernel 4):

    - taps: ``kernel_size`` shifted multiply-adds, one ``addcmul`` each (the first adds the
      bias). Used eagerly with gradients on and from ``WINDOWS_MAX_TOKENS`` tokens on
      (batch 4: 27 us against 30 us for windows; batch 32: 190 against 316);
    - windows: every token's ``kernel_size`` inputs, one multiply and a sum: fewer ops, for
      eager inference calls of a row or two (batch 1: 16 us against 29 us), as one strided
      view (``unfold``). While tracing (ONNX export) always the windows, as one Gather of the
      padded tokens with a constant (N, K) index: five graph nodes (Pad, Gather, Mul,
      ReduceSum, Add) where the taps export to thirteen, about 3 us less per conv in
      onnxruntime at batch 1 (docs/backbones.md).
    """

    WINDOWS_MAX_TOKENS = 32  # batch x tokens up to which the windows form is faster

    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__(channels, channels, kernel_size, groups=channels)
        self._taps = DerivedWeights(self._split_taps, self)

    def _split_taps(self) -> tuple[torch.Tensor, ...]:
        """K contiguous (C,) weights, one per shift; the last multiplies the current token."""
        return self.weight[:, 0, :].T.contiguous().unbind(0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        k, n = self.kernel_size[0], sequence_length(x, 1)
        padded = nn.functional.pad(x, (0, 0, k - 1, 0))  # zeros before the first token
        tracing = torch.jit.is_tracing()
        if tracing or (x.shape[0] * n <= self.WINDOWS_MAX_TOKENS and not torch.is_grad_enabled()):
            # Token t's window: inputs t-K+1 .. t, i.e. padded positions t .. t+K-1.
            if tracing:  # (B, N, K, C), one Gather
                windows, weight, axis = padded[:, _window_index(n, k)], self.weight[:, 0, :].T, 2
            else:  # (B, N, C, K), one strided view
                windows, weight, axis = padded.unfold(1, k, 1), self.weight[:, 0, :], -1
            out = (windows * weight).sum(axis)
            return out if self.bias is None else out + self.bias
        taps = self._taps.get()
        # Shift j is padded[:, j : j + n], written with constant bounds (the end counted from
        # the back): no slice bounds worked out from the length in a compiled graph.
        shifted = [padded[:, j : j - k + 1] for j in range(k - 1)] + [padded[:, k - 1 :]]
        first = shifted[0]
        out = first * taps[0] if self.bias is None else torch.addcmul(self.bias, first, taps[0])
        for j in range(1, k):
            out = torch.addcmul(out, shifted[j], taps[j])
        return out


def sequence_length(x: torch.Tensor, dim: int) -> int:
    """``x.shape[dim]``, a sequence length, as a Python int. Eager it is one already; while
    tracing this makes it a constant of the graph, as the length already is there (causal
    masks, Mamba's unrolled scan, the conv's window index), so the reshapes that take it get
    a constant shape (batch -1) instead of the Shape, Gather, Unsqueeze and Concat nodes that
    work it out. Only the batch axis of an exported graph is dynamic."""
    return int(x.shape[dim])


@functools.lru_cache(maxsize=16)
def later_positions(n: int, device: torch.device) -> torch.Tensor:
    """(N, N) bool, True above the diagonal (s > t: what a causal mask hides), kept per
    (n, device) between calls. Built from numpy, which the tracer does not record, so an
    exported graph holds it as a constant (building it from the length took six nodes)."""
    with torch.inference_mode(False):  # a normal tensor: usable with and without autograd
        return torch.from_numpy(np.triu(np.ones((n, n), dtype=bool), 1)).to(device)


def _window_index(n: int, k: int) -> torch.Tensor:
    """(N, K) int64: row t holds the padded positions t .. t+K-1, token t's window (inputs
    t-K+1 .. t before the padding). Built from numpy, which the tracer does not record, so
    the exported graph holds it as a constant (the sequence length is fixed per model)."""
    return torch.from_numpy(np.arange(n)[:, None] + np.arange(k)[None, :])


class DerivedWeights:
    """Tensors computed from a module's parameters (fused or reshaped weights), kept between
    inference calls and recomputed when any parameter changes.

    A parameter changes in place (optimizer step, ``load_state_dict``) or is replaced
    (``.to(device)``, assigning a new ``nn.Parameter``): the key is each parameter's
    identity, storage address and version counter, so all three are noticed. The modules'
    parameter dicts are collected once (walking ``module.parameters()`` on every call costs
    several microseconds, a noticeable share of a small mixer's call): a submodule added
    after the first call is not seen. While tracing (ONNX export), compiling (torch.compile)
    or with gradients on, ``build`` runs every call: the exporter records the ops on the
    parameters (and folds them into constants, as inductor does in a frozen graph), dynamo
    cannot trace the key's data pointers (a graph break), and autograd sees them.
    """

    def __init__(self, build: Callable[[], tuple[torch.Tensor, ...]], module: nn.Module) -> None:
        self.build = build
        self.module = module
        self.dicts: list[dict[str, nn.Parameter | None]] | None = None
        self.key: tuple[tuple[int, int, int], ...] | None = None
        self.value: tuple[torch.Tensor, ...] = ()

    def get(self) -> tuple[torch.Tensor, ...]:
        if torch.jit.is_tracing() or torch.is_grad_enabled() or torch.compiler.is_compiling():
            return self.build()
        if self.dicts is None:
            self.dicts = [m._parameters for m in self.module.modules()]
        key = tuple(
            (id(p), p.data_ptr(), p._version)
            for params in self.dicts
            for p in params.values()
            if p is not None
        )
        if key != self.key:
            self.value, self.key = self.build(), key
        return self.value


class TwoForms(nn.Module):
    """A mixer with a fast inference form and its reference (training) form; ``forward``
    takes the reference one when gradients are on or while :func:`reference_forms` is
    active. The two agree within float32 rounding (tests/test_backbone_forms.py). Under
    torch.compile a mixer may trace a third form, fast there (docs/backbones.md; checked
    against eager by tests/test_compile.py)."""

    reference: bool = False


@contextmanager
def reference_forms() -> Iterator[None]:
    """Every :class:`TwoForms` mixer runs its reference form inside the block (inference
    included, and ONNX export): for comparing the forms, in the tests and benchmarks."""
    TwoForms.reference = True
    try:
        yield
    finally:
        TwoForms.reference = False
