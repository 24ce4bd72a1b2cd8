"""Backbone and encoder-decoder contracts beyond the generic ones in test_policy_contract:
causality of every causal mixer, the mLSTM parallel form against its recurrence, the
encoder-decoder's encode-once split, cross-attention's backbone check, parameter matching."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from tests.conftest import SPEC, observation, randomize, tiny_config, write_model
from xil_server.backbones import BACKBONES, match_parameters, mixer_parameters
from xil_server.backbones.mamba import selective_scan
from xil_server.backbones.xlstm import mlstm_parallel
from xil_server.config import MambaConfig, TransformerConfig, XLSTMConfig
from xil_server.layers import CausalDepthwiseConv1d
from xil_server.policy import Policy
from xil_server.runtime.engine import load_engine

BACKBONE_CONFIGS = {c.model_fields["type"].default: c for c in BACKBONES.config_types()}


def randomized(module: nn.Module, seed: int = 0) -> nn.Module:
    """Non-zero weights everywhere (zero-initialised gates would hide a dependence)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.2)
    return module.eval()


@pytest.mark.parametrize("backbone", list(BACKBONE_CONFIGS))
def test_causal_mixers_do_not_look_ahead(backbone: str) -> None:
    cfg = BACKBONE_CONFIGS[backbone]()
    if not getattr(cfg, "causal", True):
        pytest.skip("not causal at its defaults")
    mixer = randomized(BACKBONES.build(cfg, 16))
    x = torch.randn(2, 9, 16)
    changed = x.clone()
    changed[:, 5] += 1.0  # a later token
    with torch.no_grad():
        a, b = mixer(x), mixer(changed)
    assert a.shape == x.shape
    torch.testing.assert_close(a[:, :5], b[:, :5], rtol=0, atol=1e-6)  # earlier: untouched
    assert (a[:, 5:] - b[:, 5:]).abs().amax() > 1e-3  # the change does reach later outputs


def test_causal_conv_equals_a_left_padded_conv1d() -> None:
    conv = randomized(CausalDepthwiseConv1d(6, 4))
    x = torch.randn(2, 9, 6)
    padded = F.pad(x.transpose(1, 2), (3, 0))  # (B, C, 3 + N)
    expected = F.conv1d(padded, conv.weight, conv.bias, groups=6).transpose(1, 2)
    with torch.no_grad():
        torch.testing.assert_close(conv(x), expected)


def test_selective_scan_equals_the_recurrence_written_out() -> None:
    """h_t = exp(dt_t a) h_{t-1} + dt_t b_t x_t, y_t = c_t . h_t, one element at a time,
    values and gradients (the vectorised scan is what training differentiates)."""
    gen = torch.Generator().manual_seed(0)
    bsz, n, e, s = 2, 5, 3, 4
    x, dt = torch.randn(bsz, n, e, generator=gen), torch.rand(bsz, n, e, generator=gen)
    a = -torch.rand(e, s, generator=gen) - 0.1
    b, c = torch.randn(bsz, n, s, generator=gen), torch.randn(bsz, n, s, generator=gen)
    inputs = [t.requires_grad_() for t in (x, dt, a, b, c)]
    y = selective_scan(*inputs)
    want = torch.zeros(bsz, n, e)
    for i in range(bsz):
        for j in range(e):
            for k in range(s):
                h = torch.tensor(0.0)
                for t in range(n):
                    h = torch.exp(dt[i, t, j] * a[j, k]) * h + dt[i, t, j] * b[i, t, k] * x[i, t, j]
                    want[i, t, j] = want[i, t, j] + c[i, t, k] * h
    torch.testing.assert_close(y, want, rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # inference and export take the plain loop, training the Function
        torch.testing.assert_close(selective_scan(x, dt, a, b, c), want, rtol=1e-5, atol=1e-6)
    weights = torch.randn(bsz, n, e, generator=gen)
    got = torch.autograd.grad((y * weights).sum(), inputs)
    expected = torch.autograd.grad((want * weights).sum(), inputs)
    for g, w in zip(got, expected, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5)


def test_mlstm_parallel_form_equals_the_recurrence() -> None:
    """h_t = C_t q_t / max(|n_t . q_t|, 1), C_t = f C + i v k^T, n_t = f n + i k (k / sqrt(d))."""
    gen = torch.Generator().manual_seed(0)
    b, h, n, d = 2, 3, 6, 4
    q, k, v = (torch.randn(b, h, n, d, generator=gen, dtype=torch.float64) for _ in range(3))
    i_pre = torch.randn(b, h, n, generator=gen, dtype=torch.float64) * 2
    f_pre = torch.randn(b, h, n, generator=gen, dtype=torch.float64) * 2
    parallel = mlstm_parallel(q, k, v, i_pre, f_pre, eps=0.0)
    ks = k / d**0.5
    c = torch.zeros(b, h, d, d, dtype=torch.float64)
    norm = torch.zeros(b, h, d, dtype=torch.float64)
    for t in range(n):
        f, i = torch.sigmoid(f_pre[..., t, None]), torch.exp(i_pre[..., t, None])
        c = f[..., None] * c + i[..., None] * v[..., t, :, None] * ks[..., t, None, :]
        norm = f * norm + i * ks[..., t, :]
        qt = q[..., t, :]
        denom = torch.clamp((norm * qt).sum(-1, keepdim=True).abs(), min=1.0)
        torch.testing.assert_close(parallel[..., t, :], (c @ qt[..., None])[..., 0] / denom)


def encoder_decoder_config(backbone: str, cross_attention: bool = False):  # type: ignore[no-untyped-def]
    extra = {"n_heads": 2} if backbone == "transformer" else {}
    return tiny_config(
        backbone={"type": backbone, **extra},
        architecture={
            "type": "encoder_decoder",
            "n_encoder_layers": 1,
            "n_decoder_layers": 2,
            "cross_attention": cross_attention,
        },
    )


ENCODER_DECODERS = [(b, False) for b in BACKBONE_CONFIGS] + [("transformer", True)]


@pytest.mark.parametrize(("backbone", "cross_attention"), ENCODER_DECODERS)
def test_encoder_decoder_context_is_what_the_decoder_reads(
    backbone: str, cross_attention: bool
) -> None:
    cfg = encoder_decoder_config(backbone, cross_attention)
    policy = randomize(Policy(cfg, SPEC)).eval()
    obs = {k: torch.from_numpy(v) for k, v in observation(SPEC, (3, cfg.obs_history)).items()}
    other = {k: torch.from_numpy(v) for k, v in observation(SPEC, (3, 2), seed=1).items()}
    x = torch.randn(3, cfg.chunk, SPEC.action_dim)
    with torch.no_grad():
        context = policy.encode(obs)
        n_obs = sum(e.n_tokens for e in policy.encoders)
        assert context.shape == (3, n_obs + 1 if cross_attention else 1, cfg.dim)
        # A cached context serves every step: the same as encoding again for each one.
        for level in (-1.0, 0.0, 1.5):
            lv = torch.full((3,), level)
            cached = policy.denoise(context, x, lv)
            fresh = policy.denoise(policy.encode(obs), x, lv)
            torch.testing.assert_close(cached, fresh, rtol=0, atol=0)
        # The decoder really is conditioned on the observations through the context.
        changed = policy.denoise(policy.encode(other), x, torch.zeros(3))
        assert (changed - policy.denoise(context, x, torch.zeros(3))).abs().amax() > 1e-3


@pytest.mark.parametrize(("backbone", "cross_attention"), [("mamba", False), ("transformer", True)])
def test_encoder_runs_once_per_request(
    tmp_path: Path, backbone: str, cross_attention: bool
) -> None:
    engine = load_engine(
        write_model(tmp_path / "m", encoder_decoder_config(backbone, cross_attention))
    )
    architecture = engine.runtime.policy.architecture  # type: ignore[attr-defined]
    calls = {"encoder": 0, "decoder": 0}
    for name in calls:
        block = getattr(architecture, name)[0]
        block.register_forward_hook(lambda *_, name=name: calls.__setitem__(name, calls[name] + 1))
    obs = observation(SPEC, (2, 2))
    engine.predict(obs, 4, [np.random.default_rng(s) for s in (0, 1)])
    assert calls == {"encoder": 1, "decoder": 4}  # one request, four denoising steps


@pytest.mark.parametrize("backbone", [b for b in BACKBONE_CONFIGS if b != "transformer"])
def test_cross_attention_needs_the_transformer(backbone: str) -> None:
    with pytest.raises(ValueError, match="needs the transformer backbone") as info:
        Policy(encoder_decoder_config(backbone, cross_attention=True), SPEC)
    message = str(info.value)
    assert "backbone.type='transformer'" in message and "cross_attention=false" in message


def test_mixers_at_their_defaults_have_comparable_sizes() -> None:
    counts = {name: mixer_parameters(cfg(), 128) for name, cfg in BACKBONE_CONFIGS.items()}
    assert max(counts.values()) <= 2 * min(counts.values()), counts
    # The count is the built module's, not a formula that could drift from it.
    assert counts["mamba"] == sum(
        p.numel() for p in BACKBONES.build(MambaConfig(), 128).parameters()
    )


@pytest.mark.parametrize("cfg", [MambaConfig(), XLSTMConfig()], ids=["mamba", "xlstm"])
def test_match_parameters_meets_the_transformer(cfg: MambaConfig | XLSTMConfig) -> None:
    target = mixer_parameters(TransformerConfig(), 128)
    matched = match_parameters(cfg, 128, target)
    assert type(matched) is type(cfg)
    assert abs(mixer_parameters(matched, 128) - target) <= 0.1 * target
    with pytest.raises(ValueError, match="no width knob"):
        match_parameters(TransformerConfig(), 128, target)
