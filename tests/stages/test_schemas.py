"""Each stage schema rejects a deliberately corrupted table (and accepts the uncorrupted one)."""

from __future__ import annotations

import duckdb
import polars as pl
import pytest

from pipelines.config import EtlConfig
from pipelines.stages import s2_features_maneuvers, s4_splits_vehicles
from pipelines.stages.common import StageError, validate
from schemas.features import ManeuverLabels, NeighbourGrid, grid_ids_present
from schemas.splits import GRID_COLUMNS, SplitSamples, VehicleSplit, vehicles_in_one_split
from schemas.staging import KEY_MAP_MAX, StagedTrajectory, check_row_key_unique
from tests.stages.helpers import run_stages
from tests.stages.scenarios import random_traffic


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    db = tmp_path_factory.mktemp("schemas") / "w.duckdb"
    run_stages(db, random_traffic(3))
    con = duckdb.connect(str(db), read_only=True)
    try:
        return {
            t: con.sql(f"select * from {t}").pl()
            for t in ("staging.trajectories", "features.maneuvers", "features.neighbour_grid",
                      "splits.vehicles", "splits.samples")
        }
    finally:
        con.close()


def _set(frame: pl.DataFrame, column: str, row: int, value) -> pl.DataFrame:
    values = frame[column].to_list()
    values[row] = value
    return frame.with_columns(pl.Series(column, values, dtype=frame[column].dtype))


@pytest.mark.parametrize(
    "model, table",
    [(StagedTrajectory, "staging.trajectories"), (ManeuverLabels, "features.maneuvers"),
     (NeighbourGrid, "features.neighbour_grid"), (VehicleSplit, "splits.vehicles"), (SplitSamples, "splits.samples")],
)
def test_uncorrupted_tables_pass(tables, model, table):
    validate(model, tables[table], table)


def test_lateral_label_4_rejected(tables):
    bad = _set(tables["features.maneuvers"], "lateral", 5, 4)
    with pytest.raises(StageError, match="lateral"):
        validate(ManeuverLabels, bad, "features.maneuvers")
    bad = _set(tables["splits.samples"], "lateral", 0, 4)
    with pytest.raises(StageError, match="lateral"):
        validate(SplitSamples, bad, "splits.samples")


def test_grid_id_absent_from_its_frame_rejected(tables):
    grid = tables["features.neighbour_grid"]
    row = grid.filter(pl.col("grid_07") != 0).row(0, named=True)
    present = set(grid.filter((pl.col("dataset_id") == row["dataset_id"]) & (pl.col("frame_id") == row["frame_id"]))
                  ["vehicle_id"].to_list())
    other = next(v for v in grid["vehicle_id"].unique().sort().to_list() if v not in present)
    idx = grid.with_row_index().filter(
        (pl.col("dataset_id") == row["dataset_id"]) & (pl.col("line_number") == row["line_number"])
    )["index"][0]
    with pytest.raises(StageError, match="grid_id_present_in_frame"):
        validate(NeighbourGrid, _set(grid, "grid_07", idx, other), "features.neighbour_grid")


def test_vehicle_in_two_splits_rejected(tables):
    samples = tables["splits.samples"]
    vid = samples.filter(pl.col("split") == "train")["vehicle_id"][0]
    ds = samples.filter(pl.col("split") == "train")["dataset_id"][0]
    idx = samples.with_row_index().filter(
        (pl.col("vehicle_id") == vid) & (pl.col("dataset_id") == ds)
    )["index"][0]
    with pytest.raises(StageError, match="vehicle_in_one_split"):
        validate(SplitSamples, _set(samples, "split", idx, "test"), "splits.samples")
    vehicles = tables["splits.vehicles"]
    doubled = pl.concat([vehicles, vehicles.head(1).with_columns(split=pl.lit("val"))])
    with pytest.raises(StageError):
        validate(VehicleSplit, doubled, "splits.vehicles")
    assert vehicles_in_one_split({"train": vehicles.head(3), "test": vehicles.slice(2, 3)}).height == 1


def test_uncapped_us101_lane_rejected(tables):
    staged = tables["staging.trajectories"]
    idx = staged.with_row_index().filter(pl.col("dataset_id") == 1)["index"][0]
    with pytest.raises(StageError, match="us101_lane_capped"):
        validate(StagedTrajectory, _set(staged, "lane_id", idx, 7), "staging.trajectories")


def test_stage_output_whole_or_not_at_all(tmp_path, monkeypatch):
    """A stage whose output fails its schema leaves the previous table in place."""
    db = tmp_path / "w.duckdb"
    run_stages(db, random_traffic(4))
    con = duckdb.connect(str(db), read_only=True)
    before = con.sql("select * from features.maneuvers order by dataset_id, line_number").pl()
    con.close()
    real = s2_features_maneuvers.label

    def broken(*args):
        lat, lon = real(*args)
        lat[3] = 4
        return lat, lon

    monkeypatch.setattr(s2_features_maneuvers, "label", broken)
    with pytest.raises(StageError, match="features.maneuvers"):
        s2_features_maneuvers.run(db, EtlConfig())
    con = duckdb.connect(str(db), read_only=True)
    after = con.sql("select * from features.maneuvers order by dataset_id, line_number").pl()
    con.close()
    assert after.equals(before)


def test_unknown_protocol_is_a_clear_error(tmp_path):
    db = tmp_path / "w.duckdb"
    run_stages(db, random_traffic(5))
    with pytest.raises(ValueError, match="'pip-5s' is not a known sample protocol"):
        s4_splits_vehicles.run(db, EtlConfig(protocol="pip-5s"))


def test_duplicated_row_key_rejected(tables):
    labels = tables["features.maneuvers"]
    with pytest.raises(StageError, match="row_key_unique"):
        validate(ManeuverLabels, pl.concat([labels, labels.head(1)]), "features.maneuvers")


def test_grid_presence_check_on_sparse_ids_uses_the_sorted_lookup():
    base = {"dataset_id": pl.Series([1, 1], dtype=pl.Int8), "vehicle_id": pl.Series([7, 1_500_000_000], dtype=pl.Int32),
            "frame_id": pl.Series([3, 3], dtype=pl.Int32), "line_number": pl.Series([1, 2], dtype=pl.Int32)}
    grid = {c: pl.Series([0, 0], dtype=pl.Int32) for c in GRID_COLUMNS}
    ok = pl.DataFrame({**base, **grid, "grid_04": pl.Series([1_500_000_000, 7], dtype=pl.Int32)})
    assert grid_ids_present(ok.select(list(base) + GRID_COLUMNS))
    bad = ok.with_columns(grid_30=pl.Series([8, 0], dtype=pl.Int32))
    assert not grid_ids_present(bad.select(list(base) + GRID_COLUMNS))


def test_grid_presence_map_rejects_an_id_of_another_frame_or_no_vehicle():
    """The presence-map path (dense ids) at its edges: the largest id in the last frame passes; the same id one
    frame earlier, where that vehicle has no row, fails; so does an id no vehicle carries, the largest of all."""
    base = {"dataset_id": pl.Series([2, 2, 2], dtype=pl.Int8), "vehicle_id": pl.Series([1, 2, 9], dtype=pl.Int32),
            "frame_id": pl.Series([5, 6, 6], dtype=pl.Int32), "line_number": pl.Series([1, 2, 3], dtype=pl.Int32)}
    grid = {c: pl.Series([0, 0, 0], dtype=pl.Int32) for c in GRID_COLUMNS}
    ok = pl.DataFrame({**base, **grid, "grid_38": pl.Series([0, 9, 2], dtype=pl.Int32)})
    assert grid_ids_present(ok.select(list(base) + GRID_COLUMNS))
    other_frame = ok.with_columns(grid_00=pl.Series([9, 0, 0], dtype=pl.Int32))  # vehicle 9 is only in frame 6
    assert not grid_ids_present(other_frame.select(list(base) + GRID_COLUMNS))
    no_vehicle = ok.with_columns(grid_12=pl.Series([0, 0, 10], dtype=pl.Int32))  # the largest id, no such vehicle
    assert not grid_ids_present(no_vehicle.select(list(base) + GRID_COLUMNS))


@pytest.mark.parametrize("line_offset", [0, 1 << 29], ids=["presence-map", "wide-key-range"])
def test_repeated_row_key_rejected_on_both_paths(tables, line_offset):
    """The (dataset_id, line_number) check marks keys in a presence map when their range is narrow and counts
    distinct keys when it is wide (a line number past KEY_MAP_MAX); both reject one repeated key, name its
    rows, and pass the table without it."""
    labels = tables["features.maneuvers"]
    far = _set(labels, "line_number", 0, labels["line_number"][0] + line_offset)  # widens the range on one path
    assert (int(far["line_number"].max()) - int(far["line_number"].min()) >= KEY_MAP_MAX) == bool(line_offset)
    assert check_row_key_unique(far.lazy()) is True
    repeated = pl.concat([far, far.slice(3, 1)])
    per_row = check_row_key_unique(repeated.lazy()).collect().to_series()
    assert per_row.arg_min() == 3 and (~per_row).sum() == 2
    with pytest.raises(StageError, match="row_key_unique"):
        validate(ManeuverLabels, repeated, "features.maneuvers")


def test_null_row_key_is_counted_the_general_way(tables):
    labels = tables["features.maneuvers"].head(5).with_columns(pl.col("line_number").cast(pl.Int32))
    nulls = _set(_set(labels, "line_number", 1, None), "line_number", 2, None)
    assert check_row_key_unique(_set(labels, "line_number", 1, None).lazy()) is True
    assert (~check_row_key_unique(nulls.lazy()).collect().to_series()).sum() == 2


def test_vehicle_in_two_splits_rejected(tables):
    samples = tables["splits.samples"]
    vehicle = samples.row(0, named=True)
    same = (pl.col("dataset_id") == vehicle["dataset_id"]) & (pl.col("vehicle_id") == vehicle["vehicle_id"])
    rows = samples.filter(same)
    assert rows.height >= 2
    other = next(s for s in ("train", "val", "test") if s != vehicle["split"])
    bad = _set(samples, "split", 0, other)
    with pytest.raises(StageError, match="vehicle_in_one_split"):
        validate(SplitSamples, bad, "splits.samples")
