"""features.*: per staged row, the reference's labels and neighbour grid (spec 2.3). Rows keyed by
(dataset_id, line_number), in staging order; feet and frames.

- ``features.maneuvers``: lateral 1 keep / 2 left / 3 right (lane at +-40 rows), longitudinal 1 normal /
  2 braking (mean speed over the next <= 50 rows / the past <= 30 rows < 0.8).
- ``features.neighbour_grid``: 39 neighbour vehicle ids (:data:`GRID_COLUMNS`), 0 = empty.
  Every non-zero id is a vehicle present in the same dataset and frame.
"""

from __future__ import annotations

import numpy as np
import pandera.polars as pa
import polars as pl

from schemas.staging import RowKeyed

GRID_COLUMNS = [f"grid_{i:02d}" for i in range(39)]
"""Neighbour vehicle ids, 0 = empty. Index i = lane * 13 + cell: lane 0 left, 1 same, 2 right;
cell 0 = 90 ft behind ... 6 = alongside ... 12 = 90 ft ahead (cells of 15 ft)."""


def grid_ids_non_negative(lf: pl.LazyFrame) -> pl.LazyFrame:
    """Per row: every grid id is 0 (empty) or a vehicle id. One pass over the 39 columns, where per-column
    checks would make 39."""
    return lf.select(pl.min_horizontal(GRID_COLUMNS) >= 0)


class ManeuverLabels(RowKeyed):
    """features.maneuvers."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    frame_id: pl.Int32 = pa.Field(ge=0)
    line_number: pl.Int32 = pa.Field(ge=1)
    lateral: pl.Int8 = pa.Field(isin=[1, 2, 3])
    """1 keep lane, 2 left lane change, 3 right lane change (lane id increases)."""
    longitudinal: pl.Int8 = pa.Field(isin=[1, 2])
    """1 normal, 2 braking."""

    class Config:
        strict = True
        coerce = False


def grid_ids_present(frame: pl.DataFrame) -> bool:
    """True when every non-zero grid id of a row is a vehicle with a row in the same dataset and frame.

    Per dataset, a presence map over (frame, vehicle id) is probed at the occupied cells only, which keeps the
    check affordable at full NGSIM scale (11 M rows x 39 ids); very sparse id ranges fall back to a sorted-key
    lookup."""
    if frame.height == 0:
        return True
    grid = frame.select(GRID_COLUMNS)
    if grid.select(pl.min_horizontal(pl.all()).min()).item() < 0:
        return False
    ds = frame["dataset_id"].to_numpy()
    bounds = np.flatnonzero(np.concatenate(([True], ds[1:] != ds[:-1], [True])))
    if np.unique(ds[bounds[:-1]]).size != bounds.size - 1:  # datasets not in runs: sort first
        frame = frame.sort("dataset_id")
        return grid_ids_present(frame)
    return all(_dataset_ids_present(frame.slice(a, b - a)) for a, b in zip(bounds[:-1], bounds[1:]))


def _dataset_ids_present(frame: pl.DataFrame) -> bool:
    fr = frame["frame_id"].to_numpy().astype(np.int64)
    vid = frame["vehicle_id"].to_numpy().astype(np.int64)
    grid = [frame[c].to_numpy() for c in GRID_COLUMNS]
    width = int(max(vid.max(), max(int(g.max()) for g in grid))) + 1
    f0 = int(fr.min())
    slot = (fr - f0) * width
    size = (int(fr.max()) - f0 + 1) * width
    if size <= 500_000_000:
        present = np.zeros(size, dtype=bool)
        present[slot] = True  # id 0, an empty cell, is present in every frame that has a row: no mask needed
        present[slot + vid] = True
        # Every cell is probed (half the cost of probing the non-zero ones), with int32 positions into reused
        # buffers: 0 <= id < width (grid_ids_present refused negative ids) and slot <= size - width, so every
        # position is inside the map, and take's mode="wrap" only skips a bounds check that cannot fail
        # (0.27 instead of 0.5 cpu-s for 2 M rows).
        slot = slot.astype(np.int32)
        position = np.empty(slot.size, dtype=np.int32)
        hit = np.empty(slot.size, dtype=bool)
        for g in grid:
            np.add(slot, g, out=position)
            np.take(present, position, out=hit, mode="wrap")
            if not hit.all():
                return False
        return True
    keys = np.unique(slot + vid)
    for g in grid:
        nz = np.flatnonzero(g)
        probe = slot[nz] + g[nz]
        hit = np.minimum(np.searchsorted(keys, probe), keys.size - 1)
        if not bool((keys[hit] == probe).all()):
            return False
    return True


class NeighbourGrid(RowKeyed):
    """features.neighbour_grid: dataset_id, vehicle_id, frame_id, line_number, grid_00 .. grid_38 (Int32)."""

    dataset_id: pl.Int8 = pa.Field(isin=[1, 2, 3, 4, 5, 6])
    vehicle_id: pl.Int32 = pa.Field(ge=1)
    frame_id: pl.Int32 = pa.Field(ge=0)
    line_number: pl.Int32 = pa.Field(ge=1)
    grid: pl.Int32 = pa.Field(regex=True, alias=r"^grid_\d\d$")

    class Config:
        strict = True
        coerce = False

    @pa.dataframe_check(name="grid_ids_non_negative")
    def grid_ids_non_negative(cls, data: pa.PolarsData) -> pl.LazyFrame:
        return grid_ids_non_negative(data.lazyframe)

    @pa.dataframe_check(name="39_grid_columns")
    def all_grid_columns(cls, data: pa.PolarsData) -> bool:
        return data.lazyframe.collect_schema().names()[4:] == GRID_COLUMNS

    @pa.dataframe_check(name="grid_id_present_in_frame")
    def ids_present(cls, data: pa.PolarsData) -> bool:
        return grid_ids_present(data.lazyframe.collect())
