"""The runtime-independent inference pipeline.

``obs (B, T, ...) -> normalize (+ instruction embeddings) -> runtime.encode -> sampling plan
over runtime.denoise -> unnormalize -> clip -> actions (B, Ta, Da)``. Imports no torch.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from xil_server.checkpoint import (
    WEIGHTS_FILE,
    CheckpointError,
    CheckpointMeta,
    load_checkpoint,
    load_meta,
    load_normalizer,
)
from xil_server.language import DEFAULT_INSTRUCTION_CACHE, LANGUAGE_KEY, InstructionEmbeddings
from xil_server.normalization import Normalizer
from xil_server.rtc import METHODS, Prefix, inpainting
from xil_server.runtime.onnx_runtime import ENCODE_FILE, LANGUAGE_FILE
from xil_server.samplers import (
    NoiseSource,
    SamplingPlan,
    make_plan,
    request_noise,
    run_plan,
    step_range,
)
from xil_server.stepping import HOST, Arrays, Flight


class Runtime(Protocol):
    name: str

    def encode(self, obs: Mapping[str, np.ndarray]) -> Any:
        """Normalized obs (B, T, ...) -> an opaque context, reused by every denoise call."""

    def denoise(self, context: Any, x: np.ndarray, level: np.ndarray) -> np.ndarray:
        """x (B, Ta, Da) float32, level (B,) float32 -> prediction (B, Ta, Da) float32."""

    def embed_language(self, ids: np.ndarray) -> np.ndarray:
        """Instruction token ids (B, ...) int64 -> language embedding (B, D) float32."""

    def join(self, contexts: Sequence[Any]) -> Any:
        """Contexts of ``encode`` -> one context of all their rows, in order (step-level
        batching: rows encoded at different times share a denoiser call). A context also
        takes numpy integer indexing, ``context[idx]``, for the rows at ``idx``."""


class GradientRuntime(Runtime, Protocol):
    """A runtime with autograd (torch): what guided real-time chunking needs."""

    def denoise_vjp(
        self, context: Any, x: np.ndarray, level: np.ndarray
    ) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
        """As ``denoise``, plus ``u (B, Ta, Da) -> J^T u``, J = d prediction / d x."""


class DeviceRuntime(Runtime, Protocol):
    """A runtime whose denoiser takes and returns arrays on its own device (torch): the
    engine then runs the whole sampling plan there (no copy to the host per step)."""

    def denoise_on_device(self, context: Any, x: Any, level: Any) -> Any:
        """x (B, Ta, Da), level (B,) float32 on the device -> prediction (B, Ta, Da) there."""

    def to_device(self, array: np.ndarray) -> Any: ...

    def to_host(self, x: Any) -> np.ndarray: ...


def noise_draws(plan: SamplingPlan) -> int:
    """How many times :func:`run_plan` calls its noise source: z_0, then once per step
    with a nonzero noise coefficient."""
    return 1 + int(np.count_nonzero(plan.noise_coef > 0))


@dataclass
class Prediction:
    actions: np.ndarray  # (B, Ta, Da) float32
    steps: int
    inference_ms: float


class PolicyEngine:
    def __init__(
        self,
        runtime: Runtime,
        meta: CheckpointMeta,
        normalizer: Normalizer,
        instruction_cache: int = DEFAULT_INSTRUCTION_CACHE,
    ) -> None:
        self.runtime = runtime
        self.meta = meta
        self.normalizer = normalizer
        self.steps = step_range(meta.policy.head)
        self.action_bounds()  # a model whose clip bound is unknown fails at load
        language = meta.policy.language()
        # Embeddings depend only on the instruction: computed once per distinct one.
        self.language = (
            None
            if language is None
            else InstructionEmbeddings(language, runtime.embed_language, instruction_cache)
        )

    def check_instruction(self, instruction: str) -> None:
        """Raises InstructionError for an instruction this model cannot take; a model
        without a language encoder takes (and ignores) any."""
        if self.language is not None:
            self.language.check(instruction)

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The normalized training range of the actions, (low (Da,), high (Da,)): sampled
        actions are clipped to it (and DDPM's x0 to it, widened by clip_sample)."""
        try:
            return self.normalizer.action_bounds(self.config.normalization.actions)
        except ValueError as err:
            raise CheckpointError(f"model {self.meta.name!r}: {err}") from None

    @property
    def rtc_methods(self) -> tuple[str, ...]:
        """The real-time chunking methods this model can serve: none for a head that does
        not sample (BC); ``hard`` on any runtime; ``guided`` where the runtime has autograd."""
        if make_plan(self.config.head, self.steps.default).signal is None:
            return ()
        return METHODS if hasattr(self.runtime, "denoise_vjp") else ("hard",)

    @property
    def spec(self):
        return self.meta.spec

    @property
    def config(self):
        return self.meta.policy

    def encode(
        self, obs: Mapping[str, np.ndarray], instructions: Sequence[str] | None = None
    ) -> Any:
        """Raw obs[key] (B, T, *frame) (+ one instruction per row) -> the runtime's context."""
        batch = next(iter(obs.values())).shape[0]
        normalized = self.normalizer.normalize_observations(obs)
        if self.language is not None:
            texts = list(instructions) if instructions is not None else [""] * batch
            if len(texts) != batch:
                raise ValueError(f"{len(texts)} instructions for a batch of {batch}")
            normalized[LANGUAGE_KEY] = self.language(texts)
        return self.runtime.encode(normalized)

    def sample(
        self,
        obs: Mapping[str, np.ndarray],
        steps: int,
        rngs: Sequence[np.random.Generator],
        instructions: Sequence[str] | None = None,
        prefixes: Sequence[Prefix | None] | None = None,
    ) -> np.ndarray:
        """The sampling plan's result before any clip: normalized chunks (B, Ta, Da).
        ``prefixes``: one real-time chunking prefix (or None) per row."""
        batch = next(iter(obs.values())).shape[0]
        if len(rngs) != batch:
            raise ValueError(f"{len(rngs)} generators for a batch of {batch}")
        inpaint = self._inpainting(prefixes, batch)
        context = self.encode(obs, instructions)
        noise = request_noise(list(rngs), (self.config.chunk, self.spec.action_dim))
        denoise = lambda x_in, level: self.runtime.denoise(context, x_in, level)  # noqa: E731
        denoise_vjp = None
        if inpaint is not None and inpaint.guided:
            runtime: GradientRuntime = self.runtime  # type: ignore[assignment]
            denoise_vjp = lambda x_in, level: runtime.denoise_vjp(context, x_in, level)  # noqa: E731
        plan = make_plan(self.config.head, self.steps.check(steps))
        device = self._device_runtime()
        if inpaint is None and device is not None:
            return self._sample_on_device(device, plan, context, noise, batch)
        return run_plan(plan, denoise, noise, batch, self.action_bounds(), inpaint, denoise_vjp)

    def _device_runtime(self) -> DeviceRuntime | None:
        """The runtime where it has a device loop (keeps x on its device: torch), else None."""
        if hasattr(self.runtime, "denoise_on_device"):
            return self.runtime  # type: ignore[return-value]
        return None

    def _sample_on_device(
        self,
        runtime: DeviceRuntime,
        plan: SamplingPlan,
        context: Any,
        noise: NoiseSource,
        batch: int,
    ) -> np.ndarray:
        """The whole plan on the runtime's device, one copy each way per request. The noise
        of every step is drawn up front from the requests' own generators, the same draws in
        the same order as the host loop makes them, so a seed gives the same actions on
        every device (to float rounding) and alone or batched."""
        draws = iter(runtime.to_device(np.stack([noise() for _ in range(noise_draws(plan))])))
        denoise = lambda x_in, level: runtime.denoise_on_device(context, x_in, level)  # noqa: E731
        x = run_plan(plan, denoise, lambda: next(draws), batch, self.action_bounds())
        return runtime.to_host(x)

    def _inpainting(self, prefixes: Sequence[Prefix | None] | None, batch: int):
        if prefixes is None:
            return None
        if len(prefixes) != batch:
            raise ValueError(f"{len(prefixes)} prefixes for a batch of {batch}")
        for p in prefixes:
            if p is not None and p.method not in self.rtc_methods:
                raise ValueError(self.unsupported(p.method))
        return inpainting(
            list(prefixes), self.config.chunk, self.spec.action_dim,
            self.normalizer.normalize_actions,
        )  # fmt: skip

    def unsupported(self, method: str) -> str:
        """Why this model cannot serve real-time chunking ``method``, naming what it can."""
        head = self.config.head.type
        if not self.rtc_methods:
            return (
                f"head {head!r} does not sample, so it cannot inpaint a prefix (real-time "
                "chunking needs a sampling head: rf, beso or ddpm); send no prefix"
            )
        return (
            f"prefix method {method!r} is not supported by the {self.runtime.name} runtime "
            f"(guided needs a vector-Jacobian product through the denoiser, i.e. torch); "
            f"this model supports: {', '.join(self.rtc_methods)}"
        )

    def predict(
        self,
        obs: Mapping[str, np.ndarray],
        steps: int | None = None,
        rngs: Sequence[np.random.Generator] | None = None,
        instructions: Sequence[str] | None = None,
        prefixes: Sequence[Prefix | None] | None = None,
    ) -> Prediction:
        """obs[key] (B, T, *frame_shape) as the spec declares; one generator and, for a
        language-conditioned model, one instruction per batch row (others ignore them);
        optionally one real-time chunking prefix (or None) per row."""
        n_steps = self.steps.check(steps)
        batch = next(iter(obs.values())).shape[0]
        generators = (
            list(rngs) if rngs is not None else [np.random.default_rng() for _ in range(batch)]
        )
        start = time.perf_counter()
        actions = self.finish(self.sample(obs, n_steps, generators, instructions, prefixes))
        return Prediction(actions, n_steps, (time.perf_counter() - start) * 1e3)

    def finish(self, x: np.ndarray) -> np.ndarray:
        """Sampled normalized chunks (B, Ta, Da) -> actions: clipped to the training range in
        normalized space (whatever the normalization mode), mapped back, and bounded to what
        the spec accepts."""
        actions = self.normalizer.unnormalize_actions(np.clip(x, *self.action_bounds()))
        return np.clip(actions, self.spec.action_low, self.spec.action_high)

    # ---------------------------------------------------------- step-level batching

    def board(
        self,
        obs: Mapping[str, np.ndarray],
        steps: Sequence[int],
        rngs: Sequence[np.random.Generator],
        tags: Sequence[Any],
        instructions: Sequence[str] | None = None,
        on_device: bool | None = None,
    ) -> Flight:
        """Encode new rows (obs (B, T, ...), one step count, generator and tag per row) and
        start their plans: a :class:`Flight` at step 0, to join one in progress
        (:meth:`Flight.join`). ``on_device``: keep x on the runtime's device (None: wherever
        the runtime has a device loop, i.e. torch on any device: one path on the CPU and on
        a GPU; numpy on the host otherwise)."""
        plans = [make_plan(self.config.head, self.steps.check(s)) for s in steps]
        context = self.encode(obs, instructions)
        shape = (self.config.chunk, self.spec.action_dim)
        arrays = self._flight_arrays(on_device)
        join = self.runtime.join
        return Flight.board(plans, rngs, tags, context, shape, join, self.action_bounds(), arrays)

    def _flight_arrays(self, on_device: bool | None) -> Arrays:
        """Where a new flight keeps x: the runtime's device (a runtime with a device loop),
        or the host."""
        device = self._device_runtime()
        if on_device is None:
            on_device = device is not None
        if not on_device:
            return HOST
        if device is None:
            raise ValueError(f"the {self.runtime.name} runtime has no device loop to keep x on")
        return Arrays(device.to_device, device.to_host, device.join)

    def advance(self, flight: Flight) -> Flight:
        """One denoiser call for every row of ``flight``, each at its own step (on the
        device, for a flight kept there)."""
        if flight.arrays is HOST:
            return flight.step(self.runtime.denoise)
        device = self._device_runtime()
        if device is None:
            raise ValueError(
                f"a flight kept on a device, and the {self.runtime.name} runtime has none"
            )
        return flight.step(device.denoise_on_device)


def example_observations(
    meta: CheckpointMeta, normalizer: Normalizer, batch: int, seed: int = 0
) -> dict[str, np.ndarray]:
    """Raw observations spread like the training data: (B, T, *frame) per key."""
    rng = np.random.default_rng(seed)
    out = {}
    for o in meta.spec.observations:
        shape = (batch, meta.policy.obs_history, *o.shape)
        if np.issubdtype(np.dtype(o.dtype), np.floating):
            affine = normalizer.observations[o.name]
            out[o.name] = (rng.standard_normal(shape) * affine.scale + affine.shift).astype(o.dtype)
        else:
            out[o.name] = rng.integers(0, 256, shape).astype(o.dtype)
    return out


def load_engine(
    path: Path,
    device: str = "cpu",
    threads: int | None = None,
    instruction_cache: int = DEFAULT_INSTRUCTION_CACHE,
    compile: str = "off",
) -> PolicyEngine:
    """Load a model directory, either format: an ONNX export (``encode.onnx``, served by
    onnxruntime without torch) or a torch checkpoint (``model.safetensors``).

    ``device``: cpu, cuda or cuda:N (onnxruntime: its CUDA execution provider).
    ``threads``: intra-op threads of the runtime (None: the runtime's default).
    ``instruction_cache``: distinct instructions whose embeddings are kept.
    ``compile``: a torch.compile mode for the torch denoiser (``off``: eager).
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: not a model directory")
    if (path / ENCODE_FILE).exists():
        from xil_server.runtime.onnx_runtime import OnnxRuntime

        if compile != "off":
            raise CheckpointError(
                f"{path}: --compile {compile} compiles the torch denoiser; this is an ONNX "
                "export (onnxruntime optimizes its graphs itself): drop --compile"
            )
        meta = load_meta(path)
        if meta.policy.language() is not None and not (path / LANGUAGE_FILE).is_file():
            raise CheckpointError(f"{path / LANGUAGE_FILE}: missing (the model takes instructions)")
        normalizer = load_normalizer(path, meta.spec)
        runtime = OnnxRuntime(path, threads, device)
        return PolicyEngine(runtime, meta, normalizer, instruction_cache)
    if (path / WEIGHTS_FILE).exists():
        from xil_server.runtime.torch_runtime import TorchRuntime

        ckpt = load_checkpoint(path)
        torch_runtime = TorchRuntime.from_checkpoint(ckpt, device, threads, compile)
        return PolicyEngine(torch_runtime, ckpt.meta, ckpt.normalizer, instruction_cache)
    raise CheckpointError(
        f"{path}: neither {WEIGHTS_FILE} (torch checkpoint) nor {ENCODE_FILE} (ONNX export)"
    )
