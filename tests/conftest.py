"""Shared fixtures: tiny policies built from every registered axis member, and a real gRPC
server on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from xil_server.checkpoint import FORMAT_VERSION, CheckpointMeta, save_checkpoint
from xil_server.config import (
    ObservationSpec,
    PolicyConfig,
    PolicySpec,
    StateEncoderConfig,
)
from xil_server.normalization import NormalizationConfig, Normalizer
from xil_server.policy import Policy
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving.service import build_server

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_MODEL = ROOT / "models" / "lift-state-beso"

SPEC = PolicySpec(
    observations=(
        ObservationSpec(name="eef_pos", shape=(3,)),
        ObservationSpec(name="gripper", shape=(2,)),
        ObservationSpec(name="hinge", shape=()),  # 0-d scalars exist (robosuite Door)
    ),
    action_dim=7,
    task="Test",
)


def tiny_config(**overrides: object) -> PolicyConfig:
    base: dict[str, object] = {
        "dim": 32,
        "obs_history": 2,
        "chunk": 4,
        "encoders": [StateEncoderConfig(keys=("eef_pos", "gripper", "hinge"), hidden_dim=32)],
        "backbone": {"type": "transformer", "n_heads": 2},
        "architecture": {"type": "decoder_only", "n_layers": 2},
        "head": {"type": "beso", "max_steps": 16},
    }
    base.update(overrides)
    return PolicyConfig.model_validate(base)


def randomize(policy: Policy, seed: int = 0) -> Policy:
    """Non-zero weights everywhere: zero-initialised AdaLN would make every block the
    identity, and equality tests would prove nothing."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.2)
    return policy


def fake_data(
    spec: PolicySpec, n: int = 64, seed: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {
        o.name: rng.normal(size=(n, *o.shape)).astype(np.float32) * 3 + 1 for o in spec.observations
    }
    actions = rng.uniform(-1, 1, size=(n, spec.action_dim)).astype(np.float32)
    actions[:, 3] = 0.0  # a constant dimension, as in the scripted expert's data
    return obs, actions


def write_model(path: Path, config: PolicyConfig, spec: PolicySpec = SPEC, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    policy = randomize(Policy(config, spec), seed)
    obs, actions = fake_data(spec)
    normalizer = Normalizer.fit(obs, actions, NormalizationConfig())
    meta = CheckpointMeta(
        format_version=FORMAT_VERSION,
        name=path.name,
        policy=config,
        spec=spec,
        provenance={"command": "tests"},
    )
    weights = {k: v.numpy() for k, v in policy.state_dict().items()}
    return save_checkpoint(path, meta, weights, normalizer)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_model(tmp_path_factory.mktemp("models") / "tiny", tiny_config())


@pytest.fixture(scope="session")
def tiny_engine(tiny_model: Path) -> PolicyEngine:
    return load_engine(tiny_model)


def observation(
    spec: PolicySpec, lead: tuple[int, ...] = (), seed: int = 0
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {o.name: rng.normal(size=lead + o.shape).astype(o.dtype) for o in spec.observations}


@pytest.fixture(scope="session")
def server(tiny_engine: PolicyEngine) -> Iterator[str]:
    """A real server on an ephemeral loopback port serving the tiny model."""
    srv, port, _ = build_server({"tiny": tiny_engine}, "127.0.0.1:0")
    srv.start()
    yield f"127.0.0.1:{port}"
    srv.stop(0).wait()
