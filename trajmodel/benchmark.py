"""`trajmodel benchmark`: every model trained with K seeds, scored on the same test samples, with honest intervals.

What it does, in order:

1. Trains each model of ``models`` (default :data:`ORDER`: cv and every learned model; physics-notebook is left
   out, its protocol is not these samples') once per seed (seeds ``seed, seed + 1, ...``), each run until its
   validation loss stops improving (early stopping) or its share of the budget ends, whichever comes first.
2. Scores every run (the weights of its best validation loss, ``best.pt``) on one sample set of the test split:
   the whole split (default), or ``sample_set="sta-eval"``: the STA-LSTM evaluation's set, which drops every
   batch of 128 consecutive samples in which no sample has a neighbour (:func:`trajmodel.evaluate.sta_eval_index`);
   ``test_every=N`` keeps every N-th sample of that set (N = 1: all).
3. Per model and 0.2 s step: RMSE (m), with a 95 % interval from a bootstrap over test vehicles and seeds
   (:mod:`trajmodel.stats`: samples of one vehicle are not independent; the estimate is the mean over seeds of
   each seed's RMSE, the interval resamples vehicles and seeds); ADE and FDE (m) over the samples whose future
   reaches the last step; NLL per step (nats, per ft^2 as in the reference; the same interval) for the probabilistic cs-lstm-m, with
   its minADE/minFDE over its 6 maneuver modes beside the most-likely-mode RMSE; the RMSE by maneuver (keep
   lane, left, right: the lateral label; braking: the longitudinal label, any lateral one).
4. Paired differences model - sta-lstm on the same samples and the same resampled vehicles; a difference whose
   interval contains 0 is marked "not significant".
5. Writes ``reports/benchmark-<protocol>.{json,csv,md}`` (the JSON has everything, the CSV one row per model,
   group and step), ``reports/benchmark-<protocol>-curves.png`` (validation loss of every run, from its
   metrics.csv), and each run's RMSE to ``eval.results``. Every file names the data's provenance.

Budget (``budget_min``): minutes of TRAINING in total, split equally over the runs of the learned models
(models x seeds); None or 0: no limit (each run ends by early stopping or its maximum epochs). Scoring comes on
top (measured on the 2-core VM, one thread: about 5 minutes per seed of all models on the demo's 316,040 test
samples, most of it the hybrid at ~2,000 samples/s).

Recipes: ``quick`` (default; for a CPU and minutes): Adam lr 1e-2 halved when a validation does not improve
(torch ReduceLROnPlateau, patience 1), batch 128, clip 10, "epochs" of 5,000 training samples, validation after
each on 4,000 evenly spaced validation samples, early stopping after 4 validations without improvement, at most
200 such epochs; cs-lstm-m pre-trains on MSE for its first 2 (then NLL + maneuver BCE). ``reference``: the
reference recipe of trajmodel/train.py (Adam 1e-3 constant, batch 128, each model's reference epochs over the
whole train split, validation each epoch on the whole val split), with early stopping (patience 5) and the
best checkpoint; on a GPU ``trajmodel benchmark --recipe reference --budget 0`` runs it in full.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import torch
from matplotlib.figure import Figure

from schemas.warehouse import Warehouse
from trajmodel import stats
from trajmodel.data import STEP, fut_len, open_split
from trajmodel.evaluate import FRAME_S, load_run_model, score_samples, sta_eval_index
from trajmodel.metrics import FT_TO_M
from trajmodel.runs import append_results, data_source, get_run, run_dir, utc_now
from trajmodel.train import TrainConfig, pick_device, train

ORDER = ["cv", "naive-lstm", "sa-lstm", "cs-lstm", "cs-lstm-m", "sta-lstm", "hybrid"]
BASELINE = "sta-lstm"
GROUPS = ["all", "keep lane", "left", "right", "braking"]
DEFAULT_SEEDS = 3
DEFAULT_BUDGET_MIN = 10.0
RECIPES = {
    "quick": {"lr": 1e-2, "scheduler": "plateau", "plateau_factor": 0.5, "plateau_patience": 1, "patience": 4,
              "epochs": 200, "max_samples": 5_000, "max_val_samples": 4_000, "batch_size": 128},
    "reference": {"lr": 1e-3, "scheduler": "none", "patience": 5, "epochs": None, "max_samples": None,
                  "max_val_samples": None, "batch_size": 128},
}
QUICK_MODEL_OPTIONS = {"cs-lstm-m": {"pretrain_epochs": 2}}


@dataclass
class BenchmarkConfig:
    warehouse: str
    models: list[str] = field(default_factory=lambda: list(ORDER))
    seeds: int = DEFAULT_SEEDS
    seed: int = 0
    protocol: str = "sta"
    budget_min: float | None = DEFAULT_BUDGET_MIN
    recipe: str = "quick"
    sample_set: str = "all"  # all | sta-eval
    test_every: int = 1
    n_boot: int = stats.DEFAULT_BOOT
    device: str = "auto"
    model_options: dict = field(default_factory=dict)  # per model name: options for build_model

    def validate(self) -> None:
        if not self.models:
            raise ValueError("--models: give at least one model")
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"--seeds must be an integer >= 1, not {self.seeds!r}")
        if self.budget_min is not None and not (isinstance(self.budget_min, (int, float)) and self.budget_min >= 0):
            raise ValueError(f"--budget must be minutes >= 0 (0: no limit), not {self.budget_min!r}")
        if self.recipe not in RECIPES:
            raise ValueError(f"--recipe must be one of {', '.join(RECIPES)}, not {self.recipe!r}")
        if self.sample_set not in ("all", "sta-eval"):
            raise ValueError(f"--sample-set must be all or sta-eval, not {self.sample_set!r}")
        if isinstance(self.test_every, bool) or not isinstance(self.test_every, int) or self.test_every < 1:
            raise ValueError(f"--test-every must be an integer >= 1, not {self.test_every!r}")
        if isinstance(self.n_boot, bool) or not isinstance(self.n_boot, int) or self.n_boot < 100:
            raise ValueError(f"--n-boot must be an integer >= 100, not {self.n_boot!r}")
        fut_len(self.protocol)

    def budget_s_per_run(self, n_runs: int) -> float | None:
        if not self.budget_min or n_runs == 0:
            return None
        return self.budget_min * 60.0 / n_runs


def train_config(cfg: BenchmarkConfig, model: str, seed: int, budget_s: float | None,
                 options: dict | None = None) -> TrainConfig:
    recipe = dict(RECIPES[cfg.recipe])
    opts = dict(QUICK_MODEL_OPTIONS.get(model, {}) if cfg.recipe == "quick" else {})
    opts.update(cfg.model_options.get(model, {}))
    opts.update(options or {})
    return TrainConfig(warehouse=cfg.warehouse, model=model, protocol=cfg.protocol, seed=seed, device=cfg.device,
                       budget_s=budget_s, model_options=opts, **recipe)


def test_index(data, sample_set: str, test_every: int) -> torch.Tensor:
    index = sta_eval_index(data) if sample_set == "sta-eval" else torch.arange(len(data))
    return index[::test_every]


@dataclass
class ScoredSet:
    """The scored sample set: indices, each sample's vehicle cluster, its maneuver groups."""

    index: torch.Tensor
    codes: np.ndarray  # (N,) cluster number of each sample's vehicle
    n_clusters: int
    groups: np.ndarray  # (G, N) bool, in GROUPS order

    @classmethod
    def build(cls, data, index: torch.Tensor) -> "ScoredSet":
        vehicle = (data.key[data.target_row[index]] >> 28).numpy()  # dataset << 28 | vehicle id
        codes, c = stats.cluster_codes(vehicle)
        lat, lon = data.lat[index].numpy(), data.lon[index].numpy()
        groups = np.stack([np.ones_like(lat, bool), lat == 0, lat == 1, lat == 2, lon == 1])
        return cls(index=index, codes=codes, n_clusters=c, groups=groups)


def reduce_scores(sc: dict, ts: ScoredSet) -> dict:
    """Per-vehicle sums of one run's per-sample errors (feet): sq/cnt (G, C, T); ade/fde/full (C, 1) over the
    samples with the whole horizon; min_ade/min_fde for multimodal models; nll (C, T) sums for probabilistic ones
    (over the existing steps, as cnt[0] counts them)."""
    sq, exists, dist = sc["sq"], sc["exists"], sc["dist"]
    full = exists[:, -1]
    out = {
        "sq": np.stack([stats.cluster_sums(sq * g[:, None], ts.codes, ts.n_clusters) for g in ts.groups]),
        "cnt": np.stack([stats.cluster_sums(exists * g[:, None], ts.codes, ts.n_clusters) for g in ts.groups]),
        "full": stats.cluster_sums(full[:, None], ts.codes, ts.n_clusters),
        "ade": stats.cluster_sums((dist.mean(1) * full)[:, None], ts.codes, ts.n_clusters),
        "fde": stats.cluster_sums((dist[:, -1] * full)[:, None], ts.codes, ts.n_clusters),
        "nll": None if sc["nll"] is None else stats.cluster_sums(sc["nll"], ts.codes, ts.n_clusters),
    }
    if sc["min_dist"] is not None:
        out["min_ade"] = stats.cluster_sums((sc["min_dist"].mean(1) * full)[:, None], ts.codes, ts.n_clusters)
        out["min_fde"] = stats.cluster_sums((sc["min_final"] * full)[:, None], ts.codes, ts.n_clusters)
    return out


def _est_dict(e: stats.Estimate, scale: float = 1.0) -> dict:
    return {"value": (e.value * scale).tolist(), "low": (e.low * scale).tolist(), "high": (e.high * scale).tolist(),
            "seed_sd": (e.seed_sd * scale).tolist()}


def _diff_dict(d: stats.Difference, scale: float = 1.0) -> dict:
    return {"value": (d.value * scale).tolist(), "low": (d.low * scale).tolist(), "high": (d.high * scale).tolist(),
            "significant": d.significant.tolist()}


def model_statistics(reduced: dict[str, list[dict]], weights: np.ndarray, baseline: str = BASELINE) -> dict:
    """Estimates (metres) per model: rmse per group and step, ade, fde (and min_ade/min_fde), and the paired
    differences to ``baseline`` when it is among the models. ``reduced``: model -> one reduce_scores per seed."""
    out: dict[str, dict] = {}
    est: dict[str, dict[str, stats.Estimate]] = {}
    for i, (model, runs) in enumerate(reduced.items()):
        e = {}
        for g, name in enumerate(GROUPS):
            e[f"rmse:{name}"] = stats.estimate(np.stack([r["sq"][g] for r in runs]), runs[0]["cnt"][g], weights,
                                               root=True, seed=1000 + i)
        for key in ("ade", "fde", "min_ade", "min_fde"):
            if key in runs[0]:
                e[key] = stats.estimate(np.stack([r[key] for r in runs]), runs[0]["full"], weights, root=False,
                                        seed=2000 + i)
        if runs[0]["nll"] is not None:  # same cluster-and-seed bootstrap as the RMSE: a mean over existing steps
            e["nll"] = stats.estimate(np.stack([r["nll"] for r in runs]), runs[0]["cnt"][0], weights, root=False,
                                      seed=3000 + i)
        est[model] = e
        out[model] = {
            "rmse": {name: _est_dict(e[f"rmse:{name}"], FT_TO_M) for name in GROUPS},
            "count": {name: runs[0]["cnt"][g].sum(0).astype(int).tolist() for g, name in enumerate(GROUPS)},
            "vehicles": {name: int((runs[0]["cnt"][g][:, 0] > 0).sum()) for g, name in enumerate(GROUPS)},
            "full_horizon_samples": int(runs[0]["full"].sum()),
            **{key: _est_dict(e[key], FT_TO_M) for key in ("ade", "fde", "min_ade", "min_fde") if key in e},
            "nll": _est_dict(e["nll"]) if "nll" in e else None,  # nats per ft^2, not scaled
        }
    if baseline in est:
        for model, e in est.items():
            if model == baseline:
                continue
            out[model]["diff_vs_" + baseline] = {
                "rmse": {name: _diff_dict(stats.difference(e[f"rmse:{name}"], est[baseline][f"rmse:{name}"]), FT_TO_M)
                         for name in GROUPS},
                **{key: _diff_dict(stats.difference(e[key], est[baseline][key]), FT_TO_M) for key in ("ade", "fde")},
            }
    return out


def run_benchmark(cfg: BenchmarkConfig, *, progress: bool = True, log: Callable[[str], None] = print,
                  write: bool = True) -> dict:
    """Trains, scores and compares (see the module docstring); returns the result dict that the JSON report holds."""
    cfg.validate()
    wh = Path(cfg.warehouse)
    for name in cfg.models:
        train_config(cfg, name, cfg.seed, None)  # unknown names and bad options fail before any training
    data, manifest = open_split(wh, "test")
    ts = ScoredSet.build(data, test_index(data, cfg.sample_set, cfg.test_every))
    learned = [m for m in cfg.models if m != "cv"]
    budget_s = cfg.budget_s_per_run(len(learned) * cfg.seeds)
    log(f"benchmark: {len(cfg.models)} model(s) x {cfg.seeds} seed(s), recipe {cfg.recipe}, "
        f"{'no time limit' if budget_s is None else f'{budget_s:.0f} s of training per run'}; test samples "
        f"{ts.index.shape[0]:,} of {len(data):,} ({cfg.sample_set}, every {cfg.test_every}), {ts.n_clusters} vehicles; "
        f"data: {data_source(manifest)}")
    device = pick_device(cfg.device)
    runs: dict[str, list[dict]] = {}
    reduced: dict[str, list[dict]] = {}
    for name in cfg.models:
        for k in range(cfg.seeds):
            tcfg = train_config(cfg, name, cfg.seed + k, None if name == "cv" else budget_s)
            run_id = train(tcfg, progress=progress)
            info, red = score_run(wh, run_id, data, ts, cfg.protocol, device, manifest)
            runs.setdefault(name, []).append(info)
            reduced.setdefault(name, []).append(red)
            log(f"{name} seed {tcfg.seed}: stopped by {info['stop_reason']} after {info['train_seconds']:.0f} s, "
                f"{info['samples']:,} training samples; RMSE at {info['horizon_s'][-1]:g} s = {info['rmse_m'][-1]:.4f} m")
    weights = stats.vehicle_weights(ts.n_clusters, cfg.n_boot, seed=cfg.seed)
    result = {
        "created_utc": utc_now().isoformat(), "config": asdict(cfg), "data_version": manifest.get("data_version"),
        "data_source": data_source(manifest), "provenance": manifest.get("provenance"),
        "protocol": cfg.protocol, "horizon_s": horizons(cfg.protocol), "groups": GROUPS,
        "test_samples": int(ts.index.shape[0]), "test_split_samples": len(data), "test_vehicles": ts.n_clusters,
        "budget_s_per_run": budget_s, "baseline": BASELINE if BASELINE in reduced else None,
        "method": "cluster bootstrap over test vehicles and seeds, %d replicates, 95 %% percentile intervals; "
                  "estimate = mean over seeds of each seed's statistic (trajmodel/stats.py)" % cfg.n_boot,
        "runs": runs, "models": model_statistics(reduced, weights),
    }
    if write:
        result["files"] = write_reports(wh, result)
    return result


def horizons(protocol: str) -> list[float]:
    return [round(STEP * FRAME_S * (i + 1), 3) for i in range(fut_len(protocol))]


def score_run(wh: Path, run_id: str, data, ts: ScoredSet, protocol: str, device, manifest: dict) -> tuple[dict, dict]:
    """(run summary, per-vehicle sums) of one trained run on the test set; its RMSE goes to eval.results."""
    row, model = load_run_model(wh, run_id, device)
    sc = score_samples(model, data, protocol, device, ts.index)
    red = reduce_scores(sc, ts)
    sq, cnt = red["sq"][0].sum(0), red["cnt"][0].sum(0)
    rmse_ft = np.sqrt(sq / np.maximum(cnt, 1))
    nll = None if red["nll"] is None else red["nll"].sum(0) / np.maximum(cnt, 1)
    horizon = horizons(protocol)
    eval_id = f"bench-{run_id}"
    now = utc_now()
    append_results(wh, [
        {"eval_id": eval_id, "run_id": run_id, "model": row["model"], "split": "test", "protocol": protocol,
         "step": i + 1, "horizon_s": horizon[i], "rmse_m": float(rmse_ft[i] * FT_TO_M), "rmse_ft": float(rmse_ft[i]),
         "nll": None if nll is None else float(nll[i]), "count": int(cnt[i]),
         "n_samples": int(ts.index.shape[0]), "data_version": manifest.get("data_version"),
         "data_source": data_source(manifest), "evaluated_utc": now}
        for i in range(len(horizon))
    ])
    info = {"run_id": run_id, "model": row["model"], "seed": row["config"].get("seed"), "stop_reason": row.get("stop_reason"),
            "epochs_done": row.get("epochs_done"), "train_seconds": row.get("train_seconds") or 0.0,
            "best_val_loss": row.get("best_val_loss"), "samples": _samples_seen(wh, run_id),
            "model_options": row["config"].get("model_options", {}), "horizon_s": horizon,
            "rmse_m": (rmse_ft * FT_TO_M).tolist()}
    return info, red


def _samples_seen(wh: Path, run_id: str) -> int:
    hist = run_dir(wh, run_id) / "history.json"
    if not hist.exists():
        return 0
    entries = json.loads(hist.read_text())
    return int(max((e.get("samples") or 0 for e in entries), default=0))


# -- reports --------------------------------------------------------------------------------------------------

def fmt_ci(v: float, lo: float, hi: float) -> str:
    return f"{v:.4f} [{lo:.4f}, {hi:.4f}]"


def fmt_diff(v: float, lo: float, hi: float, sig: bool) -> str:
    return f"{v:+.4f} [{lo:+.4f}, {hi:+.4f}]" + ("" if sig else " not significant")


def table_steps(result: dict) -> list[int]:
    """Step indices shown in tables: all 5 for sta; 1 s, 2 s, ... 5 s for cs."""
    n = len(result["horizon_s"])
    return list(range(n)) if n <= 5 else list(range(4, n, 5))


def stopped_by(runs: list[dict]) -> str:
    c = Counter(r["stop_reason"] or "?" for r in runs)
    return ", ".join(f"{k} x{v}" for k, v in sorted(c.items()))


def main_table(result: dict) -> tuple[list[str], list[list[str]]]:
    steps = table_steps(result)
    head = ["model", "stopped by", *[f"{result['horizon_s'][i]:g} s" for i in steps], "ADE", "FDE", "NLL last step"]
    rows = []
    for model, m in result["models"].items():
        r = m["rmse"]["all"]
        nll = "" if m["nll"] is None else f"{m['nll']['value'][-1]:.3f} [{m['nll']['low'][-1]:.3f}, {m['nll']['high'][-1]:.3f}]"
        rows.append([model, stopped_by(result["runs"][model]),
                     *[fmt_ci(r["value"][i], r["low"][i], r["high"][i]) for i in steps],
                     fmt_ci(m["ade"]["value"][0], m["ade"]["low"][0], m["ade"]["high"][0]),
                     fmt_ci(m["fde"]["value"][0], m["fde"]["low"][0], m["fde"]["high"][0]), nll])
        if "min_ade" in m:
            rows.append([f"{model} (min over 6 modes)", "", *["" for _ in steps],
                         fmt_ci(m["min_ade"]["value"][0], m["min_ade"]["low"][0], m["min_ade"]["high"][0]),
                         fmt_ci(m["min_fde"]["value"][0], m["min_fde"]["low"][0], m["min_fde"]["high"][0]), ""])
    return head, rows


def diff_table(result: dict) -> tuple[list[str], list[list[str]]]:
    base = result["baseline"]
    steps = table_steps(result)
    head = ["model", *[f"{result['horizon_s'][i]:g} s" for i in steps], "ADE", "FDE"]
    rows = []
    for model, m in result["models"].items():
        d = m.get(f"diff_vs_{base}")
        if not d:
            continue
        r = d["rmse"]["all"]
        rows.append([f"{model} - {base}", *[fmt_diff(r["value"][i], r["low"][i], r["high"][i], r["significant"][i]) for i in steps],
                     fmt_diff(d["ade"]["value"][0], d["ade"]["low"][0], d["ade"]["high"][0], d["ade"]["significant"][0]),
                     fmt_diff(d["fde"]["value"][0], d["fde"]["low"][0], d["fde"]["high"][0], d["fde"]["significant"][0])])
    return head, rows


def maneuver_table(result: dict) -> tuple[list[str], list[list[str]]]:
    last = len(result["horizon_s"]) - 1
    first = next(iter(result["models"].values()))
    head = ["model", *[f"{g} ({first['count'][g][last]:,} samples, {first['vehicles'][g]} veh.)" for g in GROUPS]]
    rows = []
    for model, m in result["models"].items():
        rows.append([model, *["" if np.isnan(m["rmse"][g]["value"][last]) else
                              fmt_ci(m["rmse"][g]["value"][last], m["rmse"][g]["low"][last], m["rmse"][g]["high"][last])
                              for g in GROUPS]])
    return head, rows


def _md(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|---" * len(head) + "|", *["| " + " | ".join(r) + " |" for r in rows]]


def describe(result: dict) -> str:
    c = result["config"]
    budget = "no time limit" if result["budget_s_per_run"] is None else f"{result['budget_s_per_run']:.0f} s of training per run"
    return (f"data_version {result['data_version']} ({result['data_source']}); test split: {result['test_samples']:,} of "
            f"{result['test_split_samples']:,} samples ({c['sample_set']}, every {c['test_every']}), "
            f"{result['test_vehicles']} vehicles; {c['seeds']} seed(s) per model, recipe {c['recipe']}, {budget}")


def markdown(result: dict) -> str:
    last = result["horizon_s"][-1]
    lines = [f"# Benchmark, protocol {result['protocol']} ({last:g} s), {result['created_utc'][:19]} UTC", "",
             describe(result) + ".", "",
             f"RMSE (m) per horizon, mean over seeds with its 95 % interval [low, high]; {result['method']}. "
             "ADE/FDE (m) over the samples whose future reaches the last step; NLL (cs-lstm-m only) of the "
             "mixture of its 6 maneuver modes, nats per ft^2 as in the reference, mean over seeds with its 95 % "
             "interval from the same bootstrap.", ""]
    lines += _md(*main_table(result))
    if result["baseline"]:
        lines += ["", f"## Paired differences to {result['baseline']} (m; negative = better than {result['baseline']})", "",
                  "Same test samples and resampled vehicles; seeds drawn independently per model. "
                  "\"not significant\": the 95 % interval contains 0.", ""]
        lines += _md(*diff_table(result))
    lines += ["", f"## RMSE (m) at {last:g} s by maneuver", "",
              "keep lane / left / right: the lateral label; braking: the longitudinal label (any lateral).", ""]
    lines += _md(*maneuver_table(result))
    lines += ["", "## Runs", "", "| model | seed | run | stopped by | train s | training samples | best val loss |",
              "|---|---:|---|---|---:|---:|---:|"]
    for model, rs in result["runs"].items():
        for r in rs:
            bv = "" if r["best_val_loss"] is None else f"{r['best_val_loss']:.4f}"
            lines.append(f"| {model} | {r['seed']} | {r['run_id']} | {r['stop_reason']} | {r['train_seconds']:.0f} | "
                         f"{r['samples']:,} | {bv} |")
    return "\n".join(lines) + "\n"


def write_reports(wh: Path, result: dict) -> dict:
    folder = Warehouse(wh).reports_dir
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"benchmark-{result['protocol']}"
    files = {"json": str(stem.with_suffix(".json")), "csv": str(stem.with_suffix(".csv")),
             "md": str(stem.with_suffix(".md")), "png": str(folder / f"benchmark-{result['protocol']}-curves.png")}
    atomic_write(Path(files["json"]), json.dumps({**result, "files": files}, indent=1, default=str))
    rows = []
    for model, m in result["models"].items():
        for g in GROUPS:
            r = m["rmse"][g]
            d = m.get(f"diff_vs_{result['baseline']}", {}).get("rmse", {}).get(g)
            for i, h in enumerate(result["horizon_s"]):
                rows.append({"model": model, "group": g, "step": i + 1, "horizon_s": h, "rmse_m": r["value"][i],
                             "ci_low_m": r["low"][i], "ci_high_m": r["high"][i], "seed_sd_m": r["seed_sd"][i],
                             "count": m["count"][g][i],
                             "diff_vs_baseline_m": None if d is None else d["value"][i],
                             "diff_low_m": None if d is None else d["low"][i],
                             "diff_high_m": None if d is None else d["high"][i],
                             "diff_significant": None if d is None else d["significant"][i],
                             "data_version": result["data_version"], "data_source": result["data_source"]})
    tmp = Path(files["csv"] + ".tmp")
    pl.DataFrame(rows, infer_schema_length=None).write_csv(tmp)
    tmp.replace(files["csv"])
    atomic_write(Path(files["md"]), markdown(result))
    curves_png(wh, result, Path(files["png"]))
    return files


def atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def curves_png(wh: Path, result: dict, path: Path) -> None:
    """Validation loss against training samples, one panel per learned model, one line per seed (metrics.csv)."""
    learned = [m for m in result["runs"] if m != "cv"]
    if not learned:
        return
    cols = min(3, len(learned))
    rows = -(-len(learned) // cols)
    fig = Figure(figsize=(4 * cols, 3 * rows))  # no pyplot: no backend, no global figure to close
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, model in zip(axes.flat, learned):
        for r in result["runs"][model]:
            mfile = run_dir(wh, r["run_id"]) / "metrics.csv"
            if not mfile.exists():
                continue
            val = pl.read_csv(mfile).filter(pl.col("phase") == "val")
            ax.plot(val["samples"], val["loss"], marker=".", label=f"seed {r['seed']} ({r['stop_reason']})")
        ax.set_title(model, fontsize=9)
        ax.set_xlabel("training samples")
        ax.set_ylabel("validation loss (ft² MSE; NLL after pre-training)" if model == "cs-lstm-m" else "validation MSE (ft²)",
                      fontsize=7)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(learned):]:
        ax.axis("off")
    fig.suptitle(f"validation curves; {result['data_source']}, data_version {result['data_version']}", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
