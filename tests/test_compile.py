"""torch.compile on CPU (inductor, weights frozen: ``torch_runtime.compile_for_inference``) of
the Mamba and xLSTM mixers and of whole policies, against eager: within 1e-5, one graph with no
graph break, no recompile on later calls of the same shape, and through PolicyEngine the same
actions for the same seed, for two models of one architecture with different weights in one
process (a frozen graph holds its model's weights). Tiny sizes: about 25 s on one CPU core."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch._dynamo
from torch import nn

from tests.conftest import SPEC, observation, tiny_config, write_model
from tests.test_backbone_forms import CONFIGS, DIM, assert_agree, mixer
from xil_server.backbones.mamba import Mamba
from xil_server.backbones.xlstm import MLSTM
from xil_server.layers import reference_forms
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.runtime.torch_runtime import compile_for_inference

CPU = torch.device("cpu")


def extreme(module: nn.Module) -> nn.Module:
    """Steps and gates far out, as the forms' tests (tests/test_backbone_forms.py)."""
    with torch.no_grad():
        if isinstance(module, Mamba):
            module.dt_proj.bias.fill_(8.0)
            module.a_log.copy_(
                torch.linspace(-3.0, 4.0, module.a_log.numel()).view_as(module.a_log)
            )
        elif isinstance(module, MLSTM):
            module.igate.bias.fill_(30.0)
            module.fgate.bias.fill_(-30.0)
    return module


@pytest.mark.parametrize("name", list(CONFIGS))
# Batch 4: 48 tokens, the causal conv's taps form (layers.CausalDepthwiseConv1d), whose kept
# weights a compiled graph must rebuild instead of comparing their keys (a graph break).
@pytest.mark.parametrize(("batch", "far_out"), [(1, False), (1, True), (4, False)])
def test_compiled_mixer_equals_eager_in_one_graph(name: str, batch: int, far_out: bool) -> None:
    module = mixer(name, 0)
    if far_out:
        extreme(module)
    u = torch.randn(batch, 12, DIM, generator=torch.Generator().manual_seed(3)) * 3
    with torch.inference_mode():
        eager = module(u)  # keeps derived weights: a compiled graph must not compare their keys
        with reference_forms():
            reference = module(u)
        torch._dynamo.utils.counters.clear()
        compiled = compile_for_inference(module, "default", CPU)
        got = compiled(u)
        assert not torch._dynamo.utils.counters["graph_break"], "graph breaks in the mixer"
        with torch._dynamo.config.patch(error_on_recompile=True):
            again = compiled(u)
    assert torch.isfinite(got).all()
    assert_agree(got, eager)
    assert_agree(got, reference)
    torch.testing.assert_close(again, got, rtol=0, atol=0)


def predict(engine: PolicyEngine, seed: int = 5) -> np.ndarray:
    obs = {k: v[None] for k, v in observation(SPEC, (2,), seed=1).items()}  # batch 1
    return engine.predict(obs, 4, [np.random.default_rng(seed)]).actions


@pytest.mark.parametrize("backbone", [{"type": "mamba", "expand": 1.5}, {"type": "xlstm"}])
def test_compiled_policy_gives_eager_actions(tmp_path: Path, backbone: dict[str, object]) -> None:
    config = tiny_config(backbone=backbone)
    paths = [write_model(tmp_path / f"m{seed}", config, seed=seed) for seed in (0, 1)]
    eager = [predict(load_engine(path)) for path in paths]
    assert np.abs(eager[0] - eager[1]).max() > 1e-3  # the two models differ
    compiled = [load_engine(path, compile="default") for path in paths]
    for engine, want in zip(compiled, eager, strict=True):
        np.testing.assert_allclose(predict(engine), want, rtol=0, atol=1e-5)
    with torch._dynamo.config.patch(error_on_recompile=True):
        for engine, want in zip(compiled, eager, strict=True):
            np.testing.assert_allclose(predict(engine), want, rtol=0, atol=1e-5)
            assert np.abs(predict(engine, seed=6) - want).max() > 1e-3  # the seed counts
