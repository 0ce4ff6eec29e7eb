from __future__ import annotations

import duckdb
import pytest
import torch
from typer.testing import CliRunner

from trajmodel.benchmark import DEFAULT_BUDGET_MIN, RECIPES
from trajmodel.cli import app
from trajmodel.evaluate import evaluate_run
from trajmodel.runs import get_run, latest_results, latest_runs, run_dir
from trajmodel.train import CheckpointMismatch, TrainConfig, TrainingDiverged, load_checkpoint, train


def _cfg(wh, model="sta-lstm", **kw):
    base = dict(warehouse=str(wh), model=model, epochs=2, max_samples=384, max_val_samples=256, batch_size=64, seed=7, threads=1)
    return TrainConfig(**{**base, **kw})


def _weights(wh, run_id):
    return load_checkpoint(run_dir(wh, run_id) / "last.pt")["state_dict"]


def test_resume_gives_the_same_weights_and_seed_is_deterministic(sim_warehouse):
    full = train(_cfg(sim_warehouse), progress=False)
    again = train(_cfg(sim_warehouse), progress=False)
    part = train(_cfg(sim_warehouse), progress=False, stop_after_epoch=1)
    assert get_run(sim_warehouse, part)["status"] == "running"
    assert load_checkpoint(run_dir(sim_warehouse, part) / "last.pt")["epoch"] == 1
    resumed = train(_cfg(sim_warehouse, run_id=part), resume=True, progress=False)
    assert resumed == part
    a, b, c = _weights(sim_warehouse, full), _weights(sim_warehouse, again), _weights(sim_warehouse, part)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(a[k], c[k]) for k in a)
    ckpt = load_checkpoint(run_dir(sim_warehouse, part) / "last.pt")
    assert ckpt["data_version"] == "test-v1" and ckpt["config"]["model"] == "sta-lstm" and ckpt["epoch"] == 2
    rows = (run_dir(sim_warehouse, part) / "metrics.csv").read_text().splitlines()
    assert rows[0] == "step,samples,epoch,phase,loss,lr,wall_s"
    assert [r.split(",")[3] for r in rows[1:]].count("val") == 2  # one validation per epoch, none repeated by resume
    run = get_run(sim_warehouse, part)
    assert run["status"] == "finished" and run["epochs_done"] == 2 and run["data_source"] == "unknown (no provenance in manifest)"


def test_checkpoint_of_another_model_is_refused(sim_warehouse):
    rid = train(_cfg(sim_warehouse, epochs=1), progress=False)
    with pytest.raises(CheckpointMismatch, match="checkpoint of model 'sta-lstm', not 'hybrid'"):
        train(_cfg(sim_warehouse, model="hybrid", run_id=rid), resume=True, progress=False)


def test_nan_loss_stops_with_a_clear_message(sim_warehouse, monkeypatch):
    from trajmodel.models.sta_lstm import STALSTM

    monkeypatch.setattr(STALSTM, "loss", lambda self, batch, e, t: self(batch).pred.sum() * float("nan"))
    with pytest.raises(TrainingDiverged, match=r"loss became nan at epoch 1, batch 1 .* lower --lr"):
        train(_cfg(sim_warehouse, epochs=1, run_id="nan-run"), progress=False)
    assert get_run(sim_warehouse, "nan-run")["status"] == "failed"


def test_evaluate_appends_results_and_latest_runs(sim_warehouse):
    sta = train(_cfg(sim_warehouse, epochs=1), progress=False)
    cv = train(_cfg(sim_warehouse, model="cv"), progress=False)
    pm = train(_cfg(sim_warehouse, model="cs-lstm-m", epochs=2), progress=False)
    r1 = evaluate_run(sim_warehouse, sta)
    r2 = evaluate_run(sim_warehouse, sta, max_samples=200)
    assert r1["count"][0] == r1["n_samples"] and r2["n_samples"] == 200
    assert r1["count"] == sorted(r1["count"], reverse=True)
    assert r1["nll"] is None and r1["data_version"] == "test-v1"
    rm = evaluate_run(sim_warehouse, pm, split="val")
    assert rm["nll"] is not None and len(rm["nll"]) == 5
    evaluate_run(sim_warehouse, cv)
    con = duckdb.connect(str(sim_warehouse / "eval.duckdb"), read_only=True)
    try:
        con.execute("use eval.eval")
        n = con.execute("select count(distinct eval_id), count(*) from results where run_id = ?", [sta]).fetchall()[0]
    finally:
        con.close()
    assert n == (2, 10)
    latest = {r["model"]: r for r in latest_runs(sim_warehouse)}
    assert set(latest) == {"sta-lstm", "cv", "cs-lstm-m"}
    assert latest["sta-lstm"]["run_id"] == sta and latest["sta-lstm"]["data_version"] == "test-v1"
    assert latest["sta-lstm"]["recorded_rmse_m"] == pytest.approx(r1["rmse_m"][-1])
    test_rows = latest_results(sim_warehouse, "test")
    assert {r["run_id"] for r in test_rows} == {sta, cv}
    assert [r["n_samples"] for r in test_rows if r["run_id"] == sta][0] == 200  # the latest evaluation
    for ext in ("csv", "md", "png"):
        assert (sim_warehouse / "reports" / sta / f"test-rmse.{ext}").stat().st_size > 0


def test_cli_errors(tmp_path, sim_warehouse):
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--warehouse", str(tmp_path / "none"), "--model", "sta-lstm"])
    assert res.exit_code == 1 and "does not exist" in res.output
    res = runner.invoke(app, ["train", "--warehouse", str(sim_warehouse), "--model", "lstm9000"])
    assert res.exit_code == 2 and "'lstm9000' is not one of" in res.output and "'sta-lstm'" in res.output
    (tmp_path / "empty").mkdir()
    res = runner.invoke(app, ["evaluate", "--warehouse", str(tmp_path / "empty"), "--run", "x"])
    assert res.exit_code == 1 and "not in" in res.output
    res = runner.invoke(app, ["models"])
    assert res.exit_code == 0 and "124,835" in res.output and "194,954" in res.output


def test_cli_end_to_end_compare_and_attention(sim_warehouse):
    runner = CliRunner()
    res = runner.invoke(app, ["train-all", "--warehouse", str(sim_warehouse), "--epochs", "1", "--max-samples", "256",
                              "--eval-samples", "300", "--models", "cv,physics-notebook,sta-lstm", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "published, real NGSIM" in res.output and "measured" in res.output
    sta = [r for r in latest_runs(sim_warehouse) if r["model"] == "sta-lstm"][0]["run_id"]
    sta_run = get_run(sim_warehouse, sta)
    # the benchmark's recipe, one source of truth: only the options given replace its values
    recipe = dict(RECIPES["quick"], epochs=1, max_samples=256)
    assert {k: sta_run["config"][k] for k in recipe} == recipe
    assert sta_run["config"]["budget_s"] == DEFAULT_BUDGET_MIN * 60  # the only learned model gets the whole budget
    res = runner.invoke(app, ["attention", "--warehouse", str(sim_warehouse), "--run", sta, "--max-samples", "300"])
    assert res.exit_code == 0, res.output
    folder = sim_warehouse / "reports" / sta
    assert (folder / "attention-temporal-test.png").exists() and (folder / "attention-spatial-test.png").exists()
    import numpy as np

    z = np.load(folder / "attention-test.npz")
    assert z["temporal"].shape == (300, 16) and z["spatial"].shape == (300, 40)
    assert np.allclose(z["spatial"].sum(1), 1, atol=1e-5)
    cv = [r for r in latest_runs(sim_warehouse) if r["model"] == "cv"][0]["run_id"]
    res = runner.invoke(app, ["attention", "--warehouse", str(sim_warehouse), "--run", cv])
    assert res.exit_code == 1 and "has no attention weights" in res.output
    md = (sim_warehouse / "reports" / "compare-sta.md").read_text()
    assert "physics-notebook" in md and "| ft |" in md and "unknown (no provenance in manifest), data_version test-v1" in md
