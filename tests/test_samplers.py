"""Sampling plans: stateless, step counts validated, and correct on a known denoiser."""

from __future__ import annotations

import numpy as np
import pytest

from xil_server.config import BesoConfig
from xil_server.samplers import (
    StepRangeError,
    edm_preconditioning,
    make_plan,
    request_noise,
    run_plan,
    step_range,
)

HEAD = BesoConfig(max_steps=32)


@pytest.mark.parametrize("steps", [1, 4, 16, 32])
@pytest.mark.parametrize("sampler", ["ddim", "euler_ancestral"])
def test_oracle_denoiser_recovers_the_data_point(steps: int, sampler: str) -> None:
    """If all data is one point a, the ideal denoiser is D(x) = a; every plan must land on a."""
    head = BesoConfig(max_steps=32, sampler=sampler)
    plan = make_plan(head, steps)
    target = np.linspace(-0.9, 0.9, 14, dtype=np.float32).reshape(1, 2, 7)
    sigma_of_level = lambda level: np.exp(4 * level)  # noqa: E731  (inverse of c_noise)

    def denoise(x_in: np.ndarray, level: np.ndarray) -> np.ndarray:
        sigma = sigma_of_level(level[0].astype(np.float64))
        c_skip, c_out, c_in = edm_preconditioning(sigma, head.sigma_data)
        x = x_in / c_in
        return ((target - c_skip * x) / c_out).astype(np.float32)  # F such that D(x) = target

    rng = np.random.default_rng(0)
    out = run_plan(plan, denoise, request_noise([rng], (2, 7)), 1)
    np.testing.assert_allclose(out, target, atol=1e-4)


def test_step_range_is_validated_with_the_range_in_the_message() -> None:
    rng = step_range(HEAD)
    assert (rng.min, rng.max, rng.default) == (1, 32, 4)
    assert rng.check(None) == 4
    for bad in (0, -1, 33):
        with pytest.raises(StepRangeError, match="1 to 32"):
            rng.check(bad)
    with pytest.raises(StepRangeError):
        make_plan(HEAD, 0)


def test_plans_are_immutable_data() -> None:
    plan = make_plan(HEAD, 4)
    assert plan is make_plan(HEAD, 4)  # cached: nothing in it may change between requests
    assert plan.steps == 4
    assert np.all(np.diff(np.exp(4 * plan.noise_level)) < 0)  # sigma decreases
    assert plan.init_scale == HEAD.sigma_max
