"""The ``xil.v1.PolicyService`` servicer and :class:`PolicyServer`, the gRPC server around it
(health, reflection, auth, TLS, limits, metrics, batching, sessions, drain)."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from contextlib import contextmanager
from typing import TypeVar

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.config import LanguageConfig, TaskEmbeddingConfig
from xil_server.language import InstructionError, example_instructions
from xil_server.runtime.engine import PolicyEngine, example_observations
from xil_server.samplers import StepRangeError
from xil_server.serving.auth import TokenAuthInterceptor
from xil_server.serving.batcher import Batcher, Job
from xil_server.serving.config import ServerConfig
from xil_server.serving.metrics import Metrics
from xil_server.serving.sessions import Session, SessionRegistry
from xil_server.serving.validation import RequestError, decode_frame, decode_window, invalid

log = logging.getLogger("xil.serve")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
T = TypeVar("T")


def model_health_name(model: str) -> str:
    """Per-model name in the standard health service, e.g. ``xil.v1.PolicyService/lift``."""
    return f"{SERVICE_NAME}/{model}"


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

    def predict(
        self,
        window: dict[str, np.ndarray],
        steps: int | None,
        rng: np.random.Generator,
        context: grpc.ServicerContext | None,
        instruction: str = "",
    ) -> pb.ActionChunk:
        remaining = context.time_remaining() if context is not None else None
        deadline = time.monotonic() + remaining if remaining is not None else None
        steps = self.check_steps(steps)
        job = Job(window, steps, rng, deadline, self.check_instruction(instruction))
        result = self.batcher.submit(job).result()
        return pb.ActionChunk(
            actions=tensors.encode(result.actions),
            denoising_steps=job.steps,
            inference_ms=result.inference_ms,
        )

    def warm_up(self) -> None:
        """One request at the default step count, so the first client pays no start-up cost."""
        obs = example_observations(self.engine.meta, self.engine.normalizer, 1)
        language = self.engine.config.language()
        instruction = example_instructions(language, 1)[0] if language is not None else ""
        self.predict(obs, None, np.random.default_rng(0), None, instruction)


class PolicyServicer(pb_grpc.PolicyServiceServicer):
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
                f"model {name!r} is not served; available: {', '.join(sorted(self.models))}",
            )
        return handle

    def _refuse_if_draining(self) -> None:
        if self.draining.is_set():
            raise RequestError(
                grpc.StatusCode.UNAVAILABLE, "the server is draining: retry elsewhere"
            )

    def _unary(self, method: str, context: grpc.ServicerContext, body: Callable[[], T]) -> T:
        """Run ``body``; a RequestError becomes the RPC's status. Counts every outcome."""
        try:
            result = body()
        except RequestError as err:
            self.metrics.responses.labels(method, err.code.name).inc()
            context.abort(err.code, err.message)
        self.metrics.responses.labels(method, "OK").inc()
        return result

    def _codec(self, model: str, start: float) -> None:
        self.metrics.latency.labels(model, "codec").observe(time.perf_counter() - start)

    # ------------------------------------------------------------------ RPCs

    def GetPolicyInfo(
        self, request: pb.GetPolicyInfoRequest, context: grpc.ServicerContext
    ) -> pb.PolicyInfo:
        return self._unary("GetPolicyInfo", context, lambda: self.model(request.model).info)

    def ListPolicies(
        self, request: pb.ListPoliciesRequest, context: grpc.ServicerContext
    ) -> pb.ListPoliciesResponse:
        infos = [self.models[name].info for name in sorted(self.models)]
        return self._unary(
            "ListPolicies",
            context,
            lambda: pb.ListPoliciesResponse(policies=infos, default_model=self.default),
        )

    def Predict(
        self, request: pb.PredictRequest, context: grpc.ServicerContext
    ) -> pb.PredictResponse:
        with self.in_flight():
            return self._predict(request, context)

    def _predict(
        self, request: pb.PredictRequest, context: grpc.ServicerContext
    ) -> pb.PredictResponse:
        def body() -> pb.PredictResponse:
            self._refuse_if_draining()
            start = time.perf_counter()
            handle = self.model(request.options.model)
            window = decode_window(
                request.observations,
                handle.engine.spec,
                handle.engine.config.obs_history,
                self.config.max_tensor_elements,
            )
            opts = request.options
            steps = opts.denoising_steps if opts.HasField("denoising_steps") else None
            rng = np.random.default_rng(opts.seed if opts.HasField("seed") else None)
            self._codec(handle.name, start)
            chunk = handle.predict(window, steps, rng, context, request.instruction)
            return pb.PredictResponse(chunk=chunk)

        return self._unary("Predict", context, body)

    def StreamActions(
        self, request_iterator: Iterator[pb.StreamRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamResponse]:
        with self.in_flight():
            yield from self._stream(request_iterator, context)

    def _stream(
        self, request_iterator: Iterator[pb.StreamRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamResponse]:
        try:
            self._refuse_if_draining()
            sid = self.sessions.open(context)
        except RequestError as err:
            self.metrics.responses.labels("StreamActions", err.code.name).inc()
            context.abort(err.code, err.message)
        handle: ModelHandle | None = None
        session: Session | None = None
        for request in request_iterator:
            self.sessions.touch(sid)
            try:
                if request.HasField("reset"):
                    new = self.model(request.reset.options.model)
                    # Refused at the reset, not at every frame; a refused reset changes nothing.
                    new.check_instruction(request.reset.instruction)
                    handle, session = new, Session(new.engine.config.obs_history)
                    session.reset(request.reset.instruction, request.reset.options)
                    response = pb.StreamResponse(frame_index=-1, ack=True)
                elif request.HasField("frame"):
                    if handle is None or session is None:
                        raise RequestError(
                            grpc.StatusCode.FAILED_PRECONDITION,
                            "send a reset before the first frame of a session",
                        )
                    response = self._frame(handle, session, request.frame, context)
                else:
                    raise RequestError(
                        grpc.StatusCode.INVALID_ARGUMENT, "empty stream request: set reset or frame"
                    )
                self.metrics.responses.labels("StreamActions", "OK").inc()
            except RequestError as err:
                self.metrics.responses.labels("StreamActions", err.code.name).inc()
                index = session.frame_index + 1 if session else 0
                error = pb.Error(code=err.code.value[0], message=err.message)
                response = pb.StreamResponse(frame_index=index, error=error)
            yield response

    def _frame(
        self, handle: ModelHandle, session: Session, frame: pb.Frame, context: grpc.ServicerContext
    ) -> pb.StreamResponse:
        start = time.perf_counter()
        obs = decode_frame(frame.observations, handle.engine.spec, self.config.max_tensor_elements)
        steps, rng = session.merged_options(frame.options)
        if frame.predict:
            # Validate before the frame joins the history: a refused frame changes nothing.
            handle.check_steps(steps)
        session.append(obs)
        if not frame.predict:
            return pb.StreamResponse(frame_index=session.frame_index, ack=True)
        window = session.window()
        self._codec(handle.name, start)
        chunk = handle.predict(window, steps, rng, context, session.instruction)
        return pb.StreamResponse(frame_index=session.frame_index, chunk=chunk)


class PolicyServer:
    """Build, start and drain the service for already-loaded engines."""

    def __init__(
        self, engines: dict[str, PolicyEngine], config: ServerConfig | None = None
    ) -> None:
        if not engines:
            raise ValueError("no models to serve")
        self.config = config = config or ServerConfig()
        self.metrics = Metrics()
        self.sessions = SessionRegistry(
            config.sessions.max_sessions,
            config.sessions.idle_timeout_s,
            self.metrics.active_sessions.set,
        )
        self.models = {
            name: ModelHandle(
                name,
                engine,
                Batcher(
                    name,
                    engine,
                    self.metrics,
                    config.batching.max_batch_size,
                    config.batching.max_wait_ms,
                ),
            )
            for name, engine in engines.items()
        }
        default = config.default_model or next(iter(sorted(self.models)))
        if default not in self.models:
            raise ValueError(f"default_model {default!r} is not among {sorted(self.models)}")
        self.servicer = PolicyServicer(self.models, default, config, self.metrics, self.sessions)
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=config.max_workers, thread_name_prefix="rpc"),
            interceptors=self._interceptors(),
            options=[
                ("grpc.max_receive_message_length", config.max_message_bytes),
                ("grpc.max_send_message_length", config.max_message_bytes),
            ],
            maximum_concurrent_rpcs=config.max_concurrent_rpcs,
        )
        pb_grpc.add_PolicyServiceServicer_to_server(self.servicer, self.server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server
        )
        self.port = self._bind(f"{config.host}:{config.port}")
        self.metrics_port: int | None = None

    def _interceptors(self) -> list[grpc.ServerInterceptor]:
        tokens = self.config.tokens()
        if not tokens:
            return []
        refused = self.metrics.responses
        return [TokenAuthInterceptor(tokens, lambda m: refused.labels(m, "UNAUTHENTICATED").inc())]

    def _bind(self, address: str) -> int:
        tls = self.config.tls
        if tls is None:
            port = self.server.add_insecure_port(address)
        else:
            creds = grpc.ssl_server_credentials(
                [(tls.key.read_bytes(), tls.cert.read_bytes())],
                root_certificates=tls.client_ca.read_bytes() if tls.client_ca else None,
                require_client_auth=tls.client_ca is not None,
            )
            port = self.server.add_secure_port(address, creds)
        if port == 0:
            raise OSError(f"could not bind {address}")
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
        for name, handle in self.models.items():
            handle.warm_up()
            self.health.set(model_health_name(name), health_pb2.HealthCheckResponse.SERVING)
        self.health.set("", health_pb2.HealthCheckResponse.SERVING)
        self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
        if self.config.metrics_port is not None:
            self.metrics_port = self.metrics.serve_http(
                self.config.metrics_port, self.config.metrics_host
            )
        return self

    def drain(self, grace_s: float | None = None) -> bool:
        """NOT_SERVING, refuse new work (UNAVAILABLE), let in-flight requests and open
        sessions finish within the grace period, then stop. Health checks are answered all
        along, so a load balancer sees NOT_SERVING. Returns whether everything finished."""
        self.servicer.draining.set()
        self.health.enter_graceful_shutdown()  # every service reports NOT_SERVING
        grace = self.config.drain_s if grace_s is None else grace_s
        start = time.monotonic()
        finished = self.servicer.wait_idle(grace)
        # Handlers have returned, but gRPC may still be sending their responses: stopping
        # with a grace lets those RPCs complete (new ones are refused) instead of cancelling.
        self.server.stop(max(1.0, grace - (time.monotonic() - start))).wait()
        self.close()
        return finished

    def stop(self) -> None:
        self.server.stop(0).wait()
        self.close()

    def close(self) -> None:
        self.sessions.shutdown()
        for handle in self.models.values():
            handle.batcher.close()
