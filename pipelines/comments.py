"""``COMMENT ON`` descriptions of every table, view and column of ``ngsim.duckdb``, generated from the Pandera
schemas, so that DuckDB's CLI (``duckdb_tables().comment``, ``duckdb_columns().comment``) and GUI clients
(DBeaver, DuckDB UI) describe the warehouse.

A table's description is the docstring of the schema model that names it (``"raw.trajectories ..."``), with
the reST markup removed. A column's description is the field's Pandera ``description`` where one is set, else
what the schema says about it: its type, whether it may be null, and its checks (``in [1, 9]``,
``one of 1, 2, 3``, ``matches ^[0-9a-f]{64}$``); for raw.trajectories the unit of :data:`schemas.raw.RANGES`
is added. Tables the schemas do not model (``meta.*``, ``splits.tracks``) get the text of
:data:`OTHER_TABLES` (and ``splits.tracks`` its columns from :data:`COLUMN_MODELS`). Comments are catalog metadata only: no row changes, and the content hashes of
:mod:`pipelines.integrity` (which hash rows) and the step keys stay what they were.
"""

from __future__ import annotations

import inspect
import re

import duckdb
import pandera.polars as pa

import schemas.features
import schemas.raw
import schemas.splits
import schemas.staging
from pipelines.versions import sql_text

SCHEMA_MODULES = (schemas.raw, schemas.staging, schemas.features, schemas.splits)
OTHER_TABLES = {
    "meta.step_keys": ("One row per ETL step: the key (inputs + code) of its last completed run; a step whose key "
                       "is unchanged is skipped.",
                       {"step": "the step's name", "key": "SHA-256 of the step's inputs, code and options",
                        "tables": "the tables the step wrote (JSON list)", "reports": "its stage reports (JSON)",
                        "recorded_utc": "when the step completed (UTC)"}),
    "meta.provenance": ("One row: the provenance JSON of the ingested files (simulator or real), copied into the "
                        "split manifest.", {"provenance": "JSON: source (simulator | real), simulator, files"}),
    "splits.tracks": ("View: every staged row of each split's vehicles (feet, 0.1 s frames), as published in "
                      "<split>/tracks.parquet.", {}),
}
"""Tables the schemas do not model: (description, {column: description})."""
COLUMN_MODELS = {"splits.tracks": (schemas.splits.SplitTrack, schemas.splits.SplitSamples)}
"""Tables whose columns are described by other models (the first that has the column)."""
_NAME = re.compile(r"^\s*([a-z_]+\.[a-z_]+)\b")
_MARKUP = re.compile(r":(?:class|data|func|mod):`~?([^`]+)`|``([^`]+)``")


def _plain(text: str) -> str:
    text = _MARKUP.sub(lambda m: m.group(1) or m.group(2), inspect.cleandoc(text))
    return " ".join(text.split())


def table_models() -> dict[str, type[pa.DataFrameModel]]:
    """``{"schema.table": model}`` for every schema model whose docstring starts with the table it describes."""
    out = {}
    for module in SCHEMA_MODULES:
        for obj in vars(module).values():
            if (inspect.isclass(obj) and issubclass(obj, pa.DataFrameModel) and obj.__module__ == module.__name__
                    and obj.__doc__ and (m := _NAME.match(obj.__doc__))):
                out.setdefault(m.group(1), obj)
    return out


def _check_text(check) -> str:
    stats = check.statistics or {}
    if check.name == "in_range":
        return f"in [{stats.get('min_value')}, {stats.get('max_value')}]"
    if check.name == "isin":
        return "one of " + ", ".join(map(str, stats.get("allowed_values", [])))
    if check.name == "str_matches":
        return f"matches {stats.get('pattern')}"
    if check.name == "str_length":
        return f"length >= {stats.get('min_value')}" if stats.get("max_value") is None else \
            f"length in [{stats.get('min_value')}, {stats.get('max_value')}]"
    symbols = {"greater_than_or_equal_to": ">=", "greater_than": ">", "less_than_or_equal_to": "<=",
               "less_than": "<", "equal_to": "=", "not_equal_to": "!="}
    if check.name in symbols and len(stats) == 1:
        return f"{symbols[check.name]} {next(iter(stats.values()))}"
    return check.name.replace("_", " ")


def column_text(table: str, column) -> str:
    """The description of one Pandera column of ``table``."""
    if column.description:
        return column.description
    parts = [str(column.dtype) + (", may be null" if column.nullable else "")]
    parts += [_check_text(c) for c in column.checks]
    if column.unique:
        parts.append("unique")
    text = "; ".join(parts)
    unit = schemas.raw.RANGES.get(column.name) if table == "raw.trajectories" else None
    return f"{text} ({unit[2]})" if unit and unit[2] else text


def comments(con: duckdb.DuckDBPyConnection) -> list[tuple[str, str, str | None, str]]:
    """(kind TABLE|VIEW, "schema.table", column or None, text) for every table, view and column of the
    connection's database that the schemas (or :data:`OTHER_TABLES`) describe."""
    objects = con.execute(sql_text("queries/catalog_objects")).fetchall()
    models = table_models()
    out = []
    for kind, schema, table in objects:
        name = f"{schema}.{table}"
        model = models.get(name)
        text, fixed = OTHER_TABLES.get(name, (None, {}))
        if model is None and text is None:
            continue
        out.append((kind, name, None, text or _plain(model.__doc__)))
        schemas_of = [m.to_schema().columns for m in COLUMN_MODELS.get(name, (model,) if model else ())]
        for col, _ in con.execute(sql_text("queries/table_columns"), {"schema": schema, "table": table}).fetchall():
            field = next((c for columns in schemas_of for key, c in columns.items()
                          if key == col or (c.regex and re.fullmatch(key, col))), None)
            if field is not None:
                out.append((kind, name, col, column_text(name, field)))
            elif col in fixed:
                out.append((kind, name, col, fixed[col]))
    return out


def _quote(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def write_comments(con: duckdb.DuckDBPyConnection) -> int:
    """Writes every description of :func:`comments` with ``COMMENT ON``; returns how many."""
    found = comments(con)
    for kind, name, column, text in found:
        target = ".".join(map(_quote, name.split(".")))
        if column is None:
            con.execute(f"comment on {kind} {target} is {_literal(text)}")
        else:
            con.execute(f"comment on column {target}.{_quote(column)} is {_literal(text)}")
    return len(found)
