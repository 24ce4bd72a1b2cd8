"""Stateless sampling plans shared by every runtime (torch, onnxruntime) and every head.

A head turns a step count into a :class:`SamplingPlan`: float64 coefficient arrays. One loop,
:func:`run_plan`, executes any plan with ``+``, ``*``, the network call and a noise source:

    x = init_scale * z_0
    for i in range(steps):
        pred = denoise(input_scale[i] * x, noise_level[i])
        x = x_coef[i] * x + pred_coef[i] * pred + noise_coef[i] * z_{i+1}

Every deterministic sampler of the X-IL heads is linear in (x, prediction) per step, so the
whole sampler is data. Plans hold no cursor, so two requests in flight never share state; the
noise comes from each request's own generator. This module imports no torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from xil_server.config import BCConfig, BesoConfig, DDPMConfig, HeadConfig, RFConfig


class StepRangeError(ValueError):
    """A denoising step count outside what the model supports."""


@dataclass(frozen=True)
class StepRange:
    min: int
    max: int
    default: int

    def check(self, steps: int | None) -> int:
        if steps is None:
            return self.default
        if not self.min <= steps <= self.max:
            raise StepRangeError(
                f"denoising_steps={steps} is out of range: this model accepts "
                f"{self.min} to {self.max} (default {self.default})"
            )
        return steps


@dataclass(frozen=True)
class SamplingPlan:
    init_scale: float
    input_scale: np.ndarray  # (S,)
    noise_level: np.ndarray  # (S,) the scalar the network is conditioned on
    x_coef: np.ndarray  # (S,)
    pred_coef: np.ndarray  # (S,)
    noise_coef: np.ndarray  # (S,) scale of fresh noise added after step i

    @property
    def steps(self) -> int:
        return len(self.noise_level)


# --------------------------------------------------------------------------- BESO / EDM


def edm_preconditioning(sigma, sigma_data: float):
    """EDM's (c_skip, c_out, c_in) for sigma: float, numpy or torch (only arithmetic is used).

    The denoised estimate is ``D(x) = c_skip * x + c_out * F(c_in * x, log(sigma) / 4)``.
    """
    total = sigma**2 + sigma_data**2
    return sigma_data**2 / total, sigma * sigma_data / total**0.5, total**-0.5


def beso_noise_level(log_sigma):
    """EDM's c_noise: what the network is conditioned on, given log(sigma)."""
    return 0.25 * log_sigma


def exponential_sigmas(cfg: BesoConfig, steps: int) -> np.ndarray:
    """``steps`` sigmas log-spaced from sigma_max down to sigma_min, then a final 0."""
    sigmas = np.exp(np.linspace(np.log(cfg.sigma_max), np.log(cfg.sigma_min), steps))
    if steps == 1:
        sigmas = np.array([cfg.sigma_max])
    return np.append(sigmas, 0.0)


def beso_plan(cfg: BesoConfig, steps: int) -> SamplingPlan:
    sigmas = exponential_sigmas(cfg, steps)
    sigma, sigma_next = sigmas[:-1], sigmas[1:]
    if cfg.sampler == "euler_ancestral":
        # Split the move into a deterministic step to sigma_down plus fresh noise sigma_up.
        up = np.minimum(sigma_next, np.sqrt(sigma_next**2 * (sigma**2 - sigma_next**2) / sigma**2))
        target = np.sqrt(sigma_next**2 - up**2)
    else:
        up, target = np.zeros_like(sigma), sigma_next
    c_skip, c_out, c_in = edm_preconditioning(sigma, cfg.sigma_data)
    # x' = r x + (1 - r) D(x), r = target / sigma  (DDIM in sigma; Euler on the ODE)
    ratio = target / sigma
    return SamplingPlan(
        init_scale=float(cfg.sigma_max),
        input_scale=c_in,
        noise_level=beso_noise_level(np.log(sigma)),
        x_coef=ratio + (1 - ratio) * c_skip,
        pred_coef=(1 - ratio) * c_out,
        noise_coef=up,
    )


# --------------------------------------------------------------------------- DDPM


def ddpm_alphas_cumprod(cfg: DDPMConfig) -> np.ndarray:
    """alpha-bar_t for t = 0..T-1 (float64), shared by the loss and the sampler."""
    n = cfg.train_timesteps
    if cfg.beta_schedule == "linear":
        betas = np.linspace(1e-4, 0.02, n) * (1000 / n)  # the DDPM paper's, rescaled to T
    else:  # cosine (Nichol & Dhariwal), betas capped at 0.999
        f = np.cos((np.arange(n + 1) / n + 0.008) / 1.008 * np.pi / 2) ** 2
        betas = np.minimum(1 - f[1:] / f[:-1], 0.999)
    return np.cumprod(1 - betas)


def ddpm_timesteps(cfg: DDPMConfig, steps: int) -> np.ndarray:
    """``steps`` distinct training timesteps, evenly strided from T-1 (noise) down to 0
    (distinct because steps <= T keeps the stride >= 1)."""
    return np.round(np.linspace(cfg.train_timesteps - 1, 0, steps)).astype(int)


def ddpm_plan(cfg: DDPMConfig, steps: int) -> SamplingPlan:
    """DDIM (eta 0) / DDPM-like (eta 1) updates on a strided subset, in closed form:
    x' = sqrt(ab') x0 + sqrt(1 - ab' - s^2) eps + s z with x0 = (x - sqrt(1 - ab) eps) / sqrt(ab).
    """
    abar = ddpm_alphas_cumprod(cfg)
    ts = ddpm_timesteps(cfg, steps)
    ab = abar[ts]
    ab_next = np.append(abar[ts[1:]], 1.0)  # after the last step: x0 itself
    sigma = cfg.eta * np.sqrt((1 - ab_next) / (1 - ab) * (1 - ab / ab_next))
    ratio = np.sqrt(ab_next / ab)
    return SamplingPlan(
        init_scale=1.0,
        input_scale=np.ones(steps),
        noise_level=ts / cfg.train_timesteps,
        x_coef=ratio,
        pred_coef=np.sqrt(np.maximum(1 - ab_next - sigma**2, 0.0)) - ratio * np.sqrt(1 - ab),
        noise_coef=sigma,
    )


# --------------------------------------------------------------------------- RF, BC


def rf_plan(cfg: RFConfig, steps: int) -> SamplingPlan:
    """Euler on dx/dt = v from t = 1 (noise) to 0 (actions): x' = x + (t' - t) v."""
    t = np.linspace(1.0, 0.0, steps + 1)
    return SamplingPlan(
        init_scale=1.0,
        input_scale=np.ones(steps),
        noise_level=t[:-1],
        x_coef=np.ones(steps),
        pred_coef=t[1:] - t[:-1],
        noise_coef=np.zeros(steps),
    )


def bc_plan(cfg: BCConfig, steps: int) -> SamplingPlan:
    """One network call on a zero input: the prediction is the action chunk."""
    zero = np.zeros(1)
    return SamplingPlan(0.0, zero, zero, zero, np.ones(1), zero)


# --------------------------------------------------------------------------- dispatch


def step_range(head: HeadConfig) -> StepRange:
    if isinstance(head, BCConfig):
        return StepRange(1, 1, 1)
    if isinstance(head, DDPMConfig):
        return StepRange(1, head.train_timesteps, head.default_steps)
    return StepRange(1, head.max_steps, head.default_steps)


_PLANS: dict[type, Callable[..., SamplingPlan]] = {
    BesoConfig: beso_plan,
    DDPMConfig: ddpm_plan,
    RFConfig: rf_plan,
    BCConfig: bc_plan,
}


@lru_cache(maxsize=256)
def make_plan(head: HeadConfig, steps: int) -> SamplingPlan:
    """The plan of ``head`` for ``steps`` (validated); plans are immutable, so cached."""
    step_range(head).check(steps)
    plan = _PLANS.get(type(head))
    if plan is None:
        raise TypeError(f"no sampling plan for head type {type(head).__name__}")
    return plan(head, steps)


Denoise = Callable[[np.ndarray, np.ndarray], np.ndarray]
NoiseSource = Callable[[], np.ndarray]


def run_plan(plan: SamplingPlan, denoise: Denoise, noise: NoiseSource, batch: int) -> np.ndarray:
    """Execute ``plan``; ``denoise(x_in (B,Ta,Da), level (B,)) -> (B,Ta,Da)``, ``noise() -> (B,Ta,Da)``."""
    x = np.float32(plan.init_scale) * noise()
    for i in range(plan.steps):
        level = np.full((batch,), plan.noise_level[i], dtype=np.float32)
        pred = denoise(np.float32(plan.input_scale[i]) * x, level)
        x = np.float32(plan.x_coef[i]) * x + np.float32(plan.pred_coef[i]) * pred
        if plan.noise_coef[i] > 0:
            x = x + np.float32(plan.noise_coef[i]) * noise()
    return x


def request_noise(rngs: list[np.random.Generator], shape: tuple[int, int]) -> NoiseSource:
    """Noise for a batch where row b comes from request b's own generator, so a seeded
    request gets the same actions whether it runs alone or batched with others."""

    def draw() -> np.ndarray:
        return np.stack([rng.standard_normal(shape, dtype=np.float32) for rng in rngs])

    return draw
