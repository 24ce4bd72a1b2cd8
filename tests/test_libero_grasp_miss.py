"""``clients.libero.grasp_miss``'s parts that need no LIBERO: which object an instruction
names, and the per-task table of misses (the recordings it reads are checked by
``clients.recording``; a real run is in docs/libero.md)."""

from __future__ import annotations

import pytest

from clients.libero.grasp_miss import table, target_kind

LAYOUT = ("alphabet_soup", "basket", "bbq_sauce", "salad_dressing")


def test_the_object_to_pick_is_the_one_after_pick_up_the() -> None:
    # "basket" is named too, as the destination: not the target
    text = "pick up the salad dressing and place it in the basket"
    assert target_kind(text, LAYOUT) == "salad_dressing"
    assert target_kind("pick up the bbq sauce and place it in the basket", LAYOUT) == "bbq_sauce"


def test_an_instruction_naming_no_known_kind_is_refused_with_the_kinds() -> None:
    with pytest.raises(ValueError, match=r"names none of the object kinds.*alphabet_soup"):
        target_kind("pick up the black bowl and place it on the plate", LAYOUT)


def test_table_medians_and_counts_per_task() -> None:
    rows = [(2, True, 1.0), (2, True, 2.0), (2, False, 3.0), (2, False, 1.5), (2, False, None),
            (3, False, 7.0)]  # fmt: skip
    lines = table(rows)
    assert lines[2] == "| 2 | 5 | 2 | 1.5 | 2.2 | 1/3 | 1 |"
    assert lines[3] == "| 3 | 1 | 0 | - | 7.0 | 1/1 | 0 |"
