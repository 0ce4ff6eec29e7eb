"""The ``ngsim-etl`` flow: raw NGSIM files -> warehouse tables -> Parquet splits, one named task per step.

Run it in-process with ``ngsim etl --raw warehouse/raw --warehouse warehouse``, or serve it as a deployment
with ``ngsim serve`` and trigger ``prefect deployment run ngsim-etl/ngsim-etl --watch``.

The sequence is :func:`pipelines.etl.run_sequence`; this module only gives it a runner that makes each step a
Prefect task: ``parse <file>`` per raw file (concurrent, on the flow's task runner), ``load raw files``, then
one task per stage named as in the stage report, then ``publish splits``. Each task waits for the one before
it (``wait_for``, so the UI draws the order), logs its rows in and out, and attaches a table artifact of its
report; the run report is a Markdown artifact. The steps pass paths and names, never frames or connections
(Prefect would hash them). Whether a step is skipped is decided by the key recorded inside the warehouse, not
by Prefect's cache, so a deleted warehouse is rebuilt.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.context import FlowRunContext
from prefect.futures import PrefectFuture
from prefect.states import Completed, State
from prefect.task_runners import ThreadPoolTaskRunner
from rich.console import Console
from rich.markdown import Markdown

from pipelines.config import DEFAULT_RAW, DEFAULT_WAREHOUSE, EtlConfig
from pipelines.etl import (
    EtlResult,
    Runner,
    StepResult,
    ingest_step,
    publish_step,
    republish_step,
    run_sequence,
    stage_step,
)
from pipelines.ingest import ParsedFile, load_parsed, parse_file
from pipelines.orchestration.common import IO_RETRIES, quiet_expected_tracebacks
from pipelines.report import StageReport, markdown_table
from pipelines.stages import STAGES

ETL_REPORT_KEY = "ngsim-etl-report"
_STAGES = {s.name: s for s in STAGES}


def _artifact_key(name: str) -> str:
    """Prefect artifact keys: lowercase letters, digits and dashes."""
    return "ngsim-etl-" + "".join(c if c.isalnum() else "-" for c in name.lower())


def _report_step(result: StepResult) -> StepResult | State:
    """Logs rows in and out of each report of a step, attaches them as a table artifact, and marks a skipped
    step with a state named 'Skipped'."""
    log = get_run_logger()
    for r in result.reports:
        log.info("%s -> %s: %s rows in, %s rows out, dropped %s (%.2f s)%s", r.stage, r.table, f"{r.rows_in:,}",
                 f"{r.rows_out:,}", sum(r.dropped.values()), r.duration_s, " [recorded, skipped]" if result.skipped
                 else "")
    create_table_artifact(
        key=_artifact_key(result.name),
        table=[{"stage": r.stage, "table": r.table, "rows in": r.rows_in, "rows out": r.rows_out,
                "dropped": "; ".join(f"{k}: {v}" for k, v in r.dropped.items()),
                "notes": "; ".join(f"{k}: {v}" for k, v in r.notes.items()), "seconds": round(r.duration_s, 2)}
               for r in result.reports],
        description=f"{result.name}: rows in and out" + (" (skipped as unchanged)" if result.skipped else ""),
    )
    if result.skipped:
        log.info("%s: inputs and code unchanged since the recorded run; skipped", result.name)
        return Completed(name="Skipped", message="inputs and code unchanged", data=result)
    return result


@task(name="parse raw file", **IO_RETRIES)
def parse_raw_file(path: Path, config: EtlConfig) -> ParsedFile:
    """One raw NGSIM file parsed into typed frames (runs on the flow's task runner, in parallel; a Dask
    worker's frames come back pickled)."""
    parsed = parse_file(path, config)
    get_run_logger().info("%s: %s lines read, %s rows parsed (%s layout)", parsed.source_file,
                          f"{parsed.rows_read:,}", f"{parsed.rows_loaded:,}", parsed.layout)
    return parsed


@task(name="load raw files", **IO_RETRIES)
def load_raw_files(db_path: Path, parsed: list[ParsedFile], files: list[str]) -> list[StageReport]:
    """raw.* written by a single writer from the parsed files."""
    reports = load_parsed(db_path, parsed, files)
    get_run_logger().info("raw.trajectories: %s rows loaded from %d parsed file(s)",
                          f"{sum(r.rows_out for r in reports):,}", len(parsed))
    return reports


@task(name="ingest", **IO_RETRIES)
def ingest_recorded(result: StepResult) -> Any:
    """The ingest step when its key is recorded: nothing parsed, the recorded reports reported."""
    return _report_step(result)


@task(**IO_RETRIES)
def run_stage(stage: str, db_path: Path, config: EtlConfig, key: str) -> Any:
    """One feature stage (pipelines.stages), writing its table into the build copy of the warehouse."""
    return _report_step(stage_step(_STAGES[stage], db_path, config, key))


@task(name="publish splits", **IO_RETRIES)
def publish_splits(db_path: Path, warehouse_dir: Path, config: EtlConfig, key: str) -> Any:
    """The validated Parquet splits and their manifest, published atomically as ``splits/<data version>/``."""
    return _report_step(publish_step(db_path, warehouse_dir, config, key))


@task(name="publish splits", **IO_RETRIES)
def republish_splits(warehouse_dir: Path, config: EtlConfig, key: str) -> Any:
    """Only the Parquet splits, written again from the published ngsim.duckdb (read-only) when every step is
    recorded there with its key but the splits are damaged or not that version."""
    return _report_step(republish_step(warehouse_dir, config, key))


def _edge(state: State) -> State:
    """``state`` for the next task's ``wait_for``, its result replaced by ``True``. Prefect draws an edge from
    every task that returned a value found inside a ``wait_for`` state's result (it links the values one level
    inside each result to its task); the parse tasks run on threads, so their values (file names, counts) are
    the very objects inside the load task's reports, and every later step would wait for the parse tasks too.
    A bool is never linked; Prefect still reads the state (final, completed) and the task run it names."""
    return state.model_copy(update={"data": True})


class PrefectRunner(Runner):
    """Runs each step of :func:`pipelines.etl.run_sequence` as a Prefect task that waits for the previous one."""

    def __init__(self) -> None:
        self.previous: list[State | PrefectFuture] = []

    def _call(self, t: Any, *args: Any, name: str | None = None) -> Any:
        name = name or t.name  # the task run carries the step's name, not an auto-numbered one
        t = t.with_options(name=name, task_run_name=name)
        state = t(*args, wait_for=self.previous, return_state=True)
        self.previous = [_edge(state)]
        return state.result()

    def _parse_all(self, files: list[Path], config: EtlConfig) -> list[PrefectFuture]:
        return [parse_raw_file.with_options(task_run_name=f"parse {Path(f).name}").submit(
                    f, config, wait_for=self.previous) for f in files]

    def _load(self, db_path: Path, parsed: list[PrefectFuture], files: list[str]) -> list[StageReport]:
        for future in parsed:  # a failed parse raises its own error (file, line, column); else the load task
            future.result()    # would only end "not run, upstream failed" and the flow in an UnfinishedRun traceback
        return self._call(load_raw_files, db_path, parsed, files)  # the futures are its inputs: edges to them

    def ingest(self, files: list[Path], db_path: Path, config: EtlConfig, key: str) -> StepResult:
        result = ingest_step(files, db_path, config, key, parse_all=self._parse_all, load=self._load)
        if result.skipped:
            return self._call(ingest_recorded, result)
        for r in result.reports:
            get_run_logger().info("%s: %s rows in, %s rows out", r.stage, f"{r.rows_in:,}", f"{r.rows_out:,}")
        return result

    def stage(self, stage: Any, db_path: Path, config: EtlConfig, key: str) -> StepResult:
        return self._call(run_stage, stage.name, db_path, config, key, name=stage.name)

    def publish(self, db_path: Path, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
        return self._call(publish_splits, db_path, warehouse_dir, config, key)

    def republish(self, warehouse_dir: Path, config: EtlConfig, key: str) -> StepResult:
        return self._call(republish_splits, warehouse_dir, config, key)


def report_markdown(result: EtlResult, title: str = "ngsim-etl stage report") -> str:
    skipped = ", ".join(result.skipped) or "none"
    return (f"# {title}\n\n{markdown_table(result.reports)}\n\n"
            f"Skipped as unchanged (same input file hashes and code): {skipped}\n")


PARSE_THREADS = len(os.sched_getaffinity(0))
"""Raw files parsed at once, one per usable core (CPU affinity), on threads of the flow process (Polars, numpy and hashlib release
the GIL): a process pool's workers each import Prefect and the pipeline first, 8-24 s on 2 cores."""


@flow(name="ngsim-etl", task_runner=ThreadPoolTaskRunner(max_workers=PARSE_THREADS), log_prints=True)
def ngsim_etl(
    raw_dir: str = DEFAULT_RAW,
    warehouse_dir: str = DEFAULT_WAREHOUSE,
    max_reject_fraction: float = 0.0,
    protocol: str = "reference",
    allow_partial: bool = False,
    strict: bool = False,
    raw_files: list[str] | None = None,
) -> dict:
    """Raw NGSIM files in ``raw_dir`` -> the warehouse tables and Parquet splits in ``warehouse_dir``.
    ``allow_partial`` publishes fewer than six datasets; ``strict`` refuses suspicious raw data; ``raw_files``:
    the names in ``raw_dir`` when the caller listed it already (`ngsim etl`), else it is listed here."""
    quiet_expected_tracebacks()
    config = EtlConfig(max_reject_fraction=max_reject_fraction, protocol=protocol, allow_partial=allow_partial,
                       strict=strict)
    result = run_sequence(Path(raw_dir), Path(warehouse_dir), config, PrefectRunner(), raw_names=raw_files)
    md = report_markdown(result)
    if result.skipped:
        get_run_logger().info("skipped as unchanged (same input hashes and code): %s", ", ".join(result.skipped))
    if FlowRunContext.get() is not None:
        create_markdown_artifact(markdown=md, key=ETL_REPORT_KEY, description="rows in/out/dropped per stage")
    return {"reports": [r.as_dict() for r in result.reports], "skipped": result.skipped}


def run_etl_flow(raw: Path, warehouse: Path, max_reject_fraction: float = 0.0,
                 dask_address: str | None = None, allow_partial: bool = False, strict: bool = False,
                 raw_files: list[Path] | None = None) -> dict:
    """Runs ngsim-etl in this process (its parse tasks on the Dask scheduler at ``dask_address`` if given);
    ``raw_files``: the raw folder's listing (:func:`pipelines.rawfolder.list_raw_files`) if the caller made it."""
    quiet_expected_tracebacks()
    runner_flow = ngsim_etl
    if dask_address:
        from prefect_dask import DaskTaskRunner  # only with --dask-address: it imports dask.distributed

        runner_flow = ngsim_etl.with_options(task_runner=DaskTaskRunner(address=dask_address))
    return runner_flow(raw_dir=str(Path(raw).resolve()), warehouse_dir=str(Path(warehouse).resolve()),
                       max_reject_fraction=max_reject_fraction, allow_partial=allow_partial, strict=strict,
                       raw_files=None if raw_files is None else [f.name for f in raw_files])


def print_report(out: dict, warehouse: Path) -> None:
    """The stage report of a finished run on stdout (rendered on a terminal, Markdown on a pipe)."""
    reports = [StageReport(**r) for r in out["reports"]]
    console = Console()
    console.print(Markdown(markdown_table(reports)) if console.is_terminal else markdown_table(reports),
                  soft_wrap=True)
    console.print(f"skipped as unchanged: {', '.join(out['skipped']) or 'none'}")
    console.print(f"warehouse: {Path(warehouse).resolve()}")
