"""One table of every evaluated run beside the published numbers (spec 8), printed and written to
``warehouse/reports/compare-<protocol>.{csv,md,png}``.

Columns are five horizons: for ``sta`` steps 1..5 of 0.2 s (0.2 ... 1.0 s), for ``cs`` 1 ... 5 s (steps 5, 10, ...,
25). RMSE in metres, except rows whose unit says ft (the physics-notebook protocol: 0.1 s steps, feet, as published).
Published rows say "published, real NGSIM"; measured rows say "measured" and on which data.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl
from matplotlib.figure import Figure

from schemas.warehouse import Warehouse
from trajmodel.metrics import FT_TO_M
from trajmodel.published import CS_TABLE, STA_TABLE
from trajmodel.runs import latest_results

HORIZONS = {"sta": [0.2, 0.4, 0.6, 0.8, 1.0], "cs": [1.0, 2.0, 3.0, 4.0, 5.0]}
NOTEBOOK_HORIZONS = [0.1, 0.2, 0.3, 0.4, 0.5]


def compare_rows(warehouse_dir: Path, protocol: str = "sta", split: str = "test") -> list[dict]:
    """Dicts: model, source, data, unit, run_id, values (5 horizons; None where a run lacks one)."""
    rows = []
    for pub in (STA_TABLE if protocol == "sta" else CS_TABLE):
        rows.append({"model": pub["label"], "source": "published, real NGSIM", "data": "NGSIM US-101 + I-80",
                     "unit": pub["unit"], "run_id": "", "values": pub["values"]})
    by_run: dict[str, list[dict]] = {}
    for r in latest_results(warehouse_dir, split):
        by_run.setdefault(r["run_id"], []).append(r)
    for run_id, res in by_run.items():
        first = res[0]
        notebook = first["model"] == "physics-notebook"
        want = NOTEBOOK_HORIZONS if notebook else HORIZONS[protocol]
        at = {round(r["horizon_s"], 3): r for r in res}
        if not notebook and not any(round(h, 3) in at for h in want):
            continue
        vals = [None if round(h, 3) not in at else (at[round(h, 3)]["rmse_ft"] if notebook else at[round(h, 3)]["rmse_m"]) for h in want]
        if protocol == "cs" and notebook:
            continue
        rows.append({"model": first["model"], "source": "measured", "unit": "ft" if notebook else "m",
                     "data": f"{first['data_source']}, data_version {first['data_version']}, {split} "
                             f"({first['n_samples']} samples)",
                     "run_id": run_id, "values": vals, "protocol": first["protocol"]})
    return rows


def _fmt(v) -> str:
    return "" if v is None else f"{v:.4f}"


def compare(warehouse_dir: Path, protocol: str = "sta", split: str = "test", write: bool = True) -> tuple[list[dict], dict]:
    rows = compare_rows(warehouse_dir, protocol, split)
    files = {}
    if write:
        files = _write(warehouse_dir, rows, protocol)
    return rows, files


def header(protocol: str) -> list[str]:
    return [f"{h:g} s" for h in HORIZONS[protocol]]


def _write(warehouse_dir: Path, rows: list[dict], protocol: str) -> dict:
    folder = Warehouse(warehouse_dir).reports_dir
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"compare-{protocol}"
    cols = header(protocol)
    pl.DataFrame([{"model": r["model"], "source": r["source"], "data": r["data"], "unit": r["unit"], "run_id": r["run_id"],
                   **{c: v for c, v in zip(cols, r["values"])}} for r in rows],
                 schema_overrides={c: pl.Float64 for c in cols}).write_csv(stem.with_suffix(".csv"))
    md = ["| model | source | data | unit | " + " | ".join(cols) + " |", "|---|---|---|---|" + "---:|" * len(cols)]
    for r in rows:
        md.append(f"| {r['model']} | {r['source']} | {r['data']} | {r['unit']} | " + " | ".join(_fmt(v) for v in r["values"]) + " |")
    note = ("\nHorizons are 0.2 s steps in metres, except rows in ft (physics-notebook protocol: 0.1 ... 0.5 s, feet, "
            "raw 10 Hz tracks; not comparable with the other rows, spec 4.6).\n") if protocol == "sta" else "\n"
    stem.with_suffix(".md").write_text("\n".join(md) + "\n" + note)
    fig = Figure(figsize=(7, 4.5))  # no pyplot: no backend, no global figure to close
    ax = fig.subplots()
    draw_rmse(ax, rows, protocol)
    measured = sorted({r["data"].split(", data_version")[0] for r in rows if r["source"] == "measured"})
    fig.text(0.01, -0.02, "measured on: " + ("; ".join(measured) or "no run yet"), fontsize=6, va="top", wrap=True)
    fig.savefig(stem.with_suffix(".png"), dpi=120, bbox_inches="tight")
    return {"csv": str(stem.with_suffix(".csv")), "md": str(stem.with_suffix(".md")), "png": str(stem.with_suffix(".png"))}


def draw_rmse(ax, rows: list[dict], protocol: str) -> list[str]:
    """RMSE per horizon of every row on a log axis, so that one bad run (metres off) does not squash the rest.
    Rows in feet (the physics-notebook protocol, 0.1 s steps) are converted to metres and drawn dotted at their own
    horizons rather than dropped. Returns the labels of rows with no positive value to draw (noted by the caller)."""
    skipped = []
    for r in rows:
        in_ft = r["unit"] == "ft"
        xs = NOTEBOOK_HORIZONS if in_ft else HORIZONS[protocol]
        pts = [(x, v * FT_TO_M if in_ft else v) for x, v in zip(xs, r["values"]) if v is not None and v > 0]
        if not pts:
            skipped.append(r["model"])
            continue
        published = r["source"].startswith("published")
        style = ":" if in_ft else "--" if published else "-"
        kind = "published" if published else "benchmark" if r["source"].startswith("benchmark") else "measured"
        label = f"{r['model']} ({kind}{', ft→m' if in_ft else ''})"
        ax.plot([p[0] for p in pts], [p[1] for p in pts], style, marker="s" if published else "o", ms=3,
                alpha=0.85 if published else 1.0, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("prediction horizon (s)")
    ax.set_ylabel("RMSE (m, log scale)")
    ax.set_title("RMSE per step: measured (solid), published on real NGSIM (dashed), physics rule (dotted)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return skipped


def ft_note(v_ft: float) -> str:
    return f"{v_ft:.4f} ft = {v_ft * FT_TO_M:.4f} m"
