"""``xil eval``: the environment follows the served model's declared observations, and
``--workers`` runs episodes in parallel processes with the same results."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.sim.evaluate import EvalConfig, evaluate
from clients.sim.rendering import gl_unavailable_reason
from tests.conftest import SHIPPED_MODEL, tiny_config, write_model
from xil_server.config import ObservationSpec, PolicySpec, ResNetEncoderConfig, StateEncoderConfig
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.service import PolicyServer

_GL_REASON = gl_unavailable_reason()

CAMERA_SPEC = PolicySpec(
    observations=(
        ObservationSpec(name="robot0_eef_pos", shape=(3,)),
        ObservationSpec(name="cube_pos", shape=(3,)),
        ObservationSpec(name="agentview_image", shape=(32, 32, 3), dtype="uint8"),
        ObservationSpec(name="robot0_eye_in_hand_image", shape=(24, 32, 3), dtype="uint8"),
    ),
    action_dim=7,
    task="Lift",
)


@pytest.fixture(scope="module")
def servers(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    camera_model = write_model(
        tmp_path_factory.mktemp("models") / "lift-cameras",
        tiny_config(
            obs_history=1,
            encoders=[
                StateEncoderConfig(keys=("robot0_eef_pos", "cube_pos"), hidden_dim=32),
                ResNetEncoderConfig(keys=("agentview_image", "robot0_eye_in_hand_image")),
            ],
        ),
        CAMERA_SPEC,
    )
    srv = PolicyServer(
        {"shipped": load_engine(SHIPPED_MODEL), "cameras": load_engine(Path(camera_model))},
        ServerConfig(port=0),
    ).start()
    yield srv.target
    srv.stop()


def test_workers_give_the_same_report(servers: str) -> None:
    cfg = EvalConfig(server=servers, model="shipped", episodes=3, seed_start=100_020)
    serial = evaluate(cfg, progress=False)
    parallel = evaluate(EvalConfig(**{**cfg.__dict__, "workers": 2}), progress=False)
    assert parallel["per_episode"] == serial["per_episode"]
    for key in ("episodes", "successes", "success_rate", "success_ci95", "mean_episode_length"):
        assert parallel[key] == serial[key], key
    assert parallel["requests"] == serial["requests"]
    assert parallel["config"]["workers"] == 2
    assert parallel["observations"]["cameras"] == []


@pytest.mark.skipif(_GL_REASON is not None, reason=_GL_REASON or "")
def test_eval_renders_the_cameras_the_model_declares(servers: str) -> None:
    report = evaluate(
        EvalConfig(server=servers, model="cameras", episodes=1, horizon=8), progress=False
    )
    assert report["episodes"] == 1 and report["per_episode"][0]["length"] == 8
    assert report["observations"]["cameras"] == ["agentview", "robot0_eye_in_hand"]
    assert report["observations"]["image_sizes"] == {
        "agentview": [32, 32],
        "robot0_eye_in_hand": [24, 32],
    }
