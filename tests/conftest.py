"""Shared fixtures: tiny policies built from every registered axis member, and a real gRPC
server on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.common import write_random_demos
from xil_server.checkpoint import FORMAT_VERSION, CheckpointMeta, save_checkpoint
from xil_server.config import (
    ObservationSpec,
    PolicyConfig,
    PolicySpec,
    StateEncoderConfig,
)
from xil_server.language import example_instructions
from xil_server.normalization import NormalizationConfig, Normalizer
from xil_server.policy import Policy
from xil_server.runtime.engine import PolicyEngine, load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

ROOT = Path(__file__).resolve().parent.parent

# The test models are tiny: one thread is faster, and several times faster when other work
# shares the two cores (a second spinning thread then waits for a core).
torch.set_num_threads(1)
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

# SPEC plus two small RGB cameras, for the image encoders.
VISION_SPEC = SPEC.model_copy(
    update={
        "observations": (
            *SPEC.observations,
            ObservationSpec(name="agentview", shape=(32, 32, 3), dtype="uint8"),
            ObservationSpec(name="wrist", shape=(32, 32, 3), dtype="uint8"),
            ObservationSpec(name="pointcloud", shape=(64, 6)),
            ObservationSpec(name="objects", shape=(3 * 4,)),  # 3 slots of 4, for state_slots
        )
    }
)

# One example config per registered encoder type, over VISION_SPEC's keys.
ENCODER_EXAMPLES: dict[str, dict[str, object]] = {
    "state": {"type": "state", "keys": ["eef_pos", "gripper", "hinge"], "hidden_dim": 32},
    "resnet": {"type": "resnet", "keys": ["agentview", "wrist"], "depth": 18, "shared": False},
    "dp3": {"type": "dp3", "n_samples": 32, "use_rgb": True},
    "point_attention": {"type": "point_attention", "n_layers": 2, "width": 32, "n_samples": 16},
    "task_embedding": {
        "type": "task_embedding",
        "instructions": ["pick up the cube", "open the door", "stack the blocks"],
    },
    # A tiny tower, random init, the byte-level tokenizer (context fits CLIP_EXAMPLES).
    "clip": {
        "type": "clip",
        **{"width": 32, "layers": 2, "heads": 2, "context": 40, "vocab_size": 259},
        "embed_dim": 16,
    },
}

# The encoder cases of the contract tests: each example alone, and FiLM-ResNet, which needs
# a language encoder beside it.
ENCODER_CASES: dict[str, list[dict[str, object]]] = {
    **{name: [example] for name, example in ENCODER_EXAMPLES.items()},
    "state_slots": [
        {"type": "state", "keys": ["objects"], "hidden_dim": 32, "slot_width": 4},
        ENCODER_EXAMPLES["state"],
    ],
    "resnet_film": [
        {**ENCODER_EXAMPLES["resnet"], "film": True, "shared": True},
        ENCODER_EXAMPLES["task_embedding"],
    ],
}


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


def instructions(config: PolicyConfig, batch: int) -> list[str] | None:
    """One valid instruction per row (differing between rows) for a language-conditioned
    config; None for the others, which ignore instructions."""
    language = config.language()
    return None if language is None else example_instructions(language, batch)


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
        k: v * 3 + 1 if v.dtype.kind == "f" else v for k, v in observation(spec, (n,), seed).items()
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
    """Random observations: normal floats (the server tests rely on their exact values),
    uniform uint8 images."""
    rng = np.random.default_rng(seed)
    out = {}
    for o in spec.observations:
        shape = lead + o.shape
        if o.dtype == "uint8":
            out[o.name] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            out[o.name] = rng.normal(size=shape).astype(o.dtype)
    return out


@pytest.fixture(scope="session")
def server(tiny_engine: PolicyEngine) -> Iterator[str]:
    """A real server on an ephemeral loopback port serving the tiny model."""
    srv = PolicyServer({"tiny": tiny_engine}, ServerConfig(port=0)).start()
    yield srv.target
    srv.stop()


# ------------------------------------------------ the side environments `make` builds

# A test that needs .venv-peers or .venv-libero skips, saying how to build it, where that
# environment is not built; under CI=true it fails instead, so that a CI run whose `make
# peers` or `make libero` did not build cannot pass with those tests silently skipped.


def under_ci() -> bool:
    import os  # here, not at the top: this block is appended to the fixtures above

    return os.environ.get("CI") == "true"


def require_env(path: Path, what: str) -> None:
    """Go on only where the virtual environment ``path`` is built (``make WHAT`` stamps it
    with ``.installed``); elsewhere skip with the reason, or fail under CI=true. Callable in
    a test or fixture, or at a module's top (the module skips, or fails to collect); as a
    mark, ``@pytest.mark.requires_env(PATH, WHAT)`` calls it before the test's fixtures."""
    if (path / ".installed").exists():
        return
    reason = f"{path} is not built: `make {what}` builds it (`make test` does first)"
    if under_ci():
        pytest.fail(f"{reason}; CI=true, so this fails instead of skipping", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "requires_env(path, what): needs the virtual environment PATH (`make WHAT`): "
        "skipped without it, failed under CI=true (tests.conftest.require_env)",
    )


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("requires_env"):
        require_env(*mark.args, **mark.kwargs)


def write_state_demos(file: Path, demos: int, steps: int, obs_dim: int) -> Path:
    """``demos`` demos of ``steps`` steps: one ``obs_dim``-d state observation ``x`` and 7-d
    actions in [-1, 1], in the HDF5 layout training reads (seeded: the same file each time)."""
    return write_random_demos(file, {"x": obs_dim}, demos, steps)
