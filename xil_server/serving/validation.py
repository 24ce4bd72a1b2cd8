"""Turn wire observations into the arrays the engine expects, or a precise refusal.

Every refusal is a :class:`RequestError` with a gRPC status code and a message that names the
key, what was expected and what arrived. Nothing here can raise anything else on bad input.
"""

from __future__ import annotations

from collections.abc import Mapping

import grpc
import numpy as np

from xil import tensors
from xil.v1 import policy_pb2 as pb
from xil_server.config import ObservationSpec, PolicySpec


class RequestError(Exception):
    def __init__(self, code: grpc.StatusCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def invalid(message: str) -> RequestError:
    return RequestError(grpc.StatusCode.INVALID_ARGUMENT, message)


def _describe(spec: ObservationSpec, lead: tuple[int, ...] = ()) -> str:
    return f"{spec.dtype} {list(lead + spec.shape)}"


def _check_keys(received: Mapping[str, pb.Tensor], spec: PolicySpec) -> None:
    expected = [o.name for o in spec.observations]
    missing = [k for k in expected if k not in received]
    extra = sorted(k for k in received if k not in expected)
    if missing:
        o = spec.observation(missing[0])
        raise invalid(
            f"observation {missing[0]!r} is missing (expected {_describe(o)}); "
            f"the policy needs: {', '.join(expected)}"
        )
    if extra:
        raise invalid(
            f"unknown observation key(s) {', '.join(map(repr, extra))}; "
            f"the policy takes exactly: {', '.join(expected)}"
        )


def _decode(name: str, msg: pb.Tensor, spec: ObservationSpec, max_elements: int) -> np.ndarray:
    try:
        array = tensors.decode(msg, f"observation {name!r}", max_elements)
    except tensors.TensorTooLarge as err:
        raise RequestError(grpc.StatusCode.RESOURCE_EXHAUSTED, str(err)) from None
    except tensors.TensorError as err:
        raise invalid(str(err)) from None
    if array.dtype != np.dtype(spec.dtype):
        raise invalid(
            f"observation {name!r} has dtype {array.dtype.name}, expected {spec.dtype} "
            f"(shape {list(spec.shape)} per frame)"
        )
    if np.issubdtype(array.dtype, np.floating) and not np.isfinite(array).all():
        raise invalid(f"observation {name!r} contains NaN or infinite values")
    return array


def decode_window(
    received: Mapping[str, pb.Tensor], spec: PolicySpec, history: int, max_elements: int
) -> dict[str, np.ndarray]:
    """Predict: each tensor is (history, *frame) or, with history 1, *frame -> (1, T, *frame)."""
    _check_keys(received, spec)
    out = {}
    for o in spec.observations:
        array = _decode(o.name, received[o.name], o, max_elements)
        if history == 1 and array.shape == o.shape:
            array = array[None]
        if array.shape != (history, *o.shape):
            alt = f" or {list(o.shape)}" if history == 1 else ""
            raise invalid(
                f"observation {o.name!r} has shape {list(array.shape)}, expected "
                f"{list((history, *o.shape))} (obs_history x frame){alt}, dtype {o.dtype}"
            )
        out[o.name] = array[None]
    return out


def decode_frame(
    received: Mapping[str, pb.Tensor], spec: PolicySpec, max_elements: int
) -> dict[str, np.ndarray]:
    """StreamActions: each tensor is exactly one frame, *frame."""
    _check_keys(received, spec)
    out = {}
    for o in spec.observations:
        array = _decode(o.name, received[o.name], o, max_elements)
        if array.shape != o.shape:
            raise invalid(
                f"observation {o.name!r} has shape {list(array.shape)}, expected one frame "
                f"{list(o.shape)} ({o.dtype})"
            )
        out[o.name] = array
    return out
