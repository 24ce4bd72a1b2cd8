"""Normalizer: fitting per mode, constant dimensions, round trips, 0-d keys, non-float keys and
strict persistence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from xil_server.config import NormalizationConfig
from xil_server.normalization import Affine, Normalizer


def data(n: int = 200, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {
        "pos": (rng.normal(size=(n, 3)) * np.array([0.1, 2.0, 5.0]) + np.array([1, -2, 3])).astype(
            np.float32
        ),
        "hinge": rng.uniform(-3, 3, size=(n,)).astype(np.float32),  # 0-d per frame
        "image": rng.integers(0, 256, size=(n, 4, 4, 3), dtype=np.uint8),
        "grid": rng.normal(size=(n, 2, 3)).astype(np.float64),
    }
    actions = rng.uniform(-0.7, 0.4, size=(n, 7)).astype(np.float32)
    actions[:, 3] = 0.25  # constant dimension
    actions[:, 4] = 0.0  # constant zero dimension
    return obs, actions


def fit(obs_mode: str = "gaussian", act_mode: str = "minmax") -> Normalizer:
    obs, actions = data()
    return Normalizer.fit(
        obs, actions, NormalizationConfig(observations=obs_mode, actions=act_mode)
    )


def assert_finite(*arrays: np.ndarray) -> None:
    for a in arrays:
        assert np.all(np.isfinite(a)), a


# --------------------------------------------------------------------------- fit


def test_gaussian_observations_have_zero_mean_unit_std() -> None:
    obs, _ = data()
    norm = fit("gaussian")
    out = norm.normalize_observations(obs)
    for key in ("pos", "hinge", "grid"):
        assert out[key].dtype == np.float32
        assert out[key].shape == obs[key].shape
        np.testing.assert_allclose(out[key].mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(out[key].std(0), 1.0, atol=1e-4)
    aff = norm.observations["pos"]
    assert aff.shift.dtype == np.float32 and aff.scale.dtype == np.float32
    np.testing.assert_allclose(aff.shift, obs["pos"].mean(0), rtol=1e-5)
    np.testing.assert_allclose(aff.scale, obs["pos"].std(0), rtol=1e-4)


def test_gaussian_actions() -> None:
    _, actions = data()
    norm = fit(act_mode="gaussian")
    out = norm.normalize_actions(actions)
    varying = [0, 1, 2, 5, 6]
    np.testing.assert_allclose(out.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(out[:, varying].std(0), 1.0, atol=1e-4)


def test_minmax_maps_data_range_onto_minus_one_one() -> None:
    _, actions = data()
    norm = fit(act_mode="minmax")
    out = norm.normalize_actions(actions)
    assert out.dtype == np.float32
    assert out.min() >= -1 - 1e-6 and out.max() <= 1 + 1e-6
    varying = [0, 1, 2, 5, 6]
    np.testing.assert_allclose(out[:, varying].min(0), -1.0, atol=1e-6)
    np.testing.assert_allclose(out[:, varying].max(0), 1.0, atol=1e-6)


@pytest.mark.parametrize("act_mode", ["gaussian", "minmax"])
def test_constant_dimensions_get_scale_one_and_no_nan(act_mode: str) -> None:
    _, actions = data()
    norm = fit(act_mode=act_mode)
    assert norm.actions.scale[3] == 1.0 and norm.actions.scale[4] == 1.0
    assert np.all(norm.actions.scale > 0)
    out = norm.normalize_actions(actions)
    assert_finite(norm.actions.shift, norm.actions.scale, out)
    # Centred: the constant value maps to 0 and stays 0 (a pass-through up to the shift).
    np.testing.assert_allclose(out[:, 3], 0.0, atol=1e-7)
    np.testing.assert_allclose(out[:, 4], 0.0, atol=1e-7)


def test_constant_observation_dimension() -> None:
    obs = {"x": np.tile(np.array([[2.0, 5.0]], dtype=np.float32), (10, 1))}
    obs["x"][:, 1] += np.arange(10)
    norm = Normalizer.fit(obs, np.zeros((10, 2), np.float32), NormalizationConfig())
    aff = norm.observations["x"]
    assert aff.scale[0] == 1.0 and aff.shift[0] == 2.0
    assert_finite(norm.normalize_observations(obs)["x"])
    # All-constant actions: every dimension gets scale 1.
    np.testing.assert_array_equal(norm.actions.scale, np.ones(2, np.float32))
    assert_finite(norm.normalize_actions(np.zeros((10, 2), np.float32)))


def test_mode_none_is_identity() -> None:
    obs, actions = data()
    norm = fit("none", "none")
    for aff in (*norm.observations.values(), norm.actions):
        np.testing.assert_array_equal(aff.shift, np.zeros_like(aff.shift))
        np.testing.assert_array_equal(aff.scale, np.ones_like(aff.scale))
    np.testing.assert_array_equal(norm.normalize_actions(actions), actions)
    out = norm.normalize_observations(obs)
    np.testing.assert_array_equal(out["pos"], obs["pos"])
    np.testing.assert_array_equal(out["hinge"], obs["hinge"])


def test_unknown_mode_raises() -> None:
    from xil_server.normalization import _fit

    with pytest.raises(ValueError, match="unknown normalization 'robust'"):
        _fit(np.zeros((3, 2), np.float32), "robust")


@pytest.mark.parametrize("act_mode", ["gaussian", "minmax", "none"])
def test_actions_round_trip(act_mode: str) -> None:
    _, actions = data()
    norm = fit(act_mode=act_mode)
    back = norm.unnormalize_actions(norm.normalize_actions(actions))
    assert back.dtype == np.float32
    np.testing.assert_allclose(back, actions, atol=1e-6)
    # And the other way round: [-1, 1] model outputs map into the data range (minmax).
    z = np.linspace(-1, 1, 7 * 5, dtype=np.float32).reshape(5, 7)
    np.testing.assert_allclose(norm.normalize_actions(norm.unnormalize_actions(z)), z, atol=1e-6)


def test_minmax_unnormalize_of_unit_box_is_data_range() -> None:
    _, actions = data()
    norm = fit(act_mode="minmax")
    varying = [0, 1, 2, 5, 6]
    lo = norm.unnormalize_actions(-np.ones((1, 7), np.float32))[0]
    hi = norm.unnormalize_actions(np.ones((1, 7), np.float32))[0]
    np.testing.assert_allclose(lo[varying], actions[:, varying].min(0), atol=1e-6)
    np.testing.assert_allclose(hi[varying], actions[:, varying].max(0), atol=1e-6)


def test_zero_d_observation_keys_have_scalar_stats() -> None:
    obs, _ = data()
    norm = fit()
    aff = norm.observations["hinge"]
    assert aff.shift.shape == () and aff.scale.shape == ()
    assert norm.observations["pos"].shift.shape == (3,)
    assert norm.observations["grid"].scale.shape == (2, 3)
    # Stats broadcast over any leading (batch, time) axes.
    window = obs["hinge"][:6].reshape(2, 3)
    out = norm.normalize_observations({"hinge": window})["hinge"]
    assert out.shape == (2, 3)
    np.testing.assert_allclose(out, (window - aff.shift) / aff.scale, rtol=1e-6)


def test_non_float_observations_pass_through_untouched() -> None:
    obs, _ = data()
    norm = fit()
    assert "image" not in norm.observations
    out = norm.normalize_observations(obs)
    assert out["image"] is obs["image"]
    assert out["image"].dtype == np.uint8
    # Keys the normalizer does not know pass through as well.
    ints = np.arange(4, dtype=np.int64)
    assert norm.normalize_observations({"step": ints})["step"] is ints


def test_affine_forward_inverse() -> None:
    aff = Affine(np.array([1.0, -2.0], np.float32), np.array([2.0, 0.5], np.float32))
    x = np.array([[3.0, -1.0]], np.float32)
    np.testing.assert_array_equal(aff.forward(x), [[1.0, 2.0]])
    np.testing.assert_array_equal(aff.inverse(aff.forward(x)), x)


# --------------------------------------------------------------------------- persistence


def test_to_tensors_from_tensors_round_trip(tmp_path: Path) -> None:
    obs, actions = data()
    norm = fit()
    flat = norm.to_tensors()
    assert set(flat) == {
        "action.shift",
        "action.scale",
        *(f"obs.{k}.{p}" for k in ("pos", "hinge", "grid") for p in ("shift", "scale")),
    }
    # Through a real safetensors file, as in a checkpoint.
    file = tmp_path / "normalizer.safetensors"
    save_file(flat, str(file))
    back = Normalizer.from_tensors(load_file(str(file)), ["pos", "hinge", "grid"])
    assert set(back.observations) == {"pos", "hinge", "grid"}
    for key, value in back.to_tensors().items():
        assert value.shape == flat[key].shape and value.dtype == flat[key].dtype, key
        np.testing.assert_array_equal(value, flat[key])
    a, b = norm.normalize_observations(obs), back.normalize_observations(obs)
    for key in obs:
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(norm.normalize_actions(actions), back.normalize_actions(actions))


def test_from_tensors_ignores_keys_not_requested() -> None:
    flat = fit().to_tensors()
    back = Normalizer.from_tensors(flat, ["pos"])
    assert set(back.observations) == {"pos"}


@pytest.mark.parametrize(
    "drop", ["action.shift", "action.scale", "obs.hinge.scale", "obs.pos.shift"]
)
def test_from_tensors_missing_key_raises_naming_it(drop: str) -> None:
    flat = fit().to_tensors()
    del flat[drop]
    with pytest.raises(KeyError) as info:
        Normalizer.from_tensors(flat, ["pos", "hinge", "grid"])
    assert drop in str(info.value)


def test_from_tensors_key_never_fitted() -> None:
    flat = fit().to_tensors()
    with pytest.raises(KeyError) as info:
        Normalizer.from_tensors(flat, ["pos", "velocity"])
    message = str(info.value)
    assert "obs.velocity.shift" in message and "obs.velocity.scale" in message
