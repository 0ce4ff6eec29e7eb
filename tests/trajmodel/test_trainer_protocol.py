"""The training protocol: early stopping with the best checkpoint, budget, weights_only checkpoints, failed runs,
argument checks (TrainConfig and the CLI)."""

from __future__ import annotations

import csv
import json
from datetime import datetime

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner

from trajmodel import train as train_module
from trajmodel.cli import app
from trajmodel.evaluate import evaluate_run
from trajmodel.models.baselines import CSLSTMManeuver
from trajmodel.models.sta_lstm import STALSTM
from trajmodel.runs import get_run, run_dir
from trajmodel.train import TrainConfig, TrainingFailed, load_checkpoint, train


def _cfg(wh, **kw) -> TrainConfig:
    base = dict(warehouse=str(wh), model="sta-lstm", epochs=2, max_samples=384, max_val_samples=256, batch_size=64,
                seed=3, threads=1)
    return TrainConfig(**{**base, **kw})


def _metrics(wh, run_id) -> list[dict]:
    with (run_dir(wh, run_id) / "metrics.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_early_stopping_keeps_the_best_checkpoint(sim_warehouse, monkeypatch):
    """A validation curve that falls, then rises: training stops after `patience` worse validations and
    best.pt holds the weights of the best one (the weights after 2 steps, as a 2-step run gives them)."""
    curve = iter([5.0, 4.0, 6.0, 7.0, 8.0, 9.0])
    monkeypatch.setattr(train_module, "validation_loss", lambda *a, **k: next(curve))
    rid = train(_cfg(sim_warehouse, epochs=5, val_every=64, patience=2, log_every=1, run_id="es"), progress=False)
    monkeypatch.undo()

    last = load_checkpoint(run_dir(sim_warehouse, rid) / "last.pt", "sta-lstm")
    best = load_checkpoint(run_dir(sim_warehouse, rid) / "best.pt", "sta-lstm")
    assert last["state"]["stop_reason"] == "early_stop" and last["step"] == 4  # validations after steps 1, 2, 3, 4
    assert best["step"] == 2 and best["val_loss"] == 4.0
    run = get_run(sim_warehouse, rid)
    assert run["status"] == "finished" and run["epochs_done"] == 0 and run["final_val_loss"] == 7.0
    assert (run["stop_reason"], run["best_step"], run["best_val_loss"]) == ("early_stop", 2, 4.0)

    two = train(_cfg(sim_warehouse, epochs=1, max_samples=128, run_id="two-steps"), progress=False)
    expect = load_checkpoint(run_dir(sim_warehouse, two) / "last.pt")["state_dict"]
    assert all(torch.equal(best["state_dict"][k], expect[k]) for k in expect)
    assert not all(torch.equal(last["state_dict"][k], expect[k]) for k in expect)

    rows = _metrics(sim_warehouse, rid)
    assert [float(r["loss"]) for r in rows if r["phase"] == "val"] == [5.0, 4.0, 6.0, 7.0]
    assert [int(r["step"]) for r in rows if r["phase"] == "train"] == [1, 2, 3, 4]
    assert all(r["lr"] == "0.001" and int(r["samples"]) == 64 * int(r["step"]) for r in rows)
    events = EventAccumulator(str(run_dir(sim_warehouse, rid) / "tb"))
    events.Reload()
    assert [e.value for e in events.Scalars("loss/val")] == [5.0, 4.0, 6.0, 7.0]


def test_patience_ends_cs_lstm_m_pretraining_then_the_run(sim_warehouse, monkeypatch):
    """A flat validation curve and patience 1: the MSE pre-training (5 of 8 epochs by default) ends at its second
    validation, training and validation go on with NLL + BCE at once, and the NLL phase stops the run at its own
    second validation (step 4). Before, patience never ended the pre-training: 5 epochs of MSE first."""
    seen_val, seen_train = [], []
    monkeypatch.setattr(train_module, "validation_loss", lambda model, data, cfg, epoch, total, device: seen_val.append(epoch) or 5.0)
    original = CSLSTMManeuver.loss
    monkeypatch.setattr(CSLSTMManeuver, "loss", lambda self, batch, epoch, total: seen_train.append(epoch) or original(self, batch, epoch, total))
    rid = train(_cfg(sim_warehouse, model="cs-lstm-m", epochs=8, val_every=64, patience=1, run_id="pre"), progress=False)
    monkeypatch.undo()
    last = load_checkpoint(run_dir(sim_warehouse, rid) / "last.pt", "cs-lstm-m")
    assert last["state"]["stop_reason"] == "early_stop" and last["step"] == 4 and last["state"]["final_phase"]
    history = json.loads((run_dir(sim_warehouse, rid) / "history.json").read_text())
    assert [h["objective"] for h in history] == ["mse", "mse", "nll+bce", "nll+bce"]
    assert seen_val == [0, 0, 7, 7] and seen_train == [0, 0, 7, 7]  # epoch 7 of 8: the NLL + BCE objective
    assert get_run(sim_warehouse, rid)["stop_reason"] == "early_stop"


def test_a_run_from_before_best_pt_is_scored_from_its_checkpoint_pt(sim_warehouse):
    """Runs trained before best.pt existed have only checkpoint.pt, in d9f5d84's layout (its created_utc a
    datetime, so a plain weights_only load fails): evaluate scores it and says so; no weights at all is one
    clear error."""
    rid = train(_cfg(sim_warehouse, epochs=1, max_samples=128, run_id="old"), progress=False)
    folder = run_dir(sim_warehouse, rid)
    new = evaluate_run(sim_warehouse, rid, "test", max_samples=300, write_reports=False)
    best = load_checkpoint(folder / "best.pt")
    torch.save({"model": "sta-lstm", "config": best["config"], "data_version": best["data_version"], "epoch": 1,
                "state_dict": best["state_dict"], "optim": {}, "rng": torch.get_rng_state(), "history": [],
                "created_utc": datetime(2026, 12, 1, 9, 30)}, folder / "checkpoint.pt")
    (folder / "best.pt").unlink()
    (folder / "last.pt").unlink()
    res = CliRunner().invoke(app, ["evaluate", "--warehouse", str(sim_warehouse), "--run", rid, "--max-samples", "300"])
    assert res.exit_code == 0, res.output
    assert "predates best.pt; scored its checkpoint.pt" in res.output
    old = evaluate_run(sim_warehouse, rid, "test", max_samples=300, write_reports=False)
    assert old["checkpoint"] == "checkpoint.pt" and new["checkpoint"] == "best.pt" and old["rmse_ft"] == new["rmse_ft"]
    legacy = torch.load(folder / "checkpoint.pt", weights_only=False)
    legacy["state_dict"] = {("old_" + k): v for k, v in legacy["state_dict"].items()}  # another version's names
    torch.save(legacy, folder / "checkpoint.pt")
    res = CliRunner().invoke(app, ["evaluate", "--warehouse", str(sim_warehouse), "--run", rid])
    assert res.exit_code == 1 and "its weights do not fit the current sta-lstm model" in res.output, res.output
    assert "Traceback" not in res.output
    (folder / "checkpoint.pt").unlink()
    res = CliRunner().invoke(app, ["evaluate", "--warehouse", str(sim_warehouse), "--run", rid])
    assert res.exit_code == 1 and "has no best.pt (nor an older run's checkpoint.pt)" in res.output
    assert "Traceback" not in res.output


def test_budget_stops_after_one_step_and_validates(sim_warehouse):
    rid = train(_cfg(sim_warehouse, budget_s=1e-9, run_id="budget"), progress=False)
    last = load_checkpoint(run_dir(sim_warehouse, rid) / "last.pt")
    assert last["state"]["stop_reason"] == "budget" and last["step"] == 1
    assert [(r["step"], r["phase"]) for r in _metrics(sim_warehouse, rid)] == [("1", "train"), ("1", "val")]
    run = get_run(sim_warehouse, rid)
    assert run["status"] == "finished" and run["device"] == "cpu, 1 CPU thread(s)" and run["config"]["threads_used"] == 1
    assert load_checkpoint(run_dir(sim_warehouse, rid) / "best.pt")["step"] == 1


def test_checkpoints_load_weights_only_and_resume_with_a_scheduler(sim_warehouse):
    """Both files load with torch.load(weights_only=True); a plateau-scheduled run resumed after an
    interruption ends with the weights and lr of an uninterrupted one; evaluation reads best.pt."""
    cfg = dict(epochs=3, scheduler="plateau", plateau_patience=0, plateau_factor=0.5, lr=0.05)
    full = train(_cfg(sim_warehouse, **cfg), progress=False)
    part = train(_cfg(sim_warehouse, **cfg), progress=False, stop_after_epoch=2)
    train(_cfg(sim_warehouse, run_id=part, **cfg), resume=True, progress=False)
    for rid in (full, part):
        for name in ("best.pt", "last.pt"):
            ckpt = torch.load(run_dir(sim_warehouse, rid) / name, map_location="cpu", weights_only=True)
            assert ckpt["model"] == "sta-lstm" and isinstance(ckpt["config"], dict)
    a, b = (torch.load(run_dir(sim_warehouse, r) / "last.pt", weights_only=True) for r in (full, part))
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    assert a["optim"]["param_groups"][0]["lr"] == b["optim"]["param_groups"][0]["lr"]
    assert [h["val_loss"] for h in a["state"]["history"]] == [h["val_loss"] for h in b["state"]["history"]]
    res = evaluate_run(sim_warehouse, part, max_samples=64, write_reports=False)
    assert res["n_samples"] == 64


def test_an_error_marks_the_run_failed(sim_warehouse, monkeypatch):
    calls = {"n": 0}
    real = STALSTM.loss

    def flaky(self, batch, epoch, total):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk on fire")
        return real(self, batch, epoch, total)

    monkeypatch.setattr(STALSTM, "loss", flaky)
    with pytest.raises(TrainingFailed, match=r"run failing failed \(RuntimeError: disk on fire\).*marked 'failed'"):
        train(_cfg(sim_warehouse, run_id="failing"), progress=False)
    assert get_run(sim_warehouse, "failing")["status"] == "failed"


def test_bf16_autocast_path_trains(sim_warehouse):
    rid = train(_cfg(sim_warehouse, epochs=1, max_samples=128, amp="on"), progress=False)
    assert all(torch.isfinite(v).all() for v in load_checkpoint(run_dir(sim_warehouse, rid) / "best.pt")["state_dict"].values())


@pytest.mark.parametrize("field, value, option", [
    ("epochs", 0, "--epochs"), ("batch_size", 0, "--batch-size"), ("batch_size", -128, "--batch-size"),
    ("patience", 0, "--patience"), ("max_samples", 0, "--max-samples"), ("max_val_samples", -1, "--max-val-samples"),
    ("val_every", -5, "--val-every"), ("budget_s", 0.0, "--budget-s"), ("budget_s", float("nan"), "--budget-s"),
    ("lr", -1e-3, "--lr"), ("lr", float("inf"), "--lr"), ("lr_decay", 1.5, "--lr-decay"), ("threads", 0, "--threads"),
    ("scheduler", "cosine", "--scheduler"), ("epochs", 2.5, "--epochs"), ("batch_size", True, "--batch-size"),
    ("protocol", "xx", "--protocol"), ("amp", "yes", "--amp"), ("run_id", "../../outside", "--run-id"),
    ("run_id", "", "--run-id"),
])
def test_config_rejects_bad_values(field, value, option):
    with pytest.raises(ValueError, match=f"{field} \\({option}\\) must be"):
        TrainConfig(warehouse="wh", model="sta-lstm", **{field: value})


@pytest.mark.parametrize("args, message", [
    (["--epochs", "0"], "epochs (--epochs) must be an integer >= 1"),
    (["--batch-size", "0"], "batch_size (--batch-size) must be an integer >= 1"),
    (["--batch-size", "-3"], "batch_size (--batch-size) must be an integer >= 1"),
    (["--patience", "0"], "patience (--patience) must be an integer >= 1"),
    (["--max-samples", "0"], "max_samples (--max-samples) must be an integer >= 1"),
    (["--nproc", "0"], "--nproc must be an integer >= 1"),
])
def test_cli_rejects_bad_arguments_before_any_run(tmp_path, args, message):
    wh = tmp_path / "warehouse"
    res = CliRunner().invoke(app, ["train", "--warehouse", str(wh), "--model", "sta-lstm", *args])
    assert res.exit_code == 1, res.output
    assert message in res.output and "Traceback" not in res.output
    assert not wh.exists()  # nothing recorded


def test_untrained_model_gets_one_validation_and_both_checkpoints(sim_warehouse):
    rid = train(_cfg(sim_warehouse, model="cv"), progress=False)
    run = get_run(sim_warehouse, rid)
    assert (run["status"], run["stop_reason"], run["epochs_done"]) == ("finished", "max_epochs", 0)
    rows = _metrics(sim_warehouse, rid)
    assert [(r["step"], r["phase"]) for r in rows] == [("0", "val")]
    assert float(rows[0]["loss"]) == pytest.approx(run["best_val_loss"], rel=1e-5) and run["best_val_loss"] > 0  # 6 digits
    for name in ("best.pt", "last.pt"):
        assert torch.load(run_dir(sim_warehouse, rid) / name, weights_only=True)["model"] == "cv"
