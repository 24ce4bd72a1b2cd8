"""Sampling plans: stateless, step counts validated, and exact with an ideal denoiser."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from xil_server.config import BCConfig, BesoConfig, DDPMConfig, HeadConfig, RFConfig
from xil_server.samplers import (
    StepRangeError,
    ddpm_alphas_cumprod,
    ddpm_timesteps,
    edm_preconditioning,
    make_plan,
    request_noise,
    run_plan,
    step_range,
)

HEAD = BesoConfig(max_steps=32)
TARGET = np.linspace(-0.9, 0.9, 14, dtype=np.float32).reshape(1, 2, 7)


def ideal(head: HeadConfig) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """What a perfect network predicts when all the data is the single chunk TARGET."""

    def beso(x_in: np.ndarray, level: np.ndarray) -> np.ndarray:
        assert isinstance(head, BesoConfig)
        sigma = np.exp(4 * level[0].astype(np.float64))  # inverse of c_noise = log(sigma) / 4
        c_skip, c_out, c_in = edm_preconditioning(sigma, head.sigma_data)
        return ((TARGET - c_skip * (x_in / c_in)) / c_out).astype(np.float32)

    def ddpm(x: np.ndarray, level: np.ndarray) -> np.ndarray:
        assert isinstance(head, DDPMConfig)
        t = round(float(level[0]) * head.train_timesteps)
        abar = ddpm_alphas_cumprod(head)[t]
        eps = (x - np.sqrt(abar) * TARGET) / np.sqrt(1 - abar)
        if head.prediction == "v":
            return (np.sqrt(abar) * eps - np.sqrt(1 - abar) * TARGET).astype(np.float32)
        return eps.astype(np.float32)

    def rf(x: np.ndarray, level: np.ndarray) -> np.ndarray:
        return ((x - TARGET) / level[0]).astype(np.float32)  # v = eps - a = (x_t - a) / t

    def bc(x: np.ndarray, level: np.ndarray) -> np.ndarray:
        return TARGET

    table = {BesoConfig: beso, DDPMConfig: ddpm, RFConfig: rf, BCConfig: bc}
    return table[type(head)]


HEADS = [
    BesoConfig(max_steps=32),
    BesoConfig(max_steps=32, sampler="euler_ancestral"),
    DDPMConfig(train_timesteps=32),
    DDPMConfig(train_timesteps=32, eta=1.0, beta_schedule="linear"),
    DDPMConfig(train_timesteps=32, prediction="epsilon", clip_sample=None),
    RFConfig(max_steps=32),
    BCConfig(),
]


@pytest.mark.parametrize("head", HEADS, ids=lambda h: h.type + getattr(h, "prediction", ""))
@pytest.mark.parametrize("steps", [1, 4, 16, 32])
def test_ideal_denoiser_recovers_the_data_point(head: HeadConfig, steps: int) -> None:
    if steps > step_range(head).max:
        pytest.skip("BC has one step")
    plan = make_plan(head, steps)
    unit = (-np.ones(7), np.ones(7))
    out = run_plan(plan, ideal(head), request_noise([np.random.default_rng(0)], (2, 7)), 1, unit)
    np.testing.assert_allclose(out, TARGET, atol=1e-4)


def test_step_range_is_validated_with_the_range_in_the_message() -> None:
    rng = step_range(HEAD)
    assert (rng.min, rng.max, rng.default) == (1, 32, 4)
    assert rng.check(None) == 4
    for bad in (0, -1, 33):
        with pytest.raises(StepRangeError, match="1 to 32"):
            rng.check(bad)
    with pytest.raises(StepRangeError):
        make_plan(HEAD, 0)
    assert (step_range(BCConfig()).min, step_range(BCConfig()).max) == (1, 1)
    assert step_range(DDPMConfig(train_timesteps=100)).max == 100


def test_ddpm_strides_over_its_training_timesteps() -> None:
    cfg = DDPMConfig(train_timesteps=100)
    assert list(ddpm_timesteps(cfg, 1)) == [99]  # one step starts from pure noise
    assert list(ddpm_timesteps(cfg, 4)) == [99, 66, 33, 0]
    full = ddpm_timesteps(cfg, 100)
    assert len(set(full)) == 100 and full[0] == 99 and full[-1] == 0
    abar = ddpm_alphas_cumprod(cfg)
    assert np.all(np.diff(abar) < 0) and 0 < abar[-1] < 1e-3 < abar[0] < 1


def test_plans_are_immutable_data() -> None:
    plan = make_plan(HEAD, 4)
    assert plan is make_plan(HEAD, 4)  # cached: nothing in it may change between requests
    assert plan.steps == 4
    assert np.all(np.diff(np.exp(4 * plan.noise_level)) < 0)  # sigma decreases
    assert plan.init_scale == HEAD.sigma_max
