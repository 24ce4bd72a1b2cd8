"""The install extras hold what each use needs: serving an ONNX export imports only what the
base install and the ``serve-onnx`` extra bring (no torch), and numpy < 2 constrains only the
simulator install (robosuite's mink needs it), not a torch-free client."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest
import tomllib
from packaging.requirements import Requirement

from tests.conftest import ROOT
from tests.test_onnx import BLOCK_TORCH
from xil_server.export.onnx import export_model

PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def requirements(extra: str | None = None) -> list[Requirement]:
    lines = PROJECT["dependencies"] if extra is None else PROJECT["optional-dependencies"][extra]
    return [Requirement(line) for line in lines]


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def closure(roots: list[Requirement]) -> set[str]:
    """The installed distributions that ``roots`` pull in (their unconditional requirements,
    transitively), canonical names."""
    seen: set[str] = set()
    todo = [r.name for r in roots]
    while todo:
        name = canonical(todo.pop())
        if name in seen:
            continue
        seen.add(name)
        for line in metadata.requires(name) or []:
            req = Requirement(line)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(req.name)
    return seen


# Run in a process where importing torch fails: load an ONNX export, predict once, print the
# distributions of every module imported since start-up.
PROBE = BLOCK_TORCH.replace(
    "from xil_cli.main import main\nsys.exit(main(sys.argv[1:]))\n",
    """at_startup = set(sys.modules)  # the interpreter's own (site, .pth hooks)
import json, pathlib
from importlib import metadata
import numpy as np
from xil_server.runtime.engine import example_observations, load_engine
engine = load_engine(pathlib.Path(sys.argv[1]))
obs = example_observations(engine.meta, engine.normalizer, 1)
engine.predict(obs, None, [np.random.default_rng(0)])
owners = metadata.packages_distributions()
new = set(sys.modules) - at_startup
dists = {d for m in new for d in owners.get(m.split(".")[0], [])}
print(json.dumps(sorted(dists)))
""",
)


def test_serving_an_onnx_export_needs_only_base_and_serve_onnx(
    tiny_model: Path, tmp_path: Path
) -> None:
    exported = export_model(tiny_model, tmp_path / "tiny-onnx").out
    out = subprocess.run(
        [sys.executable, "-c", PROBE, str(exported)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        check=True,
    )
    imported = {canonical(d) for d in json.loads(out.stdout.splitlines()[-1])}
    allowed = closure(requirements() + requirements("serve-onnx")) | {"xil-server"}
    assert "onnxruntime" in imported
    assert imported <= allowed, f"not in base + serve-onnx: {sorted(imported - allowed)}"
    assert "torch" not in allowed


@pytest.mark.parametrize("extra", [None, "serve-onnx", "serve"])
def test_numpy_below_2_is_not_forced_outside_sim(extra: str | None) -> None:
    for req in requirements(extra):
        if canonical(req.name) == "numpy":
            assert req.specifier.contains("2.0"), f"{extra or 'base'}: {req}"


def test_sim_extra_pins_numpy_below_2() -> None:
    (numpy,) = [r for r in requirements("sim") if canonical(r.name) == "numpy"]
    assert not numpy.specifier.contains("2.0") and numpy.specifier.contains("1.26.4")
