"""A small published warehouse built from simple simulated trajectories (test fixture, not library code).

Vehicles drive along 5 lanes at constant speed with a little acceleration; some change lanes. The sample table
follows the reference preprocessing (spec section 2: maneuver labels, 3x13 grid with floor(x + 0.5), id-threshold
split, edge filter) closely enough for the loader and models; it is written with the layout of schemas/splits.py
and published with Warehouse.publish_splits. One vehicle misses a frame (non-contiguous track). Its manifest has
no provenance record (see build_warehouse).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl

from schemas.splits import GRID_COLUMNS, SAMPLE_COLUMNS, TRACK_COLUMNS, VEHICLE_COLUMNS
from schemas.warehouse import Warehouse

_PL = {"Int8": pl.Int8, "Int32": pl.Int32, "Int64": pl.Int64, "Float32": pl.Float32, "Boolean": pl.Boolean}


def simulate(dataset_id: int, n_vehicles: int, rng: np.random.Generator) -> pl.DataFrame:
    """Raw-like rows (dataset_id, vehicle_id, frame_id, local_x, local_y, lane_id) in feet, 10 Hz."""
    rows = []
    for vid in range(1, n_vehicles + 1):
        start = int(vid * 6 + rng.integers(0, 4))
        n = int(rng.integers(60, 160))
        lane = int(rng.integers(1, 6))
        v = rng.uniform(30, 60) / 10  # ft per frame
        acc = rng.uniform(-0.004, 0.004)
        k = np.arange(n)
        y = 5.0 * (lane % 3) + rng.uniform(0, 40) + v * k + 0.5 * acc * k**2
        lanes = np.full(n, lane)
        x = (lane - 0.5) * 12.0 + rng.normal(0, 0.2, n)
        if rng.random() < 0.3 and n > 80:
            at = int(rng.integers(30, n - 40))
            d = 1 if lane < 5 and (lane == 1 or rng.random() < 0.5) else -1
            ramp = np.clip((k - at) / 30.0, 0, 1)
            x = x + 12.0 * d * ramp
            lanes = np.where(k >= at + 15, lane + d, lane)
        frames = start + k
        keep = np.ones(n, bool)
        if vid == 7:
            keep[n // 2] = False  # a missing frame: the track is not contiguous
        rows.append(pl.DataFrame({
            "dataset_id": np.full(keep.sum(), dataset_id), "vehicle_id": np.full(keep.sum(), vid),
            "frame_id": frames[keep], "local_x": x[keep], "local_y": y[keep], "lane_id": lanes[keep],
        }))
    return pl.concat(rows).sort("dataset_id", "frame_id", "vehicle_id")


def reference_rows(raw: pl.DataFrame) -> pl.DataFrame:
    """The 47-column traj rows (before split and filter): maneuvers and the 3x13 grid (spec 2.3)."""
    out = []
    for (ds,), g in raw.group_by(["dataset_id"], maintain_order=True):
        g = g.sort("frame_id", "vehicle_id")
        vid = g["vehicle_id"].to_numpy(); fr = g["frame_id"].to_numpy()
        y = g["local_y"].to_numpy().astype(np.float32); lane = g["lane_id"].to_numpy()
        lat = np.ones(len(g), np.int64); lon = np.ones(len(g), np.int64)
        grid = np.zeros((len(g), 39), np.int64)
        by_veh = {v: np.flatnonzero(vid == v) for v in np.unique(vid)}
        for v, idx in by_veh.items():
            idx = idx[np.argsort(fr[idx], kind="stable")]
            nr = len(idx)
            for j, r in enumerate(idx):
                ub, lb = idx[min(nr - 1, j + 40)], idx[max(0, j - 40)]
                if lane[ub] > lane[r] or lane[r] > lane[lb]:
                    lat[r] = 3
                elif lane[ub] < lane[r] or lane[r] < lane[lb]:
                    lat[r] = 2
                ub, lb = min(nr - 1, j + 50), max(0, j - 30)
                if ub != j and lb != j:
                    vh = (y[idx[j]] - y[idx[lb]]) / (j - lb); vf = (y[idx[ub]] - y[idx[j]]) / (ub - j)
                    if vh > 0 and vf / vh < 0.8:
                        lon[r] = 2
        for f in np.unique(fr):
            rows = np.flatnonzero(fr == f)
            for r in rows:
                for o in rows:
                    dy = np.float32(y[o] - y[r])
                    lane_off = lane[o] - lane[r]
                    if abs(lane_off) > 1 or abs(dy) >= 90 or (lane_off == 0 and dy == 0):
                        continue
                    cell = int(np.floor((dy + 90) / 15 + 0.5))
                    grid[r, (lane_off + 1) * 13 + cell] = vid[o]
        out.append(g.with_columns(
            pl.Series("lateral", lat), pl.Series("longitudinal", lon),
            *[pl.Series(c, grid[:, i]) for i, c in enumerate(GRID_COLUMNS)],
        ))
    return pl.concat(out)


def build_warehouse(root: Path, n_vehicles: int = 45, seed: int = 0, version: str = "test-v1") -> Warehouse:
    """Simulates two datasets, splits and filters them as the reference does, and publishes the splits."""
    rng = np.random.default_rng(seed)
    raw = pl.concat([simulate(ds, n_vehicles, rng) for ds in (1, 2)])
    traj = reference_rows(raw)
    wh = Warehouse(root)
    staged = wh.build_dir / f"splits-{version}"
    # the keys the publisher (pipelines/publish.py) writes, without its provenance record: like a warehouse published
    # before provenance existed (tests of provenance use the real ETL's warehouse, conftest.etl_warehouse)
    manifest = {"data_version": version, "created_utc": "2026-01-01T00:00:00Z", "protocol": "reference", "splits": {}}
    max_id = traj.group_by("dataset_id").agg(pl.col("vehicle_id").max().alias("m"))
    traj = traj.join(max_id, on="dataset_id").with_columns(
        ul1=(pl.col("m") * 0.7 + 0.5).floor(), ul2=(pl.col("m") * 0.8 + 0.5).floor()
    )
    which = {
        "train": pl.col("vehicle_id") <= pl.col("ul1"),
        "val": (pl.col("vehicle_id") > pl.col("ul1")) & (pl.col("vehicle_id") <= pl.col("ul2")),
        "test": pl.col("vehicle_id") > pl.col("ul2"),
    }
    for split, cond in which.items():
        part = traj.filter(cond)
        tracks = part.select(list(TRACK_COLUMNS)).sort("dataset_id", "vehicle_id", "frame_id")
        tracks = tracks.with_columns([pl.col(c).cast(_PL[t]) for c, t in TRACK_COLUMNS.items()])
        veh = (tracks.with_row_index("r").group_by("dataset_id", "vehicle_id", maintain_order=True)
               .agg(row_start=pl.col("r").min(), row_count=pl.len(), first_frame=pl.col("frame_id").min(),
                    last_frame=pl.col("frame_id").max())
               .with_columns(contiguous=(pl.col("last_frame") - pl.col("first_frame") + 1) == pl.col("row_count")))
        veh = veh.with_columns([pl.col(c).cast(_PL[t]) for c, t in VEHICLE_COLUMNS.items()])
        # edge filter: the 31st frame of the track <= t and the last frame > t + 1 (spec 2.6)
        f31 = tracks.group_by("dataset_id", "vehicle_id").agg(
            f31=pl.col("frame_id").sort().get(30, null_on_oob=True), last=pl.col("frame_id").max())
        samples = (part.join(f31, on=["dataset_id", "vehicle_id"])
                   .filter((pl.col("f31") <= pl.col("frame_id")) & (pl.col("last") > pl.col("frame_id") + 1))
                   .select(list(SAMPLE_COLUMNS))
                   .with_columns([pl.col(c).cast(_PL[t]) for c, t in SAMPLE_COLUMNS.items()]))
        (staged / split).mkdir(parents=True, exist_ok=True)
        samples.write_parquet(staged / split / "samples.parquet")
        tracks.write_parquet(staged / split / "tracks.parquet")
        veh.write_parquet(staged / split / "vehicles.parquet")
        manifest["splits"][split] = {"samples": samples.height, "track_rows": tracks.height, "vehicles": veh.height}
    (staged / "manifest.json").write_text(json.dumps(manifest))
    wh.publish_splits(staged, version)
    return wh
