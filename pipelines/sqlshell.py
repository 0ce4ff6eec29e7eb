"""`ngsim sql`: read-only SQL over the last published warehouse, in a sandbox that cannot change a file.

Every statement runs in a fresh in-memory DuckDB session built for it and closed after it:

1. the *published* ``ngsim.duckdb`` and ``eval.duckdb`` are attached ``READ_ONLY``, and one view per table is
   created under the same schema-qualified name (``raw.trajectories``, ``staging.*``, ``features.*``,
   ``splits.*``, ``meta.step_keys``, ``eval.runs``, ``eval.results``);
2. then the session is locked down: ``enable_external_access = false`` (no file outside the attached ones, no
   extension install or load, no network), ``allowed_directories`` = the warehouse's ``splits/`` folder (its
   Parquet files may be read with ``read_parquet``), no extension autoload/autoinstall, and
   ``lock_configuration = true`` so that no statement can undo any of it;
3. the statement is parsed by DuckDB first, and only queries run: ``SELECT`` (which includes ``FROM``,
   ``WITH``, ``DESCRIBE``, ``SHOW``, ``SUMMARIZE``, ``VALUES``) and ``EXPLAIN [ANALYZE]`` of one. Everything
   else (``ATTACH``/``DETACH``, ``COPY``, ``EXPORT``, ``INSTALL``/``LOAD``, ``SET``, ``PRAGMA``, ``CALL``, DDL,
   DML, transactions) is refused with a message naming the statement, before anything runs.

So no statement can write a file: the only files it reaches are the two DuckDB files (attached read-only) and
the published Parquet (readable only, since nothing but a query runs). Results go to the terminal, or, with
``--out FILE --format csv|parquet|json``, to a file that this tool (not DuckDB) writes outside the warehouse.

Writers never touch the published files in place (they build a private copy and publish it by atomic rename,
see :mod:`schemas.warehouse`), so a statement sees the tables of the last completed run, whole, even while a
flow is writing the next one; a session holds no file between statements, so it never blocks a flow.
"""

from __future__ import annotations

import os
import re
import readline  # noqa: F401  (line editing and history for the prompt's input())
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import polars as pl
import typer
from rich.console import Console
from rich.table import Table

from pipelines.versions import sql_text
from schemas.warehouse import Warehouse, WarehouseError

DATABASES = {"ngsim_db": "ngsim.duckdb", "eval_db": "eval.duckdb"}
"""Catalog alias -> published file name inside the warehouse."""
LOCK_WAIT_S = 3.0
QUERY_TYPES = frozenset({duckdb.StatementType.SELECT})
"""The statements a session runs; EXPLAIN is allowed when what it explains is one of these."""
OUT_FORMATS = ("csv", "parquet", "json")
STDOUT_FORMATS = ("table", "csv", "json", "markdown")
"""What `ngsim sql` prints: ``table`` is box-drawn on a terminal and plain aligned text when piped."""
TERMINAL_MAX_ROWS = 200
"""The default row cap when stdout is a terminal; piped output is not capped unless --max-rows says so."""
_EXPLAIN = re.compile(r"^\s*explain(\s+analy[sz]e)?\s", re.IGNORECASE)


class SqlRefused(ValueError):
    """A statement the read-only session does not run, or an output file it does not write."""


@dataclass
class QueryResult:
    """Column names, the first ``max_rows`` rows, and whether more rows were cut off."""

    columns: list[str]
    rows: list[tuple]
    truncated: bool = False
    notes: list[str] = field(default_factory=list)


def _quote_literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def _quote_name(text: str) -> str:
    return '"' + text.replace('"', '""') + '"'


def checked_statements(sql: str) -> list[str]:
    """The statements of ``sql``, each a query; SqlRefused naming the first one that is not (nothing has run)."""
    statements = duckdb.extract_statements(sql)
    if not statements:
        raise SqlRefused("no statement to run")
    for number, st in enumerate(statements, start=1):
        kind = st.type
        text = st.query.strip().rstrip(";").strip()
        if kind == duckdb.StatementType.EXPLAIN:
            inner = _EXPLAIN.sub("", text, count=1)
            inner_types = [s.type for s in duckdb.extract_statements(inner)] if inner != text else []
            if len(inner_types) == 1 and inner_types[0] in QUERY_TYPES:
                continue
        elif kind in QUERY_TYPES:
            continue
        what = kind.name.replace("_", " ")
        where = f"statement {number} of {len(statements)}, " if len(statements) > 1 else ""
        raise SqlRefused(
            f"{what} statement refused ({where}{text[:60]!r}): `ngsim sql` is read-only and runs only queries (SELECT, WITH, "
            "FROM, DESCRIBE, SHOW, SUMMARIZE, EXPLAIN); it attaches nothing, copies, exports, sets, installs or "
            "loads nothing. To save a result, pass --out FILE --format csv|parquet|json"
        )
    return [st.query for st in statements]


def check_out_path(out: Path, warehouse_root: Path, fmt: str) -> Path:
    """The resolved output path; SqlRefused when it is inside the warehouse, a folder, or its folder is missing."""
    if fmt not in OUT_FORMATS:
        raise SqlRefused(f"--format {fmt!r}: expected one of {', '.join(OUT_FORMATS)}")
    target = Path(out).expanduser().resolve()  # follows symlinks: a link into the warehouse is inside it
    root = Path(warehouse_root).resolve()
    if target == root or root in target.parents:
        raise SqlRefused(f"--out {out}: {target} is inside the warehouse {root}; the warehouse is read-only "
                         "for `ngsim sql`, write results somewhere else")
    if target.is_dir():
        raise SqlRefused(f"--out {out}: {target} is a folder; expected a file name")
    if not target.parent.is_dir():
        raise SqlRefused(f"--out {out}: the folder {target.parent} does not exist")
    return target


def write_result(frame: pl.DataFrame, target: Path, fmt: str) -> None:
    """Writes ``frame`` to ``target`` whole or not at all (a temporary name beside it, then one rename)."""
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        if fmt == "csv":
            frame.write_csv(tmp)
        elif fmt == "parquet":
            frame.write_parquet(tmp)
        else:
            frame.write_json(tmp)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


class Inspector:
    """A read-only SQL session over one warehouse folder; holds no warehouse file between statements."""

    def __init__(self, warehouse_dir: Path) -> None:
        self.wh = Warehouse(warehouse_dir)
        if not self.wh.root.is_dir():
            raise WarehouseError(f"warehouse folder {self.wh.root} does not exist; run `ngsim etl` first")

    def close(self) -> None:
        """Nothing to release: each statement's session is closed when it ends."""

    def __enter__(self) -> "Inspector":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the sandbox ---------------------------------------------------------------------------------
    def _attach(self, con: duckdb.DuckDBPyConnection, alias: str, path: Path) -> str | None:
        """Attaches ``path`` read-only; returns a note instead when it cannot be read right now."""
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                con.execute(f"ATTACH {_quote_literal(str(path))} AS {alias} (READ_ONLY)")
                return None
            except duckdb.IOException as exc:
                # only a writer that opens the published file in place can hold its lock: wait briefly, then skip
                if "lock" in str(exc).lower() and time.monotonic() < deadline:
                    time.sleep(0.2)
                    continue
                return self._unreadable(path, exc)
            except duckdb.Error as exc:
                return self._unreadable(path, exc)

    def _unreadable(self, path: Path, exc: BaseException) -> str:
        return (f"{path} is not a readable DuckDB file right now, its tables are left out; "
                f"`ngsim check --warehouse {self.wh.root}` says what is wrong ({exc})")

    def session(self) -> tuple[duckdb.DuckDBPyConnection, list[str], set[str]]:
        """A fresh locked-down session: (connection, notes, schema-qualified names of the views it shows)."""
        con = duckdb.connect(config={"autoload_known_extensions": False, "autoinstall_known_extensions": False})
        try:
            notes: list[str] = []
            attached: list[str] = []
            for alias, name in DATABASES.items():
                path = self.wh.root / name
                if not path.exists():
                    continue
                note = self._attach(con, alias, path)
                if note:
                    notes.append(note)
                else:
                    attached.append(alias)
            views: dict[tuple[str, str], str] = {}
            for alias in attached:
                rows = con.execute(sql_text("queries/attached_objects"), {"db": alias}).fetchall()
                for schema, table in rows:
                    views.setdefault((schema, table), f"{alias}.{_quote_name(schema)}.{_quote_name(table)}")
            for (schema, table), source in views.items():
                con.execute(f"create schema if not exists memory.{_quote_name(schema)}")
                con.execute(f"create or replace view memory.{_quote_name(schema)}.{_quote_name(table)} as "
                            f"select * from {source}")
            # no temp folder: DuckDB would add it (default <cwd>/.tmp) to the allowed directories by itself, so a
            # query could read, and a spilling one write, files there; a query too large for memory fails instead
            con.execute("set temp_directory = ''")
            con.execute("set allowed_directories = $dirs", {"dirs": [str(self.wh.splits_root) + os.sep]})
            con.execute("set enable_external_access = false")
            con.execute("set lock_configuration = true")
        except BaseException:
            con.close()
            raise
        return con, notes, {f"{s}.{t}" for s, t in views}

    # -- queries -------------------------------------------------------------------------------------
    def _run(self, sql: str, fetch):
        statements = checked_statements(sql)
        con, notes, _ = self.session()
        try:
            for st in statements[:-1]:
                con.execute(st).fetchall()
            rel = con.sql(statements[-1])
            return fetch(rel), notes
        finally:
            con.close()

    def query(self, sql: str, max_rows: int | None = None) -> QueryResult:
        """Runs the queries of ``sql`` against the newest published snapshot of both files (the last one's rows)."""

        def fetch(rel):
            if rel is None:
                return [], []
            rows = rel.fetchall() if max_rows is None else rel.limit(max_rows + 1).fetchall()
            return list(rel.columns), rows

        (columns, rows), notes = self._run(sql, fetch)
        truncated = max_rows is not None and len(rows) > max_rows
        return QueryResult(columns, rows[:max_rows] if truncated else rows, truncated, notes)

    def query_frame(self, sql: str, limit: int | None = None) -> tuple[pl.DataFrame, list[str]]:
        """All rows (or the first ``limit``) of the last query of ``sql`` as a Polars frame, and the notes."""

        def fetch(rel):
            if rel is None:
                return pl.DataFrame()
            return rel.pl() if limit is None else rel.limit(limit).pl()

        return self._run(sql, fetch)

    def tables(self) -> list[str]:
        """Schema-qualified names of every table the session shows."""
        con, _, views = self.session()
        con.close()
        return sorted(views)


# -- CLI -------------------------------------------------------------------------------------------------
HELP = """Statements end with ';'. Meta commands: .tables  .help  .quit
Tables: raw.*, staging.*, features.*, splits.*, meta.step_keys (ngsim.duckdb), eval.runs, eval.results
(eval.duckdb), always from the last completed run. Read-only: queries only (SELECT, WITH, DESCRIBE, SHOW,
SUMMARIZE, EXPLAIN); read_parquet() reaches the published splits/ folder and nothing else.
To save a result: ngsim sql "SELECT ..." --out FILE --format csv|parquet|json"""


def _print_result(console, res: QueryResult, elapsed: float) -> None:
    for note in res.notes:
        console.print(f"[yellow]note:[/] {note}", highlight=False)
    if not res.columns:
        console.print(f"ok ({elapsed:.2f} s)")
        return
    table = Table(show_lines=False, header_style="bold")
    for c in res.columns:
        table.add_column(c, overflow="fold")
    for row in res.rows:
        table.add_row(*("NULL" if v is None else str(v) for v in row))
    console.print(table)
    more = " (more rows not shown; add a LIMIT or an aggregate)" if res.truncated else ""
    console.print(f"{len(res.rows)} rows{more} ({elapsed:.2f} s)", highlight=False)


def _cell(value: object) -> str:
    return "NULL" if value is None else str(value)


def plain_table(res: QueryResult) -> str:
    """The rows as aligned plain text (a header, a dashed rule, one line per row): no box, no colour, no footer."""
    cells = [[_cell(v).replace("\n", "\\n") for v in row] for row in res.rows]
    widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(res.columns)]
    lines = [res.columns, ["-" * w for w in widths], *cells]
    return "".join("  ".join(c.ljust(w) for c, w in zip(line, widths)).rstrip() + "\n" for line in lines)


def markdown_table(res: QueryResult) -> str:
    """The rows as a GitHub-flavoured Markdown table; numeric columns right-aligned, NULL as an empty cell."""

    def esc(value: object) -> str:
        return "" if value is None else str(value).replace("|", "\\|").replace("\n", "<br>")

    numeric = [all(isinstance(r[i], (int, float)) and not isinstance(r[i], bool) for r in res.rows
                   if r[i] is not None) and bool(res.rows) for i in range(len(res.columns))]
    lines = ["| " + " | ".join(esc(c) for c in res.columns) + " |",
             "|" + "|".join("---:" if n else "---" for n in numeric) + "|"]
    lines += ["| " + " | ".join(esc(v) for v in row) + " |" for row in res.rows]
    return "\n".join(lines) + "\n"


def render(insp: Inspector, sql: str, fmt: str, max_rows: int | None) -> tuple[str, bool, list[str]]:
    """(the text `ngsim sql` prints for ``fmt`` other than the terminal table, whether rows were cut at
    ``max_rows``, the session's notes)."""
    if fmt in ("csv", "json"):
        frame, notes = insp.query_frame(sql, None if max_rows is None else max_rows + 1)
        truncated = max_rows is not None and frame.height > max_rows
        if truncated:
            frame = frame.head(max_rows)
        if fmt == "csv":
            return (frame.write_csv() if frame.width else ""), truncated, notes
        return frame.write_json() + "\n", truncated, notes
    res = insp.query(sql, max_rows=max_rows)
    if not res.columns:
        return "", False, res.notes
    return (markdown_table(res) if fmt == "markdown" else plain_table(res)), res.truncated, res.notes


def _print_plain(errors, insp: Inspector, sql: str, fmt: str, max_rows: int | None) -> bool:
    """Prints the result of ``sql`` to stdout as ``fmt``, nothing else (notes and a cut go to stderr)."""
    try:
        text, truncated, notes = render(insp, sql, fmt, max_rows)
    except (duckdb.Error, SqlRefused, pl.exceptions.PolarsError) as exc:
        _error(errors, exc)
        return False
    for note in notes:
        errors.print(f"note: {note}", highlight=False, soft_wrap=True)
    try:
        sys.stdout.write(text)
        sys.stdout.flush()
    except BrokenPipeError:  # `ngsim sql ... | head`: the reader has what it wants
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return True
    if truncated:
        errors.print(f"note: only the first {max_rows} rows are shown (--max-rows {max_rows})", highlight=False)
    return True


def _error(console, exc: BaseException) -> None:
    console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)


def _run_one(console, insp: Inspector, sql: str, max_rows: int) -> bool:
    t0 = time.perf_counter()
    try:
        res = insp.query(sql, max_rows=max_rows)
    except (duckdb.Error, SqlRefused) as exc:
        _error(console, exc)
        return False
    _print_result(console, res, time.perf_counter() - t0)
    return True


def _save_one(console, insp: Inspector, sql: str, target: Path, fmt: str) -> bool:
    t0 = time.perf_counter()
    try:
        frame, notes = insp.query_frame(sql)
        write_result(frame, target, fmt)
    except (duckdb.Error, SqlRefused, pl.exceptions.PolarsError, OSError) as exc:
        _error(console, exc)
        return False
    for note in notes:
        console.print(f"[yellow]note:[/] {note}", highlight=False)
    console.print(f"{frame.height} rows x {frame.width} columns written to {target} ({fmt}, "
                  f"{time.perf_counter() - t0:.2f} s)", highlight=False)
    return True


def interactive(insp: Inspector, console, max_rows: int) -> None:
    console.print(f"ngsim sql over {insp.wh.root}\n{HELP}", highlight=False)
    buffer: list[str] = []
    while True:
        try:
            line = input("ngsim> " if not buffer else "   ...> ")
        except EOFError:
            break
        except KeyboardInterrupt:
            buffer.clear()
            console.print()
            continue
        stripped = line.strip()
        if not buffer and stripped.startswith("."):
            cmd = stripped.split()[0]
            if cmd in (".quit", ".exit", ".q"):
                break
            if cmd == ".tables":
                console.print("\n".join(insp.tables()) or "(no tables published yet)")
            else:
                console.print(HELP, highlight=False)
            continue
        if stripped:
            buffer.append(line)
        if stripped.endswith(";"):
            _run_one(console, insp, "\n".join(buffer), max_rows)
            buffer.clear()


def stdout_is_terminal() -> bool:
    return sys.stdout.isatty()


def sql_command(query: str | None, warehouse: Path, max_rows: int | None = None, out: Path | None = None,
                fmt: str | None = None) -> None:
    """`ngsim sql [QUERY] [--format table|csv|json|markdown] [--max-rows N] [--out FILE --format
    csv|parquet|json]`: one statement (or those piped in), or an interactive prompt when none is given and stdin
    is a terminal. On a terminal, ``table`` is box-drawn with a footer and rows are capped at
    :data:`TERMINAL_MAX_ROWS`; piped, stdout gets only the rows (plain text for ``table``), uncapped unless
    ``max_rows`` is given. ``fmt`` defaults to ``table`` on stdout and ``csv`` with ``out``."""
    console = Console()
    errors = Console(stderr=True)
    terminal = stdout_is_terminal()
    if max_rows is None and terminal:
        max_rows = TERMINAL_MAX_ROWS
    try:
        if max_rows is not None and max_rows < 0:
            raise SqlRefused(f"--max-rows {max_rows}: expected 0 or more rows")
        if out is None and fmt is not None and fmt not in STDOUT_FORMATS:
            raise SqlRefused(f"--format {fmt!r} without --out: expected one of {', '.join(STDOUT_FORMATS)} "
                             "(parquet is written only to a file: add --out FILE)")
        insp = Inspector(warehouse)
        target = check_out_path(out, insp.wh.root, fmt or "csv") if out is not None else None
    except (WarehouseError, SqlRefused) as exc:
        _error(errors, exc)
        raise typer.Exit(1)
    with insp:
        if query is None and (target is not None or not sys.stdin.isatty()):
            query = sys.stdin.read()
            if not query.strip():
                if target is not None:
                    _error(errors, "--out needs a query (as the argument or on stdin)")
                    raise typer.Exit(1)
                return
        if query is None:
            interactive(insp, console, TERMINAL_MAX_ROWS if max_rows is None else max_rows)
        elif target is not None:
            if not _save_one(errors, insp, query, target, fmt or "csv"):
                raise typer.Exit(1)
        elif (fmt or "table") == "table" and terminal:
            if not _run_one(console, insp, query, max_rows):
                raise typer.Exit(1)
        elif not _print_plain(errors, insp, query, fmt or "table", max_rows):
            raise typer.Exit(1)
