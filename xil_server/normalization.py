"""Observation and action normalization as per-dimension affine maps, in numpy.

``normalized = (x - shift) / scale``. Both runtimes and the trainer apply the same numpy code,
and the statistics are saved with the checkpoint (``normalizer.safetensors``), so a served
model can never be paired with the wrong statistics. A missing key is an error.

Constant dimensions (e.g. rotation about x and y in a scripted expert's actions) get scale 1,
so they pass through instead of dividing by zero.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from xil_server.config import NormalizationConfig

_EPS = 1e-6


@dataclass(frozen=True)
class Affine:
    shift: np.ndarray  # (*feature_shape,) float32
    scale: np.ndarray  # (*feature_shape,) float32, never 0

    def forward(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.shift) / self.scale).astype(np.float32, copy=False)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return (x * self.scale + self.shift).astype(np.float32, copy=False)


def _fit(data: np.ndarray, mode: str) -> Affine:
    """Per-element statistics over the first axis: (N, *frame) -> shift, scale of shape frame."""
    flat = data.reshape(len(data), -1).astype(np.float64)
    if mode == "gaussian":
        shift, spread = flat.mean(0), flat.std(0)
    elif mode == "minmax":  # maps [min, max] to [-1, 1]
        lo, hi = flat.min(0), flat.max(0)
        shift, spread = (hi + lo) / 2, (hi - lo) / 2
    elif mode == "none":
        shift, spread = np.zeros(flat.shape[1]), np.ones(flat.shape[1])
    else:
        raise ValueError(f"unknown normalization {mode!r}; expected gaussian, minmax or none")
    # Constant dimensions pass through unscaled (centred for gaussian/minmax).
    spread = np.where(spread < _EPS, 1.0, spread)
    frame = data.shape[1:]
    return Affine(shift.astype(np.float32).reshape(frame), spread.astype(np.float32).reshape(frame))


class Normalizer:
    """Affine maps for every float observation key and for the actions."""

    def __init__(self, observations: Mapping[str, Affine], actions: Affine) -> None:
        self.observations = dict(observations)
        self.actions = actions

    @classmethod
    def fit(
        cls,
        observations: Mapping[str, np.ndarray],
        actions: np.ndarray,
        config: NormalizationConfig,
    ) -> Normalizer:
        """``observations[key]``: (N, *frame_shape) over the whole dataset; ``actions``: (N, Da)."""
        obs = {
            key: _fit(value, config.observations)
            for key, value in observations.items()
            if np.issubdtype(value.dtype, np.floating)
        }
        return cls(obs, _fit(actions, config.actions))

    def normalize_observations(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Float keys are normalized; other dtypes (e.g. uint8 images) pass to the encoders."""
        out = {}
        for key, value in obs.items():
            affine = self.observations.get(key)
            out[key] = affine.forward(value) if affine is not None else value
        return out

    def normalize_actions(self, actions: np.ndarray) -> np.ndarray:
        return self.actions.forward(actions)

    def unnormalize_actions(self, actions: np.ndarray) -> np.ndarray:
        return self.actions.inverse(actions)

    # ------------------------------------------------------------------ persistence

    def to_tensors(self) -> dict[str, np.ndarray]:
        flat = {"action.shift": self.actions.shift, "action.scale": self.actions.scale}
        for key, aff in self.observations.items():
            flat[f"obs.{key}.shift"] = aff.shift
            flat[f"obs.{key}.scale"] = aff.scale
        return flat

    @classmethod
    def from_tensors(cls, flat: Mapping[str, np.ndarray], float_keys: list[str]) -> Normalizer:
        """Strict: every float observation key of the spec and the actions must be present."""
        needed = ["action.shift", "action.scale"]
        needed += [f"obs.{k}.{part}" for k in float_keys for part in ("shift", "scale")]
        missing = [name for name in needed if name not in flat]
        if missing:
            raise KeyError(f"normalizer statistics missing: {', '.join(missing)}")
        obs = {k: Affine(flat[f"obs.{k}.shift"], flat[f"obs.{k}.scale"]) for k in float_keys}
        return cls(obs, Affine(flat["action.shift"], flat["action.scale"]))
