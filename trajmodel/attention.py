"""Attention weights of a run on a split, exported and drawn like STA-LSTM's figures (spec 4.4).

Export ``warehouse/reports/<run id>/attention-<split>.npz``: ``temporal`` (N, 16) weights of the target's 16
history points (t-3.0 s ... t), ``spatial`` (N, 40) weights of the slots j = cell * 3 + lane (lane 0 left, 1 same,
2 right; cell 0 = 90 ft behind ... 12 = 90 ft ahead) and 39 = the target itself, ``lateral``/``longitudinal``
(N,) maneuver classes (0 keep / 1 left / 2 right; 0 normal / 1 braking), ``index`` the sample rows.
Figures: the mean temporal weight of the last 6 history steps (t-5 ... t, the paper's "past six time steps",
VTP@a74b48f:plots_for_paper.ipynb cell 49), by lateral maneuver; the mean spatial weights on the 3x13 grid,
one panel per lateral maneuver (cell 183's lane index maps arange(0,39,3), arange(1,40,3), arange(2,41,3)).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from schemas.warehouse import Warehouse
from trajmodel.data import open_split
from trajmodel.evaluate import load_run_model
from trajmodel.runs import NO_PROVENANCE, data_source
from trajmodel.train import pick_device

LATERAL = ["keep lane", "left change", "right change"]


UNIFORM_SPATIAL = 1 / 40  # the weight of each of the 40 slots when attention is uniform


class NoAttention(ValueError):
    pass


def spatial_figure(res: dict):
    """The mean spatial weights on the 3x13 grid, one panel per lateral maneuver, all on ONE colour scale centred
    on the uniform level 1/40 (white; red above, blue below), so near-uniform weights do not read as structure."""
    s = res["spatial"]
    means = []
    for c in range(len(LATERAL)):
        sel = res["lateral"] == c
        means.append((s[sel].mean(0) if sel.any() else np.full(40, np.nan), int(sel.sum())))
    grids = [np.stack([m[0:39:3], m[1:39:3], m[2:39:3]]) for m, _ in means]  # lanes x cells
    finite = np.concatenate([g[np.isfinite(g)] for g in grids] + [np.array([UNIFORM_SPATIAL])])
    # at least +-20 % of uniform, so that deviations of a few per cent stay pale instead of filling the scale
    half = max(float(np.abs(finite - UNIFORM_SPATIAL).max()), 0.2 * UNIFORM_SPATIAL)
    norm = Normalize(UNIFORM_SPATIAL - half, UNIFORM_SPATIAL + half)
    fig = Figure(figsize=(7, 6), layout="constrained")  # no pyplot: no backend, no global figure to close
    axes = fig.subplots(3, 1)
    for ax, name, grid, (mean, n) in zip(axes, LATERAL, grids, means):
        im = ax.imshow(grid, cmap="RdBu_r", norm=norm, aspect="auto")
        ax.set_yticks([0, 1, 2], ["left", "same", "right"])
        ax.set_xticks(range(13), [f"{15 * k - 90:d}" for k in range(13)], fontsize=6)
        ax.set_title(f"{name} ({n} samples); target slot weight {mean[39]:.3f}", fontsize=8)
    axes[-1].set_xlabel("longitudinal offset of the cell (ft, + = ahead)")
    bar = fig.colorbar(im, ax=list(axes), shrink=0.9)
    bar.ax.axhline(UNIFORM_SPATIAL, color="k", lw=1.5)
    bar.set_label(f"mean weight, one scale for all panels (line: uniform 1/40 = {UNIFORM_SPATIAL:.3f})", fontsize=7)
    fig.suptitle(f"{res['model']}: spatial attention on the 3x13 grid\n{res.get('data_source', NO_PROVENANCE)}", fontsize=8)
    return fig


@torch.no_grad()
def collect(warehouse_dir: Path, run_id: str, split: str = "test", max_samples: int | None = 20000, device: str = "auto") -> dict:
    dev = pick_device(device)
    run, model = load_run_model(warehouse_dir, run_id, dev)
    data, manifest = open_split(warehouse_dir, split)
    model.eval()
    parts: dict[str, list] = {"temporal": [], "spatial": [], "lateral": [], "longitudinal": [], "index": []}
    for batch in data.batches(1024, run["protocol"], max_samples=max_samples):
        out = model(batch.to(dev))
        if not out.attention:
            raise NoAttention(f"model {run['model']!r} (run {run_id}) has no attention weights; "
                              "use a run of sta-lstm, hybrid or sa-lstm")
        for k in ("temporal", "spatial"):
            if k in out.attention:
                parts[k].append(out.attention[k].cpu().numpy())
        parts["lateral"].append(batch.lat.argmax(1).cpu().numpy())
        parts["longitudinal"].append(batch.lon.argmax(1).cpu().numpy())
        parts["index"].append(batch.index.cpu().numpy())
    res = {k: np.concatenate(v) for k, v in parts.items() if v}
    res["model"], res["run_id"], res["data_source"] = run["model"], run_id, data_source(manifest)
    return res


def export(warehouse_dir: Path, run_id: str, split: str = "test", max_samples: int | None = 20000, device: str = "auto") -> dict:
    """Writes the npz and the figures; returns their paths and the mean weights."""
    res = collect(warehouse_dir, run_id, split, max_samples, device)
    folder = Warehouse(warehouse_dir).reports_dir / run_id
    folder.mkdir(parents=True, exist_ok=True)
    files = {"npz": str(folder / f"attention-{split}.npz")}
    np.savez_compressed(files["npz"], **{k: v for k, v in res.items() if isinstance(v, np.ndarray)})
    summary = {}
    if "temporal" in res:
        t = res["temporal"]
        fig = Figure(figsize=(5, 3.5))
        ax = fig.subplots()
        labels = [f"t-{k}" if k else "t" for k in range(5, -1, -1)]
        for c, name in enumerate(LATERAL):
            sel = res["lateral"] == c
            if sel.any():
                ax.plot(labels, t[sel][:, -6:].mean(0), marker="o", label=f"{name} ({sel.sum()})")
        ax.plot(labels, t[:, -6:].mean(0), "k--", label="all")
        ax.axhline(1 / t.shape[1], color="grey", lw=1, ls=":", label=f"uniform 1/{t.shape[1]}")
        ax.set_xlabel("history step (0.2 s)")
        ax.set_ylabel("mean temporal attention weight")
        ax.set_title(f"{res['model']}: temporal attention, last 6 of 16 steps\n{res['data_source']}", fontsize=7)
        ax.legend(fontsize=7)
        fig.tight_layout()
        files["temporal_png"] = str(folder / f"attention-temporal-{split}.png")
        fig.savefig(files["temporal_png"], dpi=120)
        summary["temporal_mean"] = t.mean(0).tolist()
    if "spatial" in res:
        s = res["spatial"]
        fig = spatial_figure(res)
        files["spatial_png"] = str(folder / f"attention-spatial-{split}.png")
        fig.savefig(files["spatial_png"], dpi=120)
        summary["spatial_mean"] = s.mean(0).tolist()
    return {"files": files, "samples": int(res["index"].shape[0]), **summary}
