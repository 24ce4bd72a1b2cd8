"""The inference core every door sits on: the served models (:class:`ModelHandle`, each with
its engine, batcher and PolicyInfo), admission (the thread and work limits, the first-message
watchdog, drain), the batcher entry with its checks (keys, dtypes, shapes, finite and bounded
values, step range, instruction), outcome metrics, and the finite-output guarantee (the
batcher refuses a non-finite chunk). A door (``doors/``: xil.v1, openpi's websocket, the Open
Inference Protocol) translates its wire to :meth:`InferenceCore.infer` and back, and imports
nothing but this module and the shared helpers; :mod:`.server` wires them.

How calls hold threads and slots, and why the gRPC methods are registered by hand with raw
bytes: see :mod:`xil_server.serving.calls` and docs/operations.md.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

import grpc
import numpy as np

from xil.v1 import policy_pb2 as pb
from xil_server.checkpoint import CheckpointError
from xil_server.config import LanguageConfig, TaskEmbeddingConfig
from xil_server.language import InstructionError, example_instructions
from xil_server.rtc import GUIDANCE_BETA, Prefix
from xil_server.runtime.engine import PolicyEngine, example_observations
from xil_server.samplers import StepRangeError
from xil_server.serving.batcher import Batcher, Job, wait_result
from xil_server.serving.budget import Budget, Steps, calibrate
from xil_server.serving.calls import Limit, RateLimitedLog, Watchdog, first_message, parse
from xil_server.serving.config import ServerConfig
from xil_server.serving.metrics import Metrics
from xil_server.serving.sessions import SessionRegistry
from xil_server.serving.validation import (
    Received,
    RequestError,
    decode_prefix,
    decode_window,
    echo,
    invalid,
)

# The xil.v1 service's name: also the prefix of each model's name in the health service.
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
T = TypeVar("T")
WARM_UP_S = 600.0  # the warm-up's wait for its first batch (a slow model on a busy machine)


def model_health_name(model: str) -> str:
    """Per-model name in the standard health service, e.g. ``xil.v1.PolicyService/lift``."""
    return f"{SERVICE_NAME}/{model}"


def rtc_metadata(engine: PolicyEngine) -> dict[str, str]:
    """PolicyInfo.metadata on real-time chunking (docs/rtc.md): ``rtc.methods``, a JSON list
    of the prefix methods this model and runtime serve (empty: none), and, where guided is
    among them, ``rtc.guidance_beta``, the cap on the guidance weight."""
    out = {"rtc.methods": json.dumps(list(engine.rtc_methods))}
    if "guided" in engine.rtc_methods:
        out["rtc.guidance_beta"] = f"{GUIDANCE_BETA:g}"
    return out


def language_metadata(language: LanguageConfig | None) -> dict[str, str]:
    """PolicyInfo.metadata for a language-conditioned model: ``language`` (the encoder type:
    send an instruction) and, for a task table, ``language.instructions`` (a JSON list: the
    only instructions it takes). Empty for other models."""
    if language is None:
        return {}
    out: dict[str, str] = {"language": language.type}
    if isinstance(language, TaskEmbeddingConfig):
        out["language.instructions"] = json.dumps(list(language.instructions))
    return out


@dataclass(frozen=True)
class Caller:
    """Who waits for a request, whatever door it came through: when it stops waiting
    (monotonic time; None: never) and whether it is still there (a closed connection or a
    cancelled call cancels its queued job)."""

    deadline: float | None
    alive: Callable[[], bool]

    @classmethod
    def of(cls, context: grpc.ServicerContext) -> Caller:
        remaining = context.time_remaining()
        deadline = time.monotonic() + remaining if remaining is not None else None
        return cls(deadline, context.is_active)

    @classmethod
    def within(cls, seconds: float, alive: Callable[[], bool] = lambda: True) -> Caller:
        return cls(time.monotonic() + seconds, alive)


@dataclass(frozen=True)
class Answer:
    """One served chunk: actions (chunk_length, action_dim) float32 in the robot's units,
    finite and within the action range (the batcher refuses anything else)."""

    actions: np.ndarray
    denoising_steps: int
    inference_ms: float


class ModelHandle:
    """One loaded model: its engine, its batching worker and its cached PolicyInfo."""

    def __init__(
        self, name: str, engine: PolicyEngine, batcher: Batcher, deadline_margin: float = 0.8
    ) -> None:
        self.name = name
        self.engine = engine
        self.batcher = batcher
        self.deadline_margin = deadline_margin
        self._misses = batcher.metrics.child(batcher.metrics.deadline_misses, name)
        self.info = self._info()

    def _info(self) -> pb.PolicyInfo:
        meta, spec = self.engine.meta, self.engine.spec
        metadata = {"task": spec.task or ""}
        for key in ("command", "data", "git_commit"):
            if key in meta.provenance:
                metadata[f"provenance.{key}"] = str(meta.provenance[key])
        pointcloud = meta.provenance.get("observation_settings", {}).get("pointcloud")
        if pointcloud:  # how the training point clouds were made: clients rebuild them so
            metadata["pointcloud"] = json.dumps(pointcloud)
        metadata.update(language_metadata(meta.policy.language()))
        metadata.update(rtc_metadata(self.engine))
        if meta.evaluation:
            metadata.update({f"evaluation.{k}": json.dumps(v) for k, v in meta.evaluation.items()})
        return pb.PolicyInfo(
            model=self.name,
            version=meta.version,
            observations=[
                pb.TensorSpec(name=o.name, dtype=o.dtype, shape=o.shape) for o in spec.observations
            ],
            action_dim=spec.action_dim,
            chunk_length=meta.policy.chunk,
            obs_history=meta.policy.obs_history,
            control_rate_hz=spec.control_rate_hz,
            min_denoising_steps=self.engine.steps.min,
            max_denoising_steps=self.engine.steps.max,
            default_denoising_steps=self.engine.steps.default,
            components=meta.policy.components(),
            runtime=self.engine.runtime.name,
            action_low=spec.action_low,
            action_high=spec.action_high,
            metadata=metadata,
        )

    def check_instruction(self, instruction: str) -> str:
        try:
            self.engine.check_instruction(instruction)
        except InstructionError as err:
            raise invalid(f"model {self.name!r}: {err}") from None
        return instruction

    def check_steps(self, steps: Steps) -> int | Budget:
        """A step count checked against the model's range (None: its default), or the
        budget as it is (its step count is chosen when the request runs)."""
        if isinstance(steps, Budget):
            return steps
        try:
            return self.engine.steps.check(steps)
        except StepRangeError as err:
            raise RequestError(grpc.StatusCode.OUT_OF_RANGE, str(err)) from None

    def plan(self, budget: Budget) -> tuple[int, float]:
        """The step count a request with ``budget`` gets at the model's load now, and the
        time it is predicted to take (0: no prediction yet)."""
        latency = self.batcher.latency
        if latency is None:  # not warmed up yet (a server answers only once it is)
            return self.engine.steps.min, 0.0
        rows = self.batcher.plan_rows()
        n = latency.choose(budget, rows, self.engine.steps, self.deadline_margin)
        return n, latency.predict(n, rows)

    def calibrate(self) -> None:
        """Measure the step-latency model that latency budgets are planned with."""
        self.batcher.latency = calibrate(self.engine, self.batcher.max_batch_size)

    def run(
        self,
        window: dict[str, np.ndarray],
        steps: Steps,
        rng: np.random.Generator,
        caller: Caller,
        instruction: str = "",
        prefix: Prefix | None = None,
    ) -> Answer:
        """Queue one request and wait for it, within the caller's deadline and while it is
        there (a cancel or a passed deadline also cancels the queued job). A latency budget
        becomes the step count that fits it now; an answer later than the budget is still
        given, and counted (xil_deadline_misses_total)."""
        start = time.monotonic()
        checked = self.check_steps(steps)
        budget = checked if isinstance(checked, Budget) else None
        n_steps, predicted = self.plan(checked) if isinstance(checked, Budget) else (checked, 0)
        instruction = self.check_instruction(instruction)
        job = Job(
            window, n_steps, rng, caller.deadline, instruction, prefix=prefix, alive=caller.alive
        )
        result = wait_result(self.batcher.submit(job), caller.deadline, caller.alive, self.name)
        if budget is not None:
            took = time.monotonic() - start
            if self.batcher.latency is not None:
                self.batcher.latency.record(predicted, took)
            if took > budget.seconds:
                self._misses.inc()
        return Answer(result.actions, job.steps, result.inference_ms)

    def warm_up(self) -> None:
        """One request at the default step count, so the first client pays no start-up cost."""
        obs = example_observations(self.engine.meta, self.engine.normalizer, 1)
        language = self.engine.config.language()
        instruction = example_instructions(language, 1)[0] if language is not None else ""
        caller = Caller.within(WARM_UP_S)
        try:
            answer = self.run(obs, None, np.random.default_rng(0), caller, instruction)
        except RequestError as err:
            raise CheckpointError(
                f"model {self.name!r}: the warm-up request failed: {err}"
            ) from None
        if not np.isfinite(answer.actions).all():  # the batcher refuses these
            raise CheckpointError(f"model {self.name!r}: the warm-up actions are not finite")
        self.calibrate()


def request_limit(models: Iterable[ModelHandle], rows: int = 1) -> int:
    """Bytes a request may have: twice the largest observation window any served model
    takes (times ``rows`` for a door that sends several in one request), plus 1 MiB for the
    instruction, options and framing."""
    largest = 0
    for handle in models:
        frame = sum(
            int(np.prod(o.shape, dtype=np.int64)) * np.dtype(o.dtype).itemsize
            for o in handle.engine.spec.observations
        )
        largest = max(largest, frame * handle.engine.config.obs_history)
    return 2 * largest * rows + (1 << 20)


class InferenceCore:
    """What every door shares. Doors call :meth:`infer` (one request, whatever its wire),
    :meth:`unary` (a gRPC method's admission and outcome metrics), :meth:`call` (outcome
    metrics of a request from another protocol), :meth:`model`, :meth:`first` and
    :meth:`count`; they read ``config``, ``models``, ``request_limit`` and :attr:`draining`."""

    def __init__(
        self,
        models: dict[str, ModelHandle],
        default: str,
        config: ServerConfig,
        metrics: Metrics,
        sessions: SessionRegistry,
    ) -> None:
        self.models = models
        self.default = default
        self.config = config
        self.metrics = metrics
        self.sessions = sessions
        self._draining = threading.Event()
        self._in_flight = 0
        self._idle = threading.Condition()
        # Calls holding an RPC thread: never all of them (health keeps some).
        self.threads = Limit(config.max_workers - config.health_reserve, "concurrent calls")
        # Requests being worked on, counted once their message arrived.
        self.work = Limit(config.max_concurrent_rpcs, "requests in progress")
        self.watchdog = Watchdog()
        self.refusals = RateLimitedLog()
        self.request_limit = request_limit(models.values())

    # ------------------------------------------------------------------ drain

    @property
    def draining(self) -> bool:
        return self._draining.is_set()

    def drain(self) -> None:
        """Take no new work from now on (every door refuses it with UNAVAILABLE)."""
        self._draining.set()

    @contextmanager
    def in_flight(self) -> Iterator[None]:
        """Counts requests and open streams, so a drain can wait for them."""
        with self._idle:
            self._in_flight += 1
        try:
            yield
        finally:
            with self._idle:
                self._in_flight -= 1
                self._idle.notify_all()

    def wait_idle(self, timeout_s: float) -> bool:
        with self._idle:
            return self._idle.wait_for(lambda: self._in_flight == 0, timeout=timeout_s)

    def refuse_if_draining(self) -> None:
        if self.draining:
            raise RequestError(
                grpc.StatusCode.UNAVAILABLE, "the server is draining: retry elsewhere"
            )

    # ------------------------------------------------------------------ helpers

    def model(self, name: str) -> ModelHandle:
        handle = self.models.get(name or self.default)
        if handle is None:
            raise RequestError(
                grpc.StatusCode.NOT_FOUND,
                f"model {echo(name)} is not served; available: {', '.join(sorted(self.models))}",
            )
        return handle

    def first(
        self,
        requests: Iterator[bytes],
        context: grpc.ServicerContext,
        bound_s: float | None = None,
        what: str = "the request message",
    ) -> bytes | None:
        """A gRPC call's first message, within ``bound_s`` (default ``first_message_s``)."""
        bound = self.config.first_message_s if bound_s is None else bound_s
        return first_message(requests, context, self.watchdog, bound, what)

    def internal(self, method: str, err: Exception) -> RequestError:
        """An unexpected error: one rate-limited log line, INTERNAL to the client."""
        self.refusals.warning("%s: internal error %s: %s", method, type(err).__name__, err)
        return RequestError(grpc.StatusCode.INTERNAL, f"internal error: {type(err).__name__}")

    def count(self, method: str, code: str) -> None:
        """One outcome of ``method`` (a gRPC status code's name) in the metrics."""
        self.metrics.child(self.metrics.responses, method, code).inc()

    def codec(self, model: str, start: float) -> None:
        """The time since ``start`` spent decoding and checking a request for ``model``."""
        self.metrics.child(self.metrics.latency, model, "codec").observe(
            time.perf_counter() - start
        )

    def unary(
        self,
        method: str,
        message_type: Any,
        body: Callable[[Any, grpc.ServicerContext], T],
        limit: int | None = None,
    ) -> Callable[[Iterator[bytes], grpc.ServicerContext], T]:
        """The stream-shaped behavior of a unary gRPC method (of any service on this
        server): read and parse its one message (at most ``limit`` bytes, by default
        ``request_limit``), run ``body``; a RequestError becomes the call's status. Counts
        every outcome under ``method``."""
        limit = self.request_limit if limit is None else limit

        receive_time = self.metrics.child(self.metrics.calls, method, "receive")
        handler_time = self.metrics.child(self.metrics.calls, method, "handler")

        def behavior(requests: Iterator[bytes], context: grpc.ServicerContext) -> T:
            start = time.perf_counter()
            try:
                with self.threads.hold():
                    raw = self.first(requests, context)
                    received = time.perf_counter()
                    request = parse(message_type, raw, method, limit)
                    result = body(request, context)
            except RequestError as err:
                self.count(method, err.code.name)
                if (
                    err.code == grpc.StatusCode.INVALID_ARGUMENT
                    and " is not a valid " in err.message
                ):
                    self.refusals.warning("%s from %s: %s", method, context.peer(), err.message)
                context.abort(err.code, err.message)
            except Exception as err:
                error = self.internal(method, err)
                self.count(method, error.code.name)
                context.abort(error.code, error.message)
            self.count(method, "OK")
            receive_time.observe(received - start)
            handler_time.observe(time.perf_counter() - start)
            return result

        return behavior

    @contextmanager
    def call(self, method: str) -> Iterator[None]:
        """One request from a door outside gRPC (openpi's websocket), counted per outcome
        under ``method`` in the same metrics. A RequestError passes through; any other error
        is logged (rate-limited) and becomes an INTERNAL RequestError, so every door
        answers it the same way."""
        try:
            yield
        except RequestError as err:
            self.count(method, err.code.name)
            raise
        except Exception as err:
            error = self.internal(method, err)
            self.count(method, error.code.name)
            raise error from None
        self.count(method, "OK")

    # ------------------------------------------------------------------ inference

    def infer(
        self,
        model: str,
        observations: Mapping[str, Received],
        caller: Caller,
        steps: Steps = None,
        seed: int | None = None,
        instruction: str = "",
        *,
        prefix: pb.RtcPrefix | None = None,
    ) -> Answer:
        """What every door's predict comes down to: the same checks (keys, dtypes, shapes,
        finite and bounded values, step range, instruction), limits, drain, batching and
        metrics, with ``observations`` shaped as Predict takes them ((obs_history, *frame),
        or *frame with a history of 1). ``prefix``: a real-time chunking prefix (stateless:
        its actions must be set). Raises RequestError."""
        with self.in_flight():
            self.refuse_if_draining()
            with self.work.hold():
                start = time.perf_counter()
                handle = self.model(model)
                engine = handle.engine
                window = decode_window(
                    observations,
                    engine.spec,
                    engine.config.obs_history,
                    self.config.max_tensor_elements,
                    engine.normalizer.observations,
                )
                rng = np.random.default_rng(seed)
                rtc = None if prefix is None else decode_prefix(prefix, engine, None, False)
                self.codec(handle.name, start)
                return handle.run(window, steps, rng, caller, instruction, rtc)
