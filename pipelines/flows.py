"""The Prefect flows: ``ngsim-etl`` (raw NGSIM files -> warehouse tables -> Parquet splits) and
``trajmodel-eval`` (re-evaluates the latest run of each model on the current test split).

Run them in-process with ``ngsim etl --raw warehouse/raw --warehouse warehouse``, or serve them as deployments
with ``ngsim serve`` and trigger ``prefect deployment run ngsim-etl/ngsim-etl --watch``.

Every ETL step is one task named as in the stage report; the steps pass paths and table names, never frames or
connections (Prefect would hash them). Whether a step is skipped is decided by the key recorded inside the
warehouse (see :mod:`pipelines.etl`), not by Prefect's result cache, so a deleted warehouse is rebuilt.
"""

from __future__ import annotations

import logging
import math
import sys
from pathlib import Path
from typing import Any

import duckdb
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.context import FlowRunContext
from prefect.states import Completed, State
from prefect.task_runners import ProcessPoolTaskRunner

from pipelines.config import EtlConfig
from pipelines.etl import (
    EtlResult,
    StepResult,
    Steps,
    ingest_step,
    prefect_env,
    require_api,
    run_sequence,
)
from pipelines.report import StageReport, markdown_table
from schemas.warehouse import WarehouseError

DEFAULT_RAW = "warehouse/raw"
DEFAULT_WAREHOUSE = "warehouse"
ETL_REPORT_KEY = "ngsim-etl-report"
EVAL_REPORT_KEY = "trajmodel-eval-report"
RMSE_TOLERANCE_M = 0.05
"""How much worse (metres, at the last prediction step) a re-evaluation may be than the recorded value."""

_NOT_TRANSIENT = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def retry_on_io_error(task: Any, task_run: Any, state: Any) -> bool:
    """Retry a step only when it failed on I/O (a flaky disk or a briefly held DuckDB file lock)."""
    try:
        state.result()
    except _NOT_TRANSIENT:
        return False
    except (OSError, duckdb.IOException):
        return True
    except BaseException:
        return False
    return False


class _ExpectedErrorsWithoutTraceback(logging.Filter):
    """Bad input and a busy warehouse are reported by their message (which names the file, row and column);
    Prefect's traceback of such an error only buries that message."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if exc is not None and isinstance(exc, _expected_errors()):
            record.exc_info = None
            record.exc_text = None
        return True


def _expected_errors() -> tuple[type[BaseException], ...]:
    try:
        from pipelines.ingest import IngestError
    except ImportError:
        return (WarehouseError,)
    return (WarehouseError, IngestError)


def quiet_expected_tracebacks() -> None:
    """Installs the filter on the handlers of Prefect's loggers (idempotent)."""
    for name in ("prefect", ""):
        for handler in logging.getLogger(name).handlers:
            if not any(isinstance(f, _ExpectedErrorsWithoutTraceback) for f in handler.filters):
                handler.addFilter(_ExpectedErrorsWithoutTraceback())


def exit_with_flow_process() -> None:
    """Pool-worker initializer: a worker whose flow process died (kill -9) exits instead of lingering; its
    memory is tuned like the flow process's (pipelines.memory)."""
    import os
    import threading
    import time

    from pipelines.memory import tune_process_memory

    quiet_expected_tracebacks()
    tune_process_memory()  # the workers parse the raw files: large numpy temporaries
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-flow-process", daemon=True).start()


_io_retries = dict(retries=2, retry_delay_seconds=2, retry_condition_fn=retry_on_io_error, cache_policy=NO_CACHE)


@task(name="parse raw file", **_io_retries)
def parse_raw_file(path: Path, work_dir: Path, config: EtlConfig) -> Any:
    """One raw NGSIM file parsed into the work folder (runs on the flow's task runner, in parallel)."""
    from pipelines.ingest import parse_file

    return parse_file(path, work_dir, config)


@task(name="load raw files", **_io_retries)
def load_raw_files(db_path: Path, parsed: list, files: list[str]) -> list[StageReport]:
    """raw.* written by a single writer from the parsed files."""
    from pipelines.ingest import load_parsed

    return load_parsed(db_path, parsed, files)


@task(name="etl step", **_io_retries)
def etl_step(fn: Any, args: tuple) -> Any:
    """One step of the sequence; a step whose recorded key matched ends in a state named 'Skipped'."""
    result: StepResult = fn(*args)
    if result.skipped:
        get_run_logger().info("%s: inputs and code unchanged since the recorded run; skipped", result.name)
        return Completed(name="Skipped", message="inputs and code unchanged", data=result)
    return result


def _flow_parse_all(files: list[Path], work_dir: Path, config: EtlConfig) -> list:
    futures = [parse_raw_file.with_options(task_run_name=f"parse {Path(f).name}").submit(f, work_dir, config)
               for f in files]
    return [fut.result() for fut in futures]


def _flow_call(name: str, fn: Any, *args: Any) -> StepResult:
    if fn is ingest_step:
        # ingestion fans out into per-file tasks, which Prefect can only submit from the flow itself
        return fn(*args)
    out = etl_step.with_options(name=name, task_run_name=name)(fn, args)
    return out.result() if isinstance(out, State) else out


FLOW_STEPS = Steps(call=_flow_call, parse_all=_flow_parse_all, load=load_raw_files)


def report_markdown(result: EtlResult, title: str = "ngsim-etl stage report") -> str:
    skipped = ", ".join(result.skipped) or "none"
    return (f"# {title}\n\n{markdown_table(result.reports)}\n\n"
            f"Skipped as unchanged (same input file hashes and code): {skipped}\n")


@flow(name="ngsim-etl", task_runner=ProcessPoolTaskRunner(initializer=exit_with_flow_process), log_prints=True)
def ngsim_etl(
    raw_dir: str = DEFAULT_RAW,
    warehouse_dir: str = DEFAULT_WAREHOUSE,
    max_reject_fraction: float = 0.0,
    protocol: str = "reference",
) -> dict:
    """Raw NGSIM files in ``raw_dir`` -> the warehouse tables and Parquet splits in ``warehouse_dir``."""
    quiet_expected_tracebacks()
    config = EtlConfig(max_reject_fraction=max_reject_fraction, protocol=protocol)
    result = run_sequence(Path(raw_dir), Path(warehouse_dir), config, FLOW_STEPS)
    md = report_markdown(result)
    if result.skipped:
        get_run_logger().info("skipped as unchanged (same input hashes and code): %s", ", ".join(result.skipped))
    if FlowRunContext.get() is not None:
        create_markdown_artifact(markdown=md, key=ETL_REPORT_KEY, description="rows in/out/dropped per stage")
    return {"reports": [r.as_dict() for r in result.reports], "skipped": result.skipped}


# -- trajmodel-eval --------------------------------------------------------------------------------------
class EvaluationFailed(WarehouseError):
    """A scheduled re-evaluation found no model, a regression, or models trained on other data."""


@task(name="evaluate model", **_io_retries)
def evaluate_model(warehouse_dir: str, run_id: str, split: str) -> dict:
    """One model run re-evaluated on the current ``split``; the result is appended to eval.results."""
    from trajmodel.evaluate import evaluate_run

    return evaluate_run(Path(warehouse_dir), run_id, split=split)


def _last_step_rmse_m(result: dict) -> float:
    rmse = result["rmse_m"]
    values = list(rmse.values()) if isinstance(rmse, dict) else list(rmse)
    return float(values[-1])


def judge(run: dict, result: dict, current_version: str, tolerance_m: float) -> list[str]:
    """Why a re-evaluation fails: the data changed since training, or the last-step RMSE (m) got worse than
    the recorded value by more than ``tolerance_m``."""
    problems = []
    trained_on = run.get("data_version")
    if trained_on and trained_on != current_version:
        problems.append(f"data version changed since training ({trained_on} -> {current_version})")
    recorded = run.get("recorded_rmse_m")
    now = _last_step_rmse_m(result)
    if recorded is not None and math.isfinite(now) and now > float(recorded) + tolerance_m:
        problems.append(f"RMSE at the last step got worse: {now:.3f} m vs {float(recorded):.3f} m recorded "
                        f"(tolerance {tolerance_m:.3f} m)")
    if not math.isfinite(now):
        problems.append("RMSE at the last step is not finite")
    return problems


def reevaluate(warehouse_dir: Path, split: str = "test", tolerance_m: float = RMSE_TOLERANCE_M,
               evaluate: Any = None) -> tuple[list[dict], str, list[str]]:
    """The latest run of each model name, re-evaluated on the current ``split`` (RMSE in metres): one row per
    model, the Markdown report, and the reasons to fail (empty when every model is fine). ``evaluate(wh,
    run_id, split)`` defaults to trajmodel.evaluate.evaluate_run (the flow passes it as a task)."""
    from schemas.warehouse import Warehouse
    from trajmodel.runs import latest_runs

    if evaluate is None:
        from trajmodel.evaluate import evaluate_run as evaluate
    wh = Warehouse(Path(warehouse_dir))
    runs = latest_runs(wh.root)
    if not runs:
        msg = (f"evaluation with no models: {wh.eval_db_path} records no finished training run; "
               f"train one first (`trajmodel train --warehouse {wh.root} --model ...`)")
        return [], f"# trajmodel-eval failed\n\n{msg}\n", [msg]
    current = wh.splits_manifest()["data_version"]
    rows, failures = [], []
    for run in runs:
        result = evaluate(str(wh.root), run["run_id"], split)
        problems = judge(run, result, current, tolerance_m)
        failures += [f"{run['model']} ({run['run_id']}): {p}" for p in problems]
        rows.append({"model": run["model"], "run_id": run["run_id"], "rmse_last_m": _last_step_rmse_m(result),
                     "recorded_rmse_m": run.get("recorded_rmse_m"), "trained_on": run.get("data_version"),
                     "data_version": current, "status": "; ".join(problems) or "ok"})
    table = ["| model | run | RMSE last step (m) | recorded (m) | trained on data | status |",
             "|---|---|---:|---:|---|---|"]
    for r in rows:
        rec = "-" if r["recorded_rmse_m"] is None else f"{r['recorded_rmse_m']:.3f}"
        table.append(f"| {r['model']} | {r['run_id']} | {r['rmse_last_m']:.3f} | {rec} | {r['trained_on']} "
                     f"| {r['status']} |")
    verdict = ("**FAILED**:\n\n" + "\n".join(f"- {f}" for f in failures)) if failures else "All models ok."
    md = (f"# trajmodel-eval on {split} (data version {current}, tolerance {tolerance_m:.3f} m)\n\n"
          + "\n".join(table) + f"\n\n{verdict}\n")
    return rows, md, failures


@flow(name="trajmodel-eval", log_prints=True)
def trajmodel_eval(warehouse_dir: str = DEFAULT_WAREHOUSE, split: str = "test",
                   tolerance_m: float = RMSE_TOLERANCE_M) -> list[dict]:
    """Re-evaluates the latest run of each model; fails (and its artifact says why) on no models, a last-step
    RMSE worse than recorded by more than ``tolerance_m`` metres, or data that changed since training."""

    def evaluate(wh: str, run_id: str, split_: str) -> dict:
        return evaluate_model.with_options(task_run_name=f"evaluate {run_id}")(wh, run_id, split_)

    quiet_expected_tracebacks()
    rows, md, failures = reevaluate(Path(warehouse_dir), split, tolerance_m, evaluate)
    if FlowRunContext.get() is not None:
        create_markdown_artifact(markdown=md, key=EVAL_REPORT_KEY, description="re-evaluation of the latest runs")
    print(md)
    if failures:
        raise EvaluationFailed("; ".join(failures))
    return rows


# -- CLI entry -------------------------------------------------------------------------------------------
def _fail(message: str) -> None:
    import typer
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(1)


def run_etl_flow(raw: Path, warehouse: Path, max_reject_fraction: float = 0.0,
                 dask_address: str | None = None) -> dict:
    """Runs ngsim-etl in this process (on the Dask scheduler at ``dask_address`` if given)."""
    quiet_expected_tracebacks()
    prefect_env(warehouse)
    raw = Path(raw).resolve()
    if not raw.is_dir():
        raise WarehouseError(f"raw folder {raw} does not exist; create it with `ngsim synth --out {raw}`")
    require_api()
    runner_flow = ngsim_etl
    if dask_address:
        from prefect_dask import DaskTaskRunner

        runner_flow = ngsim_etl.with_options(task_runner=DaskTaskRunner(address=dask_address))
    return runner_flow(raw_dir=str(raw), warehouse_dir=str(Path(warehouse).resolve()),
                       max_reject_fraction=max_reject_fraction)


def etl_command(raw: Path, warehouse: Path, max_reject_fraction: float = 0.0, dask_address: str | None = None) -> None:
    """`ngsim etl`: the flow in-process, then the stage report; bad input ends in one clear line."""
    from rich.console import Console
    from rich.markdown import Markdown

    try:
        from pipelines.ingest import IngestError
    except ImportError:  # ingestion not written yet
        IngestError = WarehouseError  # type: ignore[misc,assignment]
    try:
        out = run_etl_flow(raw, warehouse, max_reject_fraction, dask_address)
    except (IngestError, WarehouseError) as exc:
        _fail(str(exc))
        return
    reports = [StageReport(**r) for r in out["reports"]]
    console = Console()
    # a terminal gets a rendered table; a pipe gets the Markdown itself, unwrapped
    console.print(Markdown(markdown_table(reports)) if console.is_terminal else markdown_table(reports),
                  soft_wrap=True)
    console.print(f"skipped as unchanged: {', '.join(out['skipped']) or 'none'}")
    console.print(f"warehouse: {Path(warehouse).resolve()}")


if __name__ == "__main__":  # pragma: no cover - use `ngsim etl` / `ngsim serve`
    sys.exit("run `ngsim etl` or `ngsim serve`; this module only defines the flows")
