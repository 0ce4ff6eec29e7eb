"""Evaluation of a run: RMSE per step in metres (spec 7), NLL where the model is probabilistic, sample counts;
written to ``eval.results`` and to ``warehouse/reports/<run id>/<split>-rmse.{csv,md,png}``.

The ``physics-notebook`` run is scored as the STA-LSTM notebook did (spec 4.6): every position k of every raw
10 Hz track of the split with one earlier and five later rows, prediction p[k] + j (p[k] - p[k-1]) for the next
j = 1..5 frames (0.1 s steps); its RMSE is kept in feet (``rmse_ft``, as published) and also given in metres.
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import polars as pl
import torch
from matplotlib.figure import Figure

from schemas.warehouse import Warehouse
from trajmodel.data import STEP, SplitData, fut_len, open_split
from trajmodel.losses import gaussian_nll, mixture_nll
from trajmodel.metrics import FT_TO_M, StepErrors
from trajmodel.models import build_model
from trajmodel.runs import append_results, data_source, get_run, run_dir, utc_now
from trajmodel.train import CheckpointMismatch, load_weights, pick_device

FRAME_S = 0.1


def physics_notebook_rmse(data: SplitData, steps: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """(RMSE in feet per 0.1 s step, sample count per step) of the notebook's constant-speed rule."""
    n = data.key.shape[0]
    veh = (data.key >> 28).numpy()
    xy = data.xy.numpy().astype(np.float64)
    k = np.arange(1, n - steps) if n > steps + 1 else np.arange(0)
    ok = (veh[k - 1] == veh[k]) & (veh[k + steps] == veh[k])
    k = k[ok]
    v = xy[k] - xy[k - 1]
    j = np.arange(1, steps + 1)
    err = ((xy[k][:, None] + j[None, :, None] * v[:, None] - xy[k[:, None] + j[None, :]]) ** 2).sum(-1)
    count = np.full(steps, k.size, np.int64)
    with np.errstate(invalid="ignore"):
        return np.sqrt(err.mean(0)) if k.size else np.full(steps, np.nan), count


@torch.no_grad()
def score(model, data: SplitData, protocol: str, device, max_samples: int | None = None, batch_size: int = 1024) -> StepErrors:
    model.eval()
    acc = StepErrors(fut_len(protocol))
    for batch in data.batches(batch_size, protocol, max_samples=max_samples):
        batch = batch.to(device)
        out = model.predict(batch)
        acc.add(out.pred[..., :2], batch.fut, batch.op_mask)
        if model.probabilistic:
            acc.add_nll(*model.nll_per_step(batch))
    return acc


def sta_eval_index(data: SplitData, batch_size: int = 128) -> torch.Tensor:
    """The STA-LSTM evaluation's sample set: the split in order, cut into batches of ``batch_size``, without the
    batches in which no sample has a kept neighbour (its collate returns -1 for them and evaluate.py skips them;
    leilin-research/VTP@711a736:STA-LSTM/utils.py L148-149, evaluate.py L59; spec section 3)."""
    has_nbr = (data.nbr_rows >= 0).any(1).cpu()
    n = has_nbr.shape[0]
    pad = (-n) % batch_size
    keep = torch.cat([has_nbr, torch.zeros(pad, dtype=torch.bool)]).view(-1, batch_size).any(1)
    return torch.arange(n)[keep.repeat_interleave(batch_size)[:n]]


@torch.no_grad()
def score_samples(model, data: SplitData, protocol: str, device, index: torch.Tensor, batch_size: int = 1024) -> dict:
    """Per-sample errors of ``model`` on samples ``index`` (feet): ``sq`` (N, T) squared Euclidean error,
    ``dist`` (N, T) Euclidean error, ``exists`` (N, T) whether the step exists (errors are 0 where it does not);
    ``nll`` (N, T) each sample's NLL per step for probabilistic models (0 where the step does not exist; else
    None); for models with maneuver modes
    (cs-lstm-m) ``min_dist`` (N, T) the errors of the mode with the smallest mean error over the sample's
    existing steps (minADE) and ``min_final`` (N,) the smallest error at the sample's last step over the modes
    (minFDE). The point prediction is ``model.predict``'s (cs-lstm-m: the most likely maneuver's mean, as the
    reference evaluates it), computed here from the same six modes."""
    model.eval()
    t = fut_len(protocol)
    n = index.shape[0]
    sq = np.zeros((n, t), np.float64)
    exists = np.zeros((n, t), bool)
    multimodal = hasattr(model, "modes")
    min_dist = np.zeros((n, t), np.float64) if multimodal else None
    min_final = np.zeros(n, np.float64) if multimodal else None
    nll = np.zeros((n, t), np.float64) if model.probabilistic else None
    for start in range(0, n, batch_size):
        batch = data.batch(index[start:start + batch_size], protocol).to(device)
        m = batch.op_mask[..., 0]  # (T, B)
        sl = slice(start, start + batch.size)
        cols = torch.arange(batch.size, device=m.device)
        if multimodal:
            preds, lat_pred, lon_pred, weights = model.modes(batch)
            stacked = torch.stack(preds, 0)[..., :2]  # (6, T, B, 2)
            pred = stacked[lon_pred.argmax(1) * 3 + lat_pred.argmax(1), :, cols].permute(1, 0, 2)
            mode_dist = ((stacked - batch.fut[None]) ** 2).sum(-1).sqrt() * m[None]  # (6, T, B)
            pick = (mode_dist.sum(1) / m.sum(0).clamp(min=1)[None]).argmin(0)  # (B,) the minADE mode
            min_dist[sl] = mode_dist[pick, :, cols].double().cpu().numpy()
            last = (m.sum(0).long() - 1).clamp(min=0)  # (B,) the sample's last existing step
            min_final[sl] = mode_dist[:, last, cols].min(0).values.double().cpu().numpy()
            if model.probabilistic:
                nll[sl] = (mixture_nll(preds, weights, batch.fut) * m).T.double().cpu().numpy()
        else:
            out = model.predict(batch).pred
            pred = out[..., :2]
            if model.probabilistic:
                nll[sl] = (gaussian_nll(out, batch.fut) * m).T.double().cpu().numpy()
        sq[sl] = (((pred.double() - batch.fut.double()) ** 2).sum(-1) * m.double()).T.cpu().numpy()
        exists[sl] = (m > 0).T.cpu().numpy()
    return {"sq": sq, "dist": np.sqrt(sq), "exists": exists, "nll": nll, "min_dist": min_dist, "min_final": min_final}


def load_run_model(warehouse_dir: Path, run_id: str, device="cpu"):
    """(run row, model with the weights it is scored with): best.pt, the best validation loss; for a run made
    before best.pt existed, its checkpoint.pt (trajmodel.train.load_weights). The row's ``checkpoint`` names the file."""
    run = get_run(warehouse_dir, run_id)
    ckpt, run["checkpoint"] = load_weights(run_dir(warehouse_dir, run_id), run["model"])
    path = run_dir(warehouse_dir, run_id) / run["checkpoint"]
    cfg = ckpt.get("config")
    if not isinstance(cfg, dict) or "protocol" not in cfg:
        raise CheckpointMismatch(f"{path} records no training config (protocol, model options): it cannot be scored")
    model = build_model(run["model"], fut_len(cfg["protocol"]), **cfg.get("model_options", {}))
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as err:  # weights of another version of the model's code
        first = str(err).splitlines()[0]
        raise CheckpointMismatch(f"{path}: its weights do not fit the current {run['model']} model ({first}); "
                                 f"train a new run") from None
    return run, model.to(device)


def evaluate_run(warehouse_dir: Path, run_id: str, split: str = "test", *, max_samples: int | None = None,
                 device: str = "auto", write_reports: bool = True) -> dict:
    """Scores run ``run_id`` on ``split`` and appends the result to eval.results.

    Returns {run_id, model, split, protocol, data_version, data_source, evaluated_utc, n_samples,
    horizon_s: [...], rmse_m: [...], rmse_ft: [...], nll: [...] | None, count: [...], reports: {...}}.
    """
    warehouse_dir = Path(warehouse_dir)
    dev = pick_device(device)
    run, model = load_run_model(warehouse_dir, run_id, dev)
    protocol = run["protocol"]
    data, manifest = open_split(warehouse_dir, split)
    if getattr(model, "notebook_protocol", False):
        rmse_ft, count = physics_notebook_rmse(data)
        horizon = FRAME_S * np.arange(1, 6)
        nll = None
        n_samples = int(count[0])
    else:
        acc = score(model, data, protocol, dev, max_samples)
        rmse_ft, count, nll = acc.rmse_ft(), acc.count, acc.nll_mean()
        horizon = STEP * FRAME_S * np.arange(1, len(count) + 1)
        n_samples = int(min(max_samples or len(data), len(data)))
    res = {
        "eval_id": uuid.uuid4().hex[:12], "run_id": run_id, "model": run["model"], "split": split, "protocol": protocol,
        "data_version": manifest.get("data_version"), "data_source": data_source(manifest), "evaluated_utc": utc_now(),
        "n_samples": n_samples, "horizon_s": [round(float(h), 3) for h in horizon],
        "rmse_ft": [float(x) for x in rmse_ft], "rmse_m": [float(x) * FT_TO_M for x in rmse_ft],
        "nll": None if nll is None else [float(x) for x in nll], "count": [int(c) for c in count],
        "checkpoint": run["checkpoint"],
    }
    append_results(warehouse_dir, [
        {**{k: res[k] for k in ("eval_id", "run_id", "model", "split", "protocol", "data_version", "data_source",
                                 "evaluated_utc", "n_samples")},
         "step": i + 1, "horizon_s": res["horizon_s"][i], "rmse_m": res["rmse_m"][i], "rmse_ft": res["rmse_ft"][i],
         "nll": None if nll is None else res["nll"][i], "count": res["count"][i]}
        for i in range(len(count))
    ])
    if write_reports:
        res["reports"] = write_run_report(warehouse_dir, res)
    return res


def result_table(res: dict) -> list[dict]:
    return [
        {"step": i + 1, "horizon_s": h, "rmse_m": res["rmse_m"][i], "rmse_ft": res["rmse_ft"][i],
         "nll": None if res["nll"] is None else res["nll"][i], "count": res["count"][i]}
        for i, h in enumerate(res["horizon_s"])
    ]


def write_run_report(warehouse_dir: Path, res: dict) -> dict:
    """CSV, Markdown and a PNG (RMSE per step, like the paper's figure) under reports/<run id>/."""
    folder = Warehouse(warehouse_dir).reports_dir / res["run_id"]
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"{res['split']}-rmse"
    table = pl.DataFrame(result_table(res), schema_overrides={"nll": pl.Float64})
    table.write_csv(stem.with_suffix(".csv"))
    lines = [
        f"# {res['model']} ({res['run_id']}) on {res['split']}",
        "",
        f"data_version {res['data_version']} ({res['data_source']}), {res['n_samples']} samples, "
        f"evaluated {res['evaluated_utc']:%Y-%m-%d %H:%M:%S} UTC, weights {res.get('checkpoint', 'best.pt')}",
        "",
        "| step | horizon (s) | RMSE (m) | RMSE (ft) | NLL | samples |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result_table(res):
        nll = "" if r["nll"] is None else f"{r['nll']:.3f}"
        lines.append(f"| {r['step']} | {r['horizon_s']:.1f} | {r['rmse_m']:.4f} | {r['rmse_ft']:.4f} | {nll} | {r['count']} |")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    fig = Figure(figsize=(5, 3.5))  # no pyplot: no backend, no global figure to close
    ax = fig.subplots()
    ax.plot(res["horizon_s"], res["rmse_m"], marker="o", label=res["model"])
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("RMSE (m)")
    ax.set_title(f"{res['model']}: RMSE per step ({res['split']}, {res['data_source']})", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(stem.with_suffix(".png"), dpi=120)
    return {"csv": str(stem.with_suffix(".csv")), "md": str(stem.with_suffix(".md")), "png": str(stem.with_suffix(".png"))}
