"""The robosuite task registry as a contract, over every task: the environment builds and
returns the observations the registry declares, with their shapes; the task's scripted expert
solves fixed seeds; the demonstrations ``xil demos`` writes hold the expert's actions for the
recorded observations and load with ``training.dataset``; demonstration seeds never reach the
evaluation seeds."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from clients.sim.env import env_metadata, make_env, reset
from clients.sim.evaluate import EvalConfig
from clients.sim.tasks import EVAL_SEED_START, TASKS, task_spec
from training.dataset import DemoDataset
from training.demos import max_attempts, measure_expert, record_demos
from xil_cli.main import build_parser, main

DEMOS = 2  # per task, on seeds 0 and 1


@pytest.fixture(scope="module", params=sorted(TASKS))
def recorded(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Any]:
    """(task, demo file, exit code, environment) with ``DEMOS`` demos recorded by ``xil demos``."""
    task = str(request.param)
    out = tmp_path_factory.mktemp(task) / "demos.hdf5"
    code = main(["demos", "--task", task, "--episodes", str(DEMOS), "--out", str(out), "--quiet"])
    env = make_env(task, horizon=task_spec(task).horizon)
    yield task, out, code, env
    env.close()


def test_observations_match_the_registry(recorded: Any) -> None:
    task, _, _, env = recorded
    spec = TASKS[task]
    obs = reset(env, 0)
    low_dim = {k: v for k, v in obs.items() if np.ndim(v) <= 1}
    assert set(low_dim) == set(spec.low_dim_keys)
    for key, shape in spec.low_dim_shapes.items():
        assert np.shape(obs[key]) == shape, key
        assert np.asarray(obs[key]).dtype.kind == "f", key
    assert set(spec.state_keys) <= set(low_dim)
    assert tuple(env.sim.model.camera_names) == spec.cameras
    assert env_metadata(env)["env_name"] == task and env.horizon == spec.horizon


def test_expert_solves_the_fixed_seeds(recorded: Any) -> None:
    """Both demos kept on the first two seeds: the expert solved seeds 0 and 1."""
    task, out, code, _ = recorded
    assert code == 0
    with h5py.File(out, "r") as f:
        data = f["data"]
        assert data.attrs["task"] == task and data.attrs["expert"] == TASKS[task].expert().name
        assert int(data.attrs["attempted"]) == DEMOS and int(data.attrs["kept"]) == DEMOS
        assert [int(data[f"demo_{i}"].attrs["seed"]) for i in range(DEMOS)] == [0, 1]
        assert data.attrs["perturb"] == "null"


def test_labels_are_the_experts_actions_for_the_recorded_observations(recorded: Any) -> None:
    """A fresh expert, reset on the same seed's scene, gives every stored action back from the
    stored observation alone: what a perturbed demo's labels rely on."""
    task, out, _, env = recorded
    with h5py.File(out, "r") as f:
        demo = f["data/demo_1"]
        reset(env, int(demo.attrs["seed"]))
        expert = TASKS[task].expert()
        expert.reset(env)
        actions = demo["actions"][()]
        obs = {k: demo["obs"][k][()] for k in demo["obs"]}
        for t in range(len(actions)):
            row = {k: v[t] for k, v in obs.items()}
            np.testing.assert_array_equal(actions[t], expert.act(row), err_msg=f"row {t}")


def test_demos_load_with_training_dataset(recorded: Any) -> None:
    task, out, _, _ = recorded
    spec = TASKS[task]
    data = DemoDataset.load(out, spec.state_keys, obs_history=2, chunk=4)
    with h5py.File(out, "r") as f:
        total = int(f["data"].attrs["total"])
        first = f["data/demo_0"]
        n = int(first.attrs["num_samples"])
        for key in spec.state_keys:
            np.testing.assert_array_equal(
                data.obs[key][:n], first["obs"][key][()].astype(np.float32)
            )
        np.testing.assert_array_equal(data.actions[:n], first["actions"][()])
    assert len(data) == total and data.n_demos == DEMOS
    shapes = {o.name: o.shape for o in data.spec(task, 20.0).observations}
    assert shapes == {k: spec.low_dim_shapes[k] for k in spec.state_keys}


def test_unknown_task_lists_the_registry() -> None:
    with pytest.raises(ValueError, match=r"NutAssemblySquare.*Stack"):
        task_spec("Square")


def test_demo_seeds_stay_below_the_evaluation_seeds(tmp_path: Path) -> None:
    """Evaluations start at EVAL_SEED_START (``xil eval``'s default and EvalConfig's), and a
    recording or a measurement that could reach it is refused before it runs."""
    assert EvalConfig().seed_start == EVAL_SEED_START
    eval_args = build_parser().parse_args(["eval"])
    assert eval_args.seed_start == EVAL_SEED_START
    demo_args = build_parser().parse_args(["demos", "--episodes", "100", "--out", "x.hdf5"])
    assert demo_args.seed_start + max_attempts(100) <= EVAL_SEED_START
    last_ok = EVAL_SEED_START - max_attempts(1)
    with pytest.raises(ValueError, match="evaluation seeds"):
        record_demos("Lift", 1, tmp_path / "a.hdf5", seed_start=last_ok + 1, progress=False)
    with pytest.raises(ValueError, match="evaluation seeds"):
        measure_expert("Lift", 2, seed_start=EVAL_SEED_START - 1)
    with pytest.raises(ValueError, match="evaluation seeds"):
        record_demos("Lift", 1, tmp_path / "b.hdf5", seed_start=-1, progress=False)
    assert list(tmp_path.iterdir()) == []
    code = main(["demos", "--episodes", "1", "--seed-start", str(EVAL_SEED_START), "--out",
                 str(tmp_path / "c.hdf5"), "--quiet"])  # fmt: skip
    assert code == 2 and list(tmp_path.iterdir()) == []


def test_measure_only_writes_the_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "experts"
    code = main(["demos", "--measure-only", "--task", "Lift,Stack", "--episodes", "2", "--out",
                 str(out), "--quiet"])  # fmt: skip
    assert code == 0
    import json

    table = json.loads(out.with_suffix(".json").read_text())
    rows = {r["task"]: r for r in table["rows"]}
    assert sorted(rows) == ["Lift", "Stack"]
    for task, row in rows.items():
        assert row["successes"] == 2 and row["seeds"] == [0, 1], task
        assert json.loads((out / f"{task}.json").read_text()) == row
        assert (
            f"| {task} | {row['expert']} | 0-1 | 2/2 | 100 %" in out.with_suffix(".md").read_text()
        )
    # --resume keeps what was measured with the same settings, at whatever commit it was.
    lift = json.loads((out / "Lift.json").read_text())
    lift["settings"]["commit"] = "an-older-commit"
    (out / "Lift.json").write_text(json.dumps(lift))
    capsys.readouterr()
    assert main(["demos", "--measure-only", "--task", "Lift", "--episodes", "2", "--out",
                 str(out), "--quiet", "--resume"]) == 0  # fmt: skip
    assert f"Lift: kept {out / 'Lift.json'}" in capsys.readouterr().out
    table_md = out.with_suffix(".md").read_text()
    assert "| Stack | StackExpert |" in table_md  # still in the table
    assert "| an-older-com |" in table_md  # the row kept, with its commit


@pytest.fixture(scope="module")
def task_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """One small random-weight model per task, over the task's default state keys."""
    from tests.conftest import tiny_config, write_model
    from xil_server.config import ObservationSpec, PolicySpec, StateEncoderConfig
    from xil_server.runtime.engine import load_engine
    from xil_server.serving.config import ServerConfig
    from xil_server.serving.server import PolicyServer

    engines = {}
    for task, spec in TASKS.items():
        policy_spec = PolicySpec(
            observations=tuple(
                ObservationSpec(name=k, shape=spec.low_dim_shapes[k]) for k in spec.state_keys
            ),
            action_dim=7,
            task=task,
        )
        config = tiny_config(
            obs_history=1,
            encoders=[StateEncoderConfig(keys=spec.state_keys, hidden_dim=32)],
            head={"type": "bc"},
        )
        model = write_model(tmp_path_factory.mktemp("models") / task, config, policy_spec)
        engines[task] = load_engine(model)
    server = PolicyServer(engines, ServerConfig(port=0)).start()
    yield server.target
    server.stop()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_eval_runs_the_task(task_server: str, task: str) -> None:
    """``xil eval --task`` builds the task's environment from the served model's declared
    observations (Door's include 0-d angles) and runs its episodes on evaluation seeds."""
    from clients.sim.evaluate import evaluate

    cfg = EvalConfig(server=task_server, model=task, task=task, episodes=1, horizon=4)
    report = evaluate(cfg, progress=False)
    assert report["episodes"] == 1 and report["per_episode"][0]["length"] == 4
    assert report["per_episode"][0]["seed"] == EVAL_SEED_START


@pytest.mark.parametrize("task", sorted(TASKS))
def test_eval_runs_for_the_tasks_horizon_by_default(
    task: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`xil eval --task T` without --horizon runs T's registry horizon (Can and Square need
    400 steps; a fixed 200 cut their episodes short)."""
    import clients.sim.evaluate as evaluate_module

    seen: list[int] = []

    def evaluate(cfg: Any, progress: bool = True) -> dict[str, Any]:
        seen.append(cfg.horizon)
        return {}

    monkeypatch.setattr(evaluate_module, "evaluate", evaluate)
    monkeypatch.setattr(evaluate_module, "print_summary", lambda report: None)
    assert main(["eval", "--task", task, "--episodes", "1", "--quiet"]) == 0
    assert seen == [TASKS[task].horizon]
