"""The allowlisting unpickler builds arrays, tensors, containers and reference records, and
refuses anything else by name before calling it: a pickle that would run code runs nothing."""

from __future__ import annotations

import os
import pickle
import sys
import types
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from xil_server.importers import safe_pickle
from xil_server.importers.safe_pickle import Record, UnsafePickleError


@pytest.fixture
def reference_scaler_class() -> Iterator[type]:
    """A class named like the reference's MinMaxScaler, only to write a pickle as the
    reference does (pickle.dump of the object); reading it must not need the class."""
    names = ["agents", "agents.utils", "agents.utils.scaler"]
    saved = {n: sys.modules.get(n) for n in names}
    module = types.ModuleType("agents.utils.scaler")

    class MinMaxScaler:
        def __init__(self) -> None:
            raise AssertionError("the reference class must never be constructed on load")

    MinMaxScaler.__module__ = "agents.utils.scaler"
    MinMaxScaler.__qualname__ = "MinMaxScaler"
    module.MinMaxScaler = MinMaxScaler  # type: ignore[attr-defined]
    for n in names[:-1]:
        sys.modules[n] = types.ModuleType(n)
    sys.modules["agents.utils.scaler"] = module
    yield MinMaxScaler
    for n, m in saved.items():
        if m is None:
            sys.modules.pop(n, None)
        else:
            sys.modules[n] = m


def test_reads_a_reference_scaler_as_a_record(reference_scaler_class: type) -> None:
    scaler = reference_scaler_class.__new__(reference_scaler_class)
    scaler.__dict__.update(
        scale_data=True,
        device="cuda",
        y_min=torch.tensor([-1.0, 0.5]),
        y_max=torch.tensor([1.0, 2.0]),
        y_bounds=np.array([[-1.0, -1.0], [1.0, 1.0]]),
    )
    data = pickle.dumps(scaler)
    for name in ("agents.utils.scaler", "agents.utils", "agents"):
        sys.modules.pop(name)  # the reference code is not importable while reading
    record = safe_pickle.loads(data)
    assert isinstance(record, Record) and record.name == "MinMaxScaler"
    assert record.module == "agents.utils.scaler"
    assert torch.equal(record.fields["y_min"], torch.tensor([-1.0, 0.5]))
    assert np.array_equal(record.fields["y_bounds"], np.array([[-1.0, -1.0], [1.0, 1.0]]))
    assert record.fields["device"] == "cuda" and record.fields["scale_data"] is True


def test_reads_containers_arrays_and_tensors() -> None:
    value = {"a": [1, 2.5, "x", (3, None)], "t": torch.arange(6.0).view(2, 3)[:, 1:],
             "n": np.arange(4, dtype=np.int16), "s": {1, 2}}  # fmt: skip
    out = safe_pickle.loads(pickle.dumps(value))
    assert out["a"] == value["a"] and out["s"] == {1, 2}
    assert torch.equal(out["t"], value["t"]) and np.array_equal(out["n"], value["n"])


class SystemCall:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


class Nested:
    """A callable inside a container inside an allowed structure."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[object, ...]]:
        return (dict, ({"x": [SystemCall(self.marker)]},))


class Unknown:
    def __init__(self) -> None:
        self.x = 1


@pytest.mark.parametrize(
    ("make", "named"),
    [
        (lambda m: SystemCall(m), "posix.system"),
        (lambda m: Nested(m), "posix.system"),
        (lambda m: {"scaler": Unknown()}, "test_safe_pickle.Unknown"),
        (lambda m: [eval], "builtins.eval"),
        (lambda m: np.array([SystemCall(m)], dtype=object), "refused"),
    ],
    ids=["os.system", "nested_callable", "unknown_class", "builtin", "object_array"],
)
def test_refuses_code_and_runs_nothing(make, named: str, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    marker = tmp_path / "ran"
    data = pickle.dumps(make(marker))
    with pytest.raises(UnsafePickleError, match=named.replace(".", r"\.")):
        safe_pickle.loads(data)
    assert not marker.exists()


def test_the_plain_unpickler_would_have_run_it(tmp_path: Path) -> None:
    """The hostile pickle above is real: the standard unpickler executes it."""
    marker = tmp_path / "ran"
    data = pickle.dumps(SystemCall(marker))
    with pytest.raises(UnsafePickleError):
        safe_pickle.loads(data)
    assert not marker.exists()
    pickle.loads(data)
    assert marker.exists()


FIXTURES = Path(__file__).resolve().parent / "fixtures" / "xil_reference"


def test_reads_the_committed_reference_pickles() -> None:
    """The fixtures' pickles, written by the reference code itself (its MinMaxScaler and its
    suite's task-embedding table), read without the reference code and without running it."""
    scalers = sorted(FIXTURES.glob("*/model_scaler.pkl"))
    assert len(scalers) >= 4
    for file in scalers:
        record = safe_pickle.load(file)
        assert isinstance(record, Record) and record.name == "MinMaxScaler"
        assert record.fields["y_min"].shape == record.fields["y_max"].shape == (7,)
    table = safe_pickle.load(FIXTURES / "task_embeddings" / "libero_object.pkl")
    assert isinstance(table, dict) and len(table) == 10
    assert all(v.numel() == 512 for v in table.values())
