"""The shipped model through the real server: step counts, and a full robosuite episode
streamed through StreamActions."""

from __future__ import annotations

from collections.abc import Iterator

import grpc
import numpy as np
import pytest

from clients.client import PolicyClient, PolicyError
from clients.sim.env import STATE_KEYS, make_env, reset
from clients.sim.evaluate import EvalConfig, evaluate, run_episode
from tests.conftest import SHIPPED_MODEL
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.server import default_model_dir
from xil_server.serving.service import PolicyServer


@pytest.fixture(scope="module")
def shipped_server() -> Iterator[str]:
    srv = PolicyServer(
        {"lift-state-beso": load_engine(SHIPPED_MODEL)}, ServerConfig(port=0)
    ).start()
    yield srv.target
    srv.stop()


def test_serve_defaults_to_the_shipped_model() -> None:
    assert default_model_dir() == SHIPPED_MODEL
    assert (SHIPPED_MODEL / "config.json").is_file()


def test_shipped_model_declares_lift_state(shipped_server: str) -> None:
    with PolicyClient(shipped_server) as client:
        info = client.info
    assert [o.name for o in info.observations] == list(STATE_KEYS)
    assert (info.action_dim, info.chunk_length) == (7, 10)
    assert info.metadata["task"] == "Lift"


@pytest.mark.parametrize("steps", [1, 4, 8, 16])
def test_predict_on_a_real_observation(shipped_server: str, steps: int) -> None:
    env = make_env("Lift")
    obs = reset(env, 123)
    env.close()
    with PolicyClient(shipped_server) as client:
        chunk = client.predict(obs, steps=steps, seed=0)
        assert chunk.actions.shape == (10, 7)
        assert np.all(np.abs(chunk.actions) <= 1.0)
        for bad in (0, client.info.max_denoising_steps + 1):
            with pytest.raises(PolicyError) as err:
                client.predict(obs, steps=bad)
            assert err.value.code == grpc.StatusCode.OUT_OF_RANGE
        assert client.predict(obs, steps=steps).actions.shape == (10, 7)


def test_full_episode_through_stream_actions(shipped_server: str) -> None:
    env = make_env("Lift")
    with PolicyClient(shipped_server) as client:
        episode = run_episode(client, env, seed=100_000, cfg=EvalConfig(server=shipped_server))
    env.close()
    assert episode["success"], episode
    assert 20 < episode["length"] < 200
    assert len(episode["latencies_ms"]) == -(-episode["length"] // 10)  # one request per chunk


def test_evaluate_report(shipped_server: str) -> None:
    report = evaluate(
        EvalConfig(server=shipped_server, episodes=2, seed_start=100_010, execute=5), progress=False
    )
    assert report["episodes"] == 2
    assert report["success_rate"] == 1.0
    for key in ("p50", "p95", "p99"):
        assert report["latency_ms"][key] > 0
    assert report["mean_episode_length"] > 0
    assert report["model"]["head"] == "beso"
