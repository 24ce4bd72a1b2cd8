"""The suite-wide object layout ``object-slots`` (clients/libero/suite.py), on hand-made
observations: numpy only, so it runs in the main venv. The real layout of a suite (it reads
every task's BDDL file) is exercised by the LIBERO episode in tests/test_libero.py."""

from __future__ import annotations

import numpy as np
import pytest

from clients.libero import suite as ls

LAYOUT = ("akita_black_bowl", "akita_black_bowl", "cookies", "plate")


def _obs(**positions: tuple[float, float, float]) -> dict[str, np.ndarray]:
    """Observations of objects at ``positions``; object k's quaternion is (k, k, k, k)."""
    out = {}
    for k, (name, pos) in enumerate(positions.items(), start=1):
        out[name + "_pos"] = np.array(pos, dtype=np.float64)
        out[name + "_quat"] = np.full(4, float(k))
    out[ls.EEF_POS] = np.array([0.1, -0.2, 1.0])
    return out


def test_category_strips_the_instance_number() -> None:
    assert ls.category("akita_black_bowl_2") == "akita_black_bowl"
    assert ls.category("basket_1") == "basket"
    assert ls.category("flat_stove") == "flat_stove"


def test_same_category_instances_are_ordered_by_position_not_by_name() -> None:
    # bowl_1 (the BDDL's target in every LIBERO-Spatial task) stands at larger x than bowl_2:
    # it takes the second bowl slot, so the layout does not say which bowl is the target.
    obs = _obs(akita_black_bowl_1=(0.2, 0.0, 0.9), akita_black_bowl_2=(-0.1, 0.3, 0.9),
               plate_1=(0.0, 0.0, 0.9))  # fmt: skip
    objects = ("akita_black_bowl_1", "akita_black_bowl_2", "plate_1")
    slots = ls.slot_instances(LAYOUT, objects, obs)
    assert slots == ("akita_black_bowl_2", "akita_black_bowl_1", None, "plate_1")
    # equal x: y decides
    obs["akita_black_bowl_2_pos"] = np.array([0.2, -0.5, 0.9])
    assert ls.slot_instances(LAYOUT, objects, obs)[:2] == (
        "akita_black_bowl_2",
        "akita_black_bowl_1",
    )


def test_object_slots_packs_pose_offset_and_presence_with_empty_slots_zero() -> None:
    obs = _obs(akita_black_bowl_1=(0.2, 0.0, 0.9), plate_1=(0.5, 0.6, 0.7))
    slots = ls.slot_instances(LAYOUT, ("akita_black_bowl_1", "plate_1"), obs)
    vector = ls.object_slots(slots, obs)
    assert vector.shape == (len(LAYOUT) * ls.SLOT_WIDTH,) and vector.dtype == np.float32
    rows = vector.reshape(len(LAYOUT), ls.SLOT_WIDTH)
    # the gripper stands at (0.1, -0.2, 1.0): each offset is the object's position minus it
    np.testing.assert_allclose(rows[0], [0.2, 0, 0.9, 1, 1, 1, 1, 0.1, 0.2, -0.1, 1], atol=1e-6)
    np.testing.assert_array_equal(rows[1], np.zeros(11))  # the second bowl slot: no such bowl
    np.testing.assert_array_equal(rows[2], np.zeros(11))  # no cookies in this task
    np.testing.assert_allclose(rows[3], [0.5, 0.6, 0.7, 2, 2, 2, 2, 0.4, 0.8, -0.3, 1], atol=1e-6)


def test_a_slot_keeps_its_instance_when_the_objects_move_past_each_other() -> None:
    first = _obs(akita_black_bowl_1=(0.2, 0.0, 0.9), akita_black_bowl_2=(-0.1, 0.0, 0.9))
    slots = ls.slot_instances(LAYOUT[:2], ("akita_black_bowl_1", "akita_black_bowl_2"), first)
    later = _obs(akita_black_bowl_1=(-0.3, 0.0, 1.1), akita_black_bowl_2=(-0.1, 0.0, 0.9))
    rows = ls.object_slots(slots, later).reshape(2, ls.SLOT_WIDTH)
    np.testing.assert_allclose(rows[1, :3], [-0.3, 0.0, 1.1], rtol=1e-6)  # bowl_1, carried


def test_a_missing_pose_is_a_key_error_naming_it() -> None:
    with pytest.raises(KeyError, match="plate_1_pos"):
        ls.slot_instances(LAYOUT, ("plate_1",), {})
