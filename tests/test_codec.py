from __future__ import annotations

import numpy as np
import pytest

from xil import tensors
from xil.v1 import policy_pb2 as pb


@pytest.mark.parametrize(
    "array",
    [
        np.float32(3.5),  # 0-d
        np.arange(12, dtype=np.float64).reshape(3, 4),
        np.zeros((2, 0, 3), dtype=np.float32),  # empty
        np.arange(6, dtype=np.uint8).reshape(1, 2, 3),
        np.array([True, False]),
        np.arange(4, dtype=np.int64)[::2],  # non-contiguous
    ],
)
def test_round_trip(array: np.ndarray) -> None:
    msg = pb.Tensor.FromString(tensors.encode(array).SerializeToString())
    out = tensors.decode(msg)
    assert out.dtype == np.asarray(array).dtype
    assert out.shape == np.asarray(array).shape
    np.testing.assert_array_equal(out, array)
    assert not out.flags.writeable  # a zero-copy view of the message bytes


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (pb.Tensor(dtype="complex64", shape=[1], data=b"\0" * 8), "unknown dtype"),
        (pb.Tensor(dtype="float32", shape=[2], data=b"\0" * 7), "7 data bytes"),
        (pb.Tensor(dtype="float32", shape=[-1], data=b""), "negative"),
        (pb.Tensor(dtype="float32", shape=[1] * 9, data=b"\0" * 4), "rank 9"),
        (pb.Tensor(dtype="uint8", shape=[1 << 20, 1 << 20], data=b""), "exceed the limit"),
    ],
)
def test_malformed_tensors_raise_typed_errors(msg: pb.Tensor, match: str) -> None:
    with pytest.raises(tensors.TensorError, match=match):
        tensors.decode(msg, "x")


def test_unsupported_dtype_is_refused_on_encode() -> None:
    with pytest.raises(tensors.TensorError, match="cannot be sent"):
        tensors.encode(np.zeros(2, dtype=np.complex64))
