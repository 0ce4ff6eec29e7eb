"""Stage 3, features.neighbour_grid: the 3 x 13 neighbour grid of every staged row (spec 2.3).

For a row in lane L at frame t, the vehicles at frame t in lanes L-1 (grid lane 0), L (1) and L+1 (2), capped
lane, with ``dy = y_other - y_self`` (float32 ft, as the reference subtracts singles) and ``|dy| < 90`` ft, fall
into cell ``round((dy + 90) / 15)`` (MATLAB half-away-from-zero; computed in float32 like the reference, rounded
exactly), column ``lane * 13 + cell``. In the own lane ``dy == 0`` is skipped (that is how the reference excludes
the ego). When several rows fall into one cell, the one the reference visits last wins: the latest in file order
(largest ``last_line_number`` within the dataset). 0 = empty.

Method: rows sorted by (frame, lane, y) per dataset (one argsort of a 64-bit key); for each row and each of the
three lanes two sorted searches (one merge each, :func:`sorted_positions`) give the contiguous run of candidates
within +-90 ft; the candidate pairs, generated in (row, y) order, have non-decreasing cells per row, so the winner
of each cell is one ``maximum.reduceat`` over (line << 32 | vehicle id).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import polars as pl

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages.common import Timer, connect, read_in_order, require_table, sql_text, validate
from schemas.features import NeighbourGrid
from schemas.features import GRID_COLUMNS

TABLE = "features.neighbour_grid"
INPUTS = ("staging.trajectories",)
SQL = ("features/neighbour_grid",)
CELLS = 13
CELL_FT = np.float32(15.0)
REACH_FT = np.float32(90.0)
SEARCH_FT = 91.0
"""Search half-width (ft), a little over the reach: the exact float32 test is applied to what it finds."""


def fill_grid(
    grid: np.ndarray, frame: np.ndarray, lane: np.ndarray, y: np.ndarray, vehicle: np.ndarray, order_key: np.ndarray,
) -> None:
    """Writes the grid of the n rows of ONE dataset into ``grid``, a zeroed row-major (n, 39) int32 array
    (row-major: the cells of one row are written together, which keeps the scattered writes in cache).
    ``order_key`` is each row's visit order (file order): the larger one wins a shared cell."""
    n = frame.size
    if n == 0:
        return
    y = y.astype(np.float32, copy=False)
    lanes = int(lane.max()) + 3  # room for lane - 1 >= 0 and lane + 1 in one key space
    group = (frame.astype(np.int64) - int(frame.min())) * lanes + (lane.astype(np.int64) + 1)
    if int(group.max()) < 2**32:  # lexsort((y, group)) at a tenth of its cost
        order = np.argsort(_group_then_y(group, y), kind="stable")
    else:
        order = np.lexsort((y, group))
    group_s, y_s = group[order], y[order]
    packed_s = (order_key[order].astype(np.int64) << 32) | vehicle[order].astype(np.int64)
    row_of = order.astype(np.int64)
    flat = grid.reshape(-1)
    # One monotone float64 key (group, y) for the searches; exactness comes from the float32 test below.
    y0 = float(y_s.min())
    span = float(y_s.max()) - y0 + 1000.0
    y_off = y_s.astype(np.float64) - y0
    composite = group_s * span + y_off
    for grid_lane, lane_step in ((0, -1), (1, 0), (2, 1)):
        centre = (group_s + lane_step) * span + y_off
        lo = sorted_positions(composite, centre - SEARCH_FT, side="left")
        size = sorted_positions(composite, centre + SEARCH_FT, side="right") - lo
        del centre
        for first in range(0, n, EGO_BLOCK):
            last = min(n, first + EGO_BLOCK)
            _fill_block(flat, grid_lane, lane_step, first, lo[first:last], size[first:last], y_s, packed_s, row_of)


def sorted_positions(keys: np.ndarray, needles: np.ndarray, side: str) -> np.ndarray:
    """``np.searchsorted(keys, needles, side)`` for sorted ``keys`` and ``needles`` (float64), by one stable
    sort of the two sorted runs side by side, which timsort merges in one linear pass: a third of the time of
    the binary searches for 2 M rows (0.05 instead of 0.16 s). The position of needle i is its place in the
    merged order minus the i needles before it; on a tie a needle goes before the keys equal to it ("left",
    needles first) or after them ("right", keys first), as searchsorted does. Needles out of order (none are,
    by construction) are searched the plain way."""
    if needles.size > 1 and not bool((needles[1:] >= needles[:-1]).all()):
        return np.searchsorted(keys, needles, side=side)
    if side == "left":
        merged = np.argsort(np.concatenate((needles, keys)), kind="stable")
        at = np.flatnonzero(merged < needles.size)
    else:
        merged = np.argsort(np.concatenate((keys, needles)), kind="stable")
        at = np.flatnonzero(merged >= keys.size)
    return at - np.arange(needles.size)


def _group_then_y(group: np.ndarray, y: np.ndarray) -> np.ndarray:
    """One uint64 key per row in (group, y) order: ``group`` (>= 0) in the high 32 bits, the float32 ``y``'s
    bits made to sort as the numbers do in the low 32 (sign bit set: all bits flipped; else the sign bit set).
    Equal keys are equal (group, y); -0.0 sorts just before +0.0, which moves no row across a cell: both
    give the same dy."""
    bits = y.view(np.uint32)
    ordered = np.where(bits >> np.uint32(31), ~bits, bits | np.uint32(0x80000000))
    return (group.astype(np.uint64) << np.uint64(32)) | ordered.astype(np.uint64)


EGO_BLOCK = 1 << 16
"""Rows whose candidates are paired at once: the temporaries stay a few MB, in cache, and are reused by the
allocator instead of being mapped fresh from the kernel for every lane of every dataset."""


def _fill_block(flat, grid_lane, lane_step, first, lo, size, y_s, packed_s, row_of) -> None:
    """The cells of lane ``grid_lane`` for the sorted rows ``first .. first + len(lo)``: ``lo`` and ``size``
    delimit each row's candidates (sorted positions within the search half-width)."""
    total = int(size.sum())
    if total == 0:
        return
    # candidates in (ego, y) order: for one ego and lane the cells are non-decreasing
    p_ego = np.repeat(np.arange(first, first + lo.size, dtype=np.int64), size)
    other = np.arange(total, dtype=np.int64) + np.repeat(lo - (np.cumsum(size) - size), size)
    dy = y_s[other] - y_s[p_ego]  # float32, as the reference
    keep = np.abs(dy) < REACH_FT
    if lane_step == 0:
        keep &= dy != 0
    dy, p_ego, other = dy[keep], p_ego[keep], other[keep]
    if dy.size == 0:
        return
    scaled = (dy + REACH_FT) / CELL_FT  # float32
    cell = np.floor(scaled.astype(np.float64) + 0.5).astype(np.int64)  # exact half away from zero (> 0)
    slot = p_ego * CELLS + cell
    starts = np.flatnonzero(np.concatenate(([True], slot[1:] != slot[:-1])))
    winner = np.maximum.reduceat(packed_s[other], starts)
    column = grid_lane * CELLS + cell[starts]
    flat[row_of[p_ego[starts]] * (3 * CELLS) + column] = (winner & 0xFFFFFFFF).astype(np.int32)


TRANSPOSE_ROWS = 1 << 14
"""Rows of the grid turned from row-major to column-major at a time (2.5 MB, in cache)."""

WORKERS = 2
"""Datasets whose grids are computed and validated at once, on threads (numpy and Polars release the GIL),
while the caller appends finished ones to the table."""


def run(db_path: Path, config: EtlConfig) -> StageReport:
    """One dataset at a time (datasets never share a frame): its grid is computed, validated and appended to
    the table, all in one transaction, so the memory held is a few datasets' grids, not the whole table's."""
    timer = Timer()
    filled = 0
    with connect(db_path) as con:
        require_table(con, INPUTS[0], "neighbour grid")
        staged = read_in_order(con, "staging.trajectories", [
            "dataset_id", "vehicle_id", "frame_id", "line_number", "last_line_number", "lane_id", "local_y"])
        n = staged.height
        ds = staged["dataset_id"].to_numpy()
        bounds = np.flatnonzero(np.concatenate(([True], ds[1:] != ds[:-1], [True]))) if n else np.zeros(1, int)
        parts = [staged.slice(int(a), int(b - a)) for a, b in zip(bounds[:-1], bounds[1:])]
        largest = max((p.height for p in parts), default=0)
        # WORKERS grids being computed and one being appended; dataset i uses slot i % len(slots)
        slots = [_Slot(largest) for _ in range(min(len(parts), WORKERS + 1))]
        con.execute("begin transaction")
        try:
            con.execute(f"drop table if exists {TABLE}")
            con.execute(sql_text("features/neighbour_grid"))
            with ThreadPoolExecutor(max_workers=WORKERS) as workers:
                pending = {i: workers.submit(slots[i % len(slots)].compute, parts[i])
                           for i in range(min(WORKERS, len(parts)))}
                for i in range(len(parts)):
                    out, cells = pending.pop(i).result()
                    filled += cells
                    con.register("grid_part", out)
                    con.execute(f"insert into {TABLE} by name select * from grid_part")
                    con.unregister("grid_part")
                    del out
                    if i + WORKERS < len(parts):  # its slot is that of the dataset appended before this one
                        j = i + WORKERS
                        pending[j] = workers.submit(slots[j % len(slots)].compute, parts[j])
            con.execute("commit")
        except BaseException:
            con.execute("rollback")
            raise
    return StageReport("neighbour grid", TABLE, n, n, {}, {"occupied grid cells": filled}, timer.seconds)


class _Slot:
    """Reused memory for one dataset's grid: row-major while it is filled (a row's cells are written
    together), then column by column for the table."""

    def __init__(self, rows: int) -> None:
        self.rows_buffer = np.zeros(3 * CELLS * rows, dtype=np.int32)
        self.columns_buffer = np.empty(3 * CELLS * rows, dtype=np.int32)

    def compute(self, part: pl.DataFrame) -> tuple[pl.DataFrame, int]:
        """The validated features.neighbour_grid rows of one dataset's staged rows, and its occupied cells."""
        rows = part.height
        grid = self.rows_buffer[: 3 * CELLS * rows].reshape(rows, 3 * CELLS)
        grid.fill(0)
        fill_grid(grid, *(part[c].to_numpy() for c in ("frame_id", "lane_id", "local_y", "vehicle_id",
                                                         "last_line_number")))
        by_column = self.columns_buffer[: 3 * CELLS * rows].reshape(3 * CELLS, rows)
        for first in range(0, rows, TRANSPOSE_ROWS):  # in blocks that stay in cache: 4x faster than at once
            np.copyto(by_column[:, first:first + TRANSPOSE_ROWS], grid[first:first + TRANSPOSE_ROWS].T)
        out = part.select("dataset_id", "vehicle_id", "frame_id", "line_number").with_columns(
            [pl.Series(name, by_column[j]) for j, name in enumerate(GRID_COLUMNS)]
        )
        validate(NeighbourGrid, out, f"{TABLE} (dataset {int(part['dataset_id'][0])})")
        return out, int(np.count_nonzero(grid))
