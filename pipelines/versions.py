"""Versions derived from the code, not listed: which project files a step depends on, and their hash.

A step depends on its own module, on every project module that module imports (transitively, read from the
source with :mod:`ast`, so nothing is imported), on the SQL files it declares, and on every SQL file a module of
that closure loads by a name written in its source (``sql_text("<schema>/<name>")``; :func:`loaded_sql` refuses
a call whose name it cannot read). Parent packages are not followed unless a module imports a name from them:
``from pipelines.stages.common import x`` depends on ``pipelines/stages/common.py``, not on
``pipelines/stages/__init__.py`` (which imports every stage).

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


def sql_text(name: str) -> str:
    """The text of ``sql/<name>.sql``: ``<schema>/<table>`` (the SELECT that makes the table, often a chain of
    CTEs, or its DDL) or ``queries/<name>`` (a named query): the one loader of every SQL file."""
    return (SQL_DIR / f"{name}.sql").read_text()


SQL_LOADER = sql_text.__name__
"""The name of the one loader of sql/ files (:func:`sql_text`), looked for by :func:`loaded_sql` (taken from the
function, so that no string of this module spells it)."""
LOADER_MODULE = ("pipelines", "versions.py")
"""The loader's own module (its last two path parts): :func:`loaded_sql` has nothing to read there."""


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


_TREES: dict[tuple[str, str], ast.Module] = {}
"""Parsed sources by (path, text): every step's closure shares the project's modules, so each file is parsed and
walked once per content instead of twice per step (0.66 -> 0.2 cpu-s for the step keys; the trees are read,
never changed)."""
_IMPORTS: dict[tuple[str, str], list[ast.Import | ast.ImportFrom]] = {}
_LOADED: dict[tuple[str, str], frozenset[str]] = {}


def _source(source: Path) -> tuple[tuple[str, str], ast.Module]:
    """(the cache key, the syntax tree) of ``source`` as it is now (parsed again whenever its text differs)."""
    key = (str(source), source.read_text())
    if key not in _TREES:
        _TREES[key] = ast.parse(key[1], filename=str(source))
    return key, _TREES[key]


def _imported_modules(source: Path, module: str, root: Path) -> set[str]:
    """Project modules imported by ``source`` (the file of ``module``)."""
    key, tree = _source(source)
    if key not in _IMPORTS:
        _IMPORTS[key] = [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]
    package = module if source.name == "__init__.py" else module.rpartition(".")[0]
    found: set[str] = set()
    for node in _IMPORTS[key]:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        else:
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parent = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{parent}.{base}" if base else parent
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.add(sub if module_file(sub, root) is not None else base)
    return {m for m in found if module_file(m, root) is not None}


class SqlNameError(ValueError):
    """A call of the SQL loader whose file name cannot be read from the source, so no step would be versioned
    by that file; the message names the source file and line."""


_FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
_COMPREHENSIONS = (ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp)
_SCOPES = (*_FUNCTIONS, ast.ClassDef, *_COMPREHENSIONS)
"""The nodes that open a scope of their own (the module is the outermost one)."""
Bindings = dict[tuple[int, str], list[int]]
"""Where each name is bound: ``{(id(scope node), name): [line, ...]}``."""


def _declared_here(scope: ast.AST) -> tuple[set[str], set[str]]:
    """(``global`` names, ``nonlocal`` names) declared in ``scope``'s own body (not in a scope nested in it)."""
    glob: set[str] = set()
    nonloc: set[str] = set()
    todo = list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Global):
            glob.update(node.names)
        elif isinstance(node, ast.Nonlocal):
            nonloc.update(node.names)
        if not isinstance(node, _SCOPES):
            todo.extend(ast.iter_child_nodes(node))
    return glob, nonloc


def _bindings(tree: ast.Module) -> Bindings:
    """Every binding of a name, by the scope it binds in (Python's rules): assignments (augmented and annotated
    ones, ``for``, ``with ... as``, comprehension targets, ``del``), parameters, ``def`` and ``class`` names,
    imports, ``except ... as`` and match patterns bind in their own scope; ``:=`` in the nearest scope that is
    not a comprehension; a name declared ``global`` binds in the module, one declared ``nonlocal`` in every
    enclosing function (the declarations count as bindings themselves)."""
    bound: Bindings = {}
    Chain = list[tuple[ast.AST, set[str], set[str]]]

    def bind(chain: Chain, name: str, line: int, walrus: bool = False) -> None:
        at = len(chain) - 1
        while walrus and isinstance(chain[at][0], _COMPREHENSIONS):
            at -= 1
        scope, glob, nonloc = chain[at]
        if name in glob:
            scopes = [chain[0][0]]
        elif name in nonloc:
            scopes = [s for s, _, _ in chain[1:at] if isinstance(s, _FUNCTIONS)]
        else:
            scopes = [scope]
        for s in scopes:
            bound.setdefault((id(s), name), []).append(line)

    def enter(node: ast.AST, chain: Chain) -> Chain:
        return [*chain, (node, *_declared_here(node))]

    def bind_arguments(args: ast.arguments, chain: Chain) -> None:
        for a in [*args.posonlyargs, *args.args, args.vararg, *args.kwonlyargs, args.kwarg]:
            if a is not None:
                bind(chain, a.arg, a.lineno)

    def visit(node: ast.AST, chain: Chain) -> None:
        line = getattr(node, "lineno", 0)
        if isinstance(node, ast.NamedExpr):
            bind(chain, node.target.id, line, walrus=True)
            visit(node.value, chain)
            return
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            bind(chain, node.name, line)
            outside = [*node.decorator_list, *((*node.bases, *node.keywords) if isinstance(node, ast.ClassDef)
                                               else (*node.args.defaults, *node.args.kw_defaults))]
            for child in outside:
                if child is not None:
                    visit(child, chain)
            inner = enter(node, chain)
            if not isinstance(node, ast.ClassDef):
                bind_arguments(node.args, inner)
            for statement in node.body:
                visit(statement, inner)
            return
        if isinstance(node, ast.Lambda):
            for child in [*node.args.defaults, *node.args.kw_defaults]:
                if child is not None:
                    visit(child, chain)
            inner = enter(node, chain)
            bind_arguments(node.args, inner)
            visit(node.body, inner)
            return
        if isinstance(node, _COMPREHENSIONS):
            visit(node.generators[0].iter, chain)  # evaluated in the enclosing scope
            inner = enter(node, chain)
            for i, generator in enumerate(node.generators):
                visit(generator.target, inner)
                if i:
                    visit(generator.iter, inner)
                for condition in generator.ifs:
                    visit(condition, inner)
            for part in ((node.key, node.value) if isinstance(node, ast.DictComp) else (node.elt,)):
                visit(part, inner)
            return
        if isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
            bind(chain, node.id, line)
        elif isinstance(node, ast.alias):
            bind(chain, node.asname or node.name.split(".")[0], line)
        elif isinstance(node, (ast.Global, ast.Nonlocal)):
            for name in node.names:
                bind(chain, name, line)
        elif isinstance(node, ast.ExceptHandler | ast.MatchAs | ast.MatchStar) and node.name:
            bind(chain, node.name, line)
        elif isinstance(node, ast.MatchMapping) and node.rest:
            bind(chain, node.rest, line)
        for child in ast.iter_child_nodes(node):
            visit(child, chain)

    visit(tree, [(tree, set(), set())])
    return bound


def _lines(bound: Bindings, scope: ast.AST, name: str) -> list[int]:
    """The lines where ``name`` is bound in ``scope`` (empty when it is not bound there)."""
    return sorted(bound.get((id(scope), name), []))


def _reads_module_name(name: str, chain: list[ast.AST], bound: Bindings) -> bool:
    """True when ``name``, read in the innermost scope of ``chain`` (the module first), is the module's own:
    no function or comprehension on the way binds it (a class body's names are seen only in that body)."""
    return all(not _lines(bound, scope, name) for scope in chain[1:]
               if scope is chain[-1] or not isinstance(scope, ast.ClassDef))


def _declared_names(tree: ast.Module, bound: Bindings) -> dict[str, tuple[str, ...]]:
    """Module-level names bound to a tuple of string literals (``SQL = ("staging/trajectories",)``) and bound
    nowhere else in the module's scope (no second assignment, ``+=``, ``global`` rebinding in a function); a
    use of the name counts as that tuple only where no local binding shadows it (:func:`_reads_module_name`)."""
    declared = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target, value = node.targets[0], node.value
        elif isinstance(node, ast.AnnAssign):
            target, value = node.target, node.value
        else:
            continue
        if (isinstance(target, ast.Name) and len(_lines(bound, tree, target.id)) == 1
                and isinstance(value, ast.Tuple)
                and all(isinstance(e, ast.Constant) and isinstance(e.value, str) for e in value.elts)):
            declared[target.id] = tuple(e.value for e in value.elts)
    return declared


def _loop_values(name: str, loops: list[ast.For], declared: dict[str, tuple[str, ...]], chain: list[ast.AST],
                 bound: Bindings) -> tuple[str, ...] | None:
    """The values the loop variable ``name`` takes in the innermost of ``loops`` (the ``for`` statements around
    a call, in the call's own scope) that binds it: ``for name in DECLARED`` or ``for a, name in zip(A,
    DECLARED)``, where that loop is the only binding of ``name`` in the scope (the body cannot reassign it) and
    DECLARED and ``zip`` are the module's tuple and the builtin; None otherwise."""
    if len(_lines(bound, chain[-1], name)) != 1:
        return None

    def declared_tuple(node: ast.expr) -> tuple[str, ...] | None:
        if isinstance(node, ast.Name) and _reads_module_name(node.id, chain, bound):
            return declared.get(node.id)
        return None

    for loop in reversed(loops):
        target, source = loop.target, loop.iter
        if isinstance(target, ast.Name) and target.id == name:
            return declared_tuple(source)
        if isinstance(target, ast.Tuple) and any(isinstance(e, ast.Name) and e.id == name for e in target.elts):
            at = next(i for i, e in enumerate(target.elts) if isinstance(e, ast.Name) and e.id == name)
            if (isinstance(source, ast.Call) and isinstance(source.func, ast.Name) and source.func.id == "zip"
                    and not any(_lines(bound, scope, "zip") for scope in chain)
                    and len(source.args) == len(target.elts)):
                return declared_tuple(source.args[at])
            return None
    return None


def _docstrings(tree: ast.Module) -> set[int]:
    """The ids of the string constants that are statements of their own (docstrings, bare strings)."""
    return {id(node.value) for node in ast.walk(tree)
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)}


def _called_name(func: ast.expr) -> str | None:
    return func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else None


def loaded_sql(source: Path) -> set[str]:
    """The names of the SQL files ``source`` loads with ``sql_text(<name>)``. The name must be readable from
    the source: a string literal, ``DECLARED[<index>]`` of a module-level tuple of string literals, or the
    variable of a ``for`` loop over such a tuple (also as one of ``zip``'s arguments), where the tuple is bound
    once in the module's scope and the loop variable once in the scope of the loop and the call (the same
    name elsewhere, a parameter of another function say, does not count). Anything else is a
    :class:`SqlNameError` naming the file and line, since the file it loads would version no step: a name built
    at run time, a loop variable or tuple bound again (in the loop body, by ``+=``, by ``global`` in a function,
    shadowed by a parameter or local of the same name), the loader passed as a value, imported or bound under
    another name, or looked up by its name as a string (``getattr(module, "sql_text")``); and anything that can
    rebind the module's names unseen: ``from ... import *``, ``globals``, ``vars()``, ``setattr``/``delattr`` or
    an attribute assignment on a module (an imported one, or ``sys.modules[...]``)."""
    if Path(source).parts[-2:] == LOADER_MODULE:
        return set()  # the loader's own module, which loads no SQL file
    key, tree = _source(source)
    if key in _LOADED:
        return set(_LOADED[key])
    bound = _bindings(tree)
    declared = _declared_names(tree, bound)
    docstrings = _docstrings(tree)
    modules = {alias.asname or alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
               for alias in node.names}
    names: set[str] = set()

    def a_module(node: ast.expr) -> bool:
        return (isinstance(node, ast.Name) and node.id in modules) or (
            isinstance(node, ast.Subscript) and ast.unparse(node.value) == "sys.modules")

    def fail(node: ast.AST, what: str) -> None:
        raise SqlNameError(
            f"{source}:{node.lineno}: {what}; {SQL_LOADER}() takes a string literal, DECLARED[i] of a module-level "
            "tuple of string literals, or a for-loop variable over such a tuple, each bound once in the module, "
            "so that the step keys see the SQL file it loads (pipelines.versions)")

    def bound_again(name: str, scope: ast.AST) -> str:
        lines = _lines(bound, scope, name)
        return f" ({name} is bound {len(lines)} times in its scope: lines {', '.join(map(str, lines))})" \
            if len(lines) > 1 else ""

    def visit(node: ast.AST, loops: list[ast.For], chain: list[ast.AST]) -> None:
        if isinstance(node, ast.ImportFrom):
            for alias in node.names:
                if alias.name == SQL_LOADER and alias.asname not in (None, SQL_LOADER):
                    fail(node, f"{SQL_LOADER} imported as {alias.asname}")
                if alias.name == "*":
                    fail(node, f"from {'.' * node.level}{node.module or ''} import *: the names it binds "
                               "(a declared tuple among them) cannot be read from the source")
        if (isinstance(node, ast.Name) and node.id == "globals" and isinstance(node.ctx, ast.Load)) or (
                isinstance(node, ast.Call) and _called_name(node.func) == "vars" and not node.args):
            fail(node, f"{ast.unparse(node)}: the module's names can be rebound through it unseen")
        if isinstance(node, ast.Call) and _called_name(node.func) in ("setattr", "delattr") and node.args \
                and a_module(node.args[0]):
            fail(node, f"{_called_name(node.func)}() on a module: its names can be rebound unseen")
        if isinstance(node, ast.Attribute) and not isinstance(node.ctx, ast.Load) and a_module(node.value):
            fail(node, f"{ast.unparse(node)} assigned: a module's names can be rebound unseen")
        if (isinstance(node, ast.Name) and node.id == SQL_LOADER and not isinstance(node.ctx, ast.Load)) or (
                isinstance(node, ast.arg) and node.arg == SQL_LOADER) or (
                isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == SQL_LOADER):
            fail(node, f"the name {SQL_LOADER} bound to something other than the loader")
        if isinstance(node, ast.Constant) and node.value == SQL_LOADER and id(node) not in docstrings:
            fail(node, f"a string naming {SQL_LOADER} (the loader looked up by name)")
        if isinstance(node, ast.Call) and _called_name(node.func) == SQL_LOADER:
            if len(node.args) != 1 or node.keywords:
                fail(node, f"{SQL_LOADER}() called with {len(node.args)} positional and {len(node.keywords)} "
                           "keyword argument(s), expected one name")
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                names.add(arg.value)
            elif (isinstance(arg, ast.Subscript) and isinstance(arg.value, ast.Name) and arg.value.id in declared
                  and _reads_module_name(arg.value.id, chain, bound)
                  and isinstance(arg.slice, ast.Constant) and isinstance(arg.slice.value, int)
                  and -len(declared[arg.value.id]) <= arg.slice.value < len(declared[arg.value.id])):
                names.add(declared[arg.value.id][arg.slice.value])
            elif isinstance(arg, ast.Name) and (
                    values := _loop_values(arg.id, loops, declared, chain, bound)) is not None:
                names.update(values)
            else:
                why = ""
                if isinstance(arg, ast.Name):
                    why = bound_again(arg.id, chain[-1])
                elif isinstance(arg, ast.Subscript) and isinstance(arg.value, ast.Name):
                    why = bound_again(arg.value.id, tree)
                fail(node, f"{SQL_LOADER}({ast.unparse(arg)}): a file name the source does not spell out{why}")
            for child in ast.iter_child_nodes(node):
                if child is not node.func:
                    visit(child, loops, chain)
            return
        if (isinstance(node, ast.Name) and node.id == SQL_LOADER and isinstance(node.ctx, ast.Load)) or (
                isinstance(node, ast.Attribute) and node.attr == SQL_LOADER):
            fail(node, f"{SQL_LOADER} used as a value, not called")
        if isinstance(node, _SCOPES):  # a loop outside a function or comprehension is not its loop
            loops, chain = [], [*chain, node]
        inner = [*loops, node] if isinstance(node, ast.For) else loops
        for child in ast.iter_child_nodes(node):
            visit(child, inner, chain)

    visit(tree, [], [tree])
    _LOADED[key] = frozenset(names)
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
