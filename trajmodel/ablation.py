"""`trajmodel ablate`: the hybrid's documented choices tried one at a time, selected on VALIDATION loss only.

Variants (:data:`VARIANTS`): the base (pool "last", grid "attn", no positional encoding, dropout 0, 1 Transformer
layer, options given explicitly so that the base does not move with the model's defaults) and each choice
changed alone: pool mean / attn; grid flatten / conv; positional encoding on; dropout 0.1; 2 layers.

Each variant is trained with the benchmark's recipe and seeds (:mod:`trajmodel.benchmark`; the budget is split
equally over the variants' runs and the sta-lstm runs), and its score is the mean over seeds of the best
validation loss (MSE, ft^2, on the same evenly spaced validation samples for every run). The variant with the
lowest score is selected if it beats the base beyond seed noise (:func:`select_variant`: a one-sided Welch t-test
over the seeds' best validation losses at 5 %; with one seed there is no such test and the lowest score is taken);
otherwise the base stays selected, so that a gap smaller than the run-to-run spread never moves the model's
defaults. The test split is used only after that, to compare the selected variant with
sta-lstm (trained with the same recipe, seeds and budget per run) by the paired cluster bootstrap of
:mod:`trajmodel.stats`. The report says whether the selected hybrid beats sta-lstm at every step with the
interval of the difference excluding zero, whatever the answer is. Written to ``reports/ablation-<protocol>.{json,md}``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
from scipy import stats as scipy_stats

from schemas.warehouse import Warehouse
from trajmodel import stats
from trajmodel.benchmark import (
    BASELINE, BenchmarkConfig, ScoredSet, atomic_write, describe, fmt_diff, horizons, model_statistics, score_run,
    stopped_by, table_steps, test_index, train_config,
)
from trajmodel.data import open_split
from trajmodel.runs import data_source, get_run, utc_now
from trajmodel.train import pick_device, train

BASE = {"pool": "last", "grid": "attn", "pos_enc": False, "dropout": 0.0, "layers": 1}
VARIANTS: list[tuple[str, dict]] = [
    ("base", {}),
    ("pool=mean", {"pool": "mean"}),
    ("pool=attn", {"pool": "attn"}),
    ("grid=flatten", {"grid": "flatten"}),
    ("grid=conv", {"grid": "conv"}),
    ("pos_enc=on", {"pos_enc": True}),
    ("dropout=0.1", {"dropout": 0.1}),
    ("layers=2", {"layers": 2}),
]


def run_ablation(cfg: BenchmarkConfig, *, variants: list[tuple[str, dict]] | None = None, progress: bool = True,
                 log: Callable[[str], None] = print, write: bool = True) -> dict:
    cfg.validate()
    variants = variants or VARIANTS
    wh = Path(cfg.warehouse)
    _, manifest = open_split(wh, "val")
    budget_s = cfg.budget_s_per_run((len(variants) + 1) * cfg.seeds)
    log(f"ablation: {len(variants)} hybrid variant(s) + {BASELINE} x {cfg.seeds} seed(s), recipe {cfg.recipe}, "
        f"{'no time limit' if budget_s is None else f'{budget_s:.0f} s of training per run'}; data: {data_source(manifest)}")
    rows = []
    for name, change in variants:
        options = {**BASE, **change}
        runs = []
        for k in range(cfg.seeds):
            run_id = train(train_config(cfg, "hybrid", cfg.seed + k, budget_s, options), progress=progress)
            r = get_run(wh, run_id)
            runs.append({"run_id": run_id, "seed": cfg.seed + k, "stop_reason": r.get("stop_reason"),
                         "best_val_loss": r.get("best_val_loss"), "train_seconds": r.get("train_seconds") or 0.0})
        losses = [r["best_val_loss"] for r in runs if r["best_val_loss"] is not None]
        score = float(np.mean(losses)) if losses else float("inf")
        rows.append({"variant": name, "options": options, "runs": runs, "val_loss": score,
                     "val_loss_sd": float(np.std(losses, ddof=1)) if len(losses) > 1 else None})
        log(f"hybrid {name}: best validation loss {score:.4f} ft^2 (mean of {len(losses)} seed(s))")
    winner, reason = select_variant(rows)
    for r in rows:
        r["selected"] = r is winner
    log(f"selected: hybrid {winner['variant']} ({reason})")
    base_runs = [train(train_config(cfg, BASELINE, cfg.seed + k, budget_s), progress=progress) for k in range(cfg.seeds)]

    # the test split, only now: the selected variant against sta-lstm
    data, manifest = open_split(wh, "test")
    ts = ScoredSet.build(data, test_index(data, cfg.sample_set, cfg.test_every))
    device = pick_device(cfg.device)
    label = f"hybrid[{winner['variant']}]"
    runs_info, reduced = {label: [], BASELINE: []}, {label: [], BASELINE: []}
    for model, ids in ((label, [r["run_id"] for r in winner["runs"]]), (BASELINE, base_runs)):
        for run_id in ids:
            info, red = score_run(wh, run_id, data, ts, cfg.protocol, device, manifest)
            runs_info[model].append(info)
            reduced[model].append(red)
    weights = stats.vehicle_weights(ts.n_clusters, cfg.n_boot, seed=cfg.seed)
    models = model_statistics(reduced, weights)
    diff = models[label][f"diff_vs_{BASELINE}"]["rmse"]["all"]
    beats = bool(all(v < 0 and s for v, s in zip(diff["value"], diff["significant"])))
    result = {
        "created_utc": utc_now().isoformat(), "config": asdict(cfg), "data_version": manifest.get("data_version"),
        "data_source": data_source(manifest), "provenance": manifest.get("provenance"), "protocol": cfg.protocol,
        "horizon_s": horizons(cfg.protocol), "budget_s_per_run": budget_s, "baseline": BASELINE,
        "test_samples": int(ts.index.shape[0]), "test_split_samples": len(data), "test_vehicles": ts.n_clusters,
        "variants": rows, "selected": winner["variant"], "selected_options": winner["options"],
        "selection_reason": reason,
        "runs": runs_info, "models": models, "beats_baseline_at_every_step": beats,
    }
    if write:
        result["files"] = write_ablation(wh, result)
    return result


SELECTION_ALPHA = 0.05
"""One-sided level of the Welch t-test a variant must pass against the base to be selected."""


def seed_losses(row: dict) -> list[float]:
    return [r["best_val_loss"] for r in row["runs"] if r.get("best_val_loss") is not None]


def select_variant(rows: list[dict], base: str = "base") -> tuple[dict, str]:
    """(the selected row, why): the lowest mean best validation loss, if that variant is the base, or beats the
    base beyond seed noise (one-sided Welch t-test over the seeds' losses, p < :data:`SELECTION_ALPHA`), or
    either has a single seed (no test possible; said so); otherwise the base. Validation losses only."""
    lowest = min(rows, key=lambda r: r["val_loss"])
    base_row = next((r for r in rows if r["variant"] == base), None)
    if base_row is None or lowest is base_row:
        return lowest, "the lowest mean validation loss"
    a, b = seed_losses(lowest), seed_losses(base_row)
    if len(a) < 2 or len(b) < 2:
        return lowest, "the lowest mean validation loss; one seed, so its gap to the base is not tested against seed noise"
    p = float(scipy_stats.ttest_ind(a, b, equal_var=False, alternative="less").pvalue)
    if p < SELECTION_ALPHA:
        return lowest, f"the lowest mean validation loss, below the base's beyond seed noise (Welch t, one-sided p = {p:.3f})"
    return base_row, (f"{lowest['variant']} has the lowest mean validation loss ({lowest['val_loss']:.4f} against the "
                      f"base's {base_row['val_loss']:.4f} ft^2), but not beyond seed noise (Welch t, one-sided p = "
                      f"{p:.2f} >= {SELECTION_ALPHA}), so the base stays selected")


def conclusion(result: dict) -> str:
    sel, base = result["selected"], result["baseline"]
    d = result["models"][f"hybrid[{sel}]"][f"diff_vs_{base}"]["rmse"]["all"]
    better = [h for h, v, s in zip(result["horizon_s"], d["value"], d["significant"]) if v < 0 and s]
    worse = [h for h, v, s in zip(result["horizon_s"], d["value"], d["significant"]) if v > 0 and s]
    if result["beats_baseline_at_every_step"]:
        return f"The selected hybrid ({sel}) beats {base} at every step, each interval of the difference excluding 0."
    rest = len(result["horizon_s"]) - len(better) - len(worse)
    return (f"The selected hybrid ({sel}) does NOT beat {base} at every step with the interval excluding 0: "
            f"significantly better at {', '.join(f'{h:g} s' for h in better) or 'no step'}, significantly worse at "
            f"{', '.join(f'{h:g} s' for h in worse) or 'no step'}"
            + (f", not significant at the other {rest} step(s)." if rest else "."))


def markdown(result: dict) -> str:
    base = result["baseline"]
    sel = result["selected"]
    lines = [f"# Hybrid ablation, protocol {result['protocol']}, {result['created_utc'][:19]} UTC", "",
             describe({**result, "config": result["config"]}) + ".", "",
             "Selection on the validation loss only (mean over seeds of each run's best validation MSE, ft^2); "
             "the test split is used after the selection.", "",
             f"Selected: {sel}: {result.get('selection_reason', 'the lowest mean validation loss')}.", "",
             "| variant | options | best val loss (ft^2), mean over seeds | SD over seeds | stopped by | selected |",
             "|---|---|---:|---:|---|---|"]
    for r in result["variants"]:
        opts = ", ".join(f"{k}={v}" for k, v in r["options"].items())
        sd = "n/a (1 seed)" if r["val_loss_sd"] is None else f"{r['val_loss_sd']:.4f}"
        lines.append(f"| {r['variant']} | {opts} | {r['val_loss']:.4f} | {sd} | {stopped_by(r['runs'])} | "
                     f"{'**selected**' if r['selected'] else ''} |")
    label = f"hybrid[{sel}]"
    d = result["models"][label][f"diff_vs_{base}"]["rmse"]["all"]
    steps = table_steps(result)
    lines += ["", f"## Test: {label} - {base}, RMSE (m), paired cluster bootstrap", "",
              "| " + " | ".join(f"{result['horizon_s'][i]:g} s" for i in steps) + " |", "|---:" * len(steps) + "|",
              "| " + " | ".join(fmt_diff(d["value"][i], d["low"][i], d["high"][i], d["significant"][i]) for i in steps) + " |",
              "", conclusion(result)]
    return "\n".join(lines) + "\n"


def write_ablation(wh: Path, result: dict) -> dict:
    folder = Warehouse(wh).reports_dir
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"ablation-{result['protocol']}"
    files = {"json": str(stem.with_suffix(".json")), "md": str(stem.with_suffix(".md"))}
    atomic_write(Path(files["json"]), json.dumps({**result, "files": files}, indent=1, default=str))
    atomic_write(Path(files["md"]), markdown(result))
    return files
