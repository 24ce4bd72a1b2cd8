"""The ``xil.v1.PolicyService`` servicer and the gRPC server around it."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Iterator
from concurrent import futures
from dataclasses import dataclass

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil.v1 import policy_pb2_grpc as pb_grpc
from xil_server.runtime.engine import PolicyEngine
from xil_server.samplers import StepRangeError
from xil_server.serving.sessions import Session
from xil_server.serving.validation import RequestError, decode_frame, decode_window

log = logging.getLogger("xil.serve")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name


@dataclass
class ServerLimits:
    max_message_bytes: int = 64 << 20
    max_tensor_elements: int = 1 << 24
    max_workers: int = 64


class ModelHandle:
    """One loaded model; the lock keeps concurrent requests from oversubscribing the CPU."""

    def __init__(self, name: str, engine: PolicyEngine) -> None:
        self.name = name
        self.engine = engine
        self.lock = threading.Lock()
        self.info = self._info()

    def _info(self) -> pb.PolicyInfo:
        meta, spec = self.engine.meta, self.engine.spec
        metadata = {"task": spec.task or ""}
        for key in ("command", "data", "git_commit"):
            if key in meta.provenance:
                metadata[f"provenance.{key}"] = str(meta.provenance[key])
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

    def check_steps(self, steps: int | None) -> int:
        try:
            return self.engine.steps.check(steps)
        except StepRangeError as err:
            raise RequestError(grpc.StatusCode.OUT_OF_RANGE, str(err)) from None

    def predict(
        self, window: dict[str, np.ndarray], steps: int | None, rng: np.random.Generator
    ) -> pb.ActionChunk:
        n_steps = self.check_steps(steps)
        with self.lock:
            pred = self.engine.predict(window, n_steps, [rng])
        return pb.ActionChunk(
            actions=tensors.encode(pred.actions[0]),
            denoising_steps=pred.steps,
            inference_ms=pred.inference_ms,
        )


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, models: dict[str, ModelHandle], default: str, limits: ServerLimits) -> None:
        self.models = models
        self.default = default
        self.limits = limits

    def model(self, name: str) -> ModelHandle:
        handle = self.models.get(name or self.default)
        if handle is None:
            raise RequestError(
                grpc.StatusCode.NOT_FOUND,
                f"model {name!r} is not served; available: {', '.join(sorted(self.models))}",
            )
        return handle

    def GetPolicyInfo(
        self, request: pb.GetPolicyInfoRequest, context: grpc.ServicerContext
    ) -> pb.PolicyInfo:
        try:
            return self.model(request.model).info
        except RequestError as err:
            context.abort(err.code, err.message)
            raise  # unreachable: abort raises

    def Predict(
        self, request: pb.PredictRequest, context: grpc.ServicerContext
    ) -> pb.PredictResponse:
        try:
            handle = self.model(request.options.model)
            window = decode_window(
                request.observations,
                handle.engine.spec,
                handle.engine.config.obs_history,
                self.limits.max_tensor_elements,
            )
            opts = request.options
            steps = opts.denoising_steps if opts.HasField("denoising_steps") else None
            rng = np.random.default_rng(opts.seed if opts.HasField("seed") else None)
            return pb.PredictResponse(chunk=handle.predict(window, steps, rng))
        except RequestError as err:
            context.abort(err.code, err.message)
            raise

    def StreamActions(
        self, request_iterator: Iterator[pb.StreamRequest], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamResponse]:
        handle: ModelHandle | None = None
        session: Session | None = None
        for request in request_iterator:
            try:
                if request.HasField("reset"):
                    handle = self.model(request.reset.options.model)
                    session = Session(handle.engine.config.obs_history)
                    session.reset(request.reset.instruction, request.reset.options)
                    yield pb.StreamResponse(frame_index=-1, ack=True)
                elif request.HasField("frame"):
                    if handle is None or session is None:
                        raise RequestError(
                            grpc.StatusCode.FAILED_PRECONDITION,
                            "send a reset before the first frame of a session",
                        )
                    yield self._frame(handle, session, request.frame)
                else:
                    raise RequestError(
                        grpc.StatusCode.INVALID_ARGUMENT, "empty stream request: set reset or frame"
                    )
            except RequestError as err:
                index = session.frame_index + 1 if session else 0
                yield pb.StreamResponse(
                    frame_index=index, error=pb.Error(code=err.code.value[0], message=err.message)
                )

    def _frame(self, handle: ModelHandle, session: Session, frame: pb.Frame) -> pb.StreamResponse:
        obs = decode_frame(frame.observations, handle.engine.spec, self.limits.max_tensor_elements)
        steps, rng = session.merged_options(frame.options)
        if frame.predict:
            # Validate before the frame joins the history: a refused frame changes nothing.
            handle.check_steps(steps)
        session.append(obs)
        if not frame.predict:
            return pb.StreamResponse(frame_index=session.frame_index, ack=True)
        chunk = handle.predict(session.window(), steps, rng)
        return pb.StreamResponse(frame_index=session.frame_index, chunk=chunk)


def build_server(
    models: dict[str, PolicyEngine],
    address: str,
    default: str | None = None,
    limits: ServerLimits | None = None,
) -> tuple[grpc.Server, int, health.HealthServicer]:
    """Create (not start) the server; returns it, the bound port and the health servicer."""
    limits = limits or ServerLimits()
    handles = {name: ModelHandle(name, engine) for name, engine in models.items()}
    servicer = PolicyServicer(handles, default or next(iter(handles)), limits)
    options = [
        ("grpc.max_receive_message_length", limits.max_message_bytes),
        ("grpc.max_send_message_length", limits.max_message_bytes),
    ]
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=limits.max_workers), options=options
    )
    pb_grpc.add_PolicyServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for service in ("", SERVICE_NAME):
        health_servicer.set(service, health_pb2.HealthCheckResponse.SERVING)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server
    )
    port = server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"could not bind {address}")
    return server, port, health_servicer
