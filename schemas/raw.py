"""raw.trajectories: every row of every ingested NGSIM freeway file, with its provenance.

One row per source line (FHWA ``.txt``/``.csv``) or per freeway row of the data.transportation.gov combined CSV.
Units are NGSIM's: feet, ft/s, ft/s², frames of 0.1 s, Global_Time in ms since 1970-01-01.

Key: (source_file, line_number). (dataset_id, vehicle_id, frame_id) is *not* unique: exact duplicate rows
occur in the real US-101 export and are kept here (staging removes them).

dataset_id follows the reference order (spec section 1): 1-3 US-101 07:50/08:05/08:20, 4-6 I-80
16:00/17:00/17:15.
"""

from __future__ import annotations

import pandera.polars as pa
import polars as pl

from schemas.headers import DATAGOV_HEADER, DATASETS, FHWA_HEADER, LAYOUTS  # noqa: F401 - part of this contract

# Column contract shared by ingestion (writer) and staging (reader): name -> DuckDB type, in table order.
PROVENANCE_COLUMNS: dict[str, str] = {
    "dataset_id": "TINYINT",  # 1..6, reference order
    "location": "VARCHAR",  # 'us-101' | 'i-80'
    "period": "VARCHAR",  # e.g. '0750am-0805am', '0400-0415'
    "source_file": "VARCHAR",  # file name as found in the raw folder
    "line_number": "INTEGER",  # 1-based physical line in source_file (header = line 1 for CSV)
}
SOURCE_COLUMNS: dict[str, str] = {
    "vehicle_id": "INTEGER",
    "frame_id": "INTEGER",
    "total_frames": "INTEGER",
    "global_time": "BIGINT",  # ms since epoch
    "local_x": "DOUBLE",  # ft, lateral, front centre from the left edge of the section
    "local_y": "DOUBLE",  # ft, longitudinal, front centre from the entry edge
    "global_x": "DOUBLE",  # ft, CA State Plane
    "global_y": "DOUBLE",
    "v_length": "DOUBLE",  # ft
    "v_width": "DOUBLE",  # ft
    "v_class": "TINYINT",  # 1 motorcycle, 2 auto, 3 truck
    "v_vel": "DOUBLE",  # ft/s
    "v_acc": "DOUBLE",  # ft/s²
    "lane_id": "TINYINT",
    # Only in the combined CSV; NULL on freeway rows and in FHWA files.
    "o_zone": "SMALLINT",
    "d_zone": "SMALLINT",
    "int_id": "SMALLINT",
    "section_id": "SMALLINT",
    "direction": "SMALLINT",
    "movement": "SMALLINT",
    "preceding": "INTEGER",  # vehicle id, 0 = none
    "following": "INTEGER",  # vehicle id, 0 = none
    "space_headway": "DOUBLE",  # ft, front to front
    "time_headway": "DOUBLE",  # s, 9999.99 when own speed is 0
}
RAW_COLUMNS: dict[str, str] = {**PROVENANCE_COLUMNS, **SOURCE_COLUMNS}


# ---------------------------------------------------------------------------------------------------------------
# Ingestion's own tables and the Pandera models that guard all three (checked on every ingest).

FREEWAY_LOCATIONS = ("us-101", "i-80")

# raw.rejects: one row per unparsable cell (or per line, for a wrong field count); 1-based physical lines.
REJECT_COLUMNS: dict[str, str] = {
    "source_file": "VARCHAR",
    "line_number": "INTEGER",
    "column_name": "VARCHAR",  # source spelling of the column, or '(line)' / '(field N)' for a field count
    "value": "VARCHAR",  # the offending text, NULL when the field is missing
    "reason": "VARCHAR",  # what was found and what was expected
    "line": "VARCHAR",  # the line as read (first 300 characters)
}

# raw.ingest_log: one row per file currently in the raw folder, from its latest ingest.
INGEST_LOG_COLUMNS: dict[str, str] = {
    "source_file": "VARCHAR",
    "sha256": "VARCHAR",
    "size_bytes": "BIGINT",
    "layout": "VARCHAR",  # a key of LAYOUTS
    "ingest_version": "VARCHAR",  # hash of the parser code; a file parsed by other code is parsed again
    "rows_read": "BIGINT",  # data lines (blank lines and the header excluded)
    "rows_rejected": "BIGINT",  # lines with at least one reject
    "rows_skipped": "BIGINT",  # rows of non-freeway locations (combined CSV)
    "rows_loaded": "BIGINT",  # rows in raw.trajectories = read - rejected - skipped
    "skipped_locations": "VARCHAR",  # e.g. 'lankershim:123,peachtree:10000'; '' when none
    "dataset_ids": "VARCHAR",  # e.g. '1' (FHWA) or '1,2,3,4,5,6' (combined); '' when none
    "duration_s": "DOUBLE",  # parse time, s
    "ingested_at": "TIMESTAMP",  # UTC
}

_PERIODS = sorted({period for _, period, _ in DATASETS.values()})

# Realistic bounds of every source column, inclusive: (low, high, unit and why). Ingestion refuses a row outside
# them at parse time, naming file, line and column (pipelines.layouts.check_bounds); RawTrajectory enforces the
# same bounds. Site facts from shared/spec/ngsim-traffic-facts.md (S3 = the NGSIM data dictionary).
RANGES: dict[str, tuple[float, float, str]] = {
    "vehicle_id": (1, 100_000, "an id; real files number up to a few thousand vehicles per file"),
    "frame_id": (0, 1_000_000, "0.1 s frames; a 15-min file spans about 9,000-12,000"),
    "total_frames": (1, 1_000_000, "frames of the vehicle's track"),
    "global_time": (1_104_537_600_000, 1_136_073_600_000, "ms since 1970: the NGSIM recordings are in 2005 (UTC)"),
    "local_x": (-50.0, 200.0, "ft from the section's left edge; the sections are 58-72 ft wide plus ramps"),
    "local_y": (-100.0, 3_000.0, "ft from the entry edge; the sections are 1,640 ft (I-80) and 2,100 ft (US-101)"),
    "global_x": (5_000_000.0, 7_500_000.0, "ft, CA State Plane (NAD83), the two sites' region"),
    "global_y": (1_000_000.0, 3_000_000.0, "ft, CA State Plane (NAD83), the two sites' region"),
    "v_length": (0.5, 150.0, "ft"),
    "v_width": (0.5, 30.0, "ft"),
    "v_class": (1, 3, "1 motorcycle, 2 auto, 3 truck"),
    "v_vel": (0.0, 200.0, "ft/s (136 mph)"),
    "v_acc": (-50.0, 50.0, "ft/s² (about 1.5 g; real data saturates at ±11.2)"),
    "lane_id": (1, 9, "lanes 1-6 with ramps 7-8 at US-101, 1-7 at I-80"),
    "preceding": (0, 100_000, "a vehicle id, 0 = none"),
    "following": (0, 100_000, "a vehicle id, 0 = none"),
    "space_headway": (0.0, 10_000.0, "ft, front to front"),
    "time_headway": (0.0, 10_000.0, "s; 9999.99 when the own speed is 0"),
}
"""Columns without an entry (the combined CSV's zone and movement codes) are kept as they come."""


def _bounded(column: str) -> pa.Field:
    low, high, _ = RANGES[column]
    return pa.Field(in_range={"min_value": low, "max_value": high})


class RawTrajectory(pa.DataFrameModel):
    """raw.trajectories (feet, ft/s, ft/s², 0.1 s frames). Beyond types and the key, every source column is
    held to the realistic bounds of :data:`RANGES` (non-finite numbers never pass); raw keeps what the file says
    otherwise, staging cleans."""

    dataset_id: pl.Int8 = pa.Field(isin=list(DATASETS))
    location: pl.String = pa.Field(isin=list(FREEWAY_LOCATIONS))
    period: pl.String = pa.Field(isin=_PERIODS)
    source_file: pl.String = pa.Field(str_length={"min_value": 1})
    line_number: pl.Int32 = pa.Field(ge=1)
    vehicle_id: pl.Int32 = _bounded("vehicle_id")
    frame_id: pl.Int32 = _bounded("frame_id")
    total_frames: pl.Int32 = _bounded("total_frames")
    global_time: pl.Int64 = _bounded("global_time")
    local_x: pl.Float64 = _bounded("local_x")
    local_y: pl.Float64 = _bounded("local_y")
    global_x: pl.Float64 = _bounded("global_x")
    global_y: pl.Float64 = _bounded("global_y")
    v_length: pl.Float64 = _bounded("v_length")
    v_width: pl.Float64 = _bounded("v_width")
    v_class: pl.Int8 = pa.Field(isin=[1, 2, 3])
    v_vel: pl.Float64 = _bounded("v_vel")
    v_acc: pl.Float64 = _bounded("v_acc")
    lane_id: pl.Int8 = _bounded("lane_id")
    o_zone: pl.Int16 = pa.Field(nullable=True)
    d_zone: pl.Int16 = pa.Field(nullable=True)
    int_id: pl.Int16 = pa.Field(nullable=True)
    section_id: pl.Int16 = pa.Field(nullable=True)
    direction: pl.Int16 = pa.Field(nullable=True)
    movement: pl.Int16 = pa.Field(nullable=True)
    preceding: pl.Int32 = _bounded("preceding")
    following: pl.Int32 = _bounded("following")
    space_headway: pl.Float64 = _bounded("space_headway")
    time_headway: pl.Float64 = _bounded("time_headway")

    class Config:
        strict = True
        ordered = True
        coerce = False
        unique = ["source_file", "line_number"]

    @pa.dataframe_check
    def dataset_matches_location(cls, data: pa.PolarsData) -> pl.LazyFrame:
        """dataset ids 1-3 are US-101, 4-6 I-80."""
        return data.lazyframe.select(
            (pl.col("dataset_id") <= 3) == (pl.col("location") == "us-101")
        )


class RawReject(pa.DataFrameModel):
    """raw.rejects: what could not be parsed, where, and why."""

    source_file: pl.String = pa.Field(str_length={"min_value": 1})
    line_number: pl.Int32 = pa.Field(ge=1)
    column_name: pl.String
    value: pl.String = pa.Field(nullable=True)
    reason: pl.String = pa.Field(str_length={"min_value": 1})
    line: pl.String = pa.Field(nullable=True)

    class Config:
        strict = True
        ordered = True
        coerce = False
        unique = ["source_file", "line_number", "column_name"]


class IngestLog(pa.DataFrameModel):
    """raw.ingest_log: one row per ingested file; the counts add up (read = rejected + skipped + loaded)."""

    source_file: pl.String = pa.Field(str_length={"min_value": 1}, unique=True)
    sha256: pl.String = pa.Field(str_matches=r"^[0-9a-f]{64}$")
    size_bytes: pl.Int64 = pa.Field(ge=1)
    layout: pl.String = pa.Field(isin=list(LAYOUTS))
    ingest_version: pl.String = pa.Field(str_matches=r"^[0-9a-f]{16}$")
    rows_read: pl.Int64 = pa.Field(ge=0)
    rows_rejected: pl.Int64 = pa.Field(ge=0)
    rows_skipped: pl.Int64 = pa.Field(ge=0)
    rows_loaded: pl.Int64 = pa.Field(ge=0)
    skipped_locations: pl.String
    dataset_ids: pl.String = pa.Field(str_matches=r"^([1-6](,[1-6])*)?$")
    duration_s: pl.Float64 = pa.Field(ge=0.0)
    ingested_at: pl.Datetime

    class Config:
        strict = True
        ordered = True
        coerce = False

    @pa.dataframe_check
    def counts_add_up(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return data.lazyframe.select(
            pl.col("rows_read") == pl.col("rows_rejected") + pl.col("rows_skipped") + pl.col("rows_loaded")
        )
