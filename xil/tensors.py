"""numpy <-> ``xil.v1.Tensor``: raw little-endian bytes + dtype + shape, or an encoded image.

Decoding is strict and typed: anything that is not a well-formed tensor raises
:class:`TensorError` with a message naming the tensor and the problem, never a bare
numpy/protobuf exception. The decoded array is a zero-copy, read-only view of the bytes; a
tensor with an ``encoding`` (JPEG, PNG) is decoded by :mod:`xil.images`, which checks the
file's header against the declared shape first.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from xil.v1 import policy_pb2 as pb

if TYPE_CHECKING:
    from xil.images import EncodedImage

# The dtypes the wire carries, by their numpy names.
DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("float16", "float32", "float64", "uint8", "int8", "int32", "int64", "bool")
}
# The same dtypes by their numpy dtype, for arrays already in the wire's byte order: a dict
# lookup instead of ``dtype.name`` (which formats a string on every call).
_WIRE_NAMES: dict[np.dtype, str] = {dtype: name for name, dtype in DTYPES.items()}
MAX_RANK = 8


class TensorError(ValueError):
    """A tensor message that cannot be decoded, or does not match what was expected."""


class TensorTooLarge(TensorError):
    """A tensor with more elements than the receiver accepts."""


def encode(array: np.ndarray | float | int) -> pb.Tensor:
    """Encode an array (0-d scalars included) without per-element work."""
    return fill(pb.Tensor(), array)


def fill(msg: pb.Tensor, array: np.ndarray | float | int) -> pb.Tensor:
    """Write ``array`` into ``msg`` (an empty Tensor, e.g. a request's map entry
    ``request.observations[key]``), so no intermediate message is built and copied in."""
    arr = np.asarray(array)
    name = _WIRE_NAMES.get(arr.dtype)
    if name is None:  # another byte order (or a dtype the wire does not carry)
        name = arr.dtype.name
        if name not in DTYPES:
            raise TensorError(f"dtype {name} cannot be sent; supported: {', '.join(DTYPES)}")
        arr = arr.astype(DTYPES[name])
    msg.dtype = name
    msg.shape.extend(arr.shape)
    msg.data = arr.tobytes()  # C order, whatever the array's layout
    return msg


def fill_image(msg: pb.Tensor, image: EncodedImage) -> pb.Tensor:
    """Write an encoded frame (``xil.images``) into ``msg``: its file bytes, the encoding and
    the decoded image's dtype and shape."""
    msg.dtype = image.dtype
    msg.shape.extend(image.shape)
    msg.data = image.data
    msg.encoding = image.encoding
    return msg


def check_shape(shape: tuple[int, ...], name: str, max_elements: int) -> int:
    """The element count of ``shape``, or a TensorError naming what is wrong with it
    (rank, a negative dimension, too many elements: TensorTooLarge)."""
    if len(shape) > MAX_RANK:
        raise TensorError(f"{name}: rank {len(shape)} exceeds the maximum of {MAX_RANK}")
    if shape and min(shape) < 0:
        raise TensorError(f"{name}: negative dimension in shape {list(shape)}")
    count = math.prod(shape)
    if count > max_elements:
        raise TensorTooLarge(f"{name}: {count} elements exceed the limit of {max_elements}")
    # Each dimension on its own too: a zero elsewhere makes the product small, but numpy
    # cannot even describe a shape like [0, 2**62, 2**62].
    if shape and max(shape) > max_elements:
        raise TensorError(
            f"{name}: shape {list(shape)} has a dimension beyond the limit of {max_elements} "
            "(no tensor of that shape can be represented)"
        )
    return count


def from_bytes(data: bytes, dtype: np.dtype, shape: tuple[int, ...], name: str) -> np.ndarray:
    """A read-only array over ``data``, whose length must match ``shape`` x ``dtype``."""
    expected = math.prod(shape) * dtype.itemsize  # exact (np.prod would wrap around int64)
    if len(data) != expected:
        raise TensorError(
            f"{name}: {len(data)} data bytes do not match shape {list(shape)} of "
            f"{dtype.name} ({expected} bytes expected)"
        )
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except ValueError as err:  # a shape numpy cannot represent, whatever its byte count
        raise TensorError(f"{name}: shape {list(shape)} cannot be represented ({err})") from None


def decode(msg: pb.Tensor, name: str = "tensor", max_elements: int = 1 << 26) -> np.ndarray:
    """Decode ``msg`` into a read-only array; ``name`` is used in error messages."""
    dtype = DTYPES.get(msg.dtype)
    if dtype is None:
        raise TensorError(f"{name}: unknown dtype {msg.dtype!r}; supported: {', '.join(DTYPES)}")
    shape = tuple(msg.shape)  # a repeated int64 field: Python ints
    if msg.encoding:
        from xil import images  # (which imports this module)

        image = images.EncodedImage(msg.encoding, shape, msg.data, msg.dtype)
        return image.decode(name, max_elements)
    check_shape(shape, name, max_elements)
    # msg.data read once: each read of a bytes field can copy the whole payload
    return from_bytes(msg.data, dtype, shape, name)


def received(msg: pb.Tensor, name: str = "tensor") -> np.ndarray | EncodedImage:
    """What ``msg`` carries as sent: the array of raw bytes, or the encoded frame itself
    (checked against its header, not decoded), e.g. to record or resend the same bytes."""
    if msg.encoding:
        from xil import images

        return images.check(msg.encoding, msg.dtype, tuple(msg.shape), msg.data, name)
    return decode(msg, name)


def encode_map(arrays: dict[str, np.ndarray]) -> dict[str, pb.Tensor]:
    return {key: encode(value) for key, value in arrays.items()}
