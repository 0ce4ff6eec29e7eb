"""The ngsim-etl sequence: ingest every raw file, run the feature stages, publish the Parquet splits.

One definition of the sequence serves both the plain runner (:func:`run_etl`, what tests and benchmarks call)
and the Prefect flow in :mod:`pipelines.flows`, which passes a :class:`Steps` that runs each step as a named
Prefect task and parses the files as concurrent tasks.

Skipping unchanged steps: every step has a *key*, the SHA-256 of the input files' hashes, the step's code
files, the ETL options and the keys of the steps before it. After a step succeeds, its key, the tables it wrote
and its report are recorded in ``meta.step_keys`` inside the very DuckDB file being built, so the record is
published (or lost) together with the tables it describes. A re-run skips a step only when the recorded key
matches and its tables exist: deleting the warehouse, changing a raw file, a SQL file or a stage's Python file
all make the step (and everything after it) run again.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import time
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb

from pipelines.config import EtlConfig
from pipelines.report import StageReport
from schemas.warehouse import Warehouse, WarehouseBusy, WarehouseError

REPO_ROOT = Path(__file__).resolve().parents[1]
INGEST_CODE = ("pipelines/ingest", "pipelines/ingest.py", "schemas/raw.py")
"""Code that versions the ingestion step (whichever of these exist)."""
OUTPUTS_CODE = ("pipelines/outputs.py", "pipelines/outputs", "schemas/splits.py")
"""Code that versions the published Parquet splits."""
META_TABLE = "meta.step_keys"
PUBLISH = "publish splits"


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
def code_hash(paths: Sequence[str]) -> str:
    """SHA-256 over the content of the repository files (or every *.py/*.sql under folders) in ``paths``."""
    h = hashlib.sha256()
    for rel in sorted(paths):
        p = REPO_ROOT / rel
        files = sorted(q for q in p.rglob("*") if q.suffix in (".py", ".sql")) if p.is_dir() else [p]
        for f in files:
            if f.is_file():
                h.update(str(f.relative_to(REPO_ROOT)).encode())
                h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def step_key(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def recorded_step(db_path: Path, name: str) -> tuple[str, list[StageReport]] | None:
    """The key and reports recorded for step ``name`` in ``db_path``, if its tables all still exist."""
    con = duckdb.connect(str(db_path), read_only=True)
    try:
        have = {
            f"{s}.{t}"
            for s, t in con.sql("select schema_name, table_name from duckdb_tables()").fetchall()
        }
        if META_TABLE not in have:
            return None
        rows = con.execute(f"select key, tables, reports from {META_TABLE} where step = ?", [name]).fetchall()
    finally:
        con.close()
    if not rows:
        return None
    key, tables, reports = rows[0]
    if not set(json.loads(tables)) <= have:
        return None
    return key, [StageReport(**r) for r in json.loads(reports)]


def record_step(db_path: Path, name: str, key: str, reports: list[StageReport], tables: Sequence[str]) -> None:
    con = duckdb.connect(str(db_path))
    try:
        con.execute("create schema if not exists meta")
        con.execute(
            f"create table if not exists {META_TABLE} (step varchar primary key, key varchar, tables varchar,"
            " reports varchar, recorded_utc timestamptz)"
        )
        con.execute(
            f"insert or replace into {META_TABLE} values (?, ?, ?, ?, now())",
            [name, key, json.dumps(sorted(set(tables))), json.dumps([r.as_dict() for r in reports])],
        )
    finally:
        con.close()


def _cached(db_path: Path, name: str, key: str) -> list[StageReport] | None:
    rec = recorded_step(db_path, name)
    if rec is not None and rec[0] == key:
        return rec[1]
    return None


# -- the steps -------------------------------------------------------------------------------------------
def ingest_step(raw_dir: Path, db_path: Path, config: EtlConfig, key: str, steps: "Steps") -> StepResult:
    """raw.*: the new and changed raw files parsed (``steps.parse_all``, possibly in parallel) and loaded by
    one writer (``steps.load``); files unchanged since their recorded ingest are not parsed again."""
    import shutil

    from pipelines.ingest import plan_ingest

    cached = _cached(db_path, "ingest", key)
    if cached is not None:
        return StepResult("ingest", cached, key, skipped=True)
    plan = plan_ingest(raw_dir, db_path)
    work_dir = db_path.with_name(db_path.name + ".parse")  # swept by Warehouse.building after a crash
    work_dir.mkdir(exist_ok=True)
    try:
        parsed = steps.parse_all(plan.to_parse, work_dir, config) if plan.to_parse else []
        loaded = steps.load(db_path, parsed, plan.names)
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)
    by_file = {r.stage: r for r in loaded + plan.unchanged}
    reports = [by_file.pop(f"ingest:{n}") for n in plan.names if f"ingest:{n}" in by_file]
    reports += list(by_file.values())
    record_step(db_path, "ingest", key, reports, ["raw.trajectories", "raw.rejects", "raw.ingest_log"])
    return StepResult("ingest", reports, key)


def stage_step(stage: Any, db_path: Path, config: EtlConfig, key: str) -> StepResult:
    """One feature stage: writes ``stage.table`` into ``db_path`` unless its key is recorded there."""
    cached = _cached(db_path, stage.name, key)
    if cached is not None:
        return StepResult(stage.name, cached, key, skipped=True)
    report = stage.run(db_path, config)
    record_step(db_path, stage.name, key, [report], [stage.table])
    return StepResult(stage.name, [report], key)


def publish_step(db_path: Path, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
    """The Parquet splits, published via Warehouse.publish_splits unless the same key was published."""
    from pipelines.outputs import publish_outputs

    wh = Warehouse(warehouse_dir)
    cached = _cached(db_path, PUBLISH, key)
    if cached is not None:
        try:
            wh.current_splits()
            return StepResult(PUBLISH, cached, key, skipped=True)
        except WarehouseError:
            pass  # the split folder went missing: publish again
    reports = publish_outputs(db_path, wh, config)
    record_step(db_path, PUBLISH, key, reports, [])
    return StepResult(PUBLISH, reports, key)


def plain_parse_all(files: list[Path], work_dir: Path, config: EtlConfig) -> list:
    from pipelines.ingest import parse_file

    return [parse_file(f, work_dir, config) for f in files]


def plain_load(db_path: Path, parsed: list, files: list[str]) -> list[StageReport]:
    from pipelines.ingest import load_parsed

    return load_parsed(db_path, parsed, files)


def plain_call(name: str, fn: Callable[..., StepResult], *args: Any) -> StepResult:
    return fn(*args)


@dataclass(frozen=True)
class Steps:
    """How the sequence executes its steps: ``call(name, step_fn, *args)`` runs one step (plainly, or as a
    Prefect task named ``name``), ``parse_all(files, work_dir, config)`` parses the raw files and
    ``load(db_path, parsed, file_names)`` writes them into raw.* (see pipelines.ingest.load_parsed)."""

    call: Callable[..., StepResult] = plain_call
    parse_all: Callable[[list[Path], Path, EtlConfig], list] = plain_parse_all
    load: Callable[[Path, list, list[str]], list[StageReport]] = plain_load


def run_sequence(raw_dir: Path, warehouse_dir: Path, config: EtlConfig, steps: Steps = Steps()) -> EtlResult:
    """Builds a private copy of ngsim.duckdb, runs every step in it and publishes it atomically."""
    from pipelines.ingest import file_sha256, list_raw_files
    from pipelines.memory import tune_process_memory
    from pipelines.stages import STAGES

    tune_process_memory()

    raw_dir = Path(raw_dir).resolve()
    if not raw_dir.is_dir():
        raise WarehouseError(f"raw folder {raw_dir} does not exist; create it with `ngsim synth --out {raw_dir}`")
    wh = Warehouse(warehouse_dir)
    wh.root.mkdir(parents=True, exist_ok=True)
    files = list_raw_files(raw_dir)
    inputs = [[Path(f).name, file_sha256(f)] for f in files]
    opts = config.as_dict()
    result = EtlResult()
    entered = False
    try:
        with wh.building() as db:
            entered = True
            key = step_key("ingest", inputs, code_hash(INGEST_CODE), opts)
            result.steps.append(steps.call("ingest", ingest_step, raw_dir, db, config, key, steps))
            for stage in STAGES:
                key = step_key(stage.name, key, code_hash(stage.code), opts)
                result.steps.append(steps.call(stage.name, stage_step, stage, db, config, key))
            if STAGES and importlib.util.find_spec("pipelines.outputs") is not None:
                key = step_key("publish", key, code_hash(OUTPUTS_CODE), opts)
                result.steps.append(steps.call(PUBLISH, publish_step, db, wh.root, config, key))
    except WarehouseBusy as exc:
        if entered:
            raise
        raise EtlBusy(f"another ETL run is in progress on {wh.root} ({exc})") from None
    return result


def run_etl(raw_dir: Path, warehouse_dir: Path, config: EtlConfig = EtlConfig()) -> list[StageReport]:
    """Runs the whole ETL into ``warehouse_dir`` and publishes it atomically; returns the stage reports."""
    return run_sequence(Path(raw_dir), Path(warehouse_dir), config).reports


# -- Prefect environment ---------------------------------------------------------------------------------
SERVE_URL_FILE = "ngsim-serve.url"
"""Written into PREFECT_HOME by `ngsim serve` while its local server runs, so that `ngsim etl` uses it."""


def api_healthy(url: str, timeout: float = 3.0) -> bool:
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout) as r:
            return r.status == 200
    except Exception:
        return False


def prefect_env(warehouse_dir: Path) -> None:
    """Points Prefect at the warehouse (call before importing prefect).

    PREFECT_HOME defaults to ``<warehouse>/.prefect``. Without PREFECT_API_URL, a server that `ngsim serve`
    runs for this warehouse is used if it answers; otherwise Prefect starts an ephemeral one, which takes
    20-30 s on 2 cores, so its start timeout is raised.
    """
    home = Path(os.environ.setdefault("PREFECT_HOME", str(Path(warehouse_dir).resolve() / ".prefect")))
    home.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    if not os.environ.get("PREFECT_API_URL"):
        marker = home / SERVE_URL_FILE
        if marker.exists():
            url = marker.read_text().strip()
            if url and api_healthy(url, timeout=1.0):
                os.environ["PREFECT_API_URL"] = url


@contextmanager
def prefect_api(warehouse_dir: Path) -> Iterator[str]:
    """A Prefect API for a command that runs a flow in-process (enter before importing prefect).

    PREFECT_API_URL when set, else the server of a running `ngsim serve` for this warehouse, else a local
    server started here (127.0.0.1, SQLite in ``<warehouse>/.prefect``) and stopped on exit. Not Prefect's
    ephemeral mode: its task-runner worker processes would each start one more temporary server.
    """
    prefect_env(warehouse_dir)
    url = os.environ.get("PREFECT_API_URL")
    if url:
        yield url
        return
    from pipelines.serve import start_server, stop_process

    proc, url = start_server(Path(os.environ["PREFECT_HOME"]))
    os.environ["PREFECT_API_URL"] = url
    try:
        yield url
    finally:
        _drain_prefect_workers()
        del os.environ["PREFECT_API_URL"]
        stop_process(proc)


def _drain_prefect_workers() -> None:
    """Sends the logs and events still queued to the server before it stops (else they fail at exit)."""
    import sys

    if "prefect" not in sys.modules:
        return
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=10)
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass


def require_api() -> None:
    """Fails with a clear message when PREFECT_API_URL names a server that does not answer."""
    url = os.environ.get("PREFECT_API_URL")
    if url and not api_healthy(url, timeout=3.0):
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            time.sleep(1.0)
            if api_healthy(url, timeout=3.0):
                return
        raise WarehouseError(
            f"the Prefect server at PREFECT_API_URL={url} is not reachable; start it (`prefect server start` "
            "or `ngsim serve`) or unset PREFECT_API_URL to run with a temporary local server"
        )
