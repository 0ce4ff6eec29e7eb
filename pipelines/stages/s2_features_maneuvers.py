"""Stage 2, features.maneuvers: the lateral and longitudinal maneuver labels of every staged row.

Rules of preprocess_data.m L95-119 (spec 2.3), in 0-based row positions within the vehicle's track:
``ind`` = first position of the row's frame (duplicate frames share it);
lateral: compare the lane at ``min(n-1, ind+40)`` and ``max(0, ind-40)`` with the lane at ``ind`` (endpoints
only); right (3) wins over left (2); else keep (1).
longitudinal: ``vHist = (y[ind]-y[lb])/(ind-lb)`` with ``lb = max(0, ind-30)``, ``vFut = (y[ub]-y[ind])/(ub-ind)``
with ``ub = min(n-1, ind+50)``, both in float32 ft/row as the reference computes in single; braking (2) iff
``vFut/vHist < 0.8`` under IEEE semantics (x/0 = +-inf or NaN; NaN < 0.8 is false), normal (1) otherwise and at
the first and last row of a track.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import polars as pl

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages.common import Timer, connect, read_in_order, replace_table_from_frame, require_table, validate
from schemas.features import ManeuverLabels

TABLE = "features.maneuvers"
INPUTS = ("staging.trajectories",)
SQL: tuple[str, ...] = ()
LATERAL_WINDOW_ROWS = 40  # +-4 s at 10 Hz
HISTORY_WINDOW_ROWS = 30  # 3 s
FUTURE_WINDOW_ROWS = 50  # 5 s
BRAKING_RATIO = 0.8


def first_row_of_frame(vehicle_start: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Global index of the first row of each row's (vehicle, frame) in a vehicle-then-frame sorted table: the
    reference's ``ind = find(vehtraj(:,1) == time); ind = ind(1)``."""
    idx = np.arange(frame.size, dtype=np.int64)
    starts_group = np.ones(frame.size, dtype=bool)
    starts_group[1:] = (frame[1:] != frame[:-1]) | (vehicle_start[1:] == idx[1:])
    return np.maximum.accumulate(np.where(starts_group, idx, 0))


def label(row_pos: np.ndarray, vehicle_rows: np.ndarray, frame: np.ndarray, lane: np.ndarray, y: np.ndarray):
    """(lateral, longitudinal) as int8 arrays for a table sorted by (dataset, vehicle, frame, line)."""
    start = np.arange(row_pos.size, dtype=np.int64) - row_pos
    last = start + vehicle_rows - 1
    ind = first_row_of_frame(start, frame)

    ub = np.minimum(last, ind + LATERAL_WINDOW_ROWS)
    lb = np.maximum(start, ind - LATERAL_WINDOW_ROWS)
    right = (lane[ub] > lane[ind]) | (lane[ind] > lane[lb])
    left = (lane[ub] < lane[ind]) | (lane[ind] < lane[lb])
    lateral = np.where(right, 3, np.where(left, 2, 1)).astype(np.int8)

    ub = np.minimum(last, ind + FUTURE_WINDOW_ROWS)
    lb = np.maximum(start, ind - HISTORY_WINDOW_ROWS)
    y = y.astype(np.float32, copy=False)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_hist = (y[ind] - y[lb]) / (ind - lb).astype(np.float32)
        v_fut = (y[ub] - y[ind]) / (ub - ind).astype(np.float32)
        braking = (v_fut / v_hist) < np.float32(BRAKING_RATIO)
    braking &= (ub != ind) & (lb != ind)
    longitudinal = np.where(braking, 2, 1).astype(np.int8)
    return lateral, longitudinal


def label_in_halves(row_pos: np.ndarray, vehicle_rows: np.ndarray, frame: np.ndarray, lane: np.ndarray,
                    y: np.ndarray):
    """:func:`label` of the two halves of the table, cut at a vehicle's first row, on two threads (numpy releases
    the GIL): every index it takes stays inside a vehicle's rows, so each half is labelled on its own
    (0.55 instead of 1.09 s at 10 M rows)."""
    n = row_pos.size
    starts = np.flatnonzero(row_pos[n // 2:] == 0)
    if n < 2 or not starts.size:
        return label(row_pos, vehicle_rows, frame, lane, y)
    cut = n // 2 + int(starts[0])
    halves = (slice(0, cut), slice(cut, n))
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = list(pool.map(lambda h: label(row_pos[h], vehicle_rows[h], frame[h], lane[h], y[h]), halves))
    return np.concatenate([d[0] for d in done]), np.concatenate([d[1] for d in done])


def run(db_path: Path, config: EtlConfig) -> StageReport:
    timer = Timer()
    with connect(db_path) as con:
        require_table(con, INPUTS[0], "maneuvers")
        staged = read_in_order(con, "staging.trajectories", [
            "dataset_id", "vehicle_id", "frame_id", "line_number", "row_pos", "vehicle_rows", "lane_id", "local_y"])
        lateral, longitudinal = label_in_halves(
            staged["row_pos"].to_numpy(),
            staged["vehicle_rows"].to_numpy(),
            staged["frame_id"].to_numpy(),
            staged["lane_id"].to_numpy(),
            staged["local_y"].to_numpy(),
        )
        out = staged.select("dataset_id", "vehicle_id", "frame_id", "line_number").with_columns(
            lateral=pl.Series(lateral, dtype=pl.Int8), longitudinal=pl.Series(longitudinal, dtype=pl.Int8)
        )
        validate(ManeuverLabels, out, TABLE)
        replace_table_from_frame(con, TABLE, out)
    counts = out.group_by("lateral", "longitudinal").len()
    notes = {
        f"lateral {name}": int(counts.filter(pl.col("lateral") == v)["len"].sum())
        for v, name in ((1, "keep"), (2, "left"), (3, "right"))
    }
    notes["longitudinal braking"] = int(counts.filter(pl.col("longitudinal") == 2)["len"].sum())
    return StageReport("maneuvers", TABLE, staged.height, out.height, {}, notes, timer.seconds)
