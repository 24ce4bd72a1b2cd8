"""DART-style perturbations for demonstrations: the expert's action is executed with injected
noise and occasional pushes, while the clean action (what the expert does in the state the
perturbation led to) is what a demonstration records as the label. The demonstrations then
hold off-nominal states and the expert's corrections from them.

Per step, for a clean action ``label`` (7,): Gaussian noise of standard deviation ``sigma``
(action units) is added to the translation ``[:3]``; with probability ``push_prob`` a push
starts (unless one is under way): for ``push_steps`` steps the translation is replaced by a
fixed random direction at ``push_scale`` (plus the noise). Rotation and gripper are the
expert's. The result is clipped to [-1, 1].
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Perturbation:
    sigma: float = 0.0  # translation noise, standard deviation in action units (1 = 5 cm/step)
    push_prob: float = 0.0  # chance per step that a push starts
    push_steps: int = 5  # steps a push lasts
    push_scale: float = 0.5  # push translation command (action units)
    seed: int = 0  # with the episode's seed, seeds the perturbation's own generator

    def __post_init__(self) -> None:
        if self.sigma < 0 or not np.isfinite(self.sigma):
            raise ValueError(f"perturbation sigma must be >= 0, got {self.sigma}")
        if not 0.0 <= self.push_prob <= 1.0:
            raise ValueError(f"perturbation push_prob must be in [0, 1], got {self.push_prob}")
        if self.push_steps < 1:
            raise ValueError(f"perturbation push_steps must be >= 1, got {self.push_steps}")
        if not 0.0 <= self.push_scale <= 1.0:
            raise ValueError(f"perturbation push_scale must be in [0, 1], got {self.push_scale}")

    @property
    def active(self) -> bool:
        return self.sigma > 0 or self.push_prob > 0

    @classmethod
    def parse(cls, text: str) -> Perturbation:
        """``"sigma=0.2,push_prob=0.02,push_steps=5"``; a bare number is ``sigma``."""
        names = {f.name: f.type for f in fields(cls)}
        values: dict[str, Any] = {}
        for part in (p.strip() for p in text.split(",") if p.strip()):
            key, sep, value = part.partition("=")
            if not sep:
                key, value = "sigma", key
            key = key.strip()
            if key not in names:
                raise ValueError(
                    f"--perturb: unknown setting {key!r}; settings: {', '.join(names)}"
                )
            try:
                values[key] = int(value) if key in ("push_steps", "seed") else float(value)
            except ValueError as err:
                raise ValueError(f"--perturb {key}={value!r}: a number expected") from err
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @staticmethod
    def file_attr(perturb: Perturbation | None) -> str:
        """A demo file's ``perturb`` attribute: the settings as JSON, or "null" when none or
        inactive (plain demonstrations)."""
        return perturb.to_json() if perturb is not None and perturb.active else "null"

    def for_episode(self, episode_seed: int) -> Perturber:
        return Perturber(self, episode_seed)


class Perturber:
    """One episode's perturbation stream: call it on each clean action, in order."""

    def __init__(self, cfg: Perturbation, episode_seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng([cfg.seed, episode_seed])
        self.push_left = 0
        self.push = np.zeros(3)

    def __call__(self, label: np.ndarray) -> np.ndarray:
        """(7,) clean action -> (7,) float32 executed action."""
        cfg = self.cfg
        out = np.array(label, dtype=np.float64)
        # Every draw happens every step, so the stream does not depend on the labels.
        noise = self.rng.normal(0.0, 1.0, 3) * cfg.sigma
        starts = self.rng.random() < cfg.push_prob
        direction = self.rng.normal(0.0, 1.0, 3)
        if self.push_left == 0 and starts:
            self.push_left = cfg.push_steps
            self.push = cfg.push_scale * direction / max(float(np.linalg.norm(direction)), 1e-9)
        if self.push_left > 0:
            out[:3] = self.push
            self.push_left -= 1
        out[:3] += noise
        return np.clip(out, -1.0, 1.0).astype(np.float32)
