"""trajmodel benchmark: the sample sets, per-sample scoring, the maneuver breakdown, provenance, end to end."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from schemas.warehouse import Warehouse
from trajmodel import stats
from trajmodel.ablation import run_ablation, select_variant
from trajmodel.benchmark import GROUPS, BenchmarkConfig, ScoredSet, model_statistics, reduce_scores
from trajmodel.cli import app
from trajmodel.data import open_split
from trajmodel.evaluate import score, score_samples, sta_eval_index
from trajmodel.models import build_model
from trajmodel.runs import NO_PROVENANCE, all_runs, data_source, latest_results
from trajmodel.train import TrainConfig, train


def test_sta_eval_sample_set_drops_exactly_the_neighbour_free_batches_of_128():
    nbr = torch.full((300, 39), -1, dtype=torch.int32)
    nbr[5, 3] = 17  # batch 0 (0..127) has one neighbour; batch 1 (128..255) none; batch 2 (256..299) one
    nbr[299, 38] = 4
    got = sta_eval_index(SimpleNamespace(nbr_rows=nbr))
    assert got.tolist() == list(range(128)) + list(range(256, 300))


def _hand_case():
    """6 samples of 3 vehicles, 2 steps; lateral 0 keep / 1 left / 2 right, longitudinal 1 braking."""
    key = torch.tensor([(1 << 56) | (v << 28) | f for v, f in [(1, 0), (1, 1), (2, 0), (2, 1), (3, 0), (3, 1)]])
    data = SimpleNamespace(key=key, target_row=torch.arange(6), lat=torch.tensor([0, 0, 1, 0, 2, 2]),
                           lon=torch.tensor([0, 1, 0, 0, 1, 0]))
    ts = ScoredSet.build(data, torch.arange(6))
    sq = np.array([[1.0, 4.0], [9.0, 16.0], [4.0, 0.0], [1.0, 1.0], [16.0, 25.0], [0.0, 9.0]])
    exists = np.ones((6, 2), bool)
    exists[5, 1] = False  # sample 5 has no second step
    sq[5, 1] = 0.0
    return ts, sq, exists


def test_maneuver_breakdown_is_the_rmse_of_each_group_of_samples():
    ts, sq, exists = _hand_case()
    assert ts.n_clusters == 3
    sc = {"sq": sq, "dist": np.sqrt(sq), "exists": exists, "nll": None, "min_dist": None, "min_final": None}
    red = reduce_scores(sc, ts)
    out = model_statistics({"m": [red]}, stats.vehicle_weights(ts.n_clusters, 200, seed=0))["m"]
    ft = 0.3048
    groups = {"all": [0, 1, 2, 3, 4, 5], "keep lane": [0, 1, 3], "left": [2], "right": [4, 5], "braking": [1, 4]}
    for g, rows in groups.items():
        for step in range(2):
            have = [r for r in rows if exists[r, step]]
            want = np.sqrt(sq[have, step].mean()) * ft
            assert out["rmse"][g]["value"][step] == pytest.approx(want), (g, step)
            assert out["count"][g][step] == len(have)
    # ADE/FDE over the samples with the whole horizon (all but sample 5)
    full = [0, 1, 2, 3, 4]
    assert out["ade"]["value"][0] == pytest.approx(np.sqrt(sq[full]).mean(1).mean() * ft)
    assert out["fde"]["value"][0] == pytest.approx(np.sqrt(sq[full, 1]).mean() * ft)
    assert out["vehicles"]["left"] == 1 and out["full_horizon_samples"] == 5
    assert list(out["rmse"]) == GROUPS


def test_nll_gets_the_cluster_bootstrap_interval_of_its_per_sample_values():
    """NLL is a mean over existing steps like the squared error: its estimate is the per-sample mean, its interval
    the same vehicle bootstrap. Vehicle 3's samples carry a high NLL: a replicate without it is lower, one with it
    twice higher, so the interval is wide; two seeds give the seed mean."""
    ts, sq, exists = _hand_case()
    nll = np.array([[1.0, 2.0], [1.0, 2.0], [1.5, 2.5], [1.5, 2.5], [6.0, 9.0], [6.0, 0.0]])
    nll[~exists] = 0.0
    runs = [reduce_scores({"sq": sq, "dist": np.sqrt(sq), "exists": exists, "nll": nll * k, "min_dist": None,
                           "min_final": None}, ts) for k in (1.0, 3.0)]
    weights = stats.vehicle_weights(ts.n_clusters, 400, seed=0)
    out = model_statistics({"m": runs}, weights)["m"]["nll"]
    for step in range(2):
        mean = nll[exists[:, step], step].mean()
        assert out["value"][step] == pytest.approx(2.0 * mean)  # mean over seeds of 1x and 3x
        assert out["low"][step] < mean < 2.0 * mean < out["high"][step]
        assert out["seed_sd"][step] == pytest.approx(np.std([mean, 3 * mean], ddof=1))
    one = model_statistics({"m": runs[:1]}, weights)["m"]["nll"]
    want = stats.estimate(runs[0]["nll"][None], runs[0]["cnt"][0], weights, root=False, seed=3000)
    assert one["low"] == pytest.approx(want.low.tolist()) and one["high"] == pytest.approx(want.high.tolist())


def test_per_sample_scores_agree_with_evaluate_and_min_over_modes_is_never_worse(sim_warehouse):
    data, _ = open_split(sim_warehouse, "test")
    torch.manual_seed(0)
    model = build_model("cs-lstm-m")
    index = torch.arange(len(data))
    sc = score_samples(model, data, "sta", torch.device("cpu"), index, batch_size=300)
    acc = score(model, data, "sta", torch.device("cpu"))
    cnt = sc["exists"].sum(0)
    assert cnt.tolist() == acc.count.tolist()
    assert np.sqrt(sc["sq"].sum(0) / cnt) == pytest.approx(acc.rmse_ft(), rel=1e-5)
    assert sc["nll"].sum(0) / cnt == pytest.approx(acc.nll_mean(), rel=1e-5)
    assert np.all(sc["nll"][~sc["exists"]] == 0)
    mean_err = (sc["dist"] * sc["exists"]).sum(1) / sc["exists"].sum(1)
    min_err = (sc["min_dist"] * sc["exists"]).sum(1) / sc["exists"].sum(1)
    assert np.all(min_err <= mean_err * (1 + 1e-5))  # float32 modes against the float64 scores
    last = sc["exists"].sum(1) - 1
    assert np.all(sc["min_final"] <= sc["dist"][np.arange(len(last)), last] * (1 + 1e-5))


def test_provenance_is_read_from_the_real_publishers_manifest(etl_warehouse, sim_warehouse):
    manifest = Warehouse(etl_warehouse).splits_manifest()
    prov = manifest["provenance"]
    shown = data_source(manifest)
    assert prov["source"] in ("simulator", "real")
    if prov["source"] == "simulator":
        sim = prov["simulator"]
        assert sim["seed"] == 1 and sim["minutes"] == 0.25
        assert shown == f"simulator {sim['version']}, seed 1, 0.25 min per file"
    else:
        assert shown.startswith(f"real NGSIM, {len(prov['files'])} file(s): ")
        assert all(f"{f['name']} sha256 {f['sha256'][:12]}" in shown for f in prov["files"])
    # a run records it, and `trajmodel runs` shows it
    rid = train(TrainConfig(warehouse=str(etl_warehouse), model="cv", max_val_samples=200), progress=False)
    assert [r["data_source"] for r in all_runs(etl_warehouse) if r["run_id"] == rid] == [shown]
    out = CliRunner().invoke(app, ["runs", "--warehouse", str(etl_warehouse)])
    assert out.exit_code == 0, out.output
    assert f"{manifest['data_version']}: {shown}" in out.output
    # a warehouse published without the record says so instead of guessing
    assert data_source(Warehouse(sim_warehouse).splits_manifest()) == NO_PROVENANCE


@pytest.mark.slow
def test_benchmark_end_to_end_on_the_real_etl_warehouse(etl_warehouse):
    res = CliRunner().invoke(app, [
        "benchmark", "--warehouse", str(etl_warehouse), "--models", "cv,sta-lstm", "--seeds", "2",
        "--budget", "0.1", "--test-every", "25", "--n-boot", "200", "--no-progress",
    ])
    assert res.exit_code == 0, res.output
    assert "paired differences to sta-lstm" in res.output and "by maneuver" in res.output
    reports = Warehouse(etl_warehouse).reports_dir
    result = json.loads((reports / "benchmark-sta.json").read_text())
    manifest = Warehouse(etl_warehouse).splits_manifest()
    assert result["data_source"] == data_source(manifest) and result["provenance"] == manifest["provenance"]
    assert set(result["models"]) == {"cv", "sta-lstm"}
    for model, m in result["models"].items():
        r = m["rmse"]["all"]
        assert all(lo <= v <= hi for v, lo, hi in zip(r["value"], r["low"], r["high"])), model
        assert r["value"] == sorted(r["value"])  # errors grow with the horizon
        assert len(result["runs"][model]) == 2
    stops = {r["stop_reason"] for r in result["runs"]["sta-lstm"]}
    assert stops <= {"early_stop", "budget"}
    assert all(r["train_seconds"] < 0.1 * 60 / 2 + 20 for r in result["runs"]["sta-lstm"])  # 3 s each + a validation
    d = result["models"]["cv"]["diff_vs_sta-lstm"]["rmse"]["all"]
    assert all(lo <= v <= hi for v, lo, hi in zip(d["value"], d["low"], d["high"]))
    md = (reports / "benchmark-sta.md").read_text()
    assert result["data_source"] in md
    assert (reports / "benchmark-sta-curves.png").stat().st_size > 10_000
    assert (reports / "benchmark-sta.csv").read_text().count("\n") == 2 * 5 * 5 + 1  # models x groups x steps
    assert len({r["run_id"] for r in latest_results(etl_warehouse)}) == 4


@pytest.mark.slow
def test_ablation_selects_on_validation_and_reports_the_test_comparison(sim_warehouse):
    cfg = BenchmarkConfig(warehouse=str(sim_warehouse), seeds=1, budget_min=0.15, n_boot=200, device="cpu")
    res = run_ablation(cfg, variants=[("base", {}), ("pool=mean", {"pool": "mean"})], progress=False, log=lambda s: None)
    losses = {r["variant"]: r["val_loss"] for r in res["variants"]}
    assert res["selected"] == min(losses, key=losses.get)  # one seed: the lowest, and the report says why
    assert res["selected"] == "base" or "one seed" in res["selection_reason"], res["selection_reason"]
    assert [r["variant"] for r in res["variants"] if r["selected"]] == [res["selected"]]
    label = f"hybrid[{res['selected']}]"
    assert set(res["models"]) == {label, "sta-lstm"}
    d = res["models"][label]["diff_vs_sta-lstm"]["rmse"]["all"]
    assert res["beats_baseline_at_every_step"] == all(v < 0 and s for v, s in zip(d["value"], d["significant"]))
    md = (Warehouse(sim_warehouse).reports_dir / "ablation-sta.md").read_text()
    assert "**selected**" in md and ("does NOT beat" in md or "beats sta-lstm at every step" in md)
    assert f"Selected: {res['selected']}: {res['selection_reason']}." in md


def _row(variant, losses):
    return {"variant": variant, "val_loss": float(np.mean(losses)),
            "runs": [{"best_val_loss": v} for v in losses]}


def test_a_variant_replaces_the_base_only_beyond_seed_noise():
    clear = [_row("base", [2.60, 2.61, 2.59]), _row("pos_enc=on", [2.30, 2.31, 2.29]), _row("layers=2", [9.0, 8.0, 9.5])]
    assert select_variant(clear)[0]["variant"] == "pos_enc=on"
    noisy = [_row("base", [2.52, 2.61]), _row("pos_enc=on", [2.48, 2.31])]  # the 2026-12-16 ablation's losses
    row, why = select_variant(noisy)
    assert row["variant"] == "base" and "not beyond seed noise" in why
    one_seed = [_row("base", [2.5]), _row("pool=mean", [2.4])]
    row, why = select_variant(one_seed)
    assert row["variant"] == "pool=mean" and "one seed" in why
    assert select_variant([_row("base", [2.0, 2.1]), _row("grid=conv", [3.0, 3.1])])[0]["variant"] == "base"
