"""Dependencies point one way (README, "Development"): ``xil_cli -> training ->
xil_server -> xil``, ``clients -> xil``; nothing imports ``xil_cli``, ``clients`` and
``xil_server`` never import each other, ``xil`` imports none of them, and the four axes import
neither serving, runtime nor training. The contracts live in pyproject.toml
(``[tool.importlinter]``); each is checked here by ``lint-imports``, which reads every import,
those inside functions and under TYPE_CHECKING included. A second check keeps the serving
modules free of import cycles."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import grimp
import pytest
import tomllib

from tests.conftest import ROOT

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
LINTER = PYPROJECT["tool"]["importlinter"]
CONTRACTS = {c["id"]: c for c in LINTER["contracts"]}
ROOTS = LINTER["root_packages"]

# `lint-imports`, run by this interpreter (the one whose environment holds import-linter).
LINT_IMPORTS = "import sys; from importlinter import cli; sys.exit(cli.lint_imports_command())"


def test_every_shipped_package_is_under_contract() -> None:
    """A new top-level package gets a place in the contracts, not a pass around them."""
    include = PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
    shipped = {pattern.split(".")[0].rstrip("*") for pattern in include}
    assert shipped == set(ROOTS)


@pytest.mark.parametrize("contract", sorted(CONTRACTS))
def test_imports_keep_the_contract(contract: str) -> None:
    out = subprocess.run(
        [sys.executable, "-c", LINT_IMPORTS, "--no-cache", "--no-logo", "--contract", contract],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, f"{CONTRACTS[contract]['name']}: broken\n{out.stdout}{out.stderr}"


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """The graph's strongly connected components of more than one module (Tarjan, iterative),
    each sorted: every module in one reaches every other, so each is one or more circles."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    work: list[tuple[str, Iterator[str]]] = []  # the depth-first path, each with what is left

    def visit(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        work.append((module, iter(sorted(graph.find_modules_directly_imported_by(module)))))

    for start in sorted(graph.modules):
        if start in index:
            continue
        visit(start)
        while work:
            module, successors = work[-1]
            for successor in successors:
                if successor not in index:
                    visit(successor)
                    break
                if successor in on_stack:
                    low[module] = min(low[module], index[successor])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[module])
                if low[module] == index[module]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == module:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def _describe(graph: grimp.ImportGraph, component: list[str]) -> str:
    members = set(component)
    lines = []
    for importer in component:
        for imported in sorted(graph.find_modules_directly_imported_by(importer) & members):
            for detail in graph.get_import_details(importer=importer, imported=imported):
                where = f"line {detail['line_number']}: {detail['line_contents']}"
                lines.append(f"  {importer} -> {imported}  ({where})")
    return "\n".join(lines)


def test_cycle_finder_finds_a_lazy_circle() -> None:
    graph = grimp.ImportGraph()
    for a, b in [("p.a", "p.b"), ("p.b", "p.c"), ("p.c", "p.a"), ("p.c", "p.d")]:
        graph.add_import(importer=a, imported=b)
    assert _cycles(graph) == [["p.a", "p.b", "p.c"]]


def test_serving_and_doors_import_no_circle() -> None:
    """No module of ``xil_server/serving/`` (its doors included) lies on an import cycle,
    whether the circle stays among them or passes through other modules. Imports inside
    functions count: a lazy import hides the circle from Python, not from the design."""
    graph = grimp.build_graph(*ROOTS, cache_dir=None)
    serving = {"xil_server.serving"}
    for package in list(serving):
        serving |= graph.find_descendants(package)
    circles = [c for c in _cycles(graph) if serving & set(c)]
    assert not circles, "import cycles through the serving modules:\n" + "\n".join(
        _describe(graph, c) for c in circles
    )


def test_xil_imports_without_torch_or_h5py() -> None:
    """Both sides import ``xil``: a torch-free client and the simulator install, where h5py is
    an extra. Every module of it imports with neither (the demo writer takes an open group)."""
    probe = (
        "import importlib, pkgutil, sys\n"
        "sys.modules['torch'] = sys.modules['h5py'] = None  # importing either now fails\n"
        "import xil\n"
        "for m in pkgutil.walk_packages(xil.__path__, 'xil.'):\n"
        "    importlib.import_module(m.name)\n"
        "    print(m.name)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    assert {"xil.demos_hdf5", "xil.provenance", "xil.tensors"} <= set(out.stdout.split())
