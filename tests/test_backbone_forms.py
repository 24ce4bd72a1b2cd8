"""The inference forms of the Mamba and xLSTM mixers against their reference (training)
forms: outputs within 1e-5 over sequence lengths, batch sizes, random weights and extreme
gates; fused weights follow the parameters; the exported graph keeps the batch axis dynamic."""

from __future__ import annotations

from pathlib import Path

import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from benchmarks.backbones import closed_form_scan
from xil_server.backbones import BACKBONES
from xil_server.backbones.mamba import (
    Mamba,
    _ScanFunction,
    inference_scan,
    selective_scan,
)
from xil_server.backbones.mamba import softplus as mamba_softplus
from xil_server.backbones.transformer import CrossAttention, SelfAttention
from xil_server.backbones.xlstm import MLSTM
from xil_server.config import MambaConfig, TransformerConfig, XLSTMConfig
from xil_server.layers import CausalDepthwiseConv1d, reference_forms

CONFIGS = {"mamba": MambaConfig(expand=1.125), "xlstm": XLSTMConfig(proj_factor=1.25)}
DIM = 32


def mixer(name: str, seed: int, scale: float = 0.3) -> nn.Module:
    """Random weights everywhere (zero-initialised gates would hide a difference)."""
    module = BACKBONES.build(CONFIGS[name], DIM)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * scale)
    return module.eval()


def assert_agree(fast: torch.Tensor, reference: torch.Tensor) -> None:
    """Within 1e-5 of the reference, relative to the output's scale where that exceeds 1:
    at extreme gates outputs reach 1e5, and float32 rounding alone is then above 1e-5."""
    scale = max(1.0, reference.abs().amax().item())
    assert (fast - reference).abs().amax().item() <= 1e-5 * scale


def both_forms(module: nn.Module, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    with torch.no_grad():
        fast = module(u)
        with reference_forms():
            reference = module(u)
    return fast, reference


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize(("batch", "n"), [(1, 1), (1, 12), (3, 2), (2, 12), (4, 31)])
def test_inference_form_equals_the_reference(name: str, batch: int, n: int) -> None:
    for seed in range(3):
        module = mixer(name, seed)
        u = torch.randn(batch, n, DIM, generator=torch.Generator().manual_seed(seed))
        fast, reference = both_forms(module, u)
        assert reference.abs().amax() > 1e-2  # a real signal, not two zeros
        assert_agree(fast, reference)


@pytest.mark.parametrize("dt_bias", [-20.0, 0.0, 8.0, 30.0])
def test_mamba_forms_agree_at_extreme_steps(dt_bias: float) -> None:
    """dt = softplus(. + bias): about 2e-9 (nothing decays, nothing is written) to about 30
    (exp(dt A) underflows to 0: the state is only the current token's drive)."""
    module = mixer("mamba", 0)
    assert isinstance(module, Mamba)
    with torch.no_grad():
        module.dt_proj.bias.fill_(dt_bias)
        module.a_log.copy_(torch.linspace(-3.0, 4.0, module.a_log.numel()).view_as(module.a_log))
    u = torch.randn(2, 12, DIM, generator=torch.Generator().manual_seed(1)) * 3
    fast, reference = both_forms(module, u)
    assert torch.isfinite(fast).all()
    assert_agree(fast, reference)


@pytest.mark.parametrize("gate_bias", [-30.0, 0.0, 30.0])
def test_xlstm_forms_agree_at_extreme_gates(gate_bias: float) -> None:
    """Input and forget gates far out in either direction (the cell's stabiliser at work)."""
    module = mixer("xlstm", 0)
    assert isinstance(module, MLSTM)
    with torch.no_grad():
        module.igate.bias.fill_(gate_bias)
        module.fgate.bias.fill_(-gate_bias)
    u = torch.randn(2, 12, DIM, generator=torch.Generator().manual_seed(2)) * 3
    fast, reference = both_forms(module, u)
    assert torch.isfinite(fast).all()
    assert_agree(fast, reference)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_weights_follow_the_parameters(name: str) -> None:
    """The inference form keeps weights derived from the parameters between calls: a new
    state dict (as a checkpoint load) or an in-place update (as an optimizer step) must show."""
    module = mixer(name, 0)
    u = torch.randn(1, 12, DIM, generator=torch.Generator().manual_seed(4))
    both_forms(module, u)  # derive and keep
    module.load_state_dict(mixer(name, 1).state_dict())
    fast, reference = both_forms(module, u)
    assert_agree(fast, reference)
    with torch.no_grad():
        next(module.parameters()).mul_(1.5)
    fast, reference = both_forms(module, u)
    assert_agree(fast, reference)
    # A parameter replaced by a new one (assignment, as some loaders do) must show too.
    first = next(module.children())
    assert isinstance(first, nn.Linear)
    first.weight = nn.Parameter(first.weight.detach() * -0.5)
    fast, reference = both_forms(module, u)
    assert_agree(fast, reference)


class _Wrapped(nn.Module):
    def __init__(self, inner: nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.inner(u)


def exported(module: nn.Module, example: torch.Tensor, path: Path) -> ort.InferenceSession:
    """``module`` (one input, one output) exported as xil_server/export/onnx.py does
    (TorchScript exporter, gradients off, a dynamic batch axis) and loaded in onnxruntime."""
    with torch.no_grad():
        torch.onnx.export(
            _Wrapped(module), (example,), str(path),
            input_names=["u"], output_names=["y"], opset_version=17, dynamo=False,
            dynamic_axes={"u": {0: "batch"}, "y": {0: "batch"}},
        )  # fmt: skip
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", list(CONFIGS))
def test_exported_inference_form_matches_torch_at_another_batch(name: str, tmp_path: Path) -> None:
    """Exported at example batch 2, then run at batch 3 against the in-memory module's
    reference form."""
    module = mixer(name, 0)
    session = exported(module, torch.randn(2, 12, DIM), tmp_path / f"{name}.onnx")
    u = torch.randn(3, 12, DIM, generator=torch.Generator().manual_seed(3))
    (got,) = session.run(None, {"u": u.numpy()})
    _, reference = both_forms(module, u)
    assert_agree(torch.from_numpy(got), reference)


class _CrossOnPrefix(nn.Module):
    """Cross-attention from the sequence to its first five tokens, doubled: a memory of
    another length than the queries', from the one input the export helper takes."""

    def __init__(self, inner: CrossAttention) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.inner(u, u[:, :5] * 2)


@pytest.mark.parametrize("kind", ["causal", "full", "cross"])
def test_exported_attention_matches_scaled_dot_product_attention(kind: str, tmp_path: Path) -> None:
    """The Transformer's attention as traced (transformer.attention written out: a constant
    scale and causal mask, softmax) exported at batch 2 and run at batch 3, against the
    in-memory module, which runs F.scaled_dot_product_attention."""
    torch.manual_seed(4)
    cfg = TransformerConfig(causal=kind == "causal")
    module = (
        _CrossOnPrefix(CrossAttention(cfg, DIM)) if kind == "cross" else SelfAttention(cfg, DIM)
    )
    session = exported(module.eval(), torch.randn(2, 12, DIM), tmp_path / f"{kind}.onnx")
    u = torch.randn(3, 12, DIM, generator=torch.Generator().manual_seed(5))
    (got,) = session.run(None, {"u": u.numpy()})
    with torch.no_grad():
        want = module(u)
    assert_agree(torch.from_numpy(got), want)


def test_exported_softplus_is_softplus_without_its_node(tmp_path: Path) -> None:
    """Mamba's step sizes exported (mamba.softplus while tracing: relu(x) + log(1 + exp(-|x|)),
    no Softplus node, which onnxruntime runs one element at a time) against F.softplus, from
    where softplus is exp(x) to where it is x: within two float32 ulps of max(1, softplus)."""

    class Softplus(nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return mamba_softplus(x)

    session = exported(Softplus(), torch.randn(2, 1), tmp_path / "softplus.onnx")
    graph = onnx.load(str(tmp_path / "softplus.onnx")).graph
    assert "Softplus" not in {node.op_type for node in graph.node}
    x = torch.linspace(-40.0, 40.0, 400_001)[:, None]  # the batch axis is dynamic
    (got,) = session.run(None, {"u": x.numpy()})
    want = F.softplus(x.double())
    error = (torch.from_numpy(got).double() - want).abs() / want.clamp(min=1.0)
    assert error.max().item() <= 2 * 2.0**-23


@pytest.mark.parametrize("dt_scale", [1e-6, 0.1, 100.0])
def test_benchmarked_closed_form_scan_equals_the_loop(dt_scale: float) -> None:
    """The closed form benchmarks/backbones.py times against the loop: the same scan, with no
    inf * 0 where exp(dt A) underflows (the upper triangle is masked before exp)."""
    gen = torch.Generator().manual_seed(5)
    x, dt = torch.randn(2, 9, 6, generator=gen), torch.rand(2, 9, 6, generator=gen) * dt_scale
    a = -torch.rand(6, 4, generator=gen) * 16 - 0.1
    b, c = torch.randn(2, 9, 4, generator=gen), torch.randn(2, 9, 4, generator=gen)
    with torch.no_grad():
        want = selective_scan(x, dt, a, b, c)
        for form in (closed_form_scan, inference_scan):
            got = form(x, dt, a, b, c)
            assert torch.isfinite(got).all()
            assert_agree(got, want)


def scan_by_autograd(
    x: torch.Tensor, dt: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """The recurrence token by token with autograd through every op: what the training
    form's hand-written backward must reproduce."""
    h = torch.zeros(x.shape[0], x.shape[2], a.shape[1])
    ys = []
    for t in range(x.shape[1]):
        h = torch.exp(dt[:, t, :, None] * a) * h + (dt[:, t] * x[:, t])[..., None] * b[:, t, None]
        ys.append((h * c[:, t, None]).sum(-1))
    return torch.stack(ys, dim=1)


@pytest.mark.parametrize("dt_scale", [1e-6, 0.3, 100.0])
def test_training_scan_equals_autograd_through_the_recurrence(dt_scale: float) -> None:
    """Values and all five gradients, at a batch that spans three of the training scan's row
    blocks (the last one partial), from negligible steps to steps where exp(dt A) is 0."""
    batch = 2 * _ScanFunction.ROWS + 3
    gen = torch.Generator().manual_seed(6)
    x, dt = torch.randn(batch, 7, 5, generator=gen), torch.rand(batch, 7, 5, generator=gen)
    a = -torch.rand(5, 3, generator=gen) * 16 - 0.1
    b, c = torch.randn(batch, 7, 3, generator=gen), torch.randn(batch, 7, 3, generator=gen)
    dy = torch.randn(batch, 7, 5, generator=gen)
    inputs = (x, dt * dt_scale, a, b, c)
    results = []
    for scan in (selective_scan, scan_by_autograd):
        leaves = [t.clone().requires_grad_() for t in inputs]
        y = scan(*leaves)
        y.backward(dy)
        results.append([y.detach(), *(t.grad for t in leaves)])
    for got, want in zip(*results, strict=True):
        assert got is not None and want is not None
        assert torch.isfinite(got).all()
        assert_agree(got, want)


def test_training_scan_keeps_no_state_sized_tensor_for_backward() -> None:
    """The backward recomputes the states of each row block: what autograd holds between
    forward and backward is the inputs, not the (B, N, E, S) states (14 MB per layer at
    batch 128 for the matched Mamba)."""
    gen = torch.Generator().manual_seed(7)
    x, dt = torch.randn(4, 6, 5, generator=gen), torch.rand(4, 6, 5, generator=gen)
    a = -torch.rand(5, 3, generator=gen)
    b, c = torch.randn(4, 6, 3, generator=gen), torch.randn(4, 6, 3, generator=gen)
    leaves = [t.requires_grad_() for t in (x, dt, a, b, c)]
    y = selective_scan(*leaves)
    saved = y.grad_fn.saved_tensors  # type: ignore[union-attr]
    assert saved and max(t.numel() for t in saved) < x.numel() * a.shape[1]


def causal_conv_case(batch: int) -> tuple[CausalDepthwiseConv1d, torch.Tensor, torch.Tensor]:
    """A conv, an input (batch, 12, 6) and F.conv1d's answer on the left-padded input."""
    conv = CausalDepthwiseConv1d(6, 4)
    x = torch.randn(batch, 12, 6, generator=torch.Generator().manual_seed(batch))
    want = F.conv1d(F.pad(x.transpose(1, 2), (3, 0)), conv.weight, conv.bias, groups=6)
    return conv, x, want.transpose(1, 2).detach()


@pytest.mark.parametrize("batch", [1, 2, 3, 5])
@pytest.mark.parametrize("grad", [False, True])
def test_causal_conv_forms_equal_the_convolution(batch: int, grad: bool) -> None:
    """Both eager forms of the depthwise causal conv (windows for an inference call of a row
    or two, taps otherwise) against F.conv1d on the left-padded input."""
    assert batch * 12 > CausalDepthwiseConv1d.WINDOWS_MAX_TOKENS or batch <= 2
    conv, x, want = causal_conv_case(batch)
    with torch.set_grad_enabled(grad):
        got = conv(x)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("batch", [1, 3, 5])
def test_exported_causal_conv_equals_the_convolution(batch: int, tmp_path: Path) -> None:
    """The traced form (windows by one Gather with a constant index), exported at batch 2
    and run at other batch sizes in onnxruntime, against F.conv1d."""
    conv, x, want = causal_conv_case(batch)
    session = exported(conv, torch.randn(2, 12, 6), tmp_path / "conv.onnx")
    (got,) = session.run(None, {"u": x.numpy()})
    torch.testing.assert_close(torch.from_numpy(got), want, rtol=1e-5, atol=1e-6)


def test_mlstm_output_norm_is_the_groupnorm_per_head() -> None:
    """The block's per-head norm, computed as a layer norm per head plus the affine, against
    its nn.GroupNorm (one group per head) applied to every token's (E,) vector."""
    module = mixer("xlstm", 3)
    assert isinstance(module, MLSTM)
    gen = torch.Generator().manual_seed(8)
    heads, e = module.n_heads, module.skip.numel()
    cell = torch.randn(2, heads, 12, e // heads, generator=gen) * 4 + 1
    xc, z = torch.randn(2, 12, e, generator=gen), torch.randn(2, 12, e, generator=gen)
    with torch.no_grad():
        got = module._output(cell, xc, z)
        normed = module.norm(cell.transpose(1, 2).reshape(24, e)).view(2, 12, e)
        want = module.down((normed + module.skip * xc) * F.silu(z))
    assert_agree(got, want)


def test_mamba_trains_under_bf16_autocast() -> None:
    """Training with ``bf16: true`` runs the mixer under CPU autocast: the projections give
    bfloat16 while A stays float32, and the scan's backward runs outside autocast. Its
    gradients must come back (in each parameter's dtype) and be those of float32 training up
    to bfloat16 rounding."""
    module = mixer("mamba", 0, scale=0.1).train()
    u = torch.randn(3, 12, DIM, generator=torch.Generator().manual_seed(9))
    grads = []
    for enabled in (False, True):
        module.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=enabled):
            y = module(u)
        y.float().square().mean().backward()
        grads.append([p.grad.clone() for p in module.parameters() if p.grad is not None])
    full, half = grads
    assert len(full) == len(half) == len(list(module.parameters()))
    for want, got in zip(full, half, strict=True):
        assert got.dtype == torch.float32 and torch.isfinite(got).all()
        assert (got - want).abs().amax() <= 0.05 * want.abs().amax() + 1e-6
