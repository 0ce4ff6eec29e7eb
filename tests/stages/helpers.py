"""Shared steps of the stage tests: run every stage on a raw table, and compare the result with the oracle."""

from __future__ import annotations

from pathlib import Path

import duckdb
import polars as pl

from pipelines.config import EtlConfig
from pipelines.stages import STAGES
from schemas.splits import GRID_COLUMNS
from tests.stages import oracle
from tests.stages.rawdb import raw_frame, write_raw


def run_stages(db_path: Path, rows: pl.DataFrame, config: EtlConfig = EtlConfig()) -> dict:
    write_raw(db_path, rows)
    return {s.name: s.run(db_path, config) for s in STAGES}


def stage_rows(db_path: Path) -> pl.DataFrame:
    """Every staged row with its labels, grid, split and eligibility, keyed by (dataset_id, line_number)."""
    con = duckdb.connect(str(db_path), read_only=True)
    try:
        return con.sql(
            """
            select s.dataset_id, s.line_number, s.vehicle_id, s.frame_id, s.local_x, s.local_y, s.lane_id,
                   m."lateral", m.longitudinal, g.* exclude (dataset_id, vehicle_id, frame_id, line_number),
                   v.split, (p.line_number is not null) as eligible
            from staging.trajectories s
            join features.maneuvers m on m.dataset_id = s.dataset_id and m.line_number = s.line_number
            join features.neighbour_grid g on g.dataset_id = s.dataset_id and g.line_number = s.line_number
            join splits.vehicles v on v.dataset_id = s.dataset_id and v.vehicle_id = s.vehicle_id
            left join splits.sample_rows p on p.dataset_id = s.dataset_id and p.line_number = s.line_number
            order by s.dataset_id, s.line_number
            """
        ).pl()
    finally:
        con.close()


def oracle_rows(rows: pl.DataFrame) -> dict:
    return oracle.preprocess(raw_frame(rows).to_dicts())


def mismatches(db_path: Path, rows: pl.DataFrame) -> list[str]:
    """Row-by-row differences between the stages and the oracle (empty when they agree everywhere)."""
    ours = stage_rows(db_path)
    ref = oracle_rows(rows)
    problems = []
    if ours.height != len(ref):
        problems.append(f"row count: stages {ours.height}, oracle {len(ref)}")
    for r in ours.iter_rows(named=True):
        o = ref.get((r["dataset_id"], r["line_number"]))
        if o is None:
            problems.append(f"row {(r['dataset_id'], r['line_number'])} not in the oracle")
            continue
        grid = [r[c] for c in GRID_COLUMNS]
        for name, mine, theirs in (
            ("vehicle_id", r["vehicle_id"], o["vehicle_id"]),
            ("frame_id", r["frame_id"], o["frame_id"]),
            ("local_y", r["local_y"], float(o["local_y"])),
            ("local_x", r["local_x"], float(o["local_x"])),
            ("lane_id", r["lane_id"], o["lane_id"]),
            ("lateral", r["lateral"], o["lateral"]),
            ("longitudinal", r["longitudinal"], o["longitudinal"]),
            ("grid", grid, o["grid"]),
            ("split", r["split"], o["split"]),
            ("eligible", r["eligible"], o["eligible"]),
        ):
            if mine != theirs:
                problems.append(
                    f"dataset {r['dataset_id']} vehicle {r['vehicle_id']} frame {r['frame_id']} "
                    f"line {r['line_number']}: {name} stages={mine} oracle={theirs}"
                )
    return problems
