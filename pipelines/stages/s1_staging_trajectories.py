"""Stage 1, staging.trajectories: the reference's columns of every distinct raw row (sql/staging/trajectories.sql)."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages.common import (
    StageError, Timer, build_validated_table, connect, count, in_order, require_table, sql_text,
)
from schemas.staging import StagedTrajectory

TABLE = "staging.trajectories"
INPUTS = ("raw.trajectories", "raw.ingest_log")
SQL = ("staging/trajectories",)
MIN_TRACK_ROWS = 31
"""preprocess_data.m L206-238 reads tracks{k,id}(1,31): a vehicle with fewer rows can never be a sample."""


def run(db_path: Path, config: EtlConfig) -> StageReport:
    timer = Timer()
    with connect(db_path) as con:
        for table in INPUTS:
            require_table(con, table, "staging")
        _check_one_file_per_dataset(con)
        rows_in = count(con, "raw.trajectories")
        frame = build_validated_table(con, TABLE, sql_text(SQL[0]), StagedTrajectory)
    rows_out = frame.height
    frame = in_order(frame)  # the run count below needs the table's order
    short = frame.filter((pl.col("row_pos") == 0) & (pl.col("vehicle_rows") < MIN_TRACK_ROWS))
    short_vehicles, short_rows = short.height, int(short["vehicle_rows"].sum())
    capped = int((frame["lane_id"] != frame["raw_lane_id"]).sum())
    # the table is in (dataset, vehicle, frame) order: a key on several rows is a run of equal keys
    same_key = (
        (pl.col("row_pos") > 0) & (pl.col("frame_id") == pl.col("frame_id").shift(1))
    )
    dup_frames = int(
        frame.select((same_key & ~same_key.shift(1, fill_value=False)).sum()).item()
    )
    del frame
    return StageReport(
        stage="staging",
        table=TABLE,
        rows_in=rows_in,
        rows_out=rows_out,
        dropped={"exact duplicate row (kept once; the reference keeps every copy)": rows_in - rows_out},
        notes={
            f"vehicles under {MIN_TRACK_ROWS} frames (kept for the grid, never samples)": int(short_vehicles),
            f"rows of vehicles under {MIN_TRACK_ROWS} frames": int(short_rows),
            "rows with US-101 lane >= 6 capped to 6": int(capped),
            "(dataset, vehicle, frame) keys on more than one distinct row": int(dup_frames),
        },
        duration_s=timer.seconds,
    )


def _check_one_file_per_dataset(con) -> None:
    """File order is (dataset, line) only while each dataset comes from one file; say so if not."""
    bad = con.execute(sql_text("queries/staging_datasets_of_several_files")).fetchall()
    if bad:
        ds, files = bad[0]
        raise StageError(
            f"raw.trajectories: dataset_id {ds} comes from several source files ({files}); "
            "staging expects one source file per dataset (its line_number is the file order)"
        )
