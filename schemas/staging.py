"""staging.trajectories: one row per distinct raw row, the reference's six columns (spec 2.1), per vehicle in
frame order. Feet (local_x lateral, local_y longitudinal, float32 as the reference casts to single), frames.

Sorted by (dataset_id, vehicle_id, frame_id, line_number). ``row_pos`` is the 0-based position of the row in its
vehicle's track (the reference's row index minus one), ``vehicle_rows`` the track's length. (dataset_id,
vehicle_id, frame_id) is not unique: rows of one vehicle and frame that differ in any source column are kept,
as the reference keeps them; exact duplicates are collapsed and counted in ``copies``.
"""

from __future__ import annotations

import numpy as np
import pandera.polars as pa
import polars as pl

US101_DATASETS = (1, 2, 3)
US101_MAX_LANE = 6
"""preprocess_data.m L49-51: US-101 lanes >= 6 (auxiliary lane and ramps) become 6."""


def row_key_unique_expr() -> pl.Expr:
    """True for rows whose (dataset_id, line_number) occurs once."""
    return _row_key().is_duplicated().not_()


def _row_key() -> pl.Expr:
    return pl.col("dataset_id").cast(pl.Int64) * (1 << 32) + pl.col("line_number").cast(pl.Int64)


KEY_MAP_MAX = 1 << 28
"""Largest (dataset, line) key range checked with a presence map (one byte per key); wider ranges count distinct
keys instead."""


def check_row_key_unique(lf: pl.LazyFrame) -> bool | pl.LazyFrame:
    """The (dataset_id, line_number) uniqueness check of a table: True when every key occurs once, else the
    per-row result, so that the failure names the repeated rows. The keys are marked in a presence map over
    their range (line numbers are dense): 0.15 s at 10 M rows, where counting distinct keys takes 1.1-1.6 s;
    a key range wider than :data:`KEY_MAP_MAX`, or a null key, is counted the general way."""
    keys = lf.select("dataset_id", "line_number").collect()
    if keys.height == 0:
        return True
    if keys.null_count().sum_horizontal().item() == 0:
        ds = keys["dataset_id"].to_numpy()
        line = keys["line_number"].to_numpy()
        first_ds, first_line = int(ds.min()), int(line.min())
        span = int(line.max()) - first_line + 1
        size = (int(ds.max()) - first_ds + 1) * span
        if size <= KEY_MAP_MAX:
            seen = np.zeros(size, dtype=bool)
            seen[(ds.astype(np.int64) - first_ds) * span + (line.astype(np.int64) - first_line)] = True
            if int(np.count_nonzero(seen)) == keys.height:
                return True
            return lf.select(row_key_unique_expr())
    if keys.select(_row_key().n_unique() == pl.len()).item():
        return True
    return lf.select(row_key_unique_expr())


class RowKeyed(pa.DataFrameModel):
    """Base of every table whose rows are identified by (dataset_id, line_number): its uniqueness check.
    Shared checks keep method name = check name: pandera names an inherited check after its method when
    the same check is built for a second model."""

    @pa.dataframe_check(name="row_key_unique")
    def row_key_unique(cls, data: pa.PolarsData) -> pl.LazyFrame:
        """(dataset_id, line_number) identifies a row."""
        return check_row_key_unique(data.lazyframe)


class StagedTrajectory(RowKeyed):
    """staging.trajectories."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    """0 means "empty cell" in the neighbour grid, so no vehicle may carry it."""
    frame_id: pl.Int32 = pa.Field(ge=0)
    local_x: pl.Float32 = pa.Field()
    local_y: pl.Float32 = pa.Field()
    lane_id: pl.Int8 = pa.Field(ge=1)
    """Capped lane (US-101 >= 6 -> 6)."""
    raw_lane_id: pl.Int8 = pa.Field(ge=1)
    line_number: pl.Int32 = pa.Field(ge=1)
    """First physical line of the row in its source file."""
    last_line_number: pl.Int32 = pa.Field(ge=1)
    """Last physical line among its exact copies (the copy the reference visits last)."""
    copies: pl.Int32 = pa.Field(ge=1)
    row_pos: pl.Int32 = pa.Field(ge=0)
    vehicle_rows: pl.Int32 = pa.Field(ge=1)

    class Config:
        strict = True
        coerce = False

    @pa.dataframe_check(name="positions_coherent")
    def positions_coherent(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return data.lazyframe.select(
            (pl.col("row_pos") < pl.col("vehicle_rows")) & (pl.col("last_line_number") >= pl.col("line_number"))
        )

    @pa.dataframe_check(name="finite_positions_ft")
    def finite_positions(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return data.lazyframe.select(pl.col("local_x").is_finite() & pl.col("local_y").is_finite())

    @pa.dataframe_check(name="us101_lane_capped")
    def us101_lane_capped(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return data.lazyframe.select(
            ~pl.col("dataset_id").is_in(US101_DATASETS) | (pl.col("lane_id") <= US101_MAX_LANE)
        )
