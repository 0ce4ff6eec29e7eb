"""The feature stages of ngsim-etl after ingestion, in run order (raw -> staging -> features -> splits).

One module per table, named ``s<run order>_<schema>_<table>.py``, so ``ls`` tells the order. Each stage reads
tables from, and writes its table into, the DuckDB file at ``db_path`` (a private build copy, see
:mod:`schemas.warehouse`); it validates its output with its Pandera schema and returns a StageReport.

A stage declares what it is: its table, the tables it reads, its SQL files and its module. What versions it
(its step key) is derived from these: the module's import closure and the SQL files (:mod:`pipelines.versions`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from pipelines.stages import (
    s1_staging_trajectories,
    s2_features_maneuvers,
    s3_features_neighbour_grid,
    s4_splits_vehicles,
    s5_splits_sample_rows,
)


@dataclass(frozen=True)
class Stage:
    name: str
    """As users see it in reports and the Prefect UI."""
    table: str
    """The table it writes, schema-qualified."""
    run: Callable[[Path, EtlConfig], StageReport]
    inputs: tuple[str, ...]
    """Tables it reads."""
    sql: tuple[str, ...]
    """Its SQL files, as ``sql/<name>.sql`` names (``staging/trajectories``)."""
    module: str
    """Its module; its import closure versions the stage together with the SQL files."""


def _stage(name: str, module) -> Stage:
    return Stage(name, module.TABLE, module.run, module.INPUTS, module.SQL, module.__name__)


STAGES: list[Stage] = [
    _stage("staging", s1_staging_trajectories),
    _stage("maneuvers", s2_features_maneuvers),
    _stage("neighbour grid", s3_features_neighbour_grid),
    _stage("split", s4_splits_vehicles),
    _stage("samples", s5_splits_sample_rows),
]
