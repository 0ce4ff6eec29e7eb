"""The hybrid on neighbour-free batches: in eval mode without grad torch's MultiheadAttention fast path
returned no attention weights for an empty input, and hybrid._summarise crashed (TypeError). Checked on a
published split whose val and test samples have no neighbours, through uncapped validation and evaluate."""

from __future__ import annotations

import json
import shutil

import polars as pl

from schemas.splits import GRID_COLUMNS
from schemas.warehouse import Warehouse
from trajmodel.data import open_split
from trajmodel.evaluate import evaluate_run
from trajmodel.runs import get_run
from trajmodel.train import TrainConfig, train


def _without_neighbours(root) -> None:
    """Publishes a new split version of warehouse ``root`` whose val and test samples have empty grids."""
    wh = Warehouse(root)
    version = "nonbrs"
    staged = wh.build_dir / f"splits-{version}"
    shutil.copytree(wh.current_splits(), staged)
    for split in ("val", "test"):
        path = staged / split / "samples.parquet"
        samples = pl.read_parquet(path)
        samples.with_columns(pl.lit(0, dtype=samples.schema[c]).alias(c) for c in GRID_COLUMNS).write_parquet(path)
    manifest = json.loads((staged / "manifest.json").read_text())
    (staged / "manifest.json").write_text(json.dumps({**manifest, "data_version": version}))
    wh.publish_splits(staged, version)


def test_hybrid_validates_and_evaluates_on_neighbour_free_batches(sim_warehouse):
    _without_neighbours(sim_warehouse)
    test, _ = open_split(sim_warehouse, "test")
    assert len(test) > 0 and bool((test.nbr_rows < 0).all())
    # a validation cap above the split size: validation over the whole (neighbour-free) val split
    cfg = TrainConfig(warehouse=str(sim_warehouse), model="hybrid", epochs=1, batch_size=128,
                      max_samples=256, max_val_samples=100_000, threads=1, seed=1)
    rid = train(cfg, progress=False)
    run = get_run(sim_warehouse, rid)
    assert run["status"] == "finished" and run["final_val_loss"] > 0
    res = evaluate_run(sim_warehouse, rid, "test", write_reports=False)
    assert res["n_samples"] == len(test) and all(r > 0 for r in res["rmse_m"])
