"""``xil eval``: the environment follows the served model's declared observations,
``--workers`` runs episodes in parallel processes with the same results, and a model with an
observation history sees the consecutive frames it was trained on."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from clients.client import PolicyClient
from clients.sim.env import env_options_for, make_env
from clients.sim.evaluate import EvalConfig, evaluate, run_episode
from clients.sim.rendering import gl_unavailable_reason
from tests.conftest import SHIPPED_MODEL, tiny_config, write_model
from training.dataset import DemoDataset
from xil_server.config import ObservationSpec, PolicySpec, ResNetEncoderConfig, StateEncoderConfig
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import PolicyServer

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


# A history-2 BC policy over two Lift state keys: BC is deterministic, so a chunk is a
# function of the window alone, and equal chunks mean equal windows.
HISTORY_KEYS = ("robot0_eef_pos", "cube_pos")
HISTORY_SPEC = PolicySpec(
    observations=tuple(ObservationSpec(name=k, shape=(3,)) for k in HISTORY_KEYS),
    action_dim=7,
    task="Lift",
)
HISTORY_CHUNK = 4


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
    history_model = write_model(
        tmp_path_factory.mktemp("models") / "lift-history",
        tiny_config(
            obs_history=2,
            chunk=HISTORY_CHUNK,
            encoders=[StateEncoderConfig(keys=HISTORY_KEYS, hidden_dim=32)],
            head={"type": "bc"},
        ),
        HISTORY_SPEC,
    )
    engines = {
        "shipped": load_engine(SHIPPED_MODEL),
        "cameras": load_engine(Path(camera_model)),
        "history": load_engine(Path(history_model)),
    }
    srv = PolicyServer(engines, ServerConfig(port=0)).start()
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


def _record(env: Any) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    """Make ``env`` log the frames it returns (reset, then one per step) and the actions it
    executes; the environment itself is untouched."""
    frames: list[dict[str, np.ndarray]] = []
    actions: list[np.ndarray] = []
    env_reset, env_step = env.reset, env.step

    def reset() -> Any:
        frames.append(dict(out := env_reset()))
        return out

    def step(action: np.ndarray) -> Any:
        actions.append(np.array(action))
        out = env_step(action)
        frames.append(dict(out[0]))
        return out

    env.reset, env.step = reset, step
    return frames, actions


def test_history_model_sees_the_training_window(servers: str, tmp_path: Path) -> None:
    """Every chunk of an evaluation episode equals the chunk the model gives for the window
    training.dataset builds from that episode's frames (consecutive steps ending at the
    request's step), not a window of frames a chunk apart."""
    horizon = 3 * HISTORY_CHUNK
    cfg = EvalConfig(server=servers, model="history", horizon=horizon)
    with PolicyClient(servers, model="history") as client:
        env = make_env("Lift", horizon=horizon, options=env_options_for(client.info.observations))
        frames, actions = _record(env)
        try:
            episode = run_episode(client, env, seed=100_000, cfg=cfg)
        finally:
            env.close()
        assert episode["length"] == horizon and not episode["success"]

        demo = tmp_path / "episode.hdf5"  # the episode as a demonstration, robomimic schema
        with h5py.File(demo, "w") as f:
            group = f.create_group("data/demo_0")
            group["actions"] = np.stack(actions)
            for key in HISTORY_KEYS:
                group[f"obs/{key}"] = np.stack([frame[key] for frame in frames[:horizon]])
        data = DemoDataset.load(demo, HISTORY_KEYS, obs_history=2, chunk=HISTORY_CHUNK)

        for t in range(0, horizon, HISTORY_CHUNK):  # the steps that asked for a chunk
            window = {k: data.obs[k][data.obs_index[t]] for k in HISTORY_KEYS}  # (2, 3)
            expected = client.predict(window).actions
            np.testing.assert_allclose(
                np.stack(actions[t : t + HISTORY_CHUNK]),
                expected,
                rtol=0,
                atol=1e-6,
                err_msg=f"step {t}",
            )
