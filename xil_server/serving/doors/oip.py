"""The Open Inference Protocol door (KServe v2 / Triton gRPC): ``inference.GRPCInferenceService``
served on the gRPC port itself, beside ``xil.v1.PolicyService``, over the same inference core
(:meth:`InferenceCore.infer`: checks, limits, drain, batching, metrics). docs/wire.md has the
user's view; the wire layout below is what ``tritonclient.grpc`` sends and reads.

* Inputs: one per observation key, batch-first: ``[B, *frame]`` for a model with an
  observation history of 1 (``[B, 1, *frame]`` is taken too), ``[B, T, *frame]`` otherwise.
  Data in ``raw_input_contents`` (one entry per input, in input order) or in each input's
  typed ``contents`` field, never both. ``B`` is at most ``batching.max_batch_size``: a
  request is at most one batch.
* Camera frames (uint8 (H, W, 1 or 3) observations) may travel encoded instead: a ``BYTES``
  input of shape ``[B]`` (or ``[B, 1]``) with a history of 1, ``[B, T]`` otherwise, each
  element one JPEG or PNG file (told apart by its signature), 4-byte little-endian length
  prefixed in ``raw_input_contents`` (as ``tritonclient`` serializes BYTES) or one per entry of
  ``bytes_contents``; the model's metadata still declares the decoded ``UINT8 [-1, H, W, C]``,
  which each file's header must match (``xil.images`` reads it before decoding).
* Output: ``actions``, FP32 ``[B, chunk_length, action_dim]`` in ``raw_output_contents``.
* Request parameters: ``denoising_steps`` (int) or ``deadline_ms`` (double or int: a latency
  budget, :mod:`xil_server.serving.budget`; the response's ``denoising_steps`` parameter says
  what ran), ``seed`` (int: row ``i`` draws its noise from
  ``seed + i``, so a one-row request equals ``Predict`` with that seed), ``instruction``
  (string); Triton's ``timeout`` (microseconds) bounds the request like a deadline and
  ``priority`` is accepted and ignored (one queue per model). Anything else is refused.
* Each row is one :meth:`InferenceCore.infer` call; rows of one request run concurrently
  (threads of this door's pool) so they batch in the model's batcher.
* ServerLive, ServerReady and ModelReady read the standard health service, so both always
  agree (per model, and NOT_SERVING / not ready while draining). ServerLive and ServerReady
  need no token, like the health service (a probe learns nothing from them); the other
  methods need one, like every ``xil.v1`` method.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent import futures
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2

from xil import images, tensors
from xil.inference import open_inference_grpc_pb2 as oip
from xil_server import __version__
from xil_server.serving.budget import Steps, either
from xil_server.serving.calls import Methods, raw_handlers
from xil_server.serving.core import (
    Answer,
    Caller,
    InferenceCore,
    ModelHandle,
    model_health_name,
    request_limit,
)
from xil_server.serving.validation import MAX_ECHO_ITEMS, RequestError, echo, invalid

SERVICE_NAME = oip.DESCRIPTOR.services_by_name["GRPCInferenceService"].full_name
OUTPUT = "actions"
# Answered from the health service: bounded like health checks (PolicyServer's BoundedUnary).
PROBES = tuple(f"/{SERVICE_NAME}/{m}" for m in ("ServerLive", "ServerReady", "ModelReady"))
OPEN_METHODS = PROBES[:2]  # no token needed, like grpc.health.v1

# The protocol's numeric datatypes, as little-endian numpy dtypes.
DATATYPES: dict[str, np.dtype] = {
    name: np.dtype(code).newbyteorder("<")
    for name, code in (
        ("BOOL", "bool"),
        ("UINT8", "u1"),
        ("UINT16", "u2"),
        ("UINT32", "u4"),
        ("UINT64", "u8"),
        ("INT8", "i1"),
        ("INT16", "i2"),
        ("INT32", "i4"),
        ("INT64", "i8"),
        ("FP16", "f2"),
        ("FP32", "f4"),
        ("FP64", "f8"),
    )
}
KNOWN = (*DATATYPES, "BF16", "BYTES")  # BF16 exists, but no observation takes it; BYTES: images
ENCODED = "BYTES"  # the datatype of encoded camera frames
LENGTH = 4  # bytes of the little-endian length before each BYTES element in raw contents
# Where each datatype's values travel outside raw_input_contents, and the field's own type
# (narrower datatypes share a wider field; FP16 has none: raw only).
TYPED: dict[str, tuple[str, str]] = {
    "BOOL": ("bool_contents", "bool"),
    **{t: ("int_contents", "i4") for t in ("INT8", "INT16", "INT32")},
    "INT64": ("int64_contents", "i8"),
    **{t: ("uint_contents", "u4") for t in ("UINT8", "UINT16", "UINT32")},
    "UINT64": ("uint64_contents", "u8"),
    "FP32": ("fp32_contents", "f4"),
    "FP64": ("fp64_contents", "f8"),
}
UINT64_MAX = (1 << 64) - 1  # xil.v1 seeds are uint64: seed + i stays among them
# Triton's sequence batching keeps state between requests; these models take the history.
SEQUENCE = ("sequence_id", "sequence_start", "sequence_end")


def datatype_of(numpy_name: str) -> str:
    """The protocol's name of one of the wire's dtypes (``float32`` -> ``FP32``)."""
    dtype = np.dtype(numpy_name)
    return next(name for name, d in DATATYPES.items() if d == dtype)


@dataclass(frozen=True)
class InputSpec:
    """One observation as this door takes it: batch-first, -1 for the batch."""

    name: str
    datatype: str
    row: tuple[int, ...]  # one row's shape: (T, *frame), or *frame with a history of 1
    also: tuple[int, ...] | None = None  # (1, *frame), also taken with a history of 1
    image: tuple[int, ...] | None = None  # a camera frame's (H, W, C): BYTES taken too

    @property
    def shape(self) -> list[int]:
        return [-1, *self.row]

    def __str__(self) -> str:
        return f"{self.name} {self.datatype} {self.shape}"


def input_specs(handle: ModelHandle) -> list[InputSpec]:
    history = handle.engine.config.obs_history
    specs = []
    for o in handle.engine.spec.observations:
        image = o.shape if images.encodable(np.dtype(o.dtype), o.shape) else None
        row, also = (o.shape, (1, *o.shape)) if history == 1 else ((history, *o.shape), None)
        specs.append(InputSpec(o.name, datatype_of(o.dtype), row, also, image))
    return specs


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Options:
    steps: Steps = None
    seed: int | None = None
    instruction: str = ""
    timeout_s: float | None = None


def _value(name: str, param: oip.InferParameter, kinds: tuple[str, ...]) -> Any:
    kind = param.WhichOneof("parameter_choice")
    if kind not in kinds:
        raise invalid(f"parameter {name!r} must be {' or '.join(kinds)}, got {kind or 'no value'}")
    return getattr(param, kind)


INTEGER = ("int64_param", "uint64_param")
MAX_PARAMETERS = 6  # denoising_steps, deadline_ms, seed, instruction, timeout, priority


def options(params: Mapping[str, oip.InferParameter], rows: int) -> Options:
    """The request's parameters (docstring of this module), or a refusal naming the one that
    is wrong."""
    if len(params) > MAX_PARAMETERS:  # counted before any is looked at
        raise invalid(f"{len(params)} parameters: ModelInfer takes at most {MAX_PARAMETERS}")
    steps = seed = timeout_s = None
    deadline_ms: float | None = None
    instruction = ""
    for name, param in params.items():
        if name == "denoising_steps":
            steps = int(_value(name, param, INTEGER))
        elif name == "deadline_ms":
            deadline_ms = float(_value(name, param, ("double_param", *INTEGER)))
        elif name == "seed":
            seed = int(_value(name, param, INTEGER))
            if seed < 0 or seed + rows - 1 > UINT64_MAX:
                raise invalid(
                    f"parameter 'seed' is {seed}: row i of the batch draws its noise from "
                    f"seed + i, which must be within 0 to 2**64 - 1 ({rows} rows)"
                )
        elif name == "instruction":
            instruction = str(_value(name, param, ("string_param",)))
        elif name == "timeout":
            micros = int(_value(name, param, INTEGER))
            if micros < 0:
                raise invalid(f"parameter 'timeout' is {micros}: microseconds, 0 for none")
            timeout_s = micros / 1e6 if micros else None
        elif name == "priority":
            _value(name, param, INTEGER)  # accepted and ignored: one queue per model
        elif name in SEQUENCE:
            raise invalid(
                f"parameter {name!r}: sequences are not supported; these models are "
                "stateless over ModelInfer: send the observation history in each request "
                "(xil.v1 StreamActions keeps it on the server)"
            )
        else:
            raise invalid(
                f"unknown parameter {echo(name)}; ModelInfer takes denoising_steps, "
                "deadline_ms, seed, instruction (and Triton's timeout, priority)"
            )
    return Options(either(steps, deadline_ms, "the parameters"), seed, instruction, timeout_s)


# --------------------------------------------------------------------------- inputs


def _check_names(request: oip.ModelInferRequest, specs: Sequence[InputSpec], model: str) -> None:
    takes = f"model {model!r} takes: {', '.join(map(str, specs))}"
    names = [t.name for t in request.inputs]
    if not names:
        raise invalid(f"the request has no inputs; {takes}")
    expected = {s.name for s in specs}
    unknown = [n for n in names if n not in expected]
    if unknown:
        shown = ", ".join(map(echo, unknown[:MAX_ECHO_ITEMS]))
        more = f" and {len(unknown) - MAX_ECHO_ITEMS} more" if len(unknown) > MAX_ECHO_ITEMS else ""
        raise invalid(f"{len(unknown)} unknown input(s) {shown}{more}; {takes}")
    if len(set(names)) < len(names):
        twice = next(n for i, n in enumerate(names) if n in names[:i])
        raise invalid(f"input {twice!r} appears {names.count(twice)} times; send each input once")
    missing = next((s for s in specs if s.name not in names), None)
    if missing is not None:
        raise invalid(
            f"input {missing.name!r} is missing (expected {missing.datatype} {missing.shape}); "
            f"{takes}"
        )


def _typed(tensor: oip.ModelInferRequest.InferInputTensor, shape: tuple[int, ...]) -> np.ndarray:
    """An input's values from its typed ``contents`` field."""
    name, datatype = tensor.name, tensor.datatype
    if datatype not in TYPED:
        raise invalid(f"input {name!r}: {datatype} data travels only in raw_input_contents")
    field, wire = TYPED[datatype]
    others = [f.name for f, _ in tensor.contents.ListFields() if f.name != field]
    if others:
        raise invalid(f"input {name!r} is {datatype}: its values go in {field}, not {others[0]}")
    values = np.asarray(getattr(tensor.contents, field), dtype=wire)
    count = int(np.prod(shape, dtype=np.int64))
    if values.size != count:
        raise invalid(
            f"input {name!r}: {values.size} {field} values do not match shape {list(shape)} "
            f"({count} expected)"
        )
    dtype = DATATYPES[datatype]
    if dtype != values.dtype and values.size:
        info = np.iinfo(dtype)
        low, high = values.min(), values.max()
        if low < info.min or high > info.max:
            bad = low if low < info.min else high
            raise invalid(f"input {name!r}: the value {bad} in {field} does not fit {datatype}")
    return values.astype(dtype).reshape(shape)


def _array(
    tensor: oip.ModelInferRequest.InferInputTensor,
    raw: bytes | None,
    spec: InputSpec,
    max_rows: int,
    max_elements: int,
) -> np.ndarray:
    """One input, [B, *row], as sent (its values are checked row by row by infer)."""
    name, datatype = tensor.name, tensor.datatype
    encoded = datatype == ENCODED and spec.image is not None
    if datatype != spec.datatype and not encoded:
        known = "" if datatype in KNOWN else f"; {echo(datatype)} is no datatype of the protocol"
        also = f", or {ENCODED} [-1] for JPEG / PNG files" if spec.image else ""
        raise invalid(
            f"input {name!r} has datatype {echo(datatype)}, expected {spec.datatype} "
            f"(shape {spec.shape}{also}{known})"
        )
    if tensor.parameters:
        key = next(iter(tensor.parameters))
        raise invalid(
            f"input {name!r}: input parameters are not supported ({echo(key)}; shared "
            "memory is not: send the data in the request)"
        )
    shape = tuple(int(d) for d in tensor.shape)
    if not shape or shape[0] < 0:
        raise invalid(f"input {name!r} has shape {list(shape)}, expected batch-first {spec.shape}")
    if shape[0] > max_rows:
        raise RequestError(
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            f"input {name!r} holds {shape[0]} rows; a ModelInfer request takes at most "
            f"{max_rows} (the batching.max_batch_size): split the batch",
        )
    if shape[0] == 0:
        raise invalid(f"input {name!r} holds 0 rows: send at least one")
    what = f"input {name!r}"
    try:
        if encoded:
            return _images(tensor, raw, spec, shape, max_elements)
        tensors.check_shape(shape, what, max_rows * max_elements)
        if shape[1:] not in (spec.row, spec.also):
            also = f" or {[-1, *spec.also]}" if spec.also else ""
            raise invalid(f"input {name!r} has shape {list(shape)}, expected {spec.shape}{also}")
        if raw is None:
            return _typed(tensor, shape)
        return tensors.from_bytes(raw, DATATYPES[datatype], shape, what)
    except tensors.TensorTooLarge as err:
        raise RequestError(grpc.StatusCode.RESOURCE_EXHAUSTED, str(err)) from None
    except tensors.TensorError as err:
        raise invalid(str(err)) from None


def _images(
    tensor: oip.ModelInferRequest.InferInputTensor,
    raw: bytes | None,
    spec: InputSpec,
    shape: tuple[int, ...],
    max_elements: int,
) -> np.ndarray:
    """A BYTES input of encoded camera frames, decoded: [B, *row] uint8. Each file's header
    is checked against the model's frame before that file is decoded."""
    assert spec.image is not None
    name, lead = tensor.name, spec.row[: -len(spec.image)]  # () or (T,)
    shapes = [lead] + ([(1,)] if spec.also else [])
    if shape[1:] not in shapes:
        taken = " or ".join(str([-1, *s]) for s in shapes)
        raise invalid(
            f"input {name!r} is {ENCODED} (one JPEG / PNG file per frame): shape {list(shape)}, "
            f"expected {taken}; each file decodes to UINT8 {list(spec.image)}"
        )
    count = int(np.prod(shape))
    files = _elements(tensor, raw, count) if raw is not None else _typed_bytes(tensor, count)
    frames = []
    for i, data in enumerate(files):
        where = f"input {name!r} element {i}"
        encoding = images.sniff(data)
        if encoding is None:
            raise invalid(f"{where}: neither a JPEG nor a PNG file (it begins {data[:8]!r})")
        frames.append(images.EncodedImage(encoding, spec.image, data).decode(where, max_elements))
    return np.stack(frames).reshape(*shape[:1], *spec.row)


def _elements(
    tensor: oip.ModelInferRequest.InferInputTensor, raw: bytes, count: int
) -> list[bytes]:
    """The ``count`` elements of a BYTES input's raw contents: each a 4-byte little-endian
    length, then that many bytes, nothing after the last."""
    out: list[bytes] = []
    at = 0
    view = memoryview(raw)
    while at < len(raw) and len(out) < count:
        if at + LENGTH > len(raw):
            break
        size = int.from_bytes(view[at : at + LENGTH], "little")
        at += LENGTH
        if at + size > len(raw):
            raise invalid(
                f"input {tensor.name!r} element {len(out)}: its length prefix says {size} "
                f"bytes, {len(raw) - at} remain in raw_input_contents"
            )
        out.append(bytes(view[at : at + size]))
        at += size
    if len(out) != count or at != len(raw):
        raise invalid(
            f"input {tensor.name!r}: raw_input_contents holds {len(out)} length-prefixed "
            f"element(s) and {len(raw) - at} bytes more; its shape needs {count} elements "
            f"({LENGTH}-byte little-endian length, then the file, each)"
        )
    return out


def _typed_bytes(tensor: oip.ModelInferRequest.InferInputTensor, count: int) -> list[bytes]:
    others = [f.name for f, _ in tensor.contents.ListFields() if f.name != "bytes_contents"]
    if others:
        raise invalid(
            f"input {tensor.name!r} is {ENCODED}: its files go in bytes_contents, not {others[0]}"
        )
    files = list(tensor.contents.bytes_contents)
    if len(files) != count:
        raise invalid(
            f"input {tensor.name!r}: {len(files)} bytes_contents for shape "
            f"{list(tensor.shape)} ({count} files expected)"
        )
    return files


def decode_inputs(
    request: oip.ModelInferRequest, handle: ModelHandle, max_rows: int, max_elements: int
) -> tuple[dict[str, np.ndarray], int]:
    """The inputs by name, each [B, *row], and B; or a refusal naming what is wrong."""
    specs = input_specs(handle)
    _check_names(request, specs, handle.name)
    raw: Sequence[bytes | None] = request.raw_input_contents
    if raw:
        if len(raw) != len(request.inputs):
            raise invalid(
                f"{len(raw)} raw_input_contents for {len(request.inputs)} inputs: the "
                "protocol takes one per input, in input order"
            )
        typed = next((t.name for t in request.inputs if t.HasField("contents")), None)
        if typed is not None:
            raise invalid(
                f"input {typed!r} has contents beside raw_input_contents: send the data of "
                "every input in one of the two, not both"
            )
    else:
        raw = [None] * len(request.inputs)
    by_name = {s.name: s for s in specs}
    arrays = {
        t.name: _array(t, data, by_name[t.name], max_rows, max_elements)
        for t, data in zip(request.inputs, raw, strict=True)
    }
    rows = {name: a.shape[0] for name, a in arrays.items()}
    if len(set(rows.values())) > 1:
        shown = ", ".join(f"{n} {r}" for n, r in rows.items())
        raise invalid(f"the inputs disagree on the batch size (rows: {shown})")
    return arrays, next(iter(rows.values()))


def check_outputs(request: oip.ModelInferRequest) -> None:
    for out in request.outputs:
        if out.name != OUTPUT:
            raise invalid(f"unknown output {echo(out.name)}: the model's one output is {OUTPUT!r}")


# --------------------------------------------------------------------------- the door


def health_status(core: health.HealthServicer, service: str) -> int | None:
    """What the health service answers for ``service`` (None: unknown to it), read through
    its public Check, so the two services cannot disagree."""

    class _Context:
        unknown = False

        def set_code(self, code: grpc.StatusCode) -> None:
            self.unknown = code == grpc.StatusCode.NOT_FOUND

    context = _Context()
    reply = core.Check(health_pb2.HealthCheckRequest(service=service), context)
    return None if context.unknown else int(reply.status)


SERVING = health_pb2.HealthCheckResponse.SERVING


class OpenInferenceDoor:
    """The six methods. ServerMetadata, ModelMetadata and ModelInfer go through
    :meth:`InferenceCore.unary` (the thread limit, the first-message watchdog, the size limit
    before parsing, outcome metrics); the three probes are plain unary handlers that the
    server's BoundedUnary interceptor bounds like health checks (see :data:`PROBES`)."""

    def __init__(self, core: InferenceCore, health_servicer: health.HealthServicer) -> None:
        self.core = core
        self.health = health_servicer
        config = core.config
        self.max_rows = config.batching.max_batch_size
        self.max_elements = config.max_tensor_elements
        self.infer_limit = request_limit(core.models.values(), self.max_rows)
        # Rows 1.. of a request (row 0 runs in the call's own thread); shared by all calls.
        self.pool = futures.ThreadPoolExecutor(self.max_rows, thread_name_prefix="oip-row")

    def handlers(self) -> tuple[grpc.GenericRpcHandler, grpc.GenericRpcHandler]:
        def serialize(message: Any) -> bytes:
            return bytes(message.SerializeToString())

        unary = self.core.unary
        methods: Methods = {
            "ServerMetadata": (unary("ServerMetadata", oip.ServerMetadataRequest, self.server_metadata), serialize),
            "ModelMetadata": (unary("ModelMetadata", oip.ModelMetadataRequest, self.model_metadata), serialize),
            "ModelInfer": (unary("ModelInfer", oip.ModelInferRequest, self.model_infer, self.infer_limit), serialize),
        }  # fmt: skip
        probes = {
            name: grpc.unary_unary_rpc_method_handler(
                body, request_deserializer=request.FromString, response_serializer=serialize
            )
            for name, request, body in (
                ("ServerLive", oip.ServerLiveRequest, self.server_live),
                ("ServerReady", oip.ServerReadyRequest, self.server_ready),
                ("ModelReady", oip.ModelReadyRequest, self.model_ready),
            )
        }
        return (
            raw_handlers(SERVICE_NAME, methods, {}),
            grpc.method_handlers_generic_handler(SERVICE_NAME, probes),
        )

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)

    def model(self, name: str, version: str) -> ModelHandle:
        """The named model (the protocol has no default one), or NOT_FOUND naming those served."""
        if not name:
            raise RequestError(
                grpc.StatusCode.NOT_FOUND,
                f"no model named: the Open Inference Protocol names one; served: "
                f"{', '.join(sorted(self.core.models))}",
            )
        handle = self.core.model(name)
        if version and version != handle.info.version:
            raise RequestError(
                grpc.StatusCode.NOT_FOUND,
                f"model {name!r} has no version {echo(version)}; served: {handle.info.version!r}",
            )
        return handle

    # ------------------------------------------------------------------ probes

    def server_live(self, request: oip.ServerLiveRequest, context: Any) -> oip.ServerLiveResponse:
        return oip.ServerLiveResponse(live=True)  # answering at all is being live

    def server_ready(
        self, request: oip.ServerReadyRequest, context: Any
    ) -> oip.ServerReadyResponse:
        return oip.ServerReadyResponse(ready=health_status(self.health, "") == SERVING)

    def model_ready(self, request: oip.ModelReadyRequest, context: Any) -> oip.ModelReadyResponse:
        handle = self.model(request.name, request.version)
        status = health_status(self.health, model_health_name(handle.name))
        return oip.ModelReadyResponse(ready=status == SERVING)

    # ------------------------------------------------------------------ metadata

    def server_metadata(
        self, request: oip.ServerMetadataRequest, context: Any
    ) -> oip.ServerMetadataResponse:
        return oip.ServerMetadataResponse(name="xil-server", version=__version__, extensions=[])

    def model_metadata(
        self, request: oip.ModelMetadataRequest, context: Any
    ) -> oip.ModelMetadataResponse:
        handle = self.model(request.name, request.version)
        info = handle.info
        meta = oip.ModelMetadataResponse
        return meta(
            name=handle.name,
            versions=[info.version],
            platform=f"xil_{info.runtime}",
            inputs=[
                meta.TensorMetadata(name=s.name, datatype=s.datatype, shape=s.shape)
                for s in input_specs(handle)
            ],
            outputs=[
                meta.TensorMetadata(
                    name=OUTPUT, datatype="FP32", shape=[-1, info.chunk_length, info.action_dim]
                )
            ],
            properties=self.properties(handle),
        )

    def properties(self, handle: ModelHandle) -> dict[str, str]:
        """What a client may send and what the model is: the request parameters, the batch
        bound, then PolicyInfo's fields and metadata."""
        info = handle.info
        steps = f"{info.min_denoising_steps} to {info.max_denoising_steps}"
        out = {
            "parameter.denoising_steps": f"int64_param: {steps} (default {info.default_denoising_steps})",
            "parameter.deadline_ms": "double_param > 0: a latency budget instead of denoising_steps",
            "parameter.seed": "int64_param >= 0: row i draws its noise from seed + i; unset: fresh noise",
            "parameter.instruction": "string_param: the task instruction (language-conditioned models)",
            "parameter.timeout": "int64_param: microseconds, the request's deadline",
            "max_batch_rows": str(self.max_rows),
            "obs_history": str(info.obs_history),
            "control_rate_hz": f"{info.control_rate_hz:g}",
            "action_low": f"{info.action_low:g}",
            "action_high": f"{info.action_high:g}",
            "components": json.dumps(dict(info.components)),
        }  # fmt: skip
        encodable = [s.name for s in input_specs(handle) if s.image]
        if encodable:
            out["encoded_inputs"] = (
                f"{', '.join(encodable)}: also {ENCODED}, one JPEG or PNG file per frame"
            )
        out.update(info.metadata)
        return out

    # ------------------------------------------------------------------ inference

    def model_infer(
        self, request: oip.ModelInferRequest, context: grpc.ServicerContext
    ) -> oip.ModelInferResponse:
        handle = self.model(request.model_name, request.model_version)
        check_outputs(request)
        inputs, rows = decode_inputs(request, handle, self.max_rows, self.max_elements)
        opts = options(request.parameters, rows)
        caller = Caller.of(context)
        if opts.timeout_s is not None:
            limit = time.monotonic() + opts.timeout_s
            caller = Caller(min(limit, caller.deadline or limit), caller.alive)
        answers = self.rows(handle.name, inputs, rows, caller, opts)
        actions = np.stack([a.actions for a in answers]).astype("<f4", copy=False)  # (B, H, D)
        parameters = {
            "denoising_steps": oip.InferParameter(int64_param=answers[0].denoising_steps),
            "inference_ms": oip.InferParameter(double_param=max(a.inference_ms for a in answers)),
        }
        steps = [a.denoising_steps for a in answers]
        if len(set(steps)) > 1:  # a budget is planned per row, each at the load it met
            per_row = ",".join(map(str, steps))
            parameters["denoising_steps_per_row"] = oip.InferParameter(string_param=per_row)
        return oip.ModelInferResponse(
            model_name=handle.name,
            model_version=handle.info.version,
            id=request.id,
            parameters=parameters,
            outputs=[oip.ModelInferResponse.InferOutputTensor(name=OUTPUT, datatype="FP32", shape=actions.shape)],
            raw_output_contents=[actions.tobytes()],
        )  # fmt: skip

    def rows(
        self,
        model: str,
        inputs: Mapping[str, np.ndarray],
        rows: int,
        caller: Caller,
        opts: Options,
    ) -> list[Answer]:
        """Row i through :meth:`InferenceCore.infer` (seed + i); rows 1.. in the pool, so
        the rows of one request queue together and batch. The first refused row (in row
        order) refuses the request, its message prefixed with the row when B > 1."""

        def row(i: int) -> Answer:
            seed = None if opts.seed is None else opts.seed + i
            observations = {name: array[i] for name, array in inputs.items()}
            return self.core.infer(model, observations, caller, opts.steps, seed, opts.instruction)

        if rows == 1:
            return [row(0)]
        later = [self.pool.submit(row, i) for i in range(1, rows)]
        outcomes: list[Answer | RequestError] = []
        internal = functools.partial(self.core.internal, "ModelInfer")
        for i, step in enumerate(_results(row, later, internal)):
            if isinstance(step, RequestError):
                step = RequestError(step.code, f"row {i} of {rows}: {step.message}")
            outcomes.append(step)
        refused = next((o for o in outcomes if isinstance(o, RequestError)), None)
        if refused is not None:
            raise refused
        return [o for o in outcomes if isinstance(o, Answer)]


SHUT_DOWN = "the server is shutting down: this row was not run"


def _outcome(
    get: Callable[[], Answer], internal: Callable[[Exception], RequestError]
) -> Answer | RequestError:
    """``get()``'s answer or its refusal; a row the pool cancelled (at shutdown) is
    UNAVAILABLE, any other error INTERNAL (``internal``), so one row's fate never stops the
    others from being waited for."""
    try:
        return get()
    except RequestError as err:
        return err
    except futures.CancelledError:
        return RequestError(grpc.StatusCode.UNAVAILABLE, SHUT_DOWN)
    except Exception as err:
        return internal(err)


def _results(
    first: Callable[[int], Answer],
    later: Sequence[futures.Future[Answer]],
    internal: Callable[[Exception], RequestError],
) -> Iterator[Answer | RequestError]:
    """Row 0 (run here, now), then each pooled row's outcome; every row is waited for, so
    none outlives the call, whatever any of them raised."""
    yield _outcome(lambda: first(0), internal)
    for future in later:
        yield _outcome(future.result, internal)
