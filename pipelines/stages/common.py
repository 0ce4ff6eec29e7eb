"""What every stage shares: the SQL files of sql/, a short-lived connection to the build copy of the warehouse,
writing a table whole or not at all, and Pandera validation with errors that name the table."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import duckdb
import polars as pl
from pandera.errors import SchemaError, SchemaErrors

from pipelines.versions import sql_text  # the one loader of sql/ (stdlib only, so `ngsim sql` can use it too)


class StageError(RuntimeError):
    """A stage's input or output broke its contract; the message names the table, the rows and the rule."""


def connect(db_path: Path | str = ":memory:", read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """The one way the ETL opens a DuckDB file: no progress bar (it would print into a flow's or a test's
    output). Use it as ``with connect(path) as con:``; the connection closes when the block ends."""
    con = duckdb.connect(str(db_path), read_only=read_only)
    con.execute("set enable_progress_bar = false")
    return con


def count(con: duckdb.DuckDBPyConnection, table: str) -> int:
    return con.execute(f"select count(*) from {table}").fetchall()[0][0]


def table_type(con: duckdb.DuckDBPyConnection, table: str) -> str | None:
    """'BASE TABLE' or 'VIEW' for ``table`` (``schema.name``), None when there is none."""
    schema, name = table.split(".")
    rows = con.execute(sql_text("queries/table_type"), {"schema": schema, "name": name}).fetchall()
    return rows[0][0] if rows else None


def table_exists(con: duckdb.DuckDBPyConnection, table: str) -> bool:
    return table_type(con, table) is not None


def require_table(con: duckdb.DuckDBPyConnection, table: str, stage: str) -> None:
    if not table_exists(con, table):
        raise StageError(f"stage {stage!r} reads {table}, which does not exist in this warehouse; run the stages in order")


STAGING_ORDER = ("dataset_id", "vehicle_id", "frame_id", "line_number")
"""The order staging.trajectories is written in, and the order the feature stages work in."""


def is_sorted_by(frame: pl.DataFrame, keys: tuple[str, ...]) -> bool:
    """True when ``frame`` is in ascending lexicographic order of ``keys``."""
    if frame.height < 2:
        return True
    before = pl.lit(False)
    equal = pl.lit(True)
    for k in keys:
        prev = pl.col(k).shift(1)
        before = before | (equal & (prev < pl.col(k)))
        equal = equal & (prev == pl.col(k))
    return bool(frame.select((before | equal).slice(1).all()).item())


def read_in_order(con: duckdb.DuckDBPyConnection, table: str, columns: list[str],
                  keys: tuple[str, ...] = STAGING_ORDER, where: str = "true") -> pl.DataFrame:
    """``columns`` of ``table`` in ``keys`` order. Tables written with an ORDER BY come back in that order
    (DuckDB keeps insertion order for plain scans), so the sort a SELECT ... ORDER BY would always pay is done
    only when the check finds the rows out of order."""
    missing = [k for k in keys if k not in columns]
    if missing:
        raise ValueError(f"read_in_order({table}): the order keys {missing} must be among the columns read")
    return in_order(con.sql(f"select {', '.join(columns)} from {table} where {where}").pl(), keys)


def in_order(frame: pl.DataFrame, keys: tuple[str, ...] = STAGING_ORDER) -> pl.DataFrame:
    """``frame`` in ``keys`` order: itself when the check finds it so already, else sorted."""
    return frame if is_sorted_by(frame, keys) else frame.sort(list(keys))


def validate(model, frame: pl.DataFrame, table: str) -> None:
    """Validates ``frame`` (the content of ``table``) against the Pandera ``model``; raises StageError naming
    the table, the failing checks and a few failing values."""
    try:
        model.validate(frame, lazy=True)
    except (SchemaError, SchemaErrors) as exc:
        raise StageError(f"{table} breaks its schema {model.__name__}: {_summary(exc)}") from exc


def _summary(exc: Exception) -> str:
    cases = getattr(exc, "failure_cases", None)
    if isinstance(cases, pl.DataFrame) and cases.height:
        cols = [c for c in ("column", "check", "failure_case", "index") if c in cases.columns]
        head = cases.select(pl.col(cols).cast(pl.String)).head(5).rows()
        return f"{cases.height} failure case(s), first: {head}"
    return str(exc)[:2000]


def replace_table_from_sql(con: duckdb.DuckDBPyConnection, table: str, select_sql: str, params: dict | None = None) -> None:
    """``create or replace table`` from a SELECT; callers wrap it in a transaction with the validation."""
    schema = table.split(".")[0]
    con.execute(f"create schema if not exists {schema}")
    con.execute(f"create or replace table {table} as {select_sql}", params or {})


def build_validated_table(con: duckdb.DuckDBPyConnection, table: str, select_sql: str, model,
                          params: dict | None = None,
                          then: Callable[[duckdb.DuckDBPyConnection], None] | None = None) -> pl.DataFrame:
    """Replaces ``table`` from a SELECT and validates it with ``model`` in one transaction: a table that fails
    its schema is rolled back and the previous one stays. ``then`` runs in the same transaction (views over
    the table). Returns the validated rows."""
    con.execute("begin transaction")
    try:
        replace_table_from_sql(con, table, select_sql, params)
        frame = con.sql(f"select * from {table}").pl()
        validate(model, frame, table)
        if then is not None:
            then(con)
        con.execute("commit")
    except BaseException:
        con.execute("rollback")
        raise
    return frame


def replace_view(con: duckdb.DuckDBPyConnection, view: str, select_sql: str) -> None:
    """``create or replace view``; a table of the same name (left by an older warehouse layout) is dropped."""
    schema = view.split(".")[0]
    con.execute(f"create schema if not exists {schema}")
    if table_type(con, view) not in (None, "VIEW"):
        con.execute(f"drop table {view}")
    con.execute(f"create or replace view {view} as {select_sql}")


def replace_table_from_frame(con: duckdb.DuckDBPyConnection, table: str, frame: pl.DataFrame) -> None:
    """Writes a validated Polars frame as ``table`` in one transaction (whole or not at all)."""
    schema = table.split(".")[0]
    con.execute("begin transaction")
    try:
        con.execute(f"create schema if not exists {schema}")
        con.register("stage_frame", frame)
        con.execute(f"create or replace table {table} as select * from stage_frame")
        con.unregister("stage_frame")
        con.execute("commit")
    except BaseException:
        con.execute("rollback")
        raise


class Timer:
    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.t0
