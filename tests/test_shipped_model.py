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
from clients.sim.expert import LiftExpert
from tests.conftest import SHIPPED_MODEL
from xil_server.runtime.engine import load_engine
from xil_server.serving.config import ServerConfig
from xil_server.serving.run import default_model_dir
from xil_server.serving.server import PolicyServer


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
    """The served chunk is the in-process engine's for the same seed, and it does what the
    expert it imitates does at the start: move toward the cube with the gripper open."""
    env = make_env("Lift")
    obs = reset(env, 123)
    env.close()
    engine = load_engine(SHIPPED_MODEL)
    batch = {k: np.asarray(obs[k], dtype=np.float32)[None, None] for k in STATE_KEYS}
    local = engine.predict(batch, steps, [np.random.default_rng(0)]).actions[0]
    expert = LiftExpert().act(obs)
    with PolicyClient(shipped_server) as client:
        chunk = client.predict(obs, steps=steps, seed=0)
        np.testing.assert_allclose(chunk.actions, local, rtol=0, atol=1e-6)
        move, toward = chunk.actions[0, :3], expert[:3]
        assert move @ toward > 0.9 * np.linalg.norm(move) * np.linalg.norm(toward)
        assert chunk.actions[0, 6] < -0.5  # open: the expert opens until the grasp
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
    """The report summarises its episodes: each one as run_episode plays it alone, one
    request per 5 executed actions, lengths and rates computed from them."""
    cfg = EvalConfig(server=shipped_server, episodes=2, seed_start=100_010, execute=5)
    report = evaluate(cfg, progress=False)
    env = make_env("Lift")
    with PolicyClient(shipped_server) as client:
        alone = [run_episode(client, env, seed, cfg) for seed in (100_010, 100_011)]
    env.close()
    per_request = ("latencies_ms", "steps_run")  # in the report's statistics, not its rows
    assert report["per_episode"] == [
        {k: v for k, v in e.items() if k not in per_request} for e in alone
    ]
    assert report["steps_run"] == {"mean": 4.0, "min": 4, "max": 4}  # the model's default
    lengths = [e["length"] for e in alone]
    assert report["requests"] == sum(-(-n // 5) for n in lengths)
    assert report["mean_episode_length"] == np.mean(lengths)
    assert report["successes"] == sum(e["success"] for e in alone) == 2
    lat = report["latency_ms"]
    assert lat["p50"] <= lat["p95"] <= lat["p99"]
    assert report["model"]["head"] == "beso"
