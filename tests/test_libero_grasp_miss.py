"""``clients.libero.grasp_miss``'s parts that need no LIBERO: which slot holds the target
(one of its kind, or the one nearest its init position among several), and the per-task
table of misses (the recordings it reads are checked by ``clients.recording``; a real run is
in results/libero_runs.md)."""

from __future__ import annotations

import numpy as np
import pytest

from clients.libero.grasp_miss import Outcome, table, target_slot

LAYOUT = ("akita_black_bowl", "akita_black_bowl", "cookies", "plate")


def slots(*positions: tuple[float, float, float]) -> np.ndarray:
    out = np.zeros((len(positions), 11))
    out[:, :3] = positions
    return out


def unused() -> np.ndarray:
    raise AssertionError("a kind with one slot needs no init position")


def test_a_kind_with_one_slot_is_that_slot() -> None:
    first = slots((0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0))
    assert target_slot(LAYOUT, "cookies", first, unused) == 2


def test_a_repeated_kind_is_the_slot_nearest_the_targets_init_position() -> None:
    # Slots of one kind are filled by where the instances stand, not by name: the target
    # (bowl _1) is in slot 1 here, the bowl in slot 0 stands elsewhere.
    first = slots((0.10, -0.20, 0.9), (-0.05, 0.15, 0.9), (0, 0, 0), (0, 0, 0))
    assert target_slot(LAYOUT, "akita_black_bowl", first, lambda: (-0.04, 0.16, 0.9)) == 1
    assert target_slot(LAYOUT, "akita_black_bowl", first, lambda: (0.09, -0.2, 0.9)) == 0


def test_a_kind_not_in_the_layout_is_refused_with_the_kinds() -> None:
    with pytest.raises(ValueError, match=r"'ketchup' is none of the object kinds.*cookies"):
        target_slot(LAYOUT, "ketchup", slots(*[(0, 0, 0)] * 4), unused)


def test_table_medians_and_counts_per_task() -> None:
    def row(task: int, success: bool, miss: float | None, other: bool | None = False,
            lifted: bool = False, held: bool = False) -> Outcome:  # fmt: skip
        return Outcome(task, success, miss, other, lifted, held)

    rows = [row(2, True, 1.0, lifted=True), row(2, True, 2.0, lifted=True),
            row(2, False, 3.0, other=True), row(2, False, 1.5, lifted=True, held=True),
            row(2, False, None, None), row(3, False, 7.0, True, lifted=True)]  # fmt: skip
    lines = table(rows)
    assert lines[2] == "| 2 | 5 | 2 | 1.5 | 2.2 | 1/3 | 1/3 | 1/3 | 1/1 | 1 |"
    assert lines[3] == "| 3 | 1 | 0 | - | 7.0 | 1/1 | 1/1 | 1/1 | 0/1 | 0 |"
