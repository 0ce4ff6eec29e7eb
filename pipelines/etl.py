"""The ngsim-etl run sequence: ingest every raw file, run the feature stages, publish the Parquet splits.

This module knows nothing of Prefect. :func:`run_sequence` takes a :class:`Runner`, which executes each step:
the plain :class:`Runner` (what tests and benchmarks use, through :func:`run_etl`) calls them directly;
:mod:`pipelines.orchestration.etl_flow`'s runner runs each as a named Prefect task. The raw folder is listed
once per run (:func:`pipelines.rawfolder.list_raw_files`, by `ngsim etl` before it starts anything, or here):
that listing is what the step keys hash and what the ingest plans.

Skipping unchanged steps: every step has a *key*, the SHA-256 of the input files' names and hashes, the step's
code (its module's import closure and its SQL files, :mod:`pipelines.versions`), the ETL options and the key of
the step before it (:func:`step_keys`). After a step succeeds, its key, the tables it wrote and its report are
recorded in ``meta.step_keys`` inside the very DuckDB file being built, so the record is published (or lost)
together with the tables it describes. A re-run skips a step only when the recorded key matches and its tables
exist. The published ``data_version`` is the publish step's key, so it too changes with any input or code.
When the published file records every step with its current key, nothing is copied: the run is reported from
that record, and damaged splits are written again from the published file opened read-only
(:func:`finish_recorded`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb

from pipelines import audit, integrity
from pipelines.config import EtlConfig
from pipelines.integrity import DATA_VERSION_CHARS, INTEGRITY_SQL, META_TABLE, PUBLISH
from pipelines.ingest import (
    RAW_SQL, forget_raw_digests, load_parsed, parse_files, plan_ingest, prefetch_raw_digests,
    raw_file_sha256,
)
from pipelines.memory import tune_process_memory
from pipelines.publish import PUBLISH_SQL, publish_outputs, repair_outputs
from pipelines.rawfolder import IngestError, list_raw_files, require_readable_file
from pipelines.report import StageReport
from pipelines.stages import STAGES, Stage
from pipelines.stages.common import connect, sql_text
from pipelines.versions import REPO_ROOT, code_files, code_hash
from schemas.warehouse import Warehouse, WarehouseBusy, WarehouseError

INGEST = "ingest"
INGEST_TABLES = ("raw.trajectories", "raw.rejects", "raw.ingest_log")


class EtlBusy(WarehouseError):
    """Another ngsim-etl run holds the warehouse's writer lock."""


@dataclass
class StepResult:
    """What one step of the sequence produced; ``skipped`` when its recorded key matched."""

    name: str
    reports: list[StageReport]
    key: str
    skipped: bool = False


@dataclass
class EtlResult:
    """The stage reports of a whole run, and which steps were skipped as unchanged."""

    steps: list[StepResult] = field(default_factory=list)

    @property
    def reports(self) -> list[StageReport]:
        return [r for s in self.steps for r in s.reports]

    @property
    def skipped(self) -> list[str]:
        return [s.name for s in self.steps if s.skipped]


# -- keys ------------------------------------------------------------------------------------------------
def step_key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def step_code(root: Path = REPO_ROOT) -> dict[str, list[Path]]:
    """The files that version each step, in run order: its module's import closure and its SQL files."""
    # the ingest step records the audit and the datasets-present reports beside the parse (a skip replays them)
    code = {INGEST: sorted({*code_files("pipelines.ingest", RAW_SQL, root), *code_files("pipelines.audit", root=root),
                            *code_files("pipelines.integrity", INTEGRITY_SQL, root)})}
    for stage in STAGES:
        code[stage.name] = code_files(stage.module, stage.sql, root)
    code[PUBLISH] = code_files("pipelines.publish", PUBLISH_SQL, root)
    return code


def step_keys(inputs: list[list[str]], config: EtlConfig, root: Path = REPO_ROOT) -> dict[str, str]:
    """The key of every step, in run order, for input files ``inputs`` ([name, sha256] pairs) and the code
    under ``root``. Each key chains the one before it, so a change reruns that step and every later one."""
    opts = config.as_dict()
    keys: dict[str, str] = {}
    key = inputs
    for name, files in step_code(root).items():
        key = step_key(name, key, code_hash(files, root), opts)
        keys[name] = key
    return keys


def recorded_step(db_path: Path, name: str) -> tuple[str, list[StageReport]] | None:
    """The key and reports recorded for step ``name`` in ``db_path``, if the file and its tables all exist."""
    if not db_path.exists():
        return None
    with connect(db_path, read_only=True) as con:
        have = {f"{s}.{t}" for s, t in con.execute(sql_text("queries/catalog_tables")).fetchall()}
        if META_TABLE not in have:
            return None
        rows = con.execute(sql_text("queries/step_record"), {"step": name}).fetchall()
    if not rows:
        return None
    key, tables, reports = rows[0]
    if not set(json.loads(tables)) <= have:
        return None
    return key, [StageReport(**r) for r in json.loads(reports)]


def record_step(db_path: Path, name: str, key: str, reports: list[StageReport], tables: Sequence[str]) -> None:
    with connect(db_path) as con:
        con.execute(sql_text("meta/step_keys"))
        con.execute(
            f"insert or replace into {META_TABLE} values (?, ?, ?, ?, now())",
            [name, key, json.dumps(sorted(set(tables))), json.dumps([r.as_dict() for r in reports])],
        )


def cached_reports(db_path: Path, name: str, key: str) -> list[StageReport] | None:
    """The recorded reports of step ``name`` when its recorded key is ``key`` and its tables exist."""
    rec = recorded_step(db_path, name)
    if rec is not None and rec[0] == key:
        return rec[1]
    return None


# -- the steps -------------------------------------------------------------------------------------------
def ingest_step(files: list[Path], db_path: Path, config: EtlConfig, key: str,
                parse_all=parse_files,  # one file per core, on threads
                load=load_parsed) -> StepResult:
    """raw.*: of ``files`` (the raw folder's listing, :func:`pipelines.rawfolder.list_raw_files`), the new
    and changed ones parsed (``parse_all``, possibly in parallel) and loaded by one writer (``load``); files
    unchanged since their recorded ingest (same sha256, parser code and reject allowance) are not parsed
    again."""
    cached = cached_reports(db_path, INGEST, key)
    if cached is not None:
        return StepResult(INGEST, cached, key, skipped=True)
    plan = plan_ingest(files, db_path, config)
    parsed = parse_all(plan.to_parse, config) if plan.to_parse else []  # frames in memory, no work files
    loaded = load(db_path, parsed, plan.names)
    del parsed  # frees the parsed frames (GBs at full scale) before datasets_report/audit_step: lower peak memory
    by_file = {r.stage: r for r in loaded + plan.unchanged}
    reports = [by_file.pop(f"ingest:{n}") for n in plan.names if f"ingest:{n}" in by_file]
    reports += list(by_file.values())
    reports.append(integrity.datasets_report(db_path))  # both recorded with the step: a skip keeps them
    reports.append(audit.audit_step(db_path, strict=False))
    record_step(db_path, INGEST, key, reports, INGEST_TABLES)
    return StepResult(INGEST, reports, key)


def stage_step(stage: Stage, db_path: Path, config: EtlConfig, key: str) -> StepResult:
    """One feature stage: writes ``stage.table`` into ``db_path`` unless its key is recorded there."""
    cached = cached_reports(db_path, stage.name, key)
    if cached is not None:
        return StepResult(stage.name, cached, key, skipped=True)
    report = stage.run(db_path, config)
    record_step(db_path, stage.name, key, [report], [stage.table])
    return StepResult(stage.name, [report], key)


def republish_step(warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
    """The Parquet splits written again from the published ngsim.duckdb, opened read-only, whose record of the
    publish step already holds ``key`` (its tables, view and comments are final): the database is not copied,
    rewritten or renamed; ``splits/<data version>/`` is replaced whole. When only some of its Parquet files are
    damaged and its manifest is intact (:func:`pipelines.integrity.split_repair`), only those are written again
    and the manifest is kept; else (or when one written again is not the recorded file) every file is written
    and the manifest is new."""
    wh = Warehouse(warehouse_dir)
    version = key[:DATA_VERSION_CHARS]
    repair = integrity.split_repair(wh, version)
    reports = repair_outputs(wh.db_path, wh, version, *repair) if repair is not None else None
    if reports is None:
        reports = publish_outputs(wh.db_path, wh, config, version, read_only=True)
    return StepResult(PUBLISH, reports, key)


def publish_step(db_path: Path, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
    """The Parquet splits, published as ``splits/<data version>/`` unless the same key was published."""
    wh = Warehouse(warehouse_dir)
    cached = cached_reports(db_path, PUBLISH, key)
    if cached is not None:
        try:
            if not integrity.verify_splits(wh.current_splits()):  # every file as the manifest recorded it
                return StepResult(PUBLISH, cached, key, skipped=True)
        except WarehouseError:
            pass  # the split folder went missing or its pointer is damaged: publish again
    reports = publish_outputs(db_path, wh, config, key[:DATA_VERSION_CHARS])
    record_step(db_path, PUBLISH, key, reports, [])
    return StepResult(PUBLISH, reports, key)


class Runner:
    """How :func:`run_sequence` executes its steps. This one calls them in this process, one after the other;
    the Prefect flow's runner (pipelines.orchestration.etl_flow) runs each as a named task."""

    def ingest(self, files: list[Path], db_path: Path, config: EtlConfig, key: str) -> StepResult:
        return ingest_step(files, db_path, config, key)

    def stage(self, stage: Stage, db_path: Path, config: EtlConfig, key: str) -> StepResult:
        return stage_step(stage, db_path, config, key)

    def publish(self, db_path: Path, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
        return publish_step(db_path, warehouse_dir, config, key)

    def republish(self, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
        return republish_step(warehouse_dir, config, key)


def input_digests(files: list[Path]) -> list[list[str]]:
    """[file name, sha256] of every raw file of the listing, in its order (IngestError for one that went away
    or became unreadable since it was listed)."""
    prefetch_raw_digests(files)  # hashed on all cores at once; the loop below reads the memo
    digests = []
    for f in files:
        try:
            digests.append([f.name, raw_file_sha256(f)])
        except OSError as exc:
            raise IngestError(f"{f}: cannot be read ({exc.strerror or exc}); it was listed in the raw folder "
                              "when the run began") from None
    return digests


def listed_files(raw_dir: Path, names: Sequence[str] | None) -> list[Path]:
    """The raw folder's files: ``names`` when the caller listed the folder already (`ngsim etl` does, before
    it starts anything), else listed now. A name must be a plain, visible file name in ``raw_dir`` (flow
    parameters are user input)."""
    if names is None:
        return list_raw_files(raw_dir)
    for n in names:
        if not isinstance(n, str) or n != Path(n).name or n.startswith(".") or n in ("", ".."):
            raise IngestError(f"raw file {n!r}: expected a file name inside the raw folder {raw_dir}")
    paths = [raw_dir / n for n in sorted(names)]
    for p in paths:  # a listed FIFO or folder would hang or drop its dataset, as in list_raw_files
        require_readable_file(p)
    return paths


def recorded_run(wh: Warehouse, keys: dict[str, str]) -> list[StepResult] | None:
    """Every step as the published ngsim.duckdb records it, when each is recorded there with its current key
    and its tables exist (nothing to build); None otherwise."""
    if not wh.db_path.exists():
        return None
    steps = []
    try:
        for name, key in keys.items():
            reports = cached_reports(wh.db_path, name, key)
            if reports is None:
                return None
            steps.append(StepResult(name, reports, key, skipped=True))
    except duckdb.Error:
        return None  # an unreadable file: rebuild
    return steps


def damage_step(damaged_db: list[str], damaged_splits: list[str]) -> StepResult:
    """The verification step's result for damage found in the published files, each finding printed as a
    warning."""
    damage = integrity.damage_report(damaged_db, damaged_splits)
    print("\n".join(f"warning: {note}" for note in damage.notes))
    return StepResult(integrity.VERIFY_STAGE, [damage], "")


def finish_recorded(steps: list[StepResult], damaged_splits: list[str], wh: Warehouse, config: EtlConfig,
                    runner: Runner) -> EtlResult:
    """The run when the published ngsim.duckdb already holds every step with its current key: reported from
    that record. When the published splits are damaged, or are not the version this database records (a
    publish interrupted between the two renames), they are written again from the published database, read
    only: the database itself is neither copied nor renamed (caller holds its writer lock)."""
    reports = [r for s in steps for r in s.reports]
    version = steps[-1].key[:DATA_VERSION_CHARS]
    manifest, _ = integrity.published_manifest(wh)
    if not damaged_splits and (manifest or {}).get("data_version") == version:
        audit.enforce(reports, config.strict)
        return EtlResult(steps)
    result = EtlResult()
    if damaged_splits:
        result.steps.append(damage_step([], damaged_splits))
    integrity.check_datasets(wh.db_path, wh, config.allow_partial)
    audit.enforce(reports, config.strict)
    result.steps += steps[:-1]
    result.steps.append(runner.republish(wh.root, config, steps[-1].key))
    return result


def run_sequence(raw_dir: Path, warehouse_dir: Path, config: EtlConfig, runner: Runner | None = None,
                 code_root: Path = REPO_ROOT, raw_names: Sequence[str] | None = None) -> EtlResult:
    """Builds a private copy of ngsim.duckdb, runs every step in it and publishes it atomically. The step keys
    are derived from the code under ``code_root`` (a test points it at an edited copy). ``raw_names``: the
    raw folder's listing when the caller made it already; the folder is listed once per run either way."""
    runner = runner or Runner()
    tune_process_memory()
    forget_raw_digests()  # every raw file is hashed afresh by each run, once
    raw_dir = Path(raw_dir).resolve()
    files = listed_files(raw_dir, raw_names)
    inputs = input_digests(files)
    keys = step_keys(inputs, config, code_root)
    wh = Warehouse(warehouse_dir)
    wh.root.mkdir(parents=True, exist_ok=True)
    result = EtlResult()
    entered = False
    try:
        with wh.lock("ngsim.duckdb", wait=False):
            wh.sweep_staged_splits()  # split folders a crashed publish left in .build/
            # the published files are checked against the manifest's checksums before any skip is trusted
            damaged_db, damaged_splits = integrity.published_damage(wh)
            recorded = None if damaged_db else recorded_run(wh, keys)
            if recorded is not None:
                entered = True
                return finish_recorded(recorded, damaged_splits, wh, config, runner)
        if damaged_db or damaged_splits:
            result.steps.append(damage_step(damaged_db, damaged_splits))
        with wh.building(fresh=bool(damaged_db)) as db:  # a damaged ngsim.duckdb is rebuilt from the raw files
            entered = True
            result.steps.append(runner.ingest(files, db, config, keys[INGEST]))
            integrity.record_provenance(db, raw_dir)
            integrity.check_datasets(db, wh, config.allow_partial)
            audit.enforce(result.steps[-1].reports, config.strict)
            for stage in STAGES:
                result.steps.append(runner.stage(stage, db, config, keys[stage.name]))
            result.steps.append(runner.publish(db, wh.root, config, keys[PUBLISH]))
    except WarehouseBusy as exc:
        if entered:
            raise
        raise EtlBusy(f"another ETL run is in progress on {wh.root} ({exc})") from None
    return result


def run_etl(raw_dir: Path, warehouse_dir: Path, config: EtlConfig = EtlConfig()) -> list[StageReport]:
    """Runs the whole ETL into ``warehouse_dir`` and publishes it atomically; returns the stage reports."""
    return run_sequence(Path(raw_dir), Path(warehouse_dir), config).reports
