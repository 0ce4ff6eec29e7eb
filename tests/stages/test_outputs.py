"""Published Parquet splits (layout of schemas.splits) and the reference .mat files built from them."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import polars as pl
import pytest
import scipy.io

from pipelines.config import EtlConfig
from pipelines.export_mat import export_mat_command
from pipelines.etl import PUBLISH, step_keys
from pipelines.publish import publish_outputs, take_rows
from pipelines.stages import STAGES
from schemas.splits import SAMPLE_COLUMNS, TRACK_COLUMNS, VEHICLE_COLUMNS
from schemas.warehouse import Warehouse
from tests.stages.rawdb import write_raw
from tests.stages.scenarios import random_traffic


def _version(rows) -> str:
    """The data version the ETL would give these rows (their digest standing in for the file's sha256)."""
    digest = hashlib.sha256(rows.write_csv().encode()).hexdigest()
    return step_keys([["rows.txt", digest]], EtlConfig())[PUBLISH][:16]


def _build(root, rows) -> Warehouse:
    wh = Warehouse(root)
    with wh.building() as db:
        db.unlink()
        write_raw(db, rows)
        for stage in STAGES:
            stage.run(db, EtlConfig())
        publish_outputs(db, wh, EtlConfig(), _version(rows))
    return wh


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    root = tmp_path_factory.mktemp("wh")
    rows = random_traffic(11, datasets=(1, 3, 5))
    return _build(root, rows), rows


def test_layout_types_and_manifest(published):
    wh, _ = published
    folder = wh.current_splits()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["data_version"] == folder.name
    con = wh.connect_read_only()
    try:
        for split in ("train", "val", "test"):
            samples = pl.read_parquet(folder / split / "samples.parquet")
            tracks = pl.read_parquet(folder / split / "tracks.parquet")
            vehicles = pl.read_parquet(folder / split / "vehicles.parquet")
            assert {c: str(t) for c, t in samples.schema.items()} == SAMPLE_COLUMNS
            assert {c: str(t) for c, t in tracks.schema.items()} == TRACK_COLUMNS
            assert {c: str(t) for c, t in vehicles.schema.items()} == VEHICLE_COLUMNS
            entry = manifest["splits"][split]
            assert entry["samples"] == samples.height
            assert entry["track_rows"] == tracks.height == int(vehicles["row_count"].sum())
            assert samples.height == con.execute(
                "select count(*) from splits.samples where split = ?", [split]).fetchall()[0][0]
            by_ds = samples.group_by("dataset_id").len()
            assert entry["samples_by_dataset"] == {str(d): n for d, n in by_ds.rows()}
            # offsets: a sample's own row is row_start + (frame - first_frame) when contiguous
            joined = samples.join(vehicles, on=["dataset_id", "vehicle_id"]).filter("contiguous")
            at = (joined["row_start"] + (joined["frame_id"] - joined["first_frame"])).to_numpy()
            assert np.array_equal(tracks["frame_id"].to_numpy()[at], joined["frame_id"].to_numpy())
            assert np.array_equal(tracks["local_y"].to_numpy()[at], joined["local_y"].to_numpy())
        inspect = con.sql("select split, count(*) from splits.tracks group by split").fetchall()
        assert {s for s, _ in inspect} == {"train", "val", "test"}
    finally:
        con.close()


def test_samples_files_hold_the_view_rows_in_line_order(published):
    """publish gathers the labels and grid by line_number instead of reading the view splits.samples: each
    split's samples.parquet must be exactly the view's rows of that split, in (dataset, line_number) order."""
    wh, _ = published
    folder = wh.current_splits()
    con = wh.connect_read_only()
    try:
        columns = ", ".join(f'"{c}"' for c in SAMPLE_COLUMNS)
        for split in ("train", "val", "test"):
            view = con.sql(f"select {columns} from splits.samples where split = $split "
                           "order by dataset_id, line_number", params={"split": split}).pl()
            written = pl.read_parquet(folder / split / "samples.parquet")
            assert view.height > 0
            assert written.equals(view)
    finally:
        con.close()


def test_rerun_gives_equal_tables_and_version(published, tmp_path):
    wh, rows = published
    again = _build(tmp_path / "again", rows)
    a, b = wh.current_splits(), again.current_splits()
    assert a.name == b.name
    for split in ("train", "val", "test"):
        for f in ("samples", "tracks", "vehicles"):
            assert pl.read_parquet(a / split / f"{f}.parquet").equals(pl.read_parquet(b / split / f"{f}.parquet"))


def test_data_version_follows_input_digests_and_options(published):
    wh, rows = published
    assert wh.current_splits().name == _version(rows)
    inputs = [["a.txt", "0" * 64], ["b.txt", "1" * 64]]
    base = step_keys(inputs, EtlConfig())[PUBLISH]
    assert step_keys(inputs, EtlConfig())[PUBLISH] == base
    assert step_keys(inputs, EtlConfig(max_reject_fraction=0.5))[PUBLISH] != base
    assert step_keys([inputs[0], ["b.txt", "2" * 64]], EtlConfig())[PUBLISH] != base
    assert step_keys([inputs[0], ["c.txt", "1" * 64]], EtlConfig())[PUBLISH] != base


def test_export_mat_loads_like_the_reference(published, tmp_path):
    wh, _ = published
    export_mat_command(wh.root, tmp_path / "mat")
    assert sorted(p.name for p in (tmp_path / "mat").iterdir()) == ["TestSet.mat", "TrainSet.mat", "ValSet.mat"]
    folder = wh.current_splits()
    for split, name in (("train", "TrainSet.mat"), ("val", "ValSet.mat"), ("test", "TestSet.mat")):
        mat = scipy.io.loadmat(tmp_path / "mat" / name)
        traj, tracks = mat["traj"], mat["tracks"]
        samples = pl.read_parquet(folder / split / "samples.parquet")
        vehicles = pl.read_parquet(folder / split / "vehicles.parquet")
        track_rows = pl.read_parquet(folder / split / "tracks.parquet")
        assert traj.dtype == np.float32 and traj.shape == (samples.height, 47)
        assert np.array_equal(traj, samples.cast(pl.Float32).to_numpy())
        assert tracks.dtype == object and tracks.shape == (6, int(vehicles["vehicle_id"].max()))
        # the CS-LSTM loader's access pattern: T[dsId-1][vehId-1], 3 x n (frame, x, y), empty for absent ids
        for ds, vid, start, count in vehicles.select("dataset_id", "vehicle_id", "row_start", "row_count").rows():
            cell = tracks[ds - 1][vid - 1]
            assert cell.dtype == np.float32 and cell.shape == (3, count)
            part = track_rows.slice(start, count)
            assert np.array_equal(cell[0], part["frame_id"].cast(pl.Float32).to_numpy())
            assert np.array_equal(cell[2], part["local_y"].to_numpy())
        present = set(vehicles.select("dataset_id", "vehicle_id").rows())
        empties = [(d, v) for d in range(1, 7) for v in range(1, tracks.shape[1] + 1) if (d, v) not in present]
        assert empties and all(tracks[d - 1][v - 1].size == 0 for d, v in empties)
        # getHistory-style gather on the first sample: its own frame is found in its track
        ds, vid, t = traj[0, :3]
        track = tracks[int(ds) - 1][int(vid) - 1].transpose()
        assert np.argwhere(track[:, 0] == t).size == 1
    assert not list((tmp_path / "mat").glob(".*tmp"))


@pytest.mark.parametrize("rows", [[0, 2, 3, 7], [3, 0, 7, 2], [5], []])
def test_take_rows_keeps_the_order_asked_for(rows):
    """publish's take_rows: a mask for increasing positions, a gather otherwise; both give the rows in order."""
    frame = pl.DataFrame({"a": np.arange(8, dtype=np.int32), "b": np.arange(8, dtype=np.int32) * 10})
    taken = take_rows(frame, np.array(rows, dtype=np.int64))
    assert taken["a"].to_list() == rows and taken["b"].to_list() == [10 * r for r in rows]
