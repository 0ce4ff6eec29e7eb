"""Versions derived from the code, not listed: which project files a step depends on, and their hash.

A step depends on its own module, on every project module that module imports (transitively, read from the
source with :mod:`ast`, so nothing is imported), on the SQL files it declares, and on every SQL file a module of
that closure loads by a literal name (``sql_text("<schema>/<name>")``, :func:`loaded_sql`). Parent packages are not
followed unless a module imports a name from them: ``from pipelines.stages.common import x`` depends on
``pipelines/stages/common.py``, not on ``pipelines/stages/__init__.py`` (which imports every stage).

Editing any of these files changes the step's key (see :mod:`pipelines.etl`), and so the key of every later
step and the ``data_version`` of the published splits.
"""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = ("pipelines", "schemas")
"""Top-level packages whose modules version the data (trajmodel never runs in the ETL)."""
SQL_DIR = REPO_ROOT / "sql"
"""The SQL files (a wheel installs a copy beside the packages: pyproject's force-include)."""
SQL_LOADER = "sql_text"
"""The name of the one loader of sql/ files (:func:`sql_text`), looked for by :func:`loaded_sql`."""


def sql_text(name: str) -> str:
    """The text of ``sql/<name>.sql``: ``<schema>/<table>`` (the SELECT that makes the table, often a chain of
    CTEs, or its DDL) or ``queries/<name>`` (a named query): the one loader of every SQL file."""
    return (SQL_DIR / f"{name}.sql").read_text()


def module_file(module: str, root: Path = REPO_ROOT) -> Path | None:
    """The source file of a project module (``a.b`` -> ``a/b.py`` or ``a/b/__init__.py``), None when the
    name is not a project module."""
    if module.split(".")[0] not in PROJECT_PACKAGES:
        return None
    base = root.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imported_modules(source: Path, module: str, root: Path) -> set[str]:
    """Project modules imported by ``source`` (the file of ``module``)."""
    tree = ast.parse(source.read_text(), filename=str(source))
    package = module if source.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if module_file(sub, root) is not None else base)
    return {m for m in found if module_file(m, root) is not None}


def loaded_sql(source: Path) -> set[str]:
    """The names of the SQL files ``source`` loads by a literal name: the first argument of every
    ``sql_text("<schema>/<name>")`` call (a name built at run time is declared by its step instead)."""
    names = set()
    for node in ast.walk(ast.parse(source.read_text(), filename=str(source))):
        if not (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)):
            continue
        func = node.func
        called = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None
        if called == SQL_LOADER and isinstance(node.args[0].value, str):
            names.add(node.args[0].value)
    return names


def module_closure(module: str, root: Path = REPO_ROOT) -> list[Path]:
    """The files of ``module`` and of every project module it imports, transitively, sorted."""
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = module_file(name, root)
        if path is None:
            raise ValueError(f"{name} is not a module of this project (under {root})")
        seen[name] = path
        todo.extend(_imported_modules(path, name, root) - seen.keys())
    return sorted(seen.values())


def code_files(module: str, sql: tuple[str, ...] = (), root: Path = REPO_ROOT) -> list[Path]:
    """What versions a step: its module's import closure, its declared SQL files ``sql`` and the SQL files
    the closure loads by name (``sql/<name>.sql``)."""
    closure = module_closure(module, root)
    names = {*sql, *(n for f in closure for n in loaded_sql(f))}
    return sorted({*closure, *(root / "sql" / f"{name}.sql" for name in names)})


def code_hash(files: list[Path], root: Path = REPO_ROOT) -> str:
    """SHA-256 over the repository-relative names and contents of ``files``."""
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(root)).encode())
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()
