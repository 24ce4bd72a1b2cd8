"""A user's script: openpi-client drives a policy served by ``xil serve --openpi-port``
through a robosuite Lift episode, as openpi's own examples drive theirs. It imports only
openpi_client, robosuite and numpy (it runs in .venv-peers, where none of our code is).

    python tests/peers/openpi_lift.py HOST PORT [--api-key KEY] [--seed N] [--max-steps N]

Prints one JSON line: success, steps, the server's metadata, and the first observation and
chunk (so a test can check them against xil.v1 Predict).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import robosuite
from openpi_client import action_chunk_broker, websocket_client_policy


def make_lift() -> robosuite.environments.base.MujocoEnv:
    """Lift with a Panda under OSC_POSE, state only, 20 Hz (the shipped model's setup)."""
    controller = robosuite.load_composite_controller_config(controller="BASIC", robot="Panda")
    return robosuite.make(
        "Lift",
        robots="Panda",
        controller_configs=controller,
        has_renderer=False,
        has_offscreen_renderer=False,
        use_camera_obs=False,
        use_object_obs=True,
        control_freq=20,
        horizon=1000,
        hard_reset=False,
        seed=0,
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("host")
    parser.add_argument("port", type=int)
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=150)
    args = parser.parse_args()

    env = make_lift()  # first: the server closes a connection idle for its idle timeout
    # One step before connecting: robosuite compiles its numba functions at their first call,
    # which took longer than the idle timeout on a loaded machine.
    env.reset()
    env.step(np.zeros(env.action_dim))
    obs = env.reset()
    policy = websocket_client_policy.WebsocketClientPolicy(args.host, args.port, args.api_key)
    metadata = policy.get_server_metadata()
    specs = {o["name"]: o for o in metadata["observations"]}
    broker = action_chunk_broker.ActionChunkBroker(policy, metadata["chunk_length"])

    first_obs, first_chunk, success, steps = None, None, False, 0
    while steps < args.max_steps and not success:
        element = {k: np.asarray(obs[k], dtype=s["dtype"]) for k, s in specs.items()}
        element["seed"] = args.seed  # a seeded policy: the same episode every run
        if first_obs is None:
            first_obs = {k: v.tolist() for k, v in element.items() if k in specs}
            first_chunk = policy.infer(element)["actions"].tolist()
        action = broker.infer(element)["actions"]  # one (action_dim,) row of the chunk
        obs, _, _, _ = env.step(action)
        steps += 1
        success = bool(env._check_success())
    print(
        json.dumps(
            {
                "success": success,
                "steps": steps,
                "metadata": metadata,
                "first_observation": first_obs,
                "first_chunk": first_chunk,
            }
        )
    )


if __name__ == "__main__":
    main()
