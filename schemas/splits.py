"""The published splits: what the model side reads. Feet and frames throughout.

Folder ``<warehouse>/splits/<version>/`` (``<version>`` named in ``splits/CURRENT``):

- ``manifest.json``: ``{"data_version": str, "created_utc": str, "protocol": str,
  "splits": {"train"|"val"|"test": {"samples": int, "track_rows": int, "vehicles": int,
  "samples_by_dataset": {"1": int, ...}, "max_vehicle_id": {"1": int, ...}}}}``.
  ``data_version`` changes exactly when the input files or the stage code change.
- ``<split>/samples.parquet``: the eligible samples of the split, one row per (dataset, vehicle, frame), in the
  reference order (dataset id, then raw-file order). Columns = the 47 columns of the reference ``traj`` matrix,
  see :data:`SAMPLE_COLUMNS`.
- ``<split>/tracks.parquet``: every staged row of the split's vehicles (before the eligibility filter), sorted
  by (dataset_id, vehicle_id, frame_id): columns dataset_id Int8, vehicle_id Int32, frame_id Int32,
  local_x Float32, local_y Float32. This is the reference ``tracks`` cell array, flattened.
- ``<split>/vehicles.parquet``: one row per (dataset_id, vehicle_id) of ``tracks.parquet``: row_start Int64
  (offset of its first row in tracks), row_count Int32, first_frame Int32, last_frame Int32,
  contiguous Boolean (frames are exactly first_frame..last_frame, one row each).

Gathering by offset arithmetic: the track row of (d, v, t) is ``row_start + (t - first_frame)`` when
``contiguous``, else the first row with that frame inside [row_start, row_start + row_count) (a vectorised
``searchsorted`` on the sorted (dataset, vehicle, frame) key). The history of a sample at row i is rows
``max(row_start, i - 30) .. i`` step 2; its future is ``i + 2 .. min(end, i + t_f + 1)`` step 2.
"""

from __future__ import annotations

import pandera.polars as pa
import polars as pl

from schemas.features import GRID_COLUMNS, grid_ids_non_negative  # GRID_COLUMNS: part of the published layout
from schemas.staging import RowKeyed
from schemas.warehouse import SPLITS

SAMPLE_COLUMNS: dict[str, str] = {
    "dataset_id": "Int8",
    "vehicle_id": "Int32",
    "frame_id": "Int32",
    "local_x": "Float32",  # ft
    "local_y": "Float32",  # ft
    "lane_id": "Int8",  # US-101 lanes >= 6 capped to 6
    "lateral": "Int8",  # 1 keep, 2 left, 3 right
    "longitudinal": "Int8",  # 1 normal, 2 braking
    **{c: "Int32" for c in GRID_COLUMNS},
}
TRACK_COLUMNS: dict[str, str] = {
    "dataset_id": "Int8",
    "vehicle_id": "Int32",
    "frame_id": "Int32",
    "local_x": "Float32",
    "local_y": "Float32",
}
VEHICLE_COLUMNS: dict[str, str] = {
    "dataset_id": "Int8",
    "vehicle_id": "Int32",
    "row_start": "Int64",
    "row_count": "Int32",
    "first_frame": "Int32",
    "last_frame": "Int32",
    "contiguous": "Boolean",
}


# -- Pandera models ------------------------------------------------------------------------------------------



def _one_split_per_vehicle(lf: pl.LazyFrame) -> bool | pl.LazyFrame:
    """True when no (dataset, vehicle) has rows in two splits (one aggregate per vehicle, half the cost of the
    per-row window), else the per-row result, so that the failure names the rows."""
    per_vehicle = lf.group_by("dataset_id", "vehicle_id").agg(pl.col("split").n_unique().alias("splits"))
    if per_vehicle.select((pl.col("splits") <= 1).all()).collect().item():
        return True
    return lf.select(pl.col("split").n_unique().over("dataset_id", "vehicle_id") == 1)


class SplitRows(RowKeyed):
    """Base of the tables of split rows: keyed by (dataset_id, line_number), each vehicle in one split."""

    @pa.dataframe_check(name="vehicle_in_one_split")
    def vehicle_in_one_split(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return _one_split_per_vehicle(data.lazyframe)


class VehicleSplit(pa.DataFrameModel):
    """splits.vehicles: one row per (dataset, vehicle): its split (spec 2.4) and the frames of its track that
    decide eligibility (``frame_31`` = frame of the 31st row, NULL for shorter tracks)."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    split: pl.String = pa.Field(isin=list(SPLITS))
    track_rows: pl.Int32 = pa.Field(ge=1)
    first_frame: pl.Int32 = pa.Field(ge=0)
    frame_31: pl.Int32 = pa.Field(nullable=True)
    last_frame: pl.Int32 = pa.Field(ge=0)
    max_vehicle_id: pl.Int32 = pa.Field(ge=1)
    train_max_id: pl.Int32 = pa.Field()
    val_max_id: pl.Int32 = pa.Field()

    class Config:
        strict = True
        coerce = False
        unique = ["dataset_id", "vehicle_id"]

    @pa.dataframe_check(name="split_follows_id_thresholds")
    def split_follows_thresholds(cls, data: pa.PolarsData) -> pl.LazyFrame:
        expected = (
            pl.when(pl.col("vehicle_id") <= pl.col("train_max_id")).then(pl.lit("train"))
            .when(pl.col("vehicle_id") <= pl.col("val_max_id")).then(pl.lit("val"))
            .otherwise(pl.lit("test"))
        )
        return data.lazyframe.select(pl.col("split") == expected)

    @pa.dataframe_check(name="frames_ordered")
    def frames_ordered(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return data.lazyframe.select(
            (pl.col("first_frame") <= pl.col("last_frame"))
            & (pl.col("frame_31").is_null() | pl.col("frame_31").is_between(pl.col("first_frame"), pl.col("last_frame")))
        )


def _sample_fields() -> dict:
    return dict(
        dataset_id=pa.Field(isin=[1, 2, 3, 4, 5, 6]),
        vehicle_id=pa.Field(ge=1),
        frame_id=pa.Field(ge=0),
        lane_id=pa.Field(ge=1),
        lateral=pa.Field(isin=[1, 2, 3]),
        longitudinal=pa.Field(isin=[1, 2]),
    )


class SplitSample(pa.DataFrameModel):
    """``<split>/samples.parquet``: the 47 reference columns (:data:`SAMPLE_COLUMNS`), one row per eligible
    (dataset, vehicle, frame row); no vehicle's grid names itself as the ego."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    frame_id: pl.Int32 = pa.Field(ge=0)
    local_x: pl.Float32 = pa.Field()
    local_y: pl.Float32 = pa.Field()
    lane_id: pl.Int8 = pa.Field(ge=1)
    lateral: pl.Int8 = pa.Field(isin=[1, 2, 3])
    longitudinal: pl.Int8 = pa.Field(isin=[1, 2])
    grid: pl.Int32 = pa.Field(regex=True, alias=r"^grid_\d\d$")

    class Config:
        strict = True
        coerce = False

    @pa.dataframe_check(name="grid_ids_non_negative")
    def grid_ids_non_negative(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return grid_ids_non_negative(data.lazyframe)

    @pa.dataframe_check(name="47_reference_columns")
    def reference_columns(cls, data: pa.PolarsData) -> bool:
        return data.lazyframe.collect_schema().names() == list(SAMPLE_COLUMNS)


class SplitSamples(SplitSample, SplitRows):
    """splits.samples (a DuckDB view over splits.sample_rows and the features): :class:`SplitSample` plus
    ``split`` and the row's first raw ``line_number``; a vehicle belongs to exactly one split."""

    split: pl.String = pa.Field(isin=list(SPLITS))
    line_number: pl.Int32 = pa.Field(ge=1)

    class Config:
        strict = True
        coerce = False

    @pa.dataframe_check(name="47_reference_columns")
    def reference_columns(cls, data: pa.PolarsData) -> bool:
        names = data.lazyframe.collect_schema().names()
        return names == ["split", *SAMPLE_COLUMNS, "line_number"]


class SampleRows(SplitRows):
    """splits.sample_rows: one row per eligible (dataset, vehicle, frame row) of a split (spec 2.6), with the
    first six reference columns and the row's first raw ``line_number``; a vehicle belongs to exactly one
    split. The view splits.samples adds the labels and the grid (:class:`SplitSamples`)."""

    split: pl.String = pa.Field(isin=list(SPLITS))
    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    frame_id: pl.Int32 = pa.Field(ge=0)
    local_x: pl.Float32 = pa.Field()
    local_y: pl.Float32 = pa.Field()
    lane_id: pl.Int8 = pa.Field(ge=1)
    line_number: pl.Int32 = pa.Field(ge=1)

    class Config:
        strict = True
        ordered = True
        coerce = False


class SplitTrack(pa.DataFrameModel):
    """``<split>/tracks.parquet`` (:data:`TRACK_COLUMNS`), sorted by (dataset_id, vehicle_id, frame_id)."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    frame_id: pl.Int32 = pa.Field(ge=0)
    local_x: pl.Float32 = pa.Field()
    local_y: pl.Float32 = pa.Field()

    class Config:
        strict = True
        coerce = False

    @pa.dataframe_check(name="sorted_by_dataset_vehicle_frame")
    def sorted_key(cls, data: pa.PolarsData) -> bool:
        key = data.lazyframe.select(
            pl.col("dataset_id").cast(pl.Int64) * (1 << 56)
            + pl.col("vehicle_id").cast(pl.Int64) * (1 << 28)
            + pl.col("frame_id").cast(pl.Int64)
        ).collect().to_series()
        return key.is_sorted()


class SplitVehicle(pa.DataFrameModel):
    """``<split>/vehicles.parquet`` (:data:`VEHICLE_COLUMNS`): offsets of each vehicle's rows in tracks."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    row_start: pl.Int64 = pa.Field(ge=0)
    row_count: pl.Int32 = pa.Field(ge=1)
    first_frame: pl.Int32 = pa.Field(ge=0)
    last_frame: pl.Int32 = pa.Field(ge=0)
    contiguous: pl.Boolean = pa.Field()

    class Config:
        strict = True
        coerce = False
        unique = ["dataset_id", "vehicle_id"]

    @pa.dataframe_check(name="offsets_chain")
    def offsets_chain(cls, data: pa.PolarsData) -> pl.LazyFrame:
        end = pl.col("row_start") + pl.col("row_count").cast(pl.Int64)
        return data.lazyframe.select(
            (pl.col("row_start") == end.shift(1).fill_null(0)) & (pl.col("first_frame") <= pl.col("last_frame"))
        )


def vehicles_in_one_split(vehicles_by_split: dict[str, pl.DataFrame]) -> pl.DataFrame:
    """The (dataset_id, vehicle_id) keys that appear in more than one split's vehicles table (should be empty)."""
    keys = pl.concat(
        [v.select("dataset_id", "vehicle_id").with_columns(split=pl.lit(s)) for s, v in vehicles_by_split.items()]
    )
    return keys.group_by("dataset_id", "vehicle_id").agg(pl.col("split").n_unique()).filter(pl.col("split") > 1)
