"""trajmodel-eval: re-evaluates the latest run of each model on the current test split, records the result,
and fails with the reason on no models, a last-step RMSE regression, or data changed since training."""

from __future__ import annotations

import shutil
from datetime import datetime

import duckdb
import pytest

from pipelines.orchestration.eval_flow import RMSE_TOLERANCE_M, judge, reevaluate
from schemas.warehouse import Warehouse


@pytest.fixture(scope="module")
def trained(clean_warehouse, tmp_path_factory):
    """A copy of the clean warehouse with one finished constant-velocity run (no parameters: trains in seconds)."""
    from trajmodel.train import TrainConfig, train

    wh = shutil.copytree(clean_warehouse, tmp_path_factory.mktemp("trained") / "wh")
    run_id = train(TrainConfig(warehouse=str(wh), model="cv", epochs=1, device="cpu"), progress=False)
    return wh, run_id


def _results(wh, run_id):
    """Every eval.results row of ``run_id``, read from eval.duckdb as a user's SQL would (its catalog is ``eval``)."""
    con = duckdb.connect(str(Warehouse(wh).eval_db_path), read_only=True)
    try:
        cur = con.execute("select * from eval.eval.results where run_id = ? order by evaluated_utc, step", [run_id])
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, r)) for r in cur.fetchall()]
    finally:
        con.close()


def test_evaluation_with_no_models_fails_with_a_clear_message(clean_warehouse):
    rows, md, failures = reevaluate(clean_warehouse)
    assert rows == []
    assert failures and failures[0].startswith("evaluation with no models")
    assert "trajmodel train" in failures[0] and failures[0] in md


def test_reevaluation_appends_results_with_time_and_data_version(trained, tmp_path):
    wh = shutil.copytree(trained[0], tmp_path / "wh")
    run_id = trained[1]
    version = Warehouse(wh).splits_manifest()["data_version"]
    rows, md, failures = reevaluate(wh)
    assert failures == [], md
    assert [r["run_id"] for r in rows] == [run_id]
    first = _results(wh, run_id)
    assert first and {r["data_version"] for r in first} == {version}
    assert all(isinstance(r["evaluated_utc"], datetime) for r in first)
    rows2, _, failures2 = reevaluate(wh)  # now judged against the value recorded by the first evaluation
    assert failures2 == []
    assert rows2[0]["recorded_rmse_m"] == pytest.approx(rows[0]["rmse_last_m"])
    assert len(_results(wh, run_id)) == 2 * len(first)


def test_a_last_step_rmse_worse_than_recorded_fails_the_evaluation(trained, tmp_path):
    from trajmodel.runs import append_results, get_run

    wh = shutil.copytree(trained[0], tmp_path / "wh")
    run = get_run(wh, trained[1])
    # the run's first test evaluation recorded a last-step RMSE 1 m better than the model can do now
    rows, _, _ = reevaluate(shutil.copytree(wh, tmp_path / "probe"))
    better = rows[0]["rmse_last_m"] - 1.0
    append_results(wh, [{"eval_id": "earlier", "run_id": run["run_id"], "model": run["model"], "split": "test",
                         "protocol": run["protocol"], "step": 5, "horizon_s": 1.0, "rmse_m": better,
                         "rmse_ft": better / 0.3048, "count": 1, "data_version": run["data_version"],
                         "evaluated_utc": datetime(2000, 1, 1)}])
    _, md, failures = reevaluate(wh)
    assert len(failures) == 1 and "RMSE at the last step got worse" in failures[0]
    assert "FAILED" in md and run["run_id"] in md


def test_data_changed_since_training_fails_the_evaluation(trained, tmp_path):
    from trajmodel.runs import get_run, upsert_run

    wh = shutil.copytree(trained[0], tmp_path / "wh")
    run = get_run(wh, trained[1])
    run["config"] = None
    upsert_run(wh, {**run, "data_version": "older-data"})
    _, md, failures = reevaluate(wh)
    assert len(failures) == 1 and "data version changed since training (older-data ->" in failures[0]


@pytest.mark.parametrize("now, recorded, trained_on, expect", [
    (1.00, 1.00, "v1", []),
    (1.00 + RMSE_TOLERANCE_M * 0.9, 1.00, "v1", []),
    (1.00 + RMSE_TOLERANCE_M * 1.1, 1.00, "v1", ["worse"]),
    (0.50, None, "v1", []),
    (0.50, 1.00, "v0", ["data version"]),
    (float("nan"), 1.00, "v1", ["not finite"]),
])
def test_judge(now, recorded, trained_on, expect):
    problems = judge({"data_version": trained_on, "recorded_rmse_m": recorded},
                     {"rmse_m": [0.1, 0.2, now]}, "v1", RMSE_TOLERANCE_M)
    assert len(problems) == len(expect) and all(e in p for e, p in zip(expect, problems))
