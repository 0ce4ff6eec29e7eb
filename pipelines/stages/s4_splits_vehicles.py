"""Stage 4, splits.vehicles: train / val / test per dataset on the vehicle-id thresholds (sql/splits/vehicles.sql)."""

from __future__ import annotations

from pathlib import Path

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages.common import Timer, build_validated_table, connect, count, require_table, sql_text
from pipelines.stages.protocols import protocol_of
from schemas.warehouse import SPLITS
from schemas.splits import VehicleSplit

TABLE = "splits.vehicles"
INPUTS = ("staging.trajectories",)
SQL = ("splits/vehicles",)


def run(db_path: Path, config: EtlConfig) -> StageReport:
    timer = Timer()
    protocol = protocol_of(config)
    with connect(db_path) as con:
        require_table(con, INPUTS[0], "split")
        frame = build_validated_table(con, TABLE, sql_text(SQL[0]), VehicleSplit,
                                      {"history_rows": protocol.history_rows})
        rows_in = count(con, "staging.trajectories")
        by_split = dict(con.execute(sql_text("queries/report_vehicles_per_split")).fetchall())
    notes = {f"{s} vehicles": int(by_split.get(s, 0)) for s in SPLITS}
    return StageReport("split", TABLE, rows_in, frame.height, {}, notes, timer.seconds)
