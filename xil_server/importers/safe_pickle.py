"""An allowlisting unpickler: reads the reference X-IL code's pickles (its action scaler,
its task embeddings) without running any of their code.

A pickle is a program: every global it names is looked up with ``find_class`` and may then be
called with arguments the file chose. This unpickler answers ``find_class`` from a fixed table
only: numpy's array and dtype reconstructors (object and structured dtypes refused), torch's
tensor reconstructor (its storage read back by ``torch.load(weights_only=True)``, torch's own
allowlist), plain containers, and the reference classes named in :data:`RECORDS`, which are
mapped to :class:`Record` (a data-only stand-in: the reference class is never imported, its
``__init__`` never runs). Any other global is refused with :class:`UnsafePickleError`, naming
it, before anything is called.

torch is imported only when a pickle contains a tensor, so this module imports no torch.
"""

from __future__ import annotations

import io
import pickle
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names something this unpickler does not build."""


class Record:
    """The fields of a pickled reference object, as plain data: ``fields`` is its ``__dict__``.

    The reference class is named by ``module`` and ``name``; nothing of it is imported."""

    module = ""
    name = ""

    def __init__(self) -> None:
        self.fields: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (dict, slots)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise UnsafePickleError(
                f"{self.module}.{self.name}: expected a dict of fields, got {type(state).__name__}"
            )
        self.fields = dict(state)

    def __repr__(self) -> str:
        return f"Record({self.module}.{self.name}: {sorted(self.fields)})"


def _record_class(module: str, name: str) -> type[Record]:
    return type(f"Record_{name}", (Record,), {"module": module, "name": name})


# The reference classes whose pickles are read, as records (agents/utils/scaler.py).
RECORDS: dict[tuple[str, str], type[Record]] = {
    (m, n): _record_class(m, n)
    for m, n in (
        ("agents.utils.scaler", "MinMaxScaler"),
        ("agents.utils.scaler", "Scaler"),
        ("agents.utils.scaler", "ActionScaler"),
    )
}


def _dtype(spec: Any, align: bool = False, copy: bool = False) -> np.dtype[Any]:
    """numpy.dtype for plain numeric and string dtypes only: an object dtype would unpickle
    arbitrary objects as array elements, and structured dtypes are not data we read."""
    if not isinstance(spec, str) or not spec.isalnum():
        raise UnsafePickleError(f"numpy dtype {spec!r} is refused (only plain dtypes are read)")
    dtype = np.dtype(spec)
    if dtype.kind not in "biufcSU" or dtype.fields is not None:
        raise UnsafePickleError(f"numpy dtype {spec!r} (kind {dtype.kind!r}) is refused")
    return dtype


def _ndarray_reconstruct(cls: Any, shape: Any, dtype: Any) -> np.ndarray:
    if cls is not np.ndarray:
        raise UnsafePickleError(f"numpy _reconstruct of {cls!r} is refused (only ndarray)")
    return np.ndarray.__new__(np.ndarray, shape, _dtype(dtype) if isinstance(dtype, str) else dtype)


def _numpy_scalar(dtype: Any, data: bytes | None = None) -> Any:
    if not isinstance(dtype, np.dtype) or dtype.kind not in "biufcSU":
        raise UnsafePickleError(f"numpy scalar of dtype {dtype!r} is refused")
    return np.frombuffer(data or b"", dtype=dtype, count=1)[0]


def _codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    # How protocol-2 pickles carry bytes (numpy array data among them).
    if encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r} is refused")
    return text.encode("latin1")


def _load_storage(data: bytes) -> Any:
    """A pickled torch storage is a nested torch.save: read it with torch's weights-only
    loader (torch's own allowlist), on the CPU whatever device it was saved from."""
    import torch

    return torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")


def _rebuild_tensor_v2(storage: Any, offset: int, size: Any, stride: Any, *rest: Any) -> Any:
    """torch's own reconstructor, for a storage that ``_load_storage`` read, without hooks."""
    import torch

    if not isinstance(storage, torch.storage.TypedStorage):
        raise UnsafePickleError(f"a tensor's storage must be a torch storage, not {storage!r}")
    hooks = rest[1] if len(rest) > 1 else None
    if hooks:
        raise UnsafePickleError("a tensor with backward hooks is refused")
    return torch._utils._rebuild_tensor_v2(storage, offset, tuple(size), tuple(stride), False, None)


def _ordered_dict(*args: Any) -> OrderedDict[Any, Any]:
    return OrderedDict(*args)


ALLOWED: dict[tuple[str, str], Callable[..., Any] | type] = {
    **{
        (m, "_reconstruct"): _ndarray_reconstruct
        for m in ("numpy.core.multiarray", "numpy._core.multiarray")
    },
    **{(m, "scalar"): _numpy_scalar for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _dtype,
    ("_codecs", "encode"): _codecs_encode,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch.storage", "_load_from_bytes"): _load_storage,
    ("collections", "OrderedDict"): _ordered_dict,
}
for _name, _builtin in (("set", set), ("frozenset", frozenset), ("list", list), ("dict", dict)):
    ALLOWED[("builtins", _name)] = _builtin
ALLOWED.update(RECORDS)


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` answers only from :data:`ALLOWED`."""

    def find_class(self, module: str, name: str) -> Any:
        found = ALLOWED.get((module, name))
        if found is None:
            known = ", ".join(sorted(f"{m}.{n}" for m, n in ALLOWED))
            raise UnsafePickleError(
                f"refused global {module}.{name}: this unpickler builds only numpy arrays, "
                f"torch tensors, plain containers and the reference records ({known})"
            )
        return found

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError(f"refused persistent id {pid!r}: no persistent objects are read")


def loads(data: bytes) -> Any:
    """Unpickle ``data`` through the allowlist (raises :class:`UnsafePickleError`)."""
    return SafeUnpickler(io.BytesIO(data)).load()


def load(path: str | Path) -> Any:
    return loads(Path(path).read_bytes())
