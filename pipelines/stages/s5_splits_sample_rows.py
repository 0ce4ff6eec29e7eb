"""Stage 5, splits.sample_rows: the eligible rows of every split (sql/splits/sample_rows.sql), and the view
splits.samples that gives them the 47 reference columns (sql/splits/samples.sql)."""

from __future__ import annotations

from pathlib import Path

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages.common import (
    Timer, build_validated_table, connect, count, replace_view, require_table, sql_text,
)
from pipelines.stages.protocols import protocol_of
from schemas.warehouse import SPLITS
from schemas.splits import SampleRows

TABLE = "splits.sample_rows"
VIEW = "splits.samples"
INPUTS = ("staging.trajectories", "splits.vehicles", "features.maneuvers", "features.neighbour_grid")
SQL = ("splits/sample_rows", "splits/samples")


def run(db_path: Path, config: EtlConfig) -> StageReport:
    timer = Timer()
    protocol = protocol_of(config)
    with connect(db_path) as con:
        for table in INPUTS:
            require_table(con, table, "samples")
        frame = build_validated_table(con, TABLE, sql_text(SQL[0]), SampleRows,
                                      {"min_future_frames": protocol.min_future_frames},
                                      then=lambda c: replace_view(c, VIEW, sql_text(SQL[1])))
        rows_in = count(con, "staging.trajectories")
        per = con.execute(sql_text("queries/report_samples_per_split")).fetchall()
    notes = {f"{s} samples": sum(n for s2, _, n in per if s2 == s) for s in SPLITS}
    notes.update({f"{s} samples, dataset {d}": int(n) for s, d, n in per})
    return StageReport(
        "samples",
        TABLE,
        rows_in,
        frame.height,
        {f"not eligible ({protocol.name}: < {protocol.history_rows} rows of history or last frame < t+"
         f"{protocol.min_future_frames})": rows_in - frame.height},
        notes,
        timer.seconds,
    )
