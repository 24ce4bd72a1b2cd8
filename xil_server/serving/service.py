"""The ``xil.v1.PolicyService`` servicer and :class:`PolicyServer`, the gRPC server around it
(health, reflection, auth, TLS, limits, metrics, batching, sessions, drain).

How calls hold threads and slots, and why the methods are registered by hand with raw bytes:
see :mod:`xil_server.serving.calls` and docs/operations.md.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent import futures
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.checkpoint import CheckpointError
from xil_server.config import LanguageConfig, TaskEmbeddingConfig
from xil_server.language import InstructionError, example_instructions
from xil_server.rtc import GUIDANCE_BETA, Prefix
from xil_server.runtime.engine import PolicyEngine, example_observations
from xil_server.samplers import StepRangeError
from xil_server.serving.auth import TokenAuthInterceptor
from xil_server.serving.batcher import Batcher, Job, wait_result
from xil_server.serving.calls import (
    BoundedStream,
    BoundedUnary,
    Limit,
    RateLimitedLog,
    Watchdog,
    first_message,
    parse,
    raw_handlers,
)
from xil_server.serving.config import ConfigError, ServerConfig
from xil_server.serving.metrics import Metrics
from xil_server.serving.sessions import Session, SessionRegistry
from xil_server.serving.validation import (
    Received,
    RequestError,
    decode_frame,
    decode_prefix,
    decode_window,
    echo,
    invalid,
)

if TYPE_CHECKING:
    from xil_server.doors.openpi import OpenpiDoor

log = logging.getLogger("xil.serve")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
REFLECTION_PREFIX = "/grpc.reflection."  # v1alpha, and v1 where grpcio-reflection serves it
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

    def fill(self, chunk: pb.ActionChunk) -> None:
        """Write this answer into ``chunk`` (a response's own field: nothing copied in)."""
        tensors.fill(chunk.actions, self.actions)
        chunk.denoising_steps = self.denoising_steps
        chunk.inference_ms = self.inference_ms

    def chunk(self) -> pb.ActionChunk:
        chunk = pb.ActionChunk()
        self.fill(chunk)
        return chunk


class ModelHandle:
    """One loaded model: its engine, its batching worker and its cached PolicyInfo."""

    def __init__(self, name: str, engine: PolicyEngine, batcher: Batcher) -> None:
        self.name = name
        self.engine = engine
        self.batcher = batcher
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

    def check_steps(self, steps: int | None) -> int:
        try:
            return self.engine.steps.check(steps)
        except StepRangeError as err:
            raise RequestError(grpc.StatusCode.OUT_OF_RANGE, str(err)) from None

    def run(
        self,
        window: dict[str, np.ndarray],
        steps: int | None,
        rng: np.random.Generator,
        caller: Caller,
        instruction: str = "",
        prefix: Prefix | None = None,
    ) -> Answer:
        """Queue one request and wait for it, within the caller's deadline and while it is
        there (a cancel or a passed deadline also cancels the queued job)."""
        steps = self.check_steps(steps)
        instruction = self.check_instruction(instruction)
        job = Job(
            window, steps, rng, caller.deadline, instruction, prefix=prefix, alive=caller.alive
        )
        result = wait_result(self.batcher.submit(job), caller.deadline, caller.alive, self.name)
        return Answer(result.actions, job.steps, result.inference_ms)

    def predict(
        self,
        window: dict[str, np.ndarray],
        steps: int | None,
        rng: np.random.Generator,
        context: grpc.ServicerContext | None,
        instruction: str = "",
    ) -> pb.ActionChunk:
        """:meth:`run` for a gRPC call (or, without a context, the warm-up)."""
        caller = Caller.of(context) if context is not None else Caller.within(WARM_UP_S)
        return self.run(window, steps, rng, caller, instruction).chunk()

    def warm_up(self) -> None:
        """One request at the default step count, so the first client pays no start-up cost."""
        obs = example_observations(self.engine.meta, self.engine.normalizer, 1)
        language = self.engine.config.language()
        instruction = example_instructions(language, 1)[0] if language is not None else ""
        try:
            chunk = self.predict(obs, None, np.random.default_rng(0), None, instruction)
        except RequestError as err:
            raise CheckpointError(
                f"model {self.name!r}: the warm-up request failed: {err}"
            ) from None
        if not np.isfinite(tensors.decode(chunk.actions)).all():  # the batcher refuses these
            raise CheckpointError(f"model {self.name!r}: the warm-up actions are not finite")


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


class PolicyServicer:
    """The four methods, stream-shaped over raw bytes (see :func:`handlers`)."""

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
        self.draining = threading.Event()
        self._in_flight = 0
        self._idle = threading.Condition()
        # PolicyService calls holding an RPC thread: never all of them (health keeps some).
        self.threads = Limit(config.max_workers - config.health_reserve, "concurrent calls")
        # Requests being worked on, counted once their message arrived.
        self.work = Limit(config.max_concurrent_rpcs, "requests in progress")
        self.watchdog = Watchdog()
        self.refusals = RateLimitedLog()
        self.request_limit = request_limit(models.values())

    def handlers(self) -> grpc.GenericRpcHandler:
        def serialize(message: Any) -> bytes:
            return bytes(message.SerializeToString())

        unary: dict[str, tuple[Any, Callable[[Any, grpc.ServicerContext], Any]]] = {
            "GetPolicyInfo": (pb.GetPolicyInfoRequest, self.get_policy_info),
            "ListPolicies": (pb.ListPoliciesRequest, self.list_policies),
            "Predict": (pb.PredictRequest, self.predict),
        }
        methods: dict[str, tuple[Callable[..., Any], Callable[[Any], bytes]]] = {
            name: (self.unary(name, message_type, body), serialize)
            for name, (message_type, body) in unary.items()
        }
        return raw_handlers(
            SERVICE_NAME, methods, {"StreamActions": (self.stream_actions, serialize)}
        )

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

    # ------------------------------------------------------------------ helpers

    def model(self, name: str) -> ModelHandle:
        handle = self.models.get(name or self.default)
        if handle is None:
            raise RequestError(
                grpc.StatusCode.NOT_FOUND,
                f"model {echo(name)} is not served; available: {', '.join(sorted(self.models))}",
            )
        return handle

    def _refuse_if_draining(self) -> None:
        if self.draining.is_set():
            raise RequestError(
                grpc.StatusCode.UNAVAILABLE, "the server is draining: retry elsewhere"
            )

    def _first(self, requests: Iterator[bytes], context: grpc.ServicerContext) -> bytes | None:
        return first_message(requests, context, self.watchdog, self.config.first_message_s)

    def _internal(self, method: str, err: Exception) -> RequestError:
        """An unexpected error: one rate-limited log line, INTERNAL to the client."""
        self.refusals.warning("%s: internal error %s: %s", method, type(err).__name__, err)
        return RequestError(grpc.StatusCode.INTERNAL, f"internal error: {type(err).__name__}")

    def unary(
        self,
        method: str,
        message_type: Any,
        body: Callable[[Any, grpc.ServicerContext], T],
        limit: int | None = None,
    ) -> Callable[[Iterator[bytes], grpc.ServicerContext], T]:
        """The stream-shaped behavior of a unary method (of any service on this server):
        read and parse its one message (at most ``limit`` bytes, by default
        ``request_limit``), run ``body``; a RequestError becomes the call's status. Counts
        every outcome under ``method``."""
        limit = self.request_limit if limit is None else limit

        receive_time = self.metrics.child(self.metrics.calls, method, "receive")
        handler_time = self.metrics.child(self.metrics.calls, method, "handler")

        def behavior(requests: Iterator[bytes], context: grpc.ServicerContext) -> T:
            start = time.perf_counter()
            try:
                with self.threads.hold():
                    raw = self._first(requests, context)
                    received = time.perf_counter()
                    request = parse(message_type, raw, method, limit)
                    result = body(request, context)
            except RequestError as err:
                self.metrics.responses.labels(method, err.code.name).inc()
                if (
                    err.code == grpc.StatusCode.INVALID_ARGUMENT
                    and " is not a valid " in err.message
                ):
                    self.refusals.warning("%s from %s: %s", method, context.peer(), err.message)
                context.abort(err.code, err.message)
            except Exception as err:
                error = self._internal(method, err)
                self.metrics.responses.labels(method, error.code.name).inc()
                context.abort(error.code, error.message)
            self.metrics.child(self.metrics.responses, method, "OK").inc()
            receive_time.observe(received - start)
            handler_time.observe(time.perf_counter() - start)
            return result

        return behavior

    def _codec(self, model: str, start: float) -> None:
        self.metrics.child(self.metrics.latency, model, "codec").observe(
            time.perf_counter() - start
        )

    # ------------------------------------------------------------------ RPCs

    def get_policy_info(
        self, request: pb.GetPolicyInfoRequest, context: grpc.ServicerContext
    ) -> pb.PolicyInfo:
        return self.model(request.model).info

    def list_policies(
        self, request: pb.ListPoliciesRequest, context: grpc.ServicerContext
    ) -> pb.ListPoliciesResponse:
        infos = [self.models[name].info for name in sorted(self.models)]
        return pb.ListPoliciesResponse(policies=infos, default_model=self.default)

    def predict(
        self, request: pb.PredictRequest, context: grpc.ServicerContext
    ) -> pb.PredictResponse:
        opts = request.options
        answer = self.infer(
            opts.model,
            request.observations,
            Caller.of(context),
            steps=opts.denoising_steps if opts.HasField("denoising_steps") else None,
            seed=opts.seed if opts.HasField("seed") else None,
            instruction=request.instruction,
            prefix=request.prefix if request.HasField("prefix") else None,
        )
        response = pb.PredictResponse()
        answer.fill(response.chunk)
        return response

    # ------------------------------------------------------------------ other doors

    @contextmanager
    def call(self, method: str) -> Iterator[None]:
        """One request from a door other than xil.v1 (openpi's websocket, the Open
        Inference Protocol), counted per outcome under ``method`` in the same metrics. A
        RequestError passes through; any other error is logged (rate-limited) and becomes
        an INTERNAL RequestError, so every door answers it the same way."""
        try:
            yield
        except RequestError as err:
            self.metrics.responses.labels(method, err.code.name).inc()
            raise
        except Exception as err:
            error = self._internal(method, err)
            self.metrics.responses.labels(method, error.code.name).inc()
            raise error from None
        self.metrics.child(self.metrics.responses, method, "OK").inc()

    def infer(
        self,
        model: str,
        observations: Mapping[str, Received],
        caller: Caller,
        steps: int | None = None,
        seed: int | None = None,
        instruction: str = "",
        *,
        prefix: pb.RtcPrefix | None = None,
    ) -> Answer:
        """What every door's predict comes down to: the same checks (keys, dtypes, shapes,
        finite and bounded values, step range, instruction), limits, drain, batching and
        metrics as ``Predict``, with ``observations`` shaped as Predict takes them
        ((obs_history, *frame), or *frame with a history of 1). ``prefix``: a real-time
        chunking prefix (stateless: its actions must be set). Raises RequestError."""
        with self.in_flight():
            self._refuse_if_draining()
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
                self._codec(handle.name, start)
                return handle.run(window, steps, rng, caller, instruction, rtc)

    def stream_actions(
        self, requests: Iterator[bytes], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamResponse]:
        """A session opens only once its first message arrived and parsed: a stream that
        never sends one is closed at the smaller of ``first_message_s`` and the session idle
        timeout, one whose first message is not a StreamRequest gets INVALID_ARGUMENT; in
        both cases with a status naming why, and no session was ever counted."""
        bound = min(self.config.first_message_s, self.config.sessions.idle_timeout_s)
        try:
            with self.threads.hold(), self.in_flight():
                self._refuse_if_draining()
                raw = first_message(requests, context, self.watchdog, bound, "the first request")
                if raw is None:
                    return  # the client closed without sending anything
                first = parse(pb.StreamRequest, raw, "StreamActions", self.request_limit)
                sid = self.sessions.open(context)
                try:
                    stream = _Stream(self, context, sid)
                    yield stream.respond(first)
                    for raw in requests:
                        yield stream.respond(raw)
                finally:  # whatever ends the stream (grpcio may lose its termination callback)
                    self.sessions.close(sid)
        except RequestError as err:
            self.metrics.responses.labels("StreamActions", err.code.name).inc()
            context.abort(err.code, err.message)


class _Stream:
    """One open StreamActions call: its session, and one response per request."""

    def __init__(self, servicer: PolicyServicer, context: grpc.ServicerContext, sid: int) -> None:
        self.servicer = servicer
        self.context = context
        self.sid = sid
        self.handle: ModelHandle | None = None
        self.session: Session | None = None

    def respond(self, raw: bytes | pb.StreamRequest) -> pb.StreamResponse:
        """The response to one request message (raw, or the first one, already parsed); a
        refusal is an in-stream Error and the session lives on (the refused request changed
        nothing)."""
        servicer = self.servicer
        servicer.sessions.touch(self.sid)
        try:
            request = (
                raw
                if isinstance(raw, pb.StreamRequest)
                else parse(pb.StreamRequest, raw, "StreamActions", servicer.request_limit)
            )
            response = self._dispatch(request)
            servicer.metrics.child(servicer.metrics.responses, "StreamActions", "OK").inc()
            return response
        except RequestError as err:
            error = err
        except Exception as err:
            error = servicer._internal("StreamActions", err)
        servicer.metrics.responses.labels("StreamActions", error.code.name).inc()
        index = self.session.frame_index + 1 if self.session else 0
        return pb.StreamResponse(
            frame_index=index, error=pb.Error(code=error.code.value[0], message=error.message)
        )

    def _dispatch(self, request: pb.StreamRequest) -> pb.StreamResponse:
        if request.HasField("reset"):
            reset = request.reset
            new = self.servicer.model(reset.options.model)
            # Refused at the reset, not at every frame; a refused reset changes nothing.
            new.check_instruction(reset.instruction)
            session = Session(new.engine.config.obs_history, new.name)
            session.reset(reset.instruction, reset.options, reset.start_frame_index)
            self.handle, self.session = new, session
            return pb.StreamResponse(frame_index=-1, ack=True)
        if request.HasField("frame"):
            if self.handle is None or self.session is None:
                raise RequestError(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    "send a reset before the first frame of a session",
                )
            with self.servicer.work.hold():
                return self._frame(self.handle, self.session, request.frame)
        raise invalid("empty stream request: set reset or frame")

    def _frame(self, handle: ModelHandle, session: Session, frame: pb.Frame) -> pb.StreamResponse:
        start = time.perf_counter()
        engine = handle.engine
        obs = decode_frame(
            frame.observations,
            engine.spec,
            self.servicer.config.max_tensor_elements,
            engine.normalizer.observations,
        )
        index = session.frame_index + 1
        steps, rng = session.merged_options(frame.options, index)
        if not frame.predict:
            if frame.HasField("prefix"):
                raise invalid("a frame with predict false computes no chunk: it takes no prefix")
            session.append(obs)
            return pb.StreamResponse(frame_index=index, ack=True)
        # Validate before the frame joins the history: a refused frame changes nothing.
        handle.check_steps(steps)
        prefix = (
            decode_prefix(frame.prefix, engine, session.previous, True)
            if frame.HasField("prefix")
            else None
        )
        window = session.window(obs)
        self.servicer._codec(handle.name, start)
        caller = Caller.of(self.context)
        answer = handle.run(window, steps, rng, caller, session.instruction, prefix)
        session.append(obs)  # only once answered: a refused frame never joins the history
        session.previous = answer.actions
        response = pb.StreamResponse(frame_index=index)
        answer.fill(response.chunk)
        return response


class AddressInUse(ConfigError):
    """The configured address is taken: the server binds exclusively (no SO_REUSEPORT), so
    a second server never silently shares a port and its traffic with the first."""


class PolicyServer:
    """Build, start and drain the service for already-loaded engines."""

    def __init__(
        self, engines: dict[str, PolicyEngine], config: ServerConfig | None = None
    ) -> None:
        if not engines:
            raise ValueError("no models to serve")
        self.config = config = config or ServerConfig()
        self.metrics = Metrics()
        self.health = health.HealthServicer()
        self.sessions = SessionRegistry(
            config.sessions.max_sessions,
            config.sessions.idle_timeout_s,
            self.metrics.active_sessions.set,
        )
        self.models = {name: self._handle(name, engine) for name, engine in engines.items()}
        default = config.default_model or next(iter(sorted(self.models)))
        if default not in self.models:
            raise ValueError(f"default_model {default!r} is not among {sorted(self.models)}")
        self.servicer = PolicyServicer(self.models, default, config, self.metrics, self.sessions)
        from xil_server.doors import oip  # (imported here: the door imports this module)

        # The Open Inference Protocol (KServe v2 / Triton) on the same port: xil_server/doors/oip.py
        self.oip = oip.OpenInferenceDoor(self.servicer, self.health)
        self.receive_limit = min(
            config.max_message_bytes, max(self.servicer.request_limit, self.oip.infer_limit)
        )
        # No maximum_concurrent_rpcs: grpcio would count calls from their arrival, before
        # authentication and before their message (calls.py); the servicer limits instead.
        self.executor = futures.ThreadPoolExecutor(
            max_workers=config.max_workers, thread_name_prefix="rpc"
        )
        self.server = grpc.server(
            self.executor,
            interceptors=self._interceptors(),
            options=[
                # No request larger than the largest any door takes is buffered: grpc-core
                # refuses it (RESOURCE_EXHAUSTED) before it holds the bytes.
                ("grpc.max_receive_message_length", self.receive_limit),
                ("grpc.max_send_message_length", config.max_message_bytes),
                ("grpc.so_reuseport", 0),
                # A TCP connection that has not finished its TLS/HTTP2 handshake in time is
                # closed (grpc-core's default is 120 s: one file descriptor each meanwhile).
                ("grpc.server_handshake_timeout_ms", int(config.first_message_s * 1000)),
            ],
        )
        self.server.add_generic_rpc_handlers((self.servicer.handlers(), *self.oip.handlers()))
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        if config.reflection.enabled:
            reflection.enable_server_reflection(
                (SERVICE_NAME, oip.SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME),
                self.server,
            )
        self.openpi = self._openpi_door()  # before _bind: a failed bind closes it
        self.port = self._bind(f"{config.host}:{config.port}")
        self.metrics_port: int | None = None

    def _openpi_door(self) -> OpenpiDoor | None:
        """openpi's websocket protocol over this servicer (``openpi.port``), or None."""
        if self.config.openpi.port is None:
            return None
        from xil_server.doors.openpi import OpenpiDoor  # it imports this module

        tls = self.config.tls.server_context() if self.config.tls is not None else None
        return OpenpiDoor(
            self.servicer, self.config.openpi, self.config.host, self.config.tokens(), tls
        )

    def _handle(self, name: str, engine: PolicyEngine) -> ModelHandle:
        def on_health(serving: bool) -> None:
            # A failed batching worker turns the model NOT_SERVING until it has restarted.
            status = health_pb2.HealthCheckResponse
            self.health.set(
                model_health_name(name), status.SERVING if serving else status.NOT_SERVING
            )
            if not serving:
                self.metrics.worker_restarts.labels(name).inc()

        batching = self.config.batching
        batcher = Batcher(
            name,
            engine,
            self.metrics,
            batching.max_batch_size,
            batching.max_wait_ms,
            batching.max_queue,
            on_health,
            batching.mode,
        )
        return ModelHandle(name, engine, batcher)

    def _interceptors(self) -> list[grpc.ServerInterceptor]:
        from xil_server.doors import oip

        # Health checks need no token: stalled ones are bounded like PolicyService calls,
        # on the threads kept for them. The Open Inference Protocol's probes are answered
        # from the health service, and bounded the same way.
        health_check = BoundedUnary(
            ("/grpc.health.v1.Health/Check", *oip.PROBES),
            self.servicer.watchdog,
            min(1.0, self.config.first_message_s),
            self.config.health_reserve,
        )
        bounded = [health_check]
        if self.config.reflection.enabled:
            limits = self.config.reflection
            bounded.append(
                BoundedStream(
                    REFLECTION_PREFIX,
                    self.servicer.watchdog,
                    self.servicer.threads,
                    limits.max_streams,
                    limits.idle_s,
                    limits.lifetime_s,
                )
            )
        tokens = self.config.tokens()
        if not tokens:
            if self.config.auth_configured():  # the config validator refuses this first
                raise ConfigError("authentication is configured but no token was found")
            return bounded
        refused = self.metrics.responses
        auth = TokenAuthInterceptor(
            tokens, lambda m: refused.labels(m, "UNAUTHENTICATED").inc(), oip.OPEN_METHODS
        )
        # Authentication first: a refused call holds no reflection slot.
        return [health_check, auth, *bounded[1:]]

    def _bind(self, address: str) -> int:
        tls = self.config.tls
        try:
            if tls is None:
                port = self.server.add_insecure_port(address)
            else:
                creds = grpc.ssl_server_credentials(
                    [(tls.key.read_bytes(), tls.cert.read_bytes())],
                    root_certificates=tls.client_ca.read_bytes() if tls.client_ca else None,
                    require_client_auth=tls.client_ca is not None,
                )
                port = self.server.add_secure_port(address, creds)
        except RuntimeError:  # grpcio: "Failed to bind to address ..."
            port = 0
        if port == 0:
            self.close()
            raise AddressInUse(
                f"cannot bind {address}: address in use (or not an address of this host); "
                "choose another --port or stop the server that holds it"
            )
        return port

    @property
    def target(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "[::]") else "127.0.0.1"
        return f"{host}:{self.port}"

    def start(self) -> PolicyServer:
        """Start, warm every model up, then report SERVING (per model, then overall)."""
        for service in ("", SERVICE_NAME, *map(model_health_name, self.models)):
            self.health.set(service, health_pb2.HealthCheckResponse.NOT_SERVING)
        self.server.start()
        try:
            if self.openpi is not None:
                self.openpi.start()
            for name, handle in self.models.items():
                handle.warm_up()
                self.health.set(model_health_name(name), health_pb2.HealthCheckResponse.SERVING)
        except BaseException:
            self.stop()
            raise
        self.health.set("", health_pb2.HealthCheckResponse.SERVING)
        self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
        if self.openpi is not None:
            self.openpi.ready = True
        if self.config.metrics_port is not None:
            self.metrics_port = self.metrics.serve_http(
                self.config.metrics_port, self.config.metrics_host
            )
        return self

    def drain(self, grace_s: float | None = None) -> bool:
        """NOT_SERVING, refuse new work (UNAVAILABLE), let in-flight requests and open
        sessions finish within the grace period, then cancel whatever is still open and
        stop: the drain ends within the grace period plus about a second, whatever clients
        do. Health checks are answered all along, so a load balancer sees NOT_SERVING.
        Returns whether everything finished."""
        self.servicer.draining.set()
        self.health.enter_graceful_shutdown()  # every service reports NOT_SERVING
        grace = self.config.drain_s if grace_s is None else grace_s
        finished = self.servicer.wait_idle(grace)
        if not finished:
            self.sessions.cancel_all()
            self.servicer.watchdog.cancel_all()
        if self.openpi is not None:  # replies on their way go out, then every connection closes
            self.openpi.drain(min(grace, 1.0))
        # Handlers have returned (or were cancelled), but gRPC may still be sending their
        # responses: a short grace lets those complete; then every call is cancelled.
        self.server.stop(0.5).wait(timeout=1.0)
        self.close()
        return finished

    def stop(self) -> None:
        self.server.stop(0).wait(timeout=1.0)
        self.close()

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)  # idle RPC threads end
        if self.openpi is not None:
            self.openpi.close()
        self.sessions.shutdown()
        self.oip.close()
        for handle in self.models.values():
            handle.batcher.close()
