"""Simulator files -> ingestion -> stages -> Parquet -> .mat, checked against the oracle on the ingested rows."""

from __future__ import annotations

import duckdb
import numpy as np
import polars as pl
import pytest
import scipy.io

from pipelines.etl import run_etl
from pipelines.export_mat import export_mat_command
from pipelines.synth import write_dataset
from schemas.splits import GRID_COLUMNS
from schemas.warehouse import Warehouse
from tests.stages import oracle


@pytest.mark.slow
def test_simulated_files_end_to_end(tmp_path):
    write_dataset(tmp_path / "raw", seed=3, minutes=0.2)
    run_etl(tmp_path / "raw", tmp_path / "wh")
    wh = Warehouse(tmp_path / "wh")
    con = duckdb.connect(str(wh.db_path), read_only=True)
    try:
        raw = con.sql("select * from raw.trajectories").pl()
    finally:
        con.close()
    ref = oracle.preprocess(raw.to_dicts())
    expected = {
        split: sorted(
            (k for k, v in ref.items() if v["eligible"] and v["split"] == split)
        )
        for split in ("train", "val", "test")
    }
    export_mat_command(wh.root, tmp_path / "mat")
    folder = wh.current_splits()
    for split, name in (("train", "TrainSet.mat"), ("val", "ValSet.mat"), ("test", "TestSet.mat")):
        samples = pl.read_parquet(folder / split / "samples.parquet")
        assert samples.height == len(expected[split]) > 0
        want = np.array(
            [
                [ref[k]["dataset_id"], ref[k]["vehicle_id"], ref[k]["frame_id"], ref[k]["local_x"],
                 ref[k]["local_y"], ref[k]["lane_id"], ref[k]["lateral"], ref[k]["longitudinal"], *ref[k]["grid"]]
                for k in expected[split]  # (dataset, line) order = the reference's order
            ],
            dtype=np.float32,
        )
        traj = scipy.io.loadmat(tmp_path / "mat" / name)["traj"]
        assert traj.dtype == np.float32 and traj.shape == want.shape
        assert np.array_equal(traj, want)
        assert np.array_equal(samples.select(GRID_COLUMNS).to_numpy(), want[:, 8:].astype(np.int32))
