"""The project's import graph: no cycles among the modules of pipelines/, schemas/ and trajmodel/ (every import
statement counts, also one inside a function), and trajmodel/ imports nothing from pipelines/ (the warehouse
tables and manifest are the only contract)."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pipelines", "schemas", "trajmodel")


def _modules(root: Path = REPO) -> dict[str, Path]:
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _imports(path: Path, module: str, modules: dict[str, Path]) -> set[str]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            names.update(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names)
    return {n for n in names if n in modules and n != module}


def _graph(root: Path = REPO) -> dict[str, set[str]]:
    modules = _modules(root)
    return {m: _imports(p, m, modules) for m, p in modules.items()}


def test_no_import_cycles_and_trajmodel_does_not_import_pipelines():
    graph = _graph()
    assert {"pipelines.etl", "pipelines.orchestration.etl_flow", "schemas.raw", "trajmodel.data"} <= graph.keys()
    graphlib.TopologicalSorter(graph).prepare()  # raises CycleError naming the cycle
    into_pipelines = {m: sorted(i for i in deps if i.startswith("pipelines"))
                      for m, deps in graph.items() if m.startswith("trajmodel")}
    assert {m: d for m, d in into_pipelines.items() if d} == {}


def test_the_walk_sees_a_cycle_through_an_import_inside_a_function(tmp_path):
    package = tmp_path / "pipelines"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from pipelines.b import g\n\ndef f():\n    return g()\n")
    (package / "b.py").write_text("def g():\n    from pipelines import a\n    return a\n")
    graph = _graph(tmp_path)
    assert graph["pipelines.a"] == {"pipelines.b"} and graph["pipelines.b"] == {"pipelines.a"}
    with pytest.raises(graphlib.CycleError):
        graphlib.TopologicalSorter(graph).prepare()
