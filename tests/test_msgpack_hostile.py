"""xil.msgpack_arrays against hostile messages: a dtype string is looked up in an exact
allowlist before numpy sees it (numpy evaluates comma and tuple strings), and a message may
declare only as many items, entries, containers and bytes as its limits allow, checked by
msgpack before it builds them. Every refusal is a TensorError naming the dtype or the limit."""

from __future__ import annotations

import io
from typing import Any

import msgpack
import numpy as np
import pytest

from xil import msgpack_arrays as m
from xil.tensors import DTYPES, TensorError, TensorTooLarge


def _tagged(dtype: Any, shape: list[int], data: bytes) -> bytes:
    return msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}}
    )


# --- dtype strings ------------------------------------------------------------------------

# numpy parses each of these as a structured or sub-array dtype (or fails inside its
# literal_eval with a SyntaxError); the last costs seconds and hundreds of MiB in numpy.
HOSTILE_DTYPES = {
    "syntax error": "f4,(",
    "two fields": "f4,f4",
    "sub-array": "(2,)f4",
    "nested tuple": "(" + "1," * 1000 + ")f4",
    "field list": "[('a', '<f4')]",
    "a name with a byte order": "<float32",
    "bytes": b"f4,(",
}


@pytest.mark.parametrize("dtype", HOSTILE_DTYPES.values(), ids=HOSTILE_DTYPES.keys())
def test_hostile_dtype_strings_never_reach_numpy(
    dtype: str | bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[Any] = []
    real = np.dtype

    def spy(*args: Any, **kwargs: Any) -> Any:
        seen.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(np, "dtype", spy)
    with pytest.raises(TensorError, match=r"dtype .* is not supported; supported: float16, "):
        m.unpackb(_tagged(dtype, [1], b"\0" * 4))
    monkeypatch.undo()
    assert seen == [], "numpy parsed the client's dtype string"


def test_a_long_dtype_string_is_refused_with_a_short_message() -> None:
    with pytest.raises(TensorError) as refused:
        m.unpackb(_tagged("f4" * 100_000, [1], b"\0" * 4))
    text = str(refused.value)
    assert len(text) < 400, text[:400]
    assert "200000 characters" in text and "supported: float16, float32" in text


# Spellings clients write (openpi_client writes ``dtype.str``: '<f4', '|u1', '|b1'), in
# every byte order: all decode to the array in native order.
SPELLINGS = [
    ("<f4", np.float32), (">f4", np.float32), ("=f4", np.float32), ("f4", np.float32),
    ("float32", np.float32), ("f", np.float32), ("<f8", np.float64), ("float64", np.float64),
    ("<f2", np.float16), ("|u1", np.uint8), ("uint8", np.uint8), ("B", np.uint8),
    ("|i1", np.int8), ("<i4", np.int32), (">i8", np.int64), ("int64", np.int64),
    ("|b1", np.bool_), ("?", np.bool_), ("bool", np.bool_), (b"<f4", np.float32),
]  # fmt: skip


@pytest.mark.parametrize(("text", "kind"), SPELLINGS, ids=[str(s) for s, _ in SPELLINGS])
def test_every_byte_order_of_the_wire_dtypes_is_accepted(text: str | bytes, kind: type) -> None:
    expected = np.arange(3).astype(kind)
    wire = expected.astype(np.dtype(kind).newbyteorder(">" if ">" in str(text) else "<"))
    out = m.unpackb(_tagged(text, [3], wire.tobytes()))["x"]
    assert out.dtype == np.dtype(kind) and out.dtype.isnative
    np.testing.assert_array_equal(out, expected)


def test_the_allowlist_spells_exactly_the_wire_dtypes() -> None:
    assert {dtype.name for dtype in m.DTYPE_SPELLINGS.values()} == set(DTYPES)
    for text, dtype in m.DTYPE_SPELLINGS.items():
        assert np.dtype(text) == dtype, text  # each spelling means what numpy says it means


def test_scalars_use_the_same_allowlist() -> None:
    with pytest.raises(TensorError, match="scalar: dtype 'f4,f4' is not supported"):
        m.unpackb(msgpack.packb({b"__npgeneric__": True, b"data": 1.0, b"dtype": "f4,f4"}))
    out = m.unpackb(msgpack.packb({b"__npgeneric__": True, b"data": 2, b"dtype": "<i8"}))
    assert out == 2 and out.dtype == np.int64


# --- object counts ------------------------------------------------------------------------


def test_a_million_empty_maps_are_refused_before_they_are_built() -> None:
    # 1 MiB of msgpack: the array's header declares 2**20 items.
    with pytest.raises(TensorTooLarge, match="max_array_len"):
        m.unpackb(msgpack.packb([{}] * (1 << 20)))


def test_nested_containers_are_counted() -> None:
    # 1024 arrays of 1024 empty maps (1 MiB): each container is within the per-container
    # limits, together they are a million maps.
    nested = [[{}] * 1024] * 1024
    with pytest.raises(TensorTooLarge, match="max_containers"):
        m.unpackb(msgpack.packb(nested))
    small = [[{}] * 60] * 60
    with pytest.raises(TensorTooLarge, match="max_containers"):
        m.unpackb(msgpack.packb(small), limits=m.Limits(max_array_len=64, max_containers=1000))


def _door() -> m.Limits:
    """The limits of a door whose model takes 10 observation keys, 1 MiB a message."""
    return m.Limits.for_message(max_keys=10, max_bytes=1 << 20)


OVER_THE_DOOR_LIMITS = {
    "map": ({f"k{i}": 0 for i in range(200)}, "max_map_len"),
    "array": ({"prompt": list(range(1000))}, "max_array_len"),
    "str": ({"prompt": "x" * (2 << 20)}, "max_str_len"),
    "bin": ({"prompt": b"x" * (2 << 20)}, "max_bin_len"),
    "ext": ({"prompt": msgpack.ExtType(1, b"abc")}, "max_ext_len"),
    "containers": ({f"k{i}": [[], [], []] for i in range(20)}, "max_containers"),
}


@pytest.mark.parametrize(
    ("message", "limit"), OVER_THE_DOOR_LIMITS.values(), ids=OVER_THE_DOOR_LIMITS.keys()
)
def test_each_limit_is_refused_by_name(message: Any, limit: str) -> None:
    with pytest.raises(TensorTooLarge, match=limit):
        m.unpackb(msgpack.packb(message, use_bin_type=True), limits=_door())


def test_a_door_message_within_its_limits_decodes() -> None:
    # Ten observations of rank 8, the option keys and a few unknown keys (the door, not the
    # decoder, names those).
    message = {f"obs{i}": np.zeros((1,) * 8, np.float32) for i in range(10)}
    message |= {"prompt": "pick up the cube", "seed": 3, "denoising_steps": 4, "reset": False}
    message |= {f"unknown{i}": np.int64(i) for i in range(4)}
    out = m.unpackb(m.packb(message), limits=_door())
    assert out.keys() == message.keys() and out["obs9"].shape == (1,) * 8


def test_limits_are_sized_from_the_door_figures() -> None:
    limits = m.Limits.for_message(max_keys=7, max_bytes=4 << 20)
    assert limits.max_str_len == limits.max_bin_len == 4 << 20
    assert limits.max_map_len >= 7 and limits.max_array_len >= 8  # a shape of rank MAX_RANK
    with pytest.raises(ValueError, match="max_keys"):
        m.Limits.for_message(max_keys=0, max_bytes=1 << 20)


def test_the_default_limits_keep_existing_callers_working() -> None:
    # What the openpi door's metadata holds: lists, maps and long strings.
    message = {"observations": [{"name": f"k{i}", "shape": [3]} for i in range(100)]}
    message |= {"action_low": [-1.0] * 64, "metadata": {"provenance": "x" * 100_000}}
    assert m.unpackb(m.packb(message)) == message


def test_the_stream_reader_applies_its_limits_to_every_message() -> None:
    data = m.packb({"i": 0}) + msgpack.packb([[{}] * 60] * 60) + m.packb({"i": 2})
    limits = m.Limits(max_array_len=64, max_containers=100)
    seen = []
    with pytest.raises(TensorTooLarge, match="max_containers"):
        for message in m.unpack_stream(io.BytesIO(data), limits=limits):
            seen.append(message)
    assert seen == [{"i": 0}]
    # The count starts again with each message: many small messages are fine.
    many = b"".join(msgpack.packb([{}] * 50) for _ in range(10))
    assert len(list(m.unpack_stream(io.BytesIO(many), limits=limits))) == 10
