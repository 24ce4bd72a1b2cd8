"""Layout shifts (clients.libero.shift): the draws on their own (numpy only), then in LIBERO's
simulator (one process in .venv-libero, one environment): an overlapping layout is refused,
``permute`` exchanges the placements, ``jitter`` stays within R and the table's regions, a
seed gives one layout and another seed another, and a real shifted episode of the scripted
expert (through LiberoSim, the evaluation's simulator) succeeds."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.libero.shift import (
    LayoutShift,
    derangement,
    movable_on_table,
    riders,
    table_bounds,
)

ROOT = Path(__file__).resolve().parents[1]
LIBERO_PYTHON = ROOT / ".venv-libero" / "bin" / "python"
BOUNDS = np.array([[-0.2, -0.25], [0.2, 0.25]])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("permute", LayoutShift("permute", 0)),
        ("permute:7", LayoutShift("permute", 7)),
        ("jitter:0.1", LayoutShift("jitter", 0, 0.1)),
        ("jitter:0.05:3", LayoutShift("jitter", 3, 0.05)),
    ],
)
def test_parse(text: str, expected: LayoutShift) -> None:
    assert LayoutShift.parse(text) == expected
    assert LayoutShift.parse(expected.spec) == expected


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("swap", "unknown kind 'swap'"),
        ("jitter", "jitter needs a radius"),
        ("jitter:far", "radius 'far' is no number"),
        ("jitter:0.5", r"radius must lie in \(0, 0.3\]"),
        ("permute:x", "seed 'x' is no integer"),
        ("permute:1:2", "permute takes only a seed"),
    ],
)
def test_parse_refuses(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LayoutShift.parse(text)


def test_derangement_moves_every_object() -> None:
    rng = np.random.default_rng(0)
    for n in (2, 3, 7):
        for _ in range(50):
            order = derangement(rng, n)
            assert sorted(order) == list(range(n)) and np.all(order != np.arange(n))
    with pytest.raises(ValueError, match="two objects"):
        derangement(rng, 1)


def test_permute_exchanges_placements() -> None:
    xy = np.array([[0.0, 0.1], [0.1, -0.1], [-0.1, 0.0], [0.15, 0.2]])
    new = LayoutShift("permute").draw(np.random.default_rng(1), xy, BOUNDS)
    assert sorted(map(tuple, new)) == sorted(map(tuple, xy))  # the same placements ...
    assert np.all(np.any(new != xy, axis=1))  # ... none where it was


def test_jitter_stays_within_the_radius_and_the_bounds() -> None:
    rng = np.random.default_rng(2)
    xy = rng.uniform(BOUNDS[0], BOUNDS[1], size=(6, 2))
    xy[0] = BOUNDS[0] + 0.01  # a corner: most of the disc lies outside the box
    moves = []
    for _ in range(300):
        new = LayoutShift("jitter", radius=0.1).draw(rng, xy, BOUNDS)
        moves.append(np.linalg.norm(new - xy, axis=1))
        assert np.all(new >= BOUNDS[0]) and np.all(new <= BOUNDS[1])
    dist = np.concatenate(moves)
    assert dist.max() <= 0.1 + 1e-12
    assert dist.max() > 0.09 and np.median(dist) > 0.05  # uniform in the disc: median R/sqrt 2


def test_the_seed_fixes_the_draw() -> None:
    xy = np.array([[0.0, 0.1], [0.1, -0.1], [-0.1, 0.0], [0.15, 0.2], [-0.15, -0.2]])

    def draw(shift: LayoutShift, init_state: int = 4) -> np.ndarray:
        return shift.draw(shift.rng("libero_object", 3, init_state, 0), xy, BOUNDS)

    for kind in ("permute:5", "jitter:0.1:5"):
        shift = LayoutShift.parse(kind)
        np.testing.assert_array_equal(draw(shift), draw(LayoutShift.parse(kind)))
        other = LayoutShift.parse(kind.replace(":5", ":6"))
        assert not np.array_equal(draw(shift), draw(other))
        assert not np.array_equal(draw(shift), draw(shift, init_state=5))


def test_what_moves_and_where() -> None:
    """Objects on the table's regions move, each with what stands on it (the bowl on the
    cookies); one on the stove stays."""
    problem: dict[str, Any] = {
        "objects": {"bowl": ["bowl_1", "bowl_2"], "cookies": ["cookies_1"], "plate": ["plate_1"]},
        "initial_state": [
            ["on", "bowl_1", "main_table_next_to_box_region"],
            ["on", "bowl_2", "cookies_1"],
            ["on", "cookies_1", "main_table_box_region"],
            ["on", "plate_1", "main_table_plate_region"],
            ["on", "flat_stove_1", "main_table_stove_region"],
        ],
        "regions": {
            "main_table_box_region": {"target": "main_table", "ranges": [[-0.1, 0.0, 0.0, 0.1]]},
            "main_table_plate_region": {"target": "main_table", "ranges": [[0.1, -0.2, 0.2, 0.0]]},
            "flat_stove_1_cook_region": {"target": "flat_stove_1", "ranges": []},
        },
    }
    moving = movable_on_table(problem, "main_table")
    assert moving == ["bowl_1", "cookies_1", "plate_1"]
    assert riders(problem, moving) == {"bowl_1": [], "cookies_1": ["bowl_2"], "plate_1": []}
    np.testing.assert_allclose(
        table_bounds(problem, "main_table", (0.5, 0.0, 0.9)), [[0.4, -0.2], [0.7, 0.1]]
    )


_SIM = """
import json, sys
import numpy as np
from clients.libero import suite as ls
from clients.libero import shift as sh
from clients.libero.evaluate import LiberoSim, Observations
from clients.libero.expert import expert_for, rollout
from clients.sim.runner import Episode
suite, out = sys.argv[1], sys.argv[2]
sim = LiberoSim(suite, Observations((), (), ()), ls.HORIZONS[suite], layout_shift="permute:0")
env = sim.make("0")
task, control, official = ls.task(suite, 0), env.env, env.states[0]
names = env.layouts.names
base = sh.settle(control, official)
xy = sh.object_xy(control, base, names)
res = {"names": names, "bounds": env.layouts.bounds.tolist(), "base": xy.tolist()}
# one object onto another's place: refused
target = xy.copy(); target[1] = xy[0]
res["overlap"] = sh.try_layout(control, base, names, target)[1]
res["unmoved"] = sh.try_layout(control, base, names, xy)[1]
layouts = {}
for spec in ("permute:0", "permute:1", "jitter:0.1:0", "jitter:0.1:1"):
    lay = sh.Layouts(control, suite, task, sh.LayoutShift.parse(spec))
    state, info = lay.state(0, official)
    again = sh.Layouts(control, suite, task, sh.LayoutShift.parse(spec)).state(0, official)[0]
    layouts[spec] = {"xy": sh.object_xy(control, state, names).tolist(), "info": info,
                     "same": bool(np.array_equal(state, again))}
res["layouts"] = layouts
episode = Episode(seed=0, horizon=ls.HORIZONS[suite], instruction=task.instruction, task="0",
                  init_state=0)
obs = sim.reset(env, episode)
res["episode_start"] = [np.asarray(obs[n + "_pos"])[:2].tolist() for n in names]
res["episode"] = rollout(sim, env, episode, expert_for(suite, task))
json.dump(res, open(out, "w"), default=str)
"""


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from tests.conftest import require_env

    require_env(ROOT / ".venv-libero", "libero")
    out = tmp_path_factory.mktemp("shift") / "shift.json"
    done = subprocess.run(
        [str(LIBERO_PYTHON), "-c", _SIM, "libero_object", str(out)],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl"},
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def test_an_overlapping_layout_is_refused(simulated: dict[str, Any]) -> None:
    assert simulated["overlap"] is not None and "interpenetration" in simulated["overlap"]
    assert simulated["unmoved"] is None  # the settled official layout itself passes


def test_permute_exchanges_placements_in_the_simulator(simulated: dict[str, Any]) -> None:
    base = np.array(simulated["base"])
    for spec in ("permute:0", "permute:1"):
        xy = np.array(simulated["layouts"][spec]["xy"])
        gaps = np.linalg.norm(xy[:, None] - base[None], axis=2)  # (new object, old place)
        nearest = gaps.argmin(axis=1)
        assert sorted(nearest) == list(range(len(base))), nearest  # each on another's place
        assert np.all(nearest != np.arange(len(base)))
        assert gaps.min(axis=1).max() < 0.02 + 1e-9  # DRIFT: settling moved it little


def test_jitter_stays_within_r_and_bounds_in_the_simulator(simulated: dict[str, Any]) -> None:
    base, bounds = np.array(simulated["base"]), np.array(simulated["bounds"])
    for spec in ("jitter:0.1:0", "jitter:0.1:1"):
        xy = np.array(simulated["layouts"][spec]["xy"])
        moved = np.linalg.norm(xy - base, axis=1)
        assert moved.max() <= 0.1 + 0.02, moved  # R, plus DRIFT while settling
        assert moved.max() > 0.01
        assert np.all(xy >= bounds[0] - 0.02) and np.all(xy <= bounds[1] + 0.02)


def test_a_seed_gives_one_layout(simulated: dict[str, Any]) -> None:
    layouts = simulated["layouts"]
    assert all(layout["same"] for layout in layouts.values())
    for kind in ("permute", "jitter:0.1"):
        first, second = (np.array(layouts[f"{kind}:{s}"]["xy"]) for s in (0, 1))
        assert np.abs(first - second).max() > 0.01


def test_a_shifted_episode_starts_shifted_and_the_expert_solves_it(
    simulated: dict[str, Any],
) -> None:
    start = np.array(simulated["episode_start"])
    shifted, base = np.array(simulated["layouts"]["permute:0"]["xy"]), np.array(simulated["base"])
    assert np.abs(start - shifted).max() < 0.01  # LIBERO's 5 settle steps move it little
    assert np.abs(start - base).max() > 0.05
    assert simulated["episode"]["success"], simulated["episode"]


def test_the_table_restricts_a_report_to_init_states() -> None:
    """``xil libero-table --column NAME=REPORT@0-1``: an official run over many init states
    beside a shifted run over a few, on the same episodes."""
    from xil_cli.libero_table import restrict

    episodes = [
        {"task": t, "init_state": j, "success": (t + j) % 3 != 0} for t in (0, 1) for j in range(4)
    ]
    rows = [{"task": t, "instruction": f"task {t}", "successes": 0, "episodes": 4} for t in (0, 1)]
    report = {"per_task": rows, "per_episode": episodes, "suite_average": 0.0}
    cut = restrict(report, "0-1")
    assert [(r["successes"], r["episodes"]) for r in cut["per_task"]] == [(1, 2), (2, 2)]
    assert (cut["successes"], cut["episodes"], cut["suite_average"]) == (3, 4, 0.75)
    with pytest.raises(ValueError, match="no episode of init states 9"):
        restrict(report, "9")
