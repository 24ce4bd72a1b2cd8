"""Stateless sampling plans shared by every runtime (torch, onnxruntime) and every head.

A head turns a step count into a :class:`SamplingPlan`: float64 coefficient arrays. One loop,
:func:`run_plan`, executes any plan with ``+``, ``*``, an optional clip, the network call and
a noise source:

    x = init_scale * z_0
    for i in range(steps):
        pred = denoise(input_scale[i] * x, noise_level[i])
        x0 = clip(x0_from_x[i] * x + x0_from_pred[i] * pred)      # estimate of the actions
        x = next_from_x[i] * x + next_from_x0[i] * x0 + noise_coef[i] * z_{i+1}

Every sampler of the X-IL heads (EDM/DDIM, DDIM/DDPM, Euler flow, BC) is linear in
(x, prediction) per step once written through the clean-action estimate x0, so the whole
sampler is data. Plans hold no cursor, so two requests in flight never share state; the
noise comes from each request's own generator. This module imports no torch.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any

import numpy as np

from xil_server.config import BCConfig, BesoConfig, DDPMConfig, HeadConfig, RFConfig
from xil_server.rtc import Inpainting, guidance_weight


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
    """Every step: estimate the clean actions x0 linearly from (x, prediction), optionally
    clip that estimate, then move x linearly between x and x0 (plus fresh noise)."""

    init_scale: float
    input_scale: np.ndarray  # (S,) network input = input_scale * x
    noise_level: np.ndarray  # (S,) the scalar the network is conditioned on
    x0_from_x: np.ndarray  # (S,) x0 = x0_from_x * x + x0_from_pred * pred
    x0_from_pred: np.ndarray  # (S,)
    next_from_x: np.ndarray  # (S,) x' = next_from_x * x + next_from_x0 * x0 + noise_coef * z
    next_from_x0: np.ndarray  # (S,)
    noise_coef: np.ndarray  # (S,)
    # x0 is clipped to the action bounds widened ``clip`` times about their centre (None: no
    # clip); the bounds come from the normalizer (run_plan's ``bounds``).
    clip: float | None = None
    # (S,) each step's input as the forward process makes it, x = signal * a + noise_std * eps
    # (what real-time chunking noises a prefix with); None for a plan that does not sample.
    signal: np.ndarray | None = None
    noise_std: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return len(self.noise_level)

    @cached_property
    def coefficients32(self) -> dict[str, np.ndarray]:
        """The per-step coefficients as float32 (S,), converted once per plan (make_plan
        caches plans, so once per step count), not on every request."""
        return {name: getattr(self, name).astype(np.float32) for name in COEFFICIENTS}

    @cached_property
    def per_step(self) -> tuple[dict[str, np.float32], ...]:
        """Step i's float32 coefficients by name (what :func:`estimate_x0` and
        :func:`next_x` take), once per plan."""
        c = self.coefficients32
        return tuple({name: c[name][i] for name in COEFFICIENTS} for i in range(self.steps))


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
    # x0 = D(x) = c_skip x + c_out F;  x' = r x + (1 - r) x0, r = target / sigma
    # (DDIM in sigma, which is Euler on the probability-flow ODE)
    ratio = target / sigma
    return SamplingPlan(
        init_scale=float(cfg.sigma_max),
        input_scale=c_in,
        noise_level=beso_noise_level(np.log(sigma)),
        x0_from_x=c_skip,
        x0_from_pred=c_out,
        next_from_x=ratio,
        next_from_x0=1 - ratio,
        noise_coef=up,
        signal=np.ones(steps),
        noise_std=sigma,
    )


# --------------------------------------------------------------------------- DDPM


def ddpm_alphas_cumprod(cfg: DDPMConfig) -> np.ndarray:
    """alpha-bar_t for t = 0..T-1 (float64), shared by the loss and the sampler."""
    n = cfg.train_timesteps
    if cfg.beta_schedule == "linear":
        betas = np.linspace(1e-4, 0.02, n) * (1000 / n)  # the DDPM paper's, rescaled to T
    else:  # cosine (Nichol & Dhariwal)
        f = np.cos((np.arange(n + 1) / n + 0.008) / 1.008 * np.pi / 2) ** 2
        betas = 1 - f[1:] / f[:-1]
    # Capped at 0.999 (as in improved DDPM): for small T the rescaled linear betas exceed 1.
    betas = np.minimum(betas, 0.999)
    if cfg.betas_float32:
        betas = betas.astype(np.float32).astype(np.float64)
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
    # eps consistent with the (possibly clipped) x0: (x - sqrt(ab) x0) / sqrt(1 - ab)
    to_eps = np.sqrt(np.maximum(1 - ab_next - sigma**2, 0.0)) / np.sqrt(1 - ab)
    if cfg.prediction == "v":  # x0 = sqrt(ab) x - sqrt(1 - ab) v
        x0_from_x, x0_from_pred = np.sqrt(ab), -np.sqrt(1 - ab)
    else:  # x0 = (x - sqrt(1 - ab) eps) / sqrt(ab)
        x0_from_x, x0_from_pred = 1 / np.sqrt(ab), -np.sqrt((1 - ab) / ab)
    return SamplingPlan(
        init_scale=1.0,
        input_scale=np.ones(steps),
        noise_level=ts / cfg.train_timesteps,
        x0_from_x=x0_from_x,
        x0_from_pred=x0_from_pred,
        next_from_x=to_eps,
        next_from_x0=np.sqrt(ab_next) - to_eps * np.sqrt(ab),
        noise_coef=sigma,
        clip=cfg.clip_sample,
        signal=np.sqrt(ab),
        noise_std=np.sqrt(1 - ab),
    )


# --------------------------------------------------------------------------- RF, BC


def rf_plan(cfg: RFConfig, steps: int) -> SamplingPlan:
    """Euler on dx/dt = v from t = 1 (noise) to 0 (actions): x' = x + (t' - t) v, written
    through x0 = x - t v as x' = (t'/t) x + (1 - t'/t) x0."""
    t = np.linspace(1.0, 0.0, steps + 1)
    ratio = t[1:] / t[:-1]
    return SamplingPlan(
        init_scale=1.0,
        input_scale=np.ones(steps),
        noise_level=t[:-1],
        x0_from_x=np.ones(steps),
        x0_from_pred=-t[:-1],
        next_from_x=ratio,
        next_from_x0=1 - ratio,
        noise_coef=np.zeros(steps),
        signal=1 - t[:-1],
        noise_std=t[:-1],
    )


def bc_plan(cfg: BCConfig, steps: int) -> SamplingPlan:
    """One network call on a zero input: the prediction is the action chunk."""
    zero, one = np.zeros(1), np.ones(1)
    return SamplingPlan(0.0, zero, zero, zero, one, zero, one, zero)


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
# x_in, level -> (prediction, u -> J^T u): the denoiser and its vector-Jacobian product
# w.r.t. x_in, both (B, Ta, Da).
DenoiseVjp = Callable[
    [np.ndarray, np.ndarray], tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]
]
NoiseSource = Callable[[], np.ndarray]


Bounds = tuple[np.ndarray, np.ndarray]


def x0_box(plan: SamplingPlan, bounds: Bounds | None) -> Bounds | None:
    """The box each step's x0 is clipped to: ``bounds`` (low (Da,), high (Da,)) normalized,
    widened ``plan.clip`` times about its centre; None for a plan that does not clip."""
    if plan.clip is None:
        return None
    if bounds is None:
        raise ValueError("this plan clips x0 (clip_sample), so it needs the action bounds")
    low, high = (np.asarray(b, np.float64) for b in bounds)
    centre, half = (high + low) / 2, (high - low) / 2 * plan.clip
    return (centre - half).astype(np.float32), (centre + half).astype(np.float32)


def run_plan(
    plan: SamplingPlan,
    denoise: Denoise,
    noise: NoiseSource,
    batch: int,
    bounds: Bounds | None = None,
    inpaint: Inpainting | None = None,
    denoise_vjp: DenoiseVjp | None = None,
) -> np.ndarray:
    """Execute ``plan``; ``denoise(x_in (B,Ta,Da), level (B,)) -> (B,Ta,Da)``, ``noise() -> (B,Ta,Da)``.

    ``bounds``: the normalized training range of the actions, (low (Da,), high (Da,)), used
    by plans that clip x0 (DDPM's clip_sample); the final sample is returned unclipped.
    ``inpaint``: real-time chunking prefixes per row (:mod:`xil_server.rtc`); guided rows
    need ``denoise_vjp``, the denoiser with its vector-Jacobian product w.r.t. x_in.
    """
    z0 = noise()
    box = _like(z0, x0_box(plan, bounds))
    x = np.float32(plan.init_scale) * z0
    guided = inpaint is not None and inpaint.guided
    if inpaint is not None and (plan.signal is None or plan.noise_std is None):
        raise ValueError("this head does not sample, so it cannot inpaint a prefix")
    if guided and denoise_vjp is None:
        raise ValueError("guided inpainting needs the denoiser's vector-Jacobian product")
    for i, c in enumerate(plan.per_step):
        level = _levels(z0, batch, plan.noise_level[i])
        if inpaint is not None and inpaint.hard:
            x = _overwrite(x, inpaint, plan, i, z0)
        x_in = c["input_scale"] * x
        if guided and _network_term(plan, i) >= VJP_NEGLIGIBLE:
            assert denoise_vjp is not None
            pred, vjp = denoise_vjp(x_in, level)
        else:
            pred, vjp = denoise(x_in, level), _no_vjp
        x0 = estimate_x0(c, x, pred, box)
        if guided:
            assert inpaint is not None
            x0 = x0 + _guidance(inpaint, plan, i, x0, vjp)
            if box is not None:
                x0 = _clip(x0, box)
        x = next_x(c, x, x0)
        if plan.noise_coef[i] > 0:
            x = x + c["noise_coef"] * noise()
    if inpaint is not None and inpaint.hard:
        x = np.where(inpaint.frozen, inpaint.target, x)
    return x


# One step's arithmetic, shared by run_plan (c: step i's float32 scalars, for every row) and
# step-level batching (xil_server.stepping; c: (B, 1, 1) arrays, each row at its own step).
Coefficients = Mapping[str, Any]


def estimate_x0(c: Coefficients, x: Any, pred: Any, box: tuple[Any, Any] | None) -> Any:
    """The clean-action estimate from (x, prediction), clipped to ``box`` if the plan clips."""
    x0 = c["x0_from_x"] * x + c["x0_from_pred"] * pred
    return x0 if box is None else _clip(x0, box)


def next_x(c: Coefficients, x: Any, x0: Any) -> Any:
    """The move between x and x0, before the step's fresh noise (``noise_coef * z``)."""
    return c["next_from_x"] * x + c["next_from_x0"] * x0


# The loop runs on whatever arrays the noise source returns: numpy, or torch tensors on the
# model's device (the torch runtime's device loop), so no step copies x to the host. Only
# `+`, `*` and the three helpers below touch x; inpainting is numpy only.


def _like(z: Any, box: Bounds | None) -> Any:
    """``box`` (numpy) as arrays of z's kind, on z's device (once per request, not per step)."""
    if box is None or isinstance(z, np.ndarray):
        return box
    return tuple(z.new_tensor(b) for b in box)


def _levels(z: Any, batch: int, value: float) -> Any:
    """(B,) float32 noise levels, of z's kind and on z's device."""
    if isinstance(z, np.ndarray):
        return np.full((batch,), value, dtype=np.float32)
    return z.new_full((batch,), float(value))


def _clip(x: Any, box: tuple[Any, Any]) -> Any:
    return np.clip(x, *box) if isinstance(x, np.ndarray) else x.clamp(*box)


# A step's guidance is x0 += noise_std lambda (x0_from_x u + x0_from_pred input_scale J^T u):
# where the network term's coefficient is below this (the last steps of BESO and DDPM, where
# the clean estimate is the input itself to within sigma: e.g. 1e-5 at BESO's sigma_min), the
# vector-Jacobian product is skipped and only the exact x0_from_x part applied; what is left
# out is below VJP_NEGLIGIBLE |J^T u|. For rectified flow the coefficient is 5 t^2 at small
# t, above the bound up to 64 steps; DDPM's last step is 3e-3 with the cosine schedule.
VJP_NEGLIGIBLE = 1e-3


def _network_term(plan: SamplingPlan, i: int) -> float:
    """The coefficient of J^T u in step i's guidance correction of x0."""
    assert plan.signal is not None and plan.noise_std is not None
    weight = float(guidance_weight(plan.signal[i], plan.noise_std[i]))
    return abs(plan.noise_std[i] * weight * plan.x0_from_pred[i] * plan.input_scale[i])


def _no_vjp(u: np.ndarray) -> np.ndarray:
    return np.zeros_like(u)


def _overwrite(
    x: np.ndarray, inpaint: Inpainting, plan: SamplingPlan, i: int, z0: np.ndarray
) -> np.ndarray:
    """Hard inpainting: the frozen rows become the prefix noised to step i's level with the
    request's initial noise, signal_i * Y + noise_std_i * z0 (for a deterministic sampler,
    the trajectory that ends exactly at Y)."""
    assert plan.signal is not None and plan.noise_std is not None
    noised = np.float32(plan.signal[i]) * inpaint.target + np.float32(plan.noise_std[i]) * z0
    return np.where(inpaint.frozen, noised, x)


def _guidance(
    inpaint: Inpainting,
    plan: SamplingPlan,
    i: int,
    x0: np.ndarray,
    vjp: Callable[[np.ndarray], np.ndarray],
) -> np.ndarray:
    """The pseudo-inverse guidance of step i, as a correction of the clean-action estimate
    x0 (B, Ta, Da).

    The paper's Euler step in flow time (tau: 0 noise -> 1 data) is
    x <- x + dtau (v + lambda g), g = J^T [W (Y - x1)], J = dx1/dx. Every plan here is an
    Euler (DDIM) step written through x0 in some parameterization x = s x_flow with flow
    time t = noise_std / (signal + noise_std), s = signal + noise_std; moving x0 by
    t lambda g_flow moves x_flow by exactly dtau lambda g_flow. With g_flow = s J_x^T u,
    that is x0 += noise_std lambda J_x^T u, where J_x = dx0/dx =
    x0_from_x I + x0_from_pred input_scale J_net (the clip on x0 is not differentiated).
    For rectified flow (s = 1) this is the reference algorithm step for step.
    """
    assert plan.signal is not None and plan.noise_std is not None
    c = plan.coefficients32
    u = inpaint.guide * (inpaint.target - x0)
    g = c["x0_from_x"][i] * u + (c["x0_from_pred"][i] * c["input_scale"][i]) * vjp(u)
    weight = guidance_weight(plan.signal[i], plan.noise_std[i])
    return np.float32(plan.noise_std[i] * weight) * g


COEFFICIENTS = (
    "input_scale",
    "x0_from_x",
    "x0_from_pred",
    "next_from_x",
    "next_from_x0",
    "noise_coef",
)


def request_noise(rngs: list[np.random.Generator], shape: tuple[int, int]) -> NoiseSource:
    """Noise for a batch where row b comes from request b's own generator, so a seeded
    request gets the same actions whether it runs alone or batched with others."""

    def draw() -> np.ndarray:
        return np.stack([rng.standard_normal(shape, dtype=np.float32) for rng in rngs])

    return draw
