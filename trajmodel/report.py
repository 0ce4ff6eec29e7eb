"""`trajmodel report`: one self-contained HTML page of a warehouse's results, ``WAREHOUSE/reports/index.html``.

Everything is inline (CSS in the page, figures as ``data:image/png;base64`` URIs, no script, no network), so the
file can be mailed or archived alone. Sections, in order:

1. provenance: the published split version, simulator or real data, and the manifest's ``provenance`` record;
2. the comparison table: every evaluated run of eval.results beside the published numbers (marked as such), with
   95 % confidence intervals where ``trajmodel benchmark`` wrote them;
3. RMSE per step on a log axis (``trajmodel.compare.draw_rmse``; the physics row converted from feet);
4. the per-maneuver breakdown, from the benchmark's files;
5. training and validation curves, from each run's ``models/<run id>/metrics.csv``;
6. a gallery of test scenes, one per keep / left / right / braking: the 3x13 grid, the ego and its neighbours, the
   history, the ground truth and each model's prediction, top-down, in metres;
7. the attention maps on one shared colour scale with the uniform level marked (``attention.spatial_figure``).

A section without data says so in plain words (and which command produces it); it never fails the page.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from schemas.warehouse import Warehouse, WarehouseError  # noqa: E402
from trajmodel.attention import NoAttention, collect, spatial_figure  # noqa: E402
from trajmodel.compare import compare_rows, draw_rmse, header  # noqa: E402
from trajmodel.data import GRID_CELLS, GRID_LANES, SplitData, open_split  # noqa: E402
from trajmodel.evaluate import load_run_model  # noqa: E402
from trajmodel.metrics import FT_TO_M  # noqa: E402
from trajmodel.runs import data_source, latest_runs, run_dir  # noqa: E402
from trajmodel.train import pick_device  # noqa: E402

CELL_FT = 15.0  # a grid cell's length (spec 2.4: 13 cells of 15 ft, 90 ft behind to 90 ft ahead)
LANE_FT = 12.0  # drawn lane width; the grid is lane-based, NGSIM lanes are about 12 ft (ngsim-traffic-facts.md)
SCENES = (("keep lane", "lateral keep, normal speed"), ("left change", "lateral left"),
          ("right change", "lateral right"), ("braking", "longitudinal braking"))
ATTENTION_SAMPLES = 2000
BENCHMARK_FILES = ("benchmark.json",)

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;max-width:1100px;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}th,td{border:1px solid #ddd;padding:.25em .5em;text-align:left}
td.num{text-align:right;font-variant-numeric:tabular-nums}tr.published{background:#f4f6fb;color:#345}
.badge{font-size:.75em;padding:.05em .4em;border-radius:.3em;background:#dde4f3;white-space:nowrap}
.nodata{background:#fff7e0;border-left:4px solid #e0a800;padding:.5em .8em}
.note{color:#555;font-size:.9em}img{max-width:100%;height:auto;border:1px solid #eee}
figure{margin:1em 0}figcaption{font-size:.85em;color:#444}
"""


# -- figures and html helpers ------------------------------------------------------------------------------------
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _e(value) -> str:
    return html.escape("" if value is None else str(value), quote=True)


def _figure(fig, alt: str, caption: str) -> str:
    return f'<figure><img alt="{_e(alt)}" src="{_png(fig)}"><figcaption>{_e(caption)}</figcaption></figure>'


def _nodata(text: str) -> str:
    return f'<p class="nodata">No data yet: {_e(text)}</p>'


def _empty(body: str) -> bool:
    """A section that opens with a no-data note."""
    return body.startswith('<p class="nodata">')


def _num(v, digits: int = 4) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


# -- benchmark results (written by `trajmodel benchmark`, when present) ------------------------------------------
def read_benchmark(reports: Path, protocol: str) -> tuple[dict | None, str]:
    """(``reports/benchmark-<protocol>.json``, its path); (None, why) when there is none or it cannot be read."""
    path = reports / f"benchmark-{protocol}.json"
    if not path.exists():
        return None, f"run `trajmodel benchmark --warehouse WAREHOUSE` to write {path.name}"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return None, f"{path} is not readable JSON ({exc})"
    if not isinstance(data, dict) or not isinstance(data.get("models"), dict):
        return None, f"{path}: expected a JSON object with a 'models' object"
    return data, str(path)


def _steps(stat) -> list[dict]:
    """Per-step {value, low, high, ...} from either a list of per-step objects or an object of per-step lists."""
    if isinstance(stat, list):
        return [x if isinstance(x, dict) else {"value": x} for x in stat]
    if isinstance(stat, dict) and isinstance(stat.get("value"), list):
        n = len(stat["value"])
        return [{k: (v[i] if isinstance(v, list) and i < len(v) else None) for k, v in stat.items()} for i in range(n)]
    if isinstance(stat, dict) and "value" in stat:
        return [stat]
    return []


def benchmark_rows(bench: dict | None) -> list[dict]:
    """One comparison row per benchmarked model: its RMSE over all test samples (mean over seeds) with the
    benchmark's 95 % interval per step (``ci``: [(low, high), ...])."""
    rows = []
    for model, entry in ((bench or {}).get("models") or {}).items():
        rmse = entry.get("rmse") if isinstance(entry, dict) else None
        steps = _steps(rmse.get("all")) if isinstance(rmse, dict) else []
        if not steps:
            continue
        seeds = len((bench.get("runs") or {}).get(model) or [])
        rows.append({"model": str(model), "source": f"benchmark, mean of {seeds} seed(s)", "unit": "m", "run_id": "",
                     "data": f"{bench.get('data_source', '')}, data_version {bench.get('data_version', '')}, test "
                             f"({bench.get('test_samples', '?')} samples)",
                     "values": [s.get("value") for s in steps], "ci": [(s.get("low"), s.get("high")) for s in steps]})
    return rows


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _interval(s: dict) -> str:
    if not _finite(s.get("value")):
        return "<span class='note'>no samples</span>"
    text = _num(s["value"])
    if _finite(s.get("low")) and _finite(s.get("high")):
        text += f"<br><span class='note'>[{_num(s['low'])}, {_num(s['high'])}]</span>"
    return text


# -- sections ----------------------------------------------------------------------------------------------------
def _provenance(manifest: dict, folder: Path) -> str:
    prov = manifest.get("provenance")
    rows = [("split version folder", folder.name), ("data_version", manifest.get("data_version", manifest.get("version"))),
            ("data", data_source(manifest))]
    body = "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows) + "</table>"
    if isinstance(prov, dict):
        files = prov.get("files") if isinstance(prov.get("files"), list) else []
        body += "<h3>manifest provenance</h3><table>" + "".join(
            f"<tr><th>{_e(k)}</th><td>{_e(json.dumps(v) if isinstance(v, (dict, list)) else v)}</td></tr>"
            for k, v in prov.items() if k != "files") + "</table>"
        if files:
            body += ("<table id='raw-files'><tr><th>raw file</th><th>bytes</th><th>SHA-256</th></tr>" + "".join(
                f"<tr><td>{_e(f.get('name'))}</td><td class='num'>{_e(f'{b:,}' if isinstance(b := f.get('bytes'), int) else b)}"
                f"</td><td><code>{_e(f.get('sha256'))}</code></td></tr>" for f in files if isinstance(f, dict)) + "</table>")
    else:
        body += _nodata("the split manifest has no 'provenance' record (a warehouse built before it was written); "
                        "rebuild with `ngsim etl` to record it")
    return body


def _comparison(rows: list[dict], protocol: str, method: str) -> str:
    cols = header(protocol)
    head = "".join(f"<th>{_e(c)}</th>" for c in ("model", "source", "data", "unit", *cols))
    body = []
    for r in rows:
        published = r["source"].startswith("published")
        bounds = r.get("ci") or []
        cells = []
        for i, v in enumerate(r["values"]):
            low, high = bounds[i] if i < len(bounds) else (None, None)
            cells.append(f"<td class='num'>{_interval({'value': v, 'low': low, 'high': high})}</td>")
        source = "<span class='badge'>published, real NGSIM</span>" if published else _e(r["source"])
        attrs = ("class='published'" if published else
                 f"data-benchmark-model='{_e(r['model'])}'" if "ci" in r else
                 f"data-model='{_e(r['model'])}' data-run='{_e(r['run_id'])}'")
        body.append(f"<tr {attrs}><td>{_e(r['model'])}</td><td>{source}</td><td>{_e(r['data'])}</td>"
                    f"<td>{_e(r['unit'])}</td>{''.join(cells)}</tr>")
    note = ("RMSE in metres per horizon; rows in ft are the physics-notebook protocol (0.1 … 0.5 s steps, feet, raw "
            "10 Hz tracks, spec 4.6), not comparable with the others. Published rows are the papers' numbers on real "
            "NGSIM US-101 + I-80 (trajmodel/published.py), not measured here. Measured rows: the latest evaluation of "
            "each run in eval.results.")
    note += (f" Benchmark rows: mean over seeds with the 95 % interval in brackets ({method})." if method else
             " No confidence intervals yet: `trajmodel benchmark` writes them.")
    return f"<table id='comparison-{protocol}'><tr>{head}</tr>{''.join(body)}</table><p class='note'>{_e(note)}</p>"


def _rmse_plot(rows: list[dict], protocol: str) -> str:
    fig, ax = plt.subplots(figsize=(8, 4.8))
    skipped = draw_rmse(ax, rows, protocol)
    cap = "Log RMSE axis, so that one poor run does not hide the others."
    if skipped:
        cap += " Not drawn (no positive value): " + ", ".join(skipped) + "."
    return _figure(fig, f"RMSE per step ({protocol})", cap)


def _maneuvers(bench: dict | None, why: str) -> str:
    """RMSE per step by group (all, keep lane, left, right, braking) with 95 % intervals, and the paired
    differences against the benchmark's baseline with their significance, from ``benchmark-<protocol>.json``."""
    if bench is None:
        return _nodata("no per-maneuver breakdown; " + why)
    rows, diffs = [], []
    for model, entry in bench["models"].items():
        if not isinstance(entry, dict):
            continue
        for group, stat in (entry.get("rmse") or {}).items() if isinstance(entry.get("rmse"), dict) else []:
            steps = _steps(stat)
            if steps:
                rows.append(f"<tr data-maneuver-model='{_e(model)}'><td>{_e(model)}</td><td>{_e(group)}</td>"
                            + "".join(f"<td class='num'>{_interval(s)}</td>" for s in steps) + "</tr>")
        for key, diff in entry.items():
            if not (key.startswith("diff_vs_") and isinstance(diff, dict)):
                continue
            for group, stat in (diff.get("rmse") or {}).items() if isinstance(diff.get("rmse"), dict) else []:
                steps = _steps(stat)
                if steps:
                    sig = ["" if not _finite(s.get("value")) else "significant" if s.get("significant")
                           else "not significant" for s in steps]
                    diffs.append(f"<tr><td>{_e(model)}</td><td>{_e(key[8:])}</td><td>{_e(group)}</td>"
                                 + "".join(f"<td class='num'>{_interval(s)}<br><span class='note'>{g}</span></td>"
                                           for s, g in zip(steps, sig)) + "</tr>")
    if not rows:
        return _nodata(f"{why} has no per-group RMSE")
    out = ("<table id='maneuvers'><tr><th>model</th><th>group</th><th colspan='25'>RMSE (m) per step, 95 % interval"
           "</th></tr>" + "".join(rows) + "</table>" + f"<p class='note'>From {_e(why)}.</p>")
    if diffs:
        out += ("<h3>Paired differences (model minus baseline, m)</h3><table id='differences'><tr><th>model</th>"
                "<th>baseline</th><th>group</th><th colspan='25'>difference per step, 95 % interval</th></tr>"
                + "".join(diffs) + "</table>")
    return out


def read_metrics(path: Path) -> list[dict[str, str]]:
    """The rows of a run's metrics.csv (columns step, samples, epoch, phase, loss, lr, wall_s) as strings."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "loss" not in rows[0]:
        raise ValueError(f"{path}: expected a header with a 'loss' column and at least one row")
    return rows


def _float(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _curves(wh: Path, runs: list[dict]) -> str:
    parts, missing = [], []
    for run in runs:
        path = run_dir(wh, run["run_id"]) / "metrics.csv"
        if not path.exists():
            missing.append(f"{run['model']} ({run['run_id']})")
            continue
        try:
            rows = read_metrics(path)
        except (OSError, ValueError, csv.Error) as exc:
            parts.append(f"<p class='note'>{_e(run['run_id'])}: {_e(exc)}</p>")
            continue
        x = "step" if "step" in rows[0] else next(iter(rows[0]))
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for phase in sorted({r.get("phase") or "loss" for r in rows}):
            pts = np.array([(_float(r[x]), _float(r["loss"])) for r in rows if (r.get("phase") or "loss") == phase])
            pts = pts[np.isfinite(pts).all(1)] if pts.size else pts
            if pts.size:
                ax.plot(pts[:, 0], pts[:, 1], marker="o" if phase == "val" else ".", ms=3,
                        label={"train": "training", "val": "validation"}.get(phase, phase))
        ax.set_xlabel(f"{x} (optimiser steps)" if x == "step" else x)
        ax.set_ylabel("loss (MSE ft², or NLL)")
        ax.set_yscale("log")
        ax.set_title(f"{run['model']} ({run['run_id']})", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        parts.append(_figure(fig, f"training curves {run['run_id']}", f"{path.name} of {run['run_id']}: training "
                             f"loss per logged step, validation loss per validation"))
    if missing:
        parts.append(f"<p class='note'>No metrics.csv (no training steps, e.g. cv, or trained before curves were "
                     f"recorded): {_e(', '.join(missing))}.</p>")
    return "".join(parts) if parts and any("<img" in p for p in parts) else \
        _nodata("no training curves: no finished run with a metrics.csv; run `trajmodel train-all`") + "".join(parts)


def pick_scenes(data: SplitData, n_steps: int = 5) -> dict[str, int]:
    """One test sample per scene kind with a full 3 s history and 1 s future, a clear but typical one of its label
    (the 90th percentile of a score): keep lane (normal speed) by neighbours on the grid; left / right change by the
    lateral move to that side over the next second; braking by the drop of the distance covered in the next second
    against the last one. Kinds without a candidate are left out."""
    full = data.hist_ok & (data.fut_avail >= n_steps)
    row = data.target_row
    ahead = data.xy[(row + 2 * n_steps).clamp(max=data.xy.shape[0] - 1)] - data.xy[row]  # (N, 2) ft, over 1 s
    behind = data.xy[row] - data.xy[(row - 2 * n_steps).clamp(min=0)]
    score = {"keep lane": (data.nbr_rows >= 0).sum(1).to(torch.float32), "left change": -ahead[:, 0],
             "right change": ahead[:, 0], "braking": behind[:, 1] - ahead[:, 1]}
    want = {"keep lane": (data.lat == 0) & (data.lon == 0), "left change": data.lat == 1,
            "right change": data.lat == 2, "braking": data.lon == 1}
    out = {}
    for name, sel in want.items():
        idx = torch.nonzero(sel & full).flatten()
        if idx.numel():  # the 90th percentile, not the maximum: the extremes of noisy tracks are often glitches
            order = idx[torch.argsort(score[name][idx], stable=True)]
            out[name] = int(order[int(0.9 * (order.numel() - 1))])
    return out


def _scene_figure(batch, preds: dict[str, np.ndarray], title: str):
    """Top-down, metres, travel to the right: longitudinal offset on x, lateral on y (left lane up)."""
    m = FT_TO_M
    fig, ax = plt.subplots(figsize=(9, 3.2))
    for lane in range(GRID_LANES):  # lane 0 = left: drawn above the ego's lane
        for cell in range(GRID_CELLS):
            x0 = (CELL_FT * cell - 90 - CELL_FT / 2) * m
            y0 = ((1 - lane) * LANE_FT - LANE_FT / 2) * m
            ax.add_patch(Rectangle((x0, y0), CELL_FT * m, LANE_FT * m, fill=False, lw=0.4, ec="#bbb"))
    hist = batch.hist[:, 0].numpy()
    fut = batch.fut[:, 0].numpy()
    nb = batch.nbrs.numpy()
    for j in range(nb.shape[1]):
        ax.plot(nb[:, j, 1] * m, -nb[:, j, 0] * m, color="#999", lw=1)
        ax.plot(nb[-1, j, 1] * m, -nb[-1, j, 0] * m, "s", color="#777", ms=6,
                label="neighbours (3 s history)" if j == 0 else None)
    ax.plot(hist[:, 1] * m, -hist[:, 0] * m, "k-", lw=2, label="ego history (3 s)")
    ax.plot([0], [0], "ks", ms=8, label="ego at t")
    ax.plot(fut[:, 1] * m, -fut[:, 0] * m, "g-o", ms=3, lw=2, label="ground truth")
    for name, p in preds.items():
        ax.plot(p[:, 1] * m, -p[:, 0] * m, "--", marker=".", lw=1.3, label=name)
    ax.set_xlabel("longitudinal offset (m, direction of travel →)")
    ax.set_ylabel("lateral (m, left up)")
    ax.set_xlim(-95 * m, 95 * m)
    ax.set_ylim(-1.9 * LANE_FT * m, 1.9 * LANE_FT * m)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def _gallery(wh: Path, runs: list[dict], device) -> str:
    data, _ = open_split(wh, "test")
    scenes = pick_scenes(data)
    if not scenes:
        return _nodata("the test split has no sample with 3 s of history and 1 s of future")
    models, skipped = {}, []
    for run in runs:
        if run["protocol"] != "sta" or run["model"] == "physics-notebook":
            skipped.append(f"{run['model']} ({'protocol ' + run['protocol'] if run['protocol'] != 'sta' else 'scored on raw tracks'})")
            continue
        try:
            _, model = load_run_model(wh, run["run_id"], device)
        except (WarehouseError, FileNotFoundError, ValueError, KeyError, RuntimeError) as exc:
            skipped.append(f"{run['model']} (checkpoint not loadable: {exc})")
            continue
        models[f"{run['model']} ({run['run_id']})"] = model.eval()
    parts = []
    with torch.no_grad():
        for kind, description in SCENES:
            if kind not in scenes:
                parts.append(_nodata(f"no test sample labelled {description} with a full history and future"))
                continue
            i = scenes[kind]
            batch = data.batch(torch.tensor([i]), "sta")
            preds = {name: model.predict(batch.to(device)).pred[:, 0, :2].cpu().numpy() for name, model in models.items()}
            key = int(data.key[data.target_row[i]])
            ds, veh, frame = key >> 56, (key >> 28) & ((1 << 28) - 1), key & ((1 << 28) - 1)
            title = f"{kind}: sample {i} (dataset {ds}, vehicle {veh}, frame {frame}), {batch.nbrs.shape[1]} neighbours"
            parts.append(_figure(_scene_figure(batch, preds, title), f"scene {kind}",
                                 f"{kind}: grid of 3 lanes × 13 cells of 15 ft; 1 s of prediction in 0.2 s steps"))
    if not models:
        parts.insert(0, _nodata("no model predictions: no finished STA-protocol run to load (run `trajmodel train-all`)"))
    if skipped:
        parts.append(f"<p class='note'>Not drawn: {_e('; '.join(skipped))}.</p>")
    return "".join(parts)


def _attention(wh: Path, runs: list[dict], device) -> str:
    parts = []
    for run in runs:
        npz = Warehouse(wh).reports_dir / run["run_id"] / "attention-test.npz"
        if npz.exists():
            with np.load(npz) as z:
                res = {k: z[k] for k in z.files}
            source = f"{npz.name} ({int(res['lateral'].shape[0])} samples)"
        else:
            try:
                res = collect(wh, run["run_id"], "test", ATTENTION_SAMPLES, str(device))
            except NoAttention:
                continue
            except (WarehouseError, FileNotFoundError, ValueError, KeyError, RuntimeError) as exc:
                parts.append(f"<p class='note'>{_e(run['run_id'])}: attention not computed ({_e(exc)})</p>")
                continue
            source = f"{int(res['lateral'].shape[0])} evenly spaced test samples"
        if "spatial" not in res:
            continue
        res["model"] = run["model"]
        parts.append(_figure(spatial_figure(res), f"spatial attention {run['run_id']}",
                             f"{run['model']} ({run['run_id']}), {source}: mean weight of each grid slot by lateral "
                             f"maneuver; one colour scale for all panels, white = uniform 1/40"))
    return "".join(parts) or _nodata("no finished run of a model with attention (sta-lstm, hybrid, sa-lstm)")


# -- the page ----------------------------------------------------------------------------------------------------
def build_report(warehouse_dir: Path, device: str = "auto") -> Path:
    """Writes WAREHOUSE/reports/index.html (through a temporary file and a rename) and returns its path."""
    wh = Path(warehouse_dir)
    store = Warehouse(wh)
    if not store.root.is_dir():
        raise WarehouseError(f"warehouse folder {store.root} does not exist; run `ngsim etl --warehouse {wh}` first")
    folder = store.current_splits()
    manifest = store.splits_manifest()
    dev = pick_device(device)
    runs = latest_runs(wh)
    reports = store.reports_dir
    sections: list[tuple[str, str, str]] = [("provenance", "Provenance", _provenance(manifest, folder))]
    for protocol in ("sta", "cs"):
        # a run is compared under its own protocol (an STA run's 1 s value is not a CS-protocol result)
        rows = [r for r in compare_rows(wh, protocol, "test") if r["source"] != "measured" or r.get("protocol") == protocol]
        bench, why = read_benchmark(reports, protocol)
        if protocol == "sta":
            sta_bench = (bench, why)
        measured = [r for r in rows if r["source"] == "measured"]
        if protocol == "cs" and not measured and bench is None:
            continue
        n_pub = sum(r["source"].startswith("published") for r in rows)
        rows = rows[:n_pub] + benchmark_rows(bench) + rows[n_pub:]
        title = "0.2 … 1.0 s (STA-LSTM protocol)" if protocol == "sta" else "1 … 5 s (CS-LSTM protocol)"
        table = _comparison(rows, protocol, str((bench or {}).get("method") or ""))
        if not measured:
            table = _nodata("no evaluated run on test; run `trajmodel train-all` or `trajmodel evaluate`") + table
        sections.append((f"comparison-{protocol}", f"Comparison, {title}", table))
        sections.append((f"rmse-{protocol}", f"RMSE per step, {title}", _rmse_plot(rows, protocol)))
    sections.append(("maneuvers", "Per-maneuver breakdown (0.2 … 1.0 s)", _maneuvers(*sta_bench)))
    sections.append(("curves", "Training and validation curves", _curves(wh, runs)))
    sections.append(("gallery", "Test scenes", _gallery(wh, runs, dev)))
    sections.append(("attention", "Spatial attention", _attention(wh, runs, dev)))
    status = "".join(f"<li><a href='#{sid}'>{_e(title)}</a>{' <span class=badge>no data yet</span>' if _empty(body) else ''}</li>"
                     for sid, title, body in sections)
    now = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    page = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>NGSIM benchmark report</title>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{CSS}</style></head><body>"
            f"<h1>NGSIM trajectory-prediction report</h1><p class='note'>Warehouse {_e(store.root.resolve())}, "
            f"written {now} by <code>trajmodel report</code>. Data: {_e(data_source(manifest))}; units: metres and "
            f"seconds (the warehouse keeps feet and 0.1 s frames).</p><ul>{status}</ul>"
            + "".join(f"<section id='{sid}'><h2>{_e(title)}</h2>{body}</section>" for sid, title, body in sections)
            + "</body></html>")
    reports.mkdir(parents=True, exist_ok=True)
    out = reports / "index.html"
    tmp = out.with_name(".index.html.tmp")
    tmp.write_text(page, encoding="utf-8")
    os.replace(tmp, out)
    return out
