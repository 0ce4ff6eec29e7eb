"""The ``trajmodel-eval`` flow: re-evaluates the latest run of each model on the current test split, and fails
when a model regressed (RMSE in metres at the last prediction step) or was trained on other data.

Served with ``ngsim serve`` (daily by default, ``--eval-cron``); run now with
``prefect deployment run trajmodel-eval/trajmodel-eval --watch``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact
from prefect.context import FlowRunContext

from pipelines.config import DEFAULT_WAREHOUSE
from pipelines.orchestration.common import IO_RETRIES, quiet_expected_tracebacks
from schemas.warehouse import Warehouse, WarehouseError
from trajmodel.evaluate import evaluate_run
from trajmodel.runs import latest_runs

EVAL_REPORT_KEY = "trajmodel-eval-report"
RMSE_TOLERANCE_M = 0.05
"""How much worse (metres, at the last prediction step) a re-evaluation may be than the recorded value."""


class EvaluationFailed(WarehouseError):
    """A scheduled re-evaluation found no model, a regression, or models trained on other data."""


@task(name="evaluate model", **IO_RETRIES)
def evaluate_model(warehouse_dir: str, run_id: str, split: str) -> dict:
    """One model run re-evaluated on the current ``split``; the result is appended to eval.results."""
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
    if evaluate is None:
        evaluate = evaluate_run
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
