"""The stages' own functions on frames of a few rows: the neighbour-grid cell a vehicle falls into and which of
two vehicles in one cell wins, and the lane-change and braking labels."""

from __future__ import annotations

import duckdb
import numpy as np

from pipelines.stages.common import sql_text
from pipelines.stages.s2_features_maneuvers import label, label_in_halves
from pipelines.stages.s3_features_neighbour_grid import fill_grid, sorted_positions
from schemas.features import GRID_COLUMNS


def _grid(lane, y, vehicle, order_key):
    n = len(lane)
    grid = np.zeros((n, 39), dtype=np.int32)
    fill_grid(grid, np.zeros(n, np.int32), np.array(lane, np.int8), np.array(y, np.float32),
              np.array(vehicle, np.int32), np.array(order_key, np.int64))
    return grid


def test_grid_cells_and_the_last_visited_of_two_vehicles_in_one_cell():
    # ego 1 in lane 2 at y = 100 ft; 2 and 3 ahead in its lane at +30 and +31 ft (both cell 8: round(120/15),
    # round(121/15)); 4 alongside in lane 1 (left: grid lane 0, cell 6)
    lane, y, vehicle = [2, 2, 2, 1], [100.0, 130.0, 131.0, 100.0], [1, 2, 3, 4]
    grid = _grid(lane, y, vehicle, order_key=[1, 2, 3, 4])
    assert grid[0, 13 + 8] == 3  # the later visit wins the shared cell
    assert grid[0, 6] == 4
    assert grid[3, 2 * 13 + 6] == 1  # seen from 4, ego 1 is alongside on its right
    assert np.count_nonzero(grid[0]) == 2
    swapped = _grid(lane, y, vehicle, order_key=[1, 3, 2, 4])
    assert swapped[0, 13 + 8] == 2
    # 90 ft and more away is outside the grid; the ego itself (dy = 0 in its own lane) never appears
    far = _grid([2, 2], [100.0, 190.0], [1, 2], [1, 2])
    assert not far.any()


def test_sorted_positions_match_searchsorted_on_ties_and_both_sides():
    rng = np.random.default_rng(3)
    keys = np.sort(rng.integers(0, 50, 2_000).astype(np.float64))  # many equal keys
    needles = np.sort(np.concatenate((rng.integers(-5, 55, 1_500).astype(np.float64), keys[::7])))
    for side in ("left", "right"):
        assert np.array_equal(sorted_positions(keys, needles, side), np.searchsorted(keys, needles, side=side))
    unsorted = needles[::-1].copy()  # out of order: searched the plain way, same answer
    assert np.array_equal(sorted_positions(keys, unsorted, "left"), np.searchsorted(keys, unsorted, side="left"))
    assert sorted_positions(keys, needles[:0], "right").size == 0


def test_lane_change_and_braking_labels():
    n = 120
    row_pos = np.arange(n, dtype=np.int32)
    rows = np.full(n, n, dtype=np.int32)
    frame = np.arange(n, dtype=np.int32)
    lane = np.where(row_pos < 60, 2, 3).astype(np.int8)  # one change to the right at row 60
    y = np.arange(n, dtype=np.float32) * 5.0  # constant speed: never braking
    lateral, longitudinal = label(row_pos, rows, frame, lane, y)
    assert lateral[0] == 1 and lateral[n - 1] == 1  # lane 40 rows before and after unchanged
    assert lateral[30] == 3 and lateral[90] == 3  # lane 40 rows later / earlier differs: a right change
    assert (longitudinal == 1).all()
    slowing = np.concatenate([np.arange(60) * 5.0, 300 + np.arange(60) * 1.0]).astype(np.float32)
    _, longitudinal = label(row_pos, rows, frame, np.full(n, 2, np.int8), slowing)
    assert longitudinal[59] == 2  # next 5 s at 1/5 the speed of the last 3 s: braking (< 0.8)
    assert longitudinal[0] == 1 and longitudinal[n - 1] == 1


def test_grid_table_ddl_matches_the_validated_frame():
    """sql/features/neighbour_grid.sql creates the columns, in order and types, that NeighbourGrid validates and
    the stage inserts (by name), the grid columns run-length encoded."""
    con = duckdb.connect()
    con.execute(sql_text("features/neighbour_grid"))
    got = con.execute("select column_name, data_type from duckdb_columns() where table_name = 'neighbour_grid' "
                      "order by column_index").fetchall()
    con.close()
    keys = [("dataset_id", "TINYINT"), ("vehicle_id", "INTEGER"), ("frame_id", "INTEGER"), ("line_number", "INTEGER")]
    assert got == keys + [(c, "INTEGER") for c in GRID_COLUMNS]


def test_labels_of_the_two_halves_are_the_labels_of_the_whole():
    """label_in_halves cuts the table at a vehicle's first row: the same labels as one pass, whether the cut
    falls inside the middle vehicle or not, with lane changes and braking near the cut."""
    rng = np.random.default_rng(7)
    for lengths in ([50, 130, 7, 90, 64], [400], [1, 1, 300, 2]):
        row_pos = np.concatenate([np.arange(k) for k in lengths]).astype(np.int32)
        rows = np.concatenate([np.full(k, k) for k in lengths]).astype(np.int32)
        frame = np.concatenate([np.sort(rng.choice(200, k, replace=k > 200)) for k in lengths]).astype(np.int32)
        lane = rng.integers(1, 4, row_pos.size).astype(np.int8)
        y = np.cumsum(rng.uniform(0, 6, row_pos.size)).astype(np.float32)
        whole = label(row_pos, rows, frame, lane, y)
        halves = label_in_halves(row_pos, rows, frame, lane, y)
        assert np.array_equal(whole[0], halves[0]) and np.array_equal(whole[1], halves[1])
