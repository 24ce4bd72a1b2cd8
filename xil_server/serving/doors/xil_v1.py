"""The ``xil.v1.PolicyService`` door: GetPolicyInfo, ListPolicies, Predict (stateless, the
client sends the whole history) and StreamActions (one stream = one robot session, the
server keeps its history), each translated to :class:`~xil_server.serving.core.InferenceCore`
calls. The methods are stream-shaped over raw bytes (see :mod:`xil_server.serving.calls`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import grpc

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.serving.budget import steps_of
from xil_server.serving.calls import parse, raw_handlers
from xil_server.serving.core import SERVICE_NAME, Answer, Caller, InferenceCore, ModelHandle
from xil_server.serving.sessions import Session
from xil_server.serving.validation import RequestError, decode_frame, decode_prefix, invalid

METHOD_STREAM = "StreamActions"


def fill(chunk: pb.ActionChunk, answer: Answer) -> None:
    """Write ``answer`` into ``chunk`` (a response's own field: nothing copied in)."""
    tensors.fill(chunk.actions, answer.actions)
    chunk.denoising_steps = answer.denoising_steps
    chunk.inference_ms = answer.inference_ms


class PolicyDoor:
    """The four methods over :class:`InferenceCore`."""

    def __init__(self, core: InferenceCore) -> None:
        self.core = core

    def handlers(self) -> grpc.GenericRpcHandler:
        def serialize(message: Any) -> bytes:
            return bytes(message.SerializeToString())

        unary: dict[str, tuple[Any, Callable[[Any, grpc.ServicerContext], Any]]] = {
            "GetPolicyInfo": (pb.GetPolicyInfoRequest, self.get_policy_info),
            "ListPolicies": (pb.ListPoliciesRequest, self.list_policies),
            "Predict": (pb.PredictRequest, self.predict),
        }
        methods: dict[str, tuple[Callable[..., Any], Callable[[Any], bytes]]] = {
            name: (self.core.unary(name, message_type, body), serialize)
            for name, (message_type, body) in unary.items()
        }
        return raw_handlers(
            SERVICE_NAME, methods, {METHOD_STREAM: (self.stream_actions, serialize)}
        )

    def get_policy_info(
        self, request: pb.GetPolicyInfoRequest, context: grpc.ServicerContext
    ) -> pb.PolicyInfo:
        return self.core.model(request.model).info

    def list_policies(
        self, request: pb.ListPoliciesRequest, context: grpc.ServicerContext
    ) -> pb.ListPoliciesResponse:
        models = self.core.models
        infos = [models[name].info for name in sorted(models)]
        return pb.ListPoliciesResponse(policies=infos, default_model=self.core.default)

    def predict(
        self, request: pb.PredictRequest, context: grpc.ServicerContext
    ) -> pb.PredictResponse:
        opts = request.options
        answer = self.core.infer(
            opts.model,
            request.observations,
            Caller.of(context),
            steps=steps_of(opts),
            seed=opts.seed if opts.HasField("seed") else None,
            instruction=request.instruction,
            prefix=request.prefix if request.HasField("prefix") else None,
        )
        response = pb.PredictResponse()
        fill(response.chunk, answer)
        return response

    def stream_actions(
        self, requests: Iterator[bytes], context: grpc.ServicerContext
    ) -> Iterator[pb.StreamResponse]:
        """A session opens only once its first message arrived and parsed: a stream that
        never sends one is closed at the smaller of ``first_message_s`` and the session idle
        timeout, one whose first message is not a StreamRequest gets INVALID_ARGUMENT; in
        both cases with a status naming why, and no session was ever counted."""
        core = self.core
        bound = min(core.config.first_message_s, core.config.sessions.idle_timeout_s)
        try:
            with core.threads.hold(), core.in_flight():
                core.refuse_if_draining()
                raw = core.first(requests, context, bound, "the first request")
                if raw is None:
                    return  # the client closed without sending anything
                first = parse(pb.StreamRequest, raw, METHOD_STREAM, core.request_limit)
                sid = core.sessions.open(context)
                try:
                    stream = _Stream(core, context, sid)
                    yield stream.respond(first)
                    for raw in requests:
                        yield stream.respond(raw)
                finally:  # whatever ends the stream (grpcio may lose its termination callback)
                    core.sessions.close(sid)
        except RequestError as err:
            core.count(METHOD_STREAM, err.code.name)
            context.abort(err.code, err.message)


class _Stream:
    """One open StreamActions call: its session, and one response per request."""

    def __init__(self, core: InferenceCore, context: grpc.ServicerContext, sid: int) -> None:
        self.core = core
        self.context = context
        self.sid = sid
        self.handle: ModelHandle | None = None
        self.session: Session | None = None

    def respond(self, raw: bytes | pb.StreamRequest) -> pb.StreamResponse:
        """The response to one request message (raw, or the first one, already parsed); a
        refusal is an in-stream Error and the session lives on (the refused request changed
        nothing)."""
        core = self.core
        core.sessions.touch(self.sid)
        try:
            request = (
                raw
                if isinstance(raw, pb.StreamRequest)
                else parse(pb.StreamRequest, raw, METHOD_STREAM, core.request_limit)
            )
            response = self._dispatch(request)
            core.count(METHOD_STREAM, "OK")
            return response
        except RequestError as err:
            error = err
        except Exception as err:
            error = core.internal(METHOD_STREAM, err)
        core.count(METHOD_STREAM, error.code.name)
        index = self.session.frame_index + 1 if self.session else 0
        return pb.StreamResponse(
            frame_index=index, error=pb.Error(code=error.code.value[0], message=error.message)
        )

    def _dispatch(self, request: pb.StreamRequest) -> pb.StreamResponse:
        if request.HasField("reset"):
            reset = request.reset
            new = self.core.model(reset.options.model)
            # Refused at the reset, not at every frame; a refused reset changes nothing.
            new.check_instruction(reset.instruction)
            steps_of(reset.options, "reset.options")  # both a step count and a budget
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
            with self.core.work.hold():
                return self._frame(self.handle, self.session, request.frame)
        raise invalid("empty stream request: set reset or frame")

    def _frame(self, handle: ModelHandle, session: Session, frame: pb.Frame) -> pb.StreamResponse:
        start = time.perf_counter()
        engine = handle.engine
        obs = decode_frame(
            frame.observations,
            engine.spec,
            self.core.config.max_tensor_elements,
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
        self.core.codec(handle.name, start)
        caller = Caller.of(self.context)
        answer = handle.run(window, steps, rng, caller, session.instruction, prefix)
        session.append(obs)  # only once answered: a refused frame never joins the history
        session.previous = answer.actions
        response = pb.StreamResponse(frame_index=index)
        fill(response.chunk, answer)
        return response
