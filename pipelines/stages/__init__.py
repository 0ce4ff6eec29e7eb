"""The feature stages of ngsim-etl after ingestion, in run order (raw -> staging -> features -> splits).

Each stage reads tables from, and writes its table into, the DuckDB file at ``db_path`` (a private build copy,
see :mod:`schemas.warehouse`); it validates its output with its Pandera schema and returns a StageReport.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipelines.config import EtlConfig
from pipelines.report import StageReport


@dataclass(frozen=True)
class Stage:
    name: str
    """As users see it in reports and the Prefect UI."""
    table: str
    """The table it writes, schema-qualified."""
    run: Callable[[Path, EtlConfig], StageReport]
    code: tuple[str, ...]
    """Repository-relative paths of the SQL and Python files whose content versions the stage."""
    inputs: tuple[str, ...]
    """Tables it reads."""


def _stages() -> list[Stage]:
    from pipelines.stages import grid, maneuvers, samples, split, staging

    common = ("pipelines/stages/common.py", "pipelines/stages/protocols.py")
    return [
        Stage("staging", staging.TABLE, staging.run,
              ("sql/staging_trajectories.sql", "pipelines/stages/staging.py", "schemas/staging.py", *common),
              ("raw.trajectories",)),
        Stage("maneuvers", maneuvers.TABLE, maneuvers.run,
              ("pipelines/stages/maneuvers.py", "schemas/features.py", *common),
              ("staging.trajectories",)),
        Stage("neighbour grid", grid.TABLE, grid.run,
              ("pipelines/stages/grid.py", "schemas/features.py", *common),
              ("staging.trajectories",)),
        Stage("split", split.TABLE, split.run,
              ("sql/splits_vehicles.sql", "pipelines/stages/split.py", "schemas/splits.py", *common),
              ("staging.trajectories",)),
        Stage("samples", samples.TABLE, samples.run,
              ("sql/splits_sample_rows.sql", "sql/splits_samples.sql", "pipelines/stages/samples.py",
               "schemas/splits.py", *common),
              ("staging.trajectories", "splits.vehicles", "features.maneuvers", "features.neighbour_grid")),
    ]


STAGES: list[Stage] = _stages()
