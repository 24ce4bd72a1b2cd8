"""The same contract for every registered member of every axis: build from config, forward
shapes, a few training steps reduce the loss, save -> load reproduces the actions, and every
head samples at 1, 4 and 16 steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import (
    ENCODER_CASES,
    ENCODER_EXAMPLES,
    SPEC,
    VISION_SPEC,
    fake_data,
    instructions,
    observation,
    tiny_config,
    write_model,
)
from xil_server.architectures import ARCHITECTURES
from xil_server.backbones import BACKBONES
from xil_server.config import PolicyConfig
from xil_server.encoders import ENCODERS
from xil_server.heads import HEADS
from xil_server.normalization import Normalizer
from xil_server.policy import Policy
from xil_server.runtime.engine import load_engine
from xil_server.samplers import StepRangeError

# One default-constructible config per registered member (type field only).
BACKBONE_TYPES = [c.model_fields["type"].default for c in BACKBONES.config_types()]
ARCHITECTURE_TYPES = [c.model_fields["type"].default for c in ARCHITECTURES.config_types()]
HEAD_TYPES = [c.model_fields["type"].default for c in HEADS.config_types()]
ENCODER_TYPES = [c.model_fields["type"].default for c in ENCODERS.config_types()]


# One example per registered head, each allowing up to 16 steps where it has steps.
HEAD_EXAMPLES: dict[str, dict[str, object]] = {
    "beso": {"type": "beso", "max_steps": 16},
    "ddpm": {"type": "ddpm", "train_timesteps": 16},
    "rf": {"type": "rf", "max_steps": 16},
    "bc": {"type": "bc"},
}


def combo(backbone: str, architecture: str, head: str) -> PolicyConfig:
    # Backbone- and architecture-specific fields; a member not listed runs at its defaults.
    # The Transformer encoder-decoder runs with cross-attention, its superset variant.
    backbones: dict[str, dict[str, object]] = {"transformer": {"n_heads": 2}}
    architectures: dict[str, dict[str, object]] = {
        "decoder_only": {"n_layers": 2},
        "encoder_decoder": {
            "n_encoder_layers": 1,
            "n_decoder_layers": 2,
            "cross_attention": backbone == "transformer",
        },
    }
    return tiny_config(
        backbone={"type": backbone, **backbones.get(backbone, {})},
        architecture={"type": architecture, **architectures.get(architecture, {})},
        head=HEAD_EXAMPLES[head],
    )


COMBOS = [(b, a, h) for b in BACKBONE_TYPES for a in ARCHITECTURE_TYPES for h in HEAD_TYPES]


def test_every_axis_has_members() -> None:
    assert ENCODER_TYPES and BACKBONE_TYPES and ARCHITECTURE_TYPES and HEAD_TYPES
    assert set(ENCODER_TYPES) == set(ENCODER_EXAMPLES), "add an example for each new encoder"
    assert set(HEAD_TYPES) == set(HEAD_EXAMPLES), "add an example for each new head"


ENCODER_CASE_NAMES = list(ENCODER_CASES)


def encoder_config(case: str) -> PolicyConfig:
    return tiny_config(encoders=ENCODER_CASES[case])


def torch_obs(spec, lead: tuple[int, ...], seed: int = 0) -> dict[str, torch.Tensor]:  # type: ignore[no-untyped-def]
    return {k: torch.from_numpy(v) for k, v in observation(spec, lead, seed).items()}


@pytest.mark.parametrize("encoder", ENCODER_CASE_NAMES)
def test_encoder_declares_its_tokens(encoder: str) -> None:
    cfg = encoder_config(encoder)
    policy = Policy(cfg, VISION_SPEC)
    texts = instructions(cfg, 3)
    obs = policy.with_language(torch_obs(VISION_SPEC, (3, cfg.obs_history)), texts)
    for enc in policy.encoders:
        tokens = enc(obs)
        assert tokens.shape == (3, enc.n_tokens, cfg.dim)  # declared, not discovered
    pred = policy.denoise(policy.encode(obs), torch.randn(3, cfg.chunk, 7), torch.zeros(3))
    assert pred.shape == (3, cfg.chunk, 7)


# FiLM-ResNet trains as the ResNet does (30 s more on two cores); that its FiLM layers learn is
# tests/test_language.py::test_film_layers_get_gradients.
@pytest.mark.parametrize("encoder", [c for c in ENCODER_CASE_NAMES if c != "resnet_film"])
def test_encoder_training_steps_reduce_loss(encoder: str) -> None:
    torch.manual_seed(0)
    cfg = encoder_config(encoder)
    policy = Policy(cfg, VISION_SPEC)
    obs = torch_obs(VISION_SPEC, (8, cfg.obs_history))
    actions = torch.rand(8, cfg.chunk, 7) * 2 - 1
    assert_training_reduces_loss(
        policy, obs, actions, steps=30, probes=4, texts=instructions(cfg, 8)
    )


def assert_training_reduces_loss(
    policy: Policy,
    obs: dict[str, torch.Tensor],
    actions: torch.Tensor,
    steps: int,
    probes: int,
    texts: list[str] | None = None,
) -> None:
    """A few AdamW steps on one fixed batch cut the loss by at least 20 %."""
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)

    def mean_loss() -> float:
        torch.manual_seed(123)  # the same noise draws before and after training
        with torch.no_grad():
            return float(np.mean([policy.loss(obs, actions, texts).item() for _ in range(probes)]))

    before = mean_loss()
    for _ in range(steps):
        loss = policy.loss(obs, actions, texts)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert mean_loss() < 0.8 * before


@pytest.mark.parametrize("encoder", ENCODER_CASE_NAMES)
def test_encoder_save_load_reproduces_actions(tmp_path: Path, encoder: str) -> None:
    cfg = encoder_config(encoder)
    path = write_model(tmp_path / "m", cfg, VISION_SPEC)
    obs = observation(VISION_SPEC, (2, cfg.obs_history))
    texts = instructions(cfg, 2)
    a = load_engine(path).predict(obs, 4, [np.random.default_rng(s) for s in (1, 2)], texts)
    b = load_engine(path).predict(obs, 4, [np.random.default_rng(s) for s in (1, 2)], texts)
    np.testing.assert_array_equal(a.actions, b.actions)


@pytest.mark.parametrize(("backbone", "architecture", "head"), COMBOS)
def test_forward_shapes(backbone: str, architecture: str, head: str) -> None:
    cfg = combo(backbone, architecture, head)
    policy = Policy(cfg, SPEC)
    obs = {k: torch.from_numpy(v) for k, v in observation(SPEC, (3, cfg.obs_history)).items()}
    context = policy.encode(obs)
    assert context.shape[0] == 3
    x = torch.randn(3, cfg.chunk, SPEC.action_dim)
    pred = policy.denoise(context, x, torch.zeros(3))
    assert pred.shape == (3, cfg.chunk, SPEC.action_dim)


@pytest.mark.parametrize(("backbone", "architecture", "head"), COMBOS)
def test_training_steps_reduce_loss(backbone: str, architecture: str, head: str) -> None:
    torch.manual_seed(0)
    cfg = combo(backbone, architecture, head)
    policy = Policy(cfg, SPEC)
    obs = {k: torch.from_numpy(v) for k, v in observation(SPEC, (32, cfg.obs_history)).items()}
    actions = torch.from_numpy(
        np.random.default_rng(0).uniform(-1, 1, (32, cfg.chunk, SPEC.action_dim)).astype(np.float32)
    )
    assert_training_reduces_loss(policy, obs, actions, steps=60, probes=8)


@pytest.mark.parametrize(("backbone", "architecture", "head"), COMBOS)
@pytest.mark.parametrize("steps", [1, 4, 16])
def test_save_load_reproduces_actions(
    tmp_path: Path, backbone: str, architecture: str, head: str, steps: int
) -> None:
    cfg = combo(backbone, architecture, head)
    path = write_model(tmp_path / "m", cfg)
    obs = observation(SPEC, (2, cfg.obs_history))
    engine = load_engine(path)
    if steps > engine.steps.max:  # BC has exactly one step: more is refused, with the range
        with pytest.raises(StepRangeError, match="1 to 1"):
            engine.predict(obs, steps)
        return
    first = load_engine(path).predict(obs, steps, [np.random.default_rng(s) for s in (1, 2)])
    second = load_engine(path).predict(obs, steps, [np.random.default_rng(s) for s in (1, 2)])
    assert first.actions.shape == (2, cfg.chunk, SPEC.action_dim)
    assert first.steps == steps
    np.testing.assert_array_equal(first.actions, second.actions)
    assert np.all(np.abs(first.actions) <= 1.0)


def test_seeded_request_is_independent_of_its_batch(tiny_engine) -> None:  # type: ignore[no-untyped-def]
    """Each row draws its noise from its own generator: batching cannot change its actions."""
    obs = observation(SPEC, (3, 2))
    batched = tiny_engine.predict(obs, 4, [np.random.default_rng(s) for s in (7, 8, 9)])
    alone = tiny_engine.predict({k: v[1:2] for k, v in obs.items()}, 4, [np.random.default_rng(8)])
    np.testing.assert_allclose(batched.actions[1], alone.actions[0], atol=1e-5)


def test_different_seeds_give_different_actions(tiny_engine) -> None:  # type: ignore[no-untyped-def]
    obs = observation(SPEC, (1, 2))
    a = tiny_engine.predict(obs, 4, [np.random.default_rng(1)]).actions
    b = tiny_engine.predict(obs, 4, [np.random.default_rng(2)]).actions
    assert not np.allclose(a, b)


def test_normalizer_statistics_are_used(tmp_path: Path) -> None:
    """Serving with other statistics changes the actions: the stats travel with the weights."""
    path = write_model(tmp_path / "m", tiny_config())
    engine = load_engine(path)
    obs = observation(SPEC, (1, 2))
    a = engine.predict(obs, 4, [np.random.default_rng(0)]).actions
    other_obs, other_actions = fake_data(SPEC, seed=5)
    other_actions *= 0.5
    engine.normalizer = Normalizer.fit(other_obs, other_actions, engine.config.normalization)
    b = engine.predict(obs, 4, [np.random.default_rng(0)]).actions
    assert not np.allclose(a, b)


def test_furthest_point_sampling() -> None:
    from xil_server.encoders.pointcloud import furthest_point_sampling

    # Two tight clusters and one outlier: 3 samples must hit all three groups.
    rng = np.random.default_rng(0)
    a = rng.normal(0, 0.01, (20, 3))
    b = rng.normal(0, 0.01, (20, 3)) + np.array([1.0, 0.0, 0.0])
    points = torch.tensor(np.concatenate([a, b, [[0, 5, 0]]]), dtype=torch.float32)[None]
    points = torch.cat([points, points.flip(1)])  # batch of 2, different point order
    out = furthest_point_sampling(points, 3)
    assert out.shape == (2, 3, 3)
    for row in out:
        groups = {int(p[1] > 2) * 2 or int(p[0] > 0.5) for p in row}
        assert groups == {0, 1, 2}


def test_point_encoders_ignore_point_order() -> None:
    for name in ("dp3", "point_attention"):
        cfg = tiny_config(encoders=[{**ENCODER_EXAMPLES[name], "n_samples": None}])
        policy = Policy(cfg, VISION_SPEC).eval()
        obs = torch_obs(VISION_SPEC, (2, cfg.obs_history))
        shuffled = dict(obs, pointcloud=obs["pointcloud"][:, :, torch.randperm(64)])
        (enc,) = policy.encoders
        torch.testing.assert_close(enc(obs), enc(shuffled), atol=1e-5, rtol=1e-5)
