"""Test helper: raw.trajectories tables built by hand (columns of schemas.raw.RAW_COLUMNS) in a fresh DuckDB file,
plus a raw.ingest_log row per source file (all its columns), so the stages can run on rows that come from no file."""

from __future__ import annotations

import hashlib
from datetime import datetime
from pathlib import Path

import duckdb
import numpy as np
import polars as pl

from pipelines.ingest import INGEST_VERSION
from schemas.raw import DATASETS, INGEST_LOG_COLUMNS, RAW_COLUMNS
from schemas.warehouse import create_database

_POLARS = {"TINYINT": pl.Int8, "SMALLINT": pl.Int16, "INTEGER": pl.Int32, "BIGINT": pl.Int64,
           "DOUBLE": pl.Float64, "VARCHAR": pl.String}


def raw_frame(rows: pl.DataFrame) -> pl.DataFrame:
    """Completes a frame holding at least dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id (and
    optionally line_number, in physical line order per dataset) to the full raw column set."""
    n = rows.height
    out = {}
    ds = rows["dataset_id"].cast(pl.Int64)
    for name, sql_type in RAW_COLUMNS.items():
        if name in rows.columns:
            out[name] = rows[name].cast(_POLARS[sql_type])
        elif name == "location":
            out[name] = ds.replace_strict({k: v[0] for k, v in DATASETS.items()}, return_dtype=pl.String)
        elif name == "period":
            out[name] = ds.replace_strict({k: v[1] for k, v in DATASETS.items()}, return_dtype=pl.String)
        elif name == "source_file":
            out[name] = ds.replace_strict({k: v[2] for k, v in DATASETS.items()}, return_dtype=pl.String)
        elif name == "line_number":
            out[name] = pl.Series(np.arange(1, n + 1), dtype=pl.Int32)
        elif name in ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement"):
            out[name] = pl.Series([None] * n, dtype=pl.Int16)
        else:
            out[name] = pl.Series(np.zeros(n), dtype=pl.Float64).cast(_POLARS[sql_type])
    return pl.DataFrame(out)


def write_raw(db_path: Path, rows: pl.DataFrame, layout: str = "fhwa-txt") -> Path:
    """A fresh warehouse DuckDB file at ``db_path`` whose raw.trajectories holds ``rows`` (completed), every
    file logged in raw.ingest_log as of ``layout``."""
    create_database(db_path)
    raw = raw_frame(rows)
    cols = ", ".join(f"{c} {t}" for c, t in RAW_COLUMNS.items())
    con = duckdb.connect(str(db_path))
    try:
        con.execute("create schema raw")
        con.execute(f"create table raw.trajectories ({cols})")
        con.register("rows_in", raw)
        con.execute("insert into raw.trajectories select * from rows_in")
        log = (
            raw.group_by("source_file")
            .agg(pl.len().alias("rows"), pl.col("dataset_id").unique().sort().cast(pl.String).str.join(","))
            .sort("source_file")
        )
        con.execute(f"create table raw.ingest_log ({', '.join(f'{c} {t}' for c, t in INGEST_LOG_COLUMNS.items())})")
        for source_file, rows, dataset_ids in log.iter_rows():
            digest = hashlib.sha256(source_file.encode()).hexdigest()  # a stand-in: these rows come from no file
            con.execute(
                f"insert into raw.ingest_log values ({', '.join('?' * len(INGEST_LOG_COLUMNS))})",
                [source_file, digest, 0, layout, INGEST_VERSION, rows, 0, 0, rows, "", dataset_ids, 0.0,
                 datetime(2026, 1, 1)],
            )
    finally:
        con.close()
    return db_path
