"""numpy arrays in msgpack, in the layout openpi's ``openpi_client.msgpack_numpy`` uses.

An array is the map ``{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4", b"shape": [..]}``
and a numpy scalar ``{b"__npgeneric__": True, b"data": value, b"dtype": "<f4"}``. An encoded
camera frame (:mod:`xil.images`) is a map of the same layout under its own tag, ``{b"__image__":
True, b"encoding": "jpeg", b"data": <the file's bytes>, b"dtype": "|u1", b"shape": [H, W, C]}``
(dtype and shape: the decoded image's); it unpacks to an :class:`xil.images.EncodedImage`,
not decoded, so a receiver checks and decodes only the frames it wants, naming them
(``EncodedImage.decode``). openpi's own unpacker leaves such a map as it is (it builds arrays from
``__ndarray__`` maps only). The same
layout serves the openpi websocket door (so ``openpi-client`` talks to ``xil serve``
unchanged) and the episode recordings (``xil eval --record``), so one module encodes both.

Decoding is strict: only the dtypes the gRPC wire carries (``xil.tensors.DTYPES``, spelled as
numpy names or type codes in any byte order: :data:`DTYPE_SPELLINGS`), a rank of at most
``tensors.MAX_RANK``, byte counts that match the shape, and an element limit. Anything else
raises :class:`xil.tensors.TensorError` naming the problem. There is no pickle or object-dtype
fallback: msgpack itself only builds plain values.

A client's dtype string is looked up in that exact list and never given to numpy:
``np.dtype`` evaluates comma and tuple strings (structured dtypes, through
``ast.literal_eval``): one 1 MiB string such as ``"(1,1,1,...)f4"`` takes numpy over a second
of CPU and hundreds of MiB, and ``"f4,("`` raises a SyntaxError. And what a message may declare is
bounded before it is built (:class:`Limits`): items per array, entries per map, bytes per
string or binary, and maps and arrays in all (1 MiB of empty maps is a million dicts and as
many hook calls otherwise). A limit exceeded raises :class:`xil.tensors.TensorTooLarge`
naming it.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, BinaryIO

import msgpack
import numpy as np

from xil import images
from xil.tensors import DTYPES, MAX_RANK, TensorError, TensorTooLarge, check_shape, from_bytes

ARRAY = b"__ndarray__"
SCALAR = b"__npgeneric__"
MAX_ELEMENTS = 1 << 26  # default per array: 64 Mi elements (a 256 MiB float32 tensor)
MAX_ECHO = 32  # characters of a refused dtype string quoted back


def _spellings() -> dict[str, np.dtype]:
    """Every spelling of a wire dtype: its numpy name (``float32``), type code (``f``) and
    kind and size (``f4``), each also with a byte order (``<f4``, ``>f4``, ``=f4``, ``|f4``),
    as numpy reads them. Built from these fixed strings only, once."""
    out = {}
    for name, wire in DTYPES.items():
        for base in (name, wire.char, wire.str[1:]):
            for order in ("", "<", ">", "=", "|"):
                try:
                    dtype = np.dtype(order + base)
                except TypeError:  # numpy takes no byte order before a name ("<float32")
                    continue
                if dtype.name == name:
                    out[order + base] = dtype
    return out


DTYPE_SPELLINGS: dict[str, np.dtype] = _spellings()
_LONGEST_SPELLING = max(map(len, DTYPE_SPELLINGS))
MAX_LIST_LEN = 64  # items of a list in a door's message: a shape, with room to name its rank
KEY_SLACK = 16  # map entries past a door's keys: a few unknown keys reach its own check


@dataclass(frozen=True)
class Limits:
    """What one message may declare. msgpack checks the first five at each container's or
    string's header, before it builds anything (the names are msgpack's own arguments);
    ``max_containers`` counts the maps and arrays of the message, at every level, as they
    are built. The defaults bound any message without being in anyone's way; a door sizes
    them from what its requests can hold (:meth:`for_message`)."""

    max_array_len: int = 1 << 16  # items of one array
    max_map_len: int = 1 << 12  # entries of one map
    max_str_len: int = MAX_ELEMENTS * 8  # bytes of one string
    max_bin_len: int = MAX_ELEMENTS * 8  # bytes of one binary: the largest tensor's data
    max_ext_len: int = 0  # nothing here is an extension type
    max_containers: int = 1 << 14  # maps and arrays in all

    @classmethod
    def for_message(cls, max_keys: int, max_bytes: int) -> Limits:
        """The limits of one request: a map of at most ``max_keys`` keys (the observation
        keys and option keys a request may hold), each value an array or scalar in openpi's
        layout (a map, and a shape list of at most ``MAX_RANK`` items) or an option value, in
        a message of at most ``max_bytes``."""
        if max_keys < 1 or max_bytes < 1:
            raise ValueError(
                f"Limits.for_message(max_keys={max_keys}, max_bytes={max_bytes}): both must be "
                "at least 1"
            )
        map_len = max(max_keys, 5) + KEY_SLACK  # 5: the entries of a tagged map (an image's)
        return cls(
            max_array_len=max(MAX_LIST_LEN, MAX_RANK),
            max_map_len=map_len,
            max_str_len=max_bytes,
            max_bin_len=max_bytes,
            max_ext_len=0,
            # Every value a tagged array (its map and its shape list), and the message's map.
            max_containers=2 * map_len + 1,
        )

    def msgpack_arguments(self) -> dict[str, int]:
        """The arguments of ``msgpack.unpackb`` / ``msgpack.Unpacker`` that these are."""
        return {
            "max_array_len": self.max_array_len,
            "max_map_len": self.max_map_len,
            "max_str_len": self.max_str_len,
            "max_bin_len": self.max_bin_len,
            "max_ext_len": self.max_ext_len,
        }


DEFAULT_LIMITS = Limits()
# msgpack's refusal of a declared length: "1048576 exceeds max_array_len(65536)".
_EXCEEDS = re.compile(r"(\d+) exceeds (max_(array|map|str|bin|ext)_len)\((\d+)\)")
_WHAT = {
    "array": ("an array", "items"),
    "map": ("a map", "entries"),
    "str": ("a string", "bytes"),
    "bin": ("a binary", "bytes"),
    "ext": ("an extension value", "bytes"),
}


def _pack(obj: Any) -> Any:
    """msgpack's ``default`` hook: arrays, numpy scalars and encoded frames as tagged maps."""
    if isinstance(obj, images.EncodedImage):
        return {
            images.IMAGE: True,
            b"encoding": obj.encoding,
            b"data": obj.data,
            b"dtype": np.dtype(obj.dtype).str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.name not in DTYPES:
            raise TensorError(f"dtype {obj.dtype} cannot be packed; supported: {', '.join(DTYPES)}")
        if isinstance(obj, np.generic):
            return {SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
        array = np.asarray(obj, order="C")  # (ascontiguousarray makes 0-d arrays 1-d)
        return {
            ARRAY: True,
            b"data": array.tobytes(),
            b"dtype": array.dtype.str,
            b"shape": list(array.shape),
        }
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _echo(value: Any) -> str:
    """A refused dtype as quoted back: short, whatever was sent."""
    if value is None:
        return "(missing)"
    if not isinstance(value, str | bytes):
        return f"of type {type(value).__name__}"
    if len(value) <= MAX_ECHO:
        return repr(value)
    unit = "characters" if isinstance(value, str) else "bytes"
    return f"{value[:MAX_ECHO]!r}... ({len(value)} {unit})"


def _dtype(value: Any, where: str) -> np.dtype:
    """The dtype a tagged map names, looked up exactly: numpy never parses the text."""
    dtype = None
    if isinstance(value, str | bytes) and len(value) <= _LONGEST_SPELLING:
        text = value.decode("latin-1") if isinstance(value, bytes) else value
        dtype = DTYPE_SPELLINGS.get(text)
    if dtype is None:
        raise TensorError(
            f"{where}: dtype {_echo(value)} is not supported; supported: {', '.join(DTYPES)} "
            "(numpy names or type codes in any byte order, e.g. '<f4', '|u1', 'float32')"
        )
    return dtype


def _shape(value: Any, where: str, max_elements: int) -> tuple[int, ...]:
    if not isinstance(value, list | tuple) or not all(
        isinstance(d, int) and not isinstance(d, bool) for d in value
    ):
        raise TensorError(f"{where}: shape {value!r} is not a list of integers")
    shape = tuple(value)
    check_shape(shape, where, max_elements)
    return shape


def _array(obj: dict[Any, Any], max_elements: int) -> np.ndarray:
    where = "array"
    dtype = _dtype(obj.get(b"dtype"), where)
    shape = _shape(obj.get(b"shape"), where, max_elements)
    data = obj.get(b"data")
    if not isinstance(data, bytes):
        raise TensorError(f"{where}: data is {type(data).__name__}, expected bytes")
    # Native byte order: the caller gets what it would have built itself.
    return from_bytes(data, dtype, shape, where).astype(dtype.newbyteorder("="), copy=False)


def _image(obj: dict[Any, Any], max_elements: int) -> images.EncodedImage:
    where = "image"
    encoding = obj.get(b"encoding")
    if not isinstance(encoding, str):
        raise TensorError(
            f"{where}: encoding is {type(encoding).__name__}, expected a string "
            f"({', '.join(images.ENCODINGS)})"
        )
    dtype = _dtype(obj.get(b"dtype"), where)
    shape = _shape(obj.get(b"shape"), where, max_elements)
    data = obj.get(b"data")
    if not isinstance(data, bytes):
        raise TensorError(f"{where}: data is {type(data).__name__}, expected bytes")
    return images.EncodedImage(encoding, shape, data, dtype.name)


def _scalar(obj: dict[Any, Any]) -> np.generic:
    dtype = _dtype(obj.get(b"dtype"), "scalar")
    data = obj.get(b"data")
    if not isinstance(data, bool | int | float):
        raise TensorError(f"scalar: data is {type(data).__name__}, expected a number")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError) as err:
        raise TensorError(f"scalar: {data!r} is not a {dtype.name} ({err})") from None


class _Decoder:
    """msgpack's hooks: tagged maps become arrays, and the maps and arrays of the message
    being decoded are counted (``containers``: reset it before each message)."""

    def __init__(self, max_elements: int, max_containers: int) -> None:
        self.max_elements = max_elements
        self.max_containers = max_containers
        self.containers = 0

    def _count(self) -> None:
        self.containers += 1
        if self.containers > self.max_containers:
            raise TensorTooLarge(
                f"the message holds more than {self.max_containers} maps and arrays, beyond "
                f"the limit max_containers={self.max_containers}"
            )

    def map(self, obj: dict[Any, Any]) -> Any:
        self._count()
        if obj.get(ARRAY) is True:
            return _array(obj, self.max_elements)
        if obj.get(images.IMAGE) is True:
            return _image(obj, self.max_elements)
        if obj.get(SCALAR) is True:
            return _scalar(obj)
        return obj

    def list(self, obj: list[Any]) -> list[Any]:
        self._count()
        return obj

    def unpacker_arguments(self, limits: Limits) -> dict[str, Any]:
        return {
            "object_hook": self.map,
            "list_hook": self.list,
            "raw": False,
            "strict_map_key": False,
            **limits.msgpack_arguments(),
        }


def _error(err: Exception) -> TensorError:
    """msgpack's (or a value's) error as a TensorError; a declared length beyond its limit is
    a TensorTooLarge naming the limit."""
    exceeds = _EXCEEDS.search(str(err)) if isinstance(err, ValueError) else None
    if exceeds is not None:
        count, name, kind, limit = exceeds.groups()
        what, unit = _WHAT[kind]
        return TensorTooLarge(
            f"the message holds {what} of {count} {unit}, beyond the limit {name}={limit}"
        )
    if isinstance(err, msgpack.exceptions.StackError):
        return TensorError("not a valid msgpack message: containers nested too deep for msgpack")
    return TensorError(f"not a valid msgpack message: {type(err).__name__}: {err}")


def packb(obj: Any) -> bytes:
    """One msgpack message; arrays and numpy scalars tagged as openpi tags them."""
    return bytes(msgpack.packb(obj, default=_pack, use_bin_type=True))


def unpackb(
    data: bytes, max_elements: int = MAX_ELEMENTS, *, limits: Limits = DEFAULT_LIMITS
) -> Any:
    """Decode one message; a malformed message or tagged array raises TensorError, one that
    declares more than ``limits`` or an array of more than ``max_elements`` elements
    TensorTooLarge (a TensorError too)."""
    decoder = _Decoder(max_elements, limits.max_containers)
    try:
        return msgpack.unpackb(data, **decoder.unpacker_arguments(limits))
    except TensorError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise _error(err) from None


def unpack_stream(
    stream: BinaryIO, max_elements: int = MAX_ELEMENTS, *, limits: Limits = DEFAULT_LIMITS
) -> Iterator[Any]:
    """The messages of a file of concatenated messages, in order, each within ``limits``. A
    truncated last message raises TensorError (msgpack cannot tell it from the end of the
    file otherwise)."""
    start = stream.tell()
    decoder = _Decoder(max_elements, limits.max_containers)
    unpacker = msgpack.Unpacker(stream, **decoder.unpacker_arguments(limits))
    end = start  # where the last whole message ended
    try:
        for message in unpacker:
            end = start + unpacker.tell()
            yield message
            decoder.containers = 0  # the next message's count
    except TensorError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise _error(err) from None
    # The unpacker has read to the end of the file: bytes past the last whole message are a
    # message cut short (msgpack's own iterator just stops there).
    if stream.tell() != end:
        raise TensorError(f"the stream ends inside a message (truncated at byte {end})")
