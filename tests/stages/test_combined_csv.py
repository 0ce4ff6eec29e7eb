"""The combined data.transportation.gov CSV gives exactly what the six FHWA files of the same traffic give:
the neighbour grid (where the reference keeps, of two vehicles in one cell, the one it visits last in the FHWA
file's order, by Vehicle_ID then Frame_ID) and the published splits, whatever the CSV's own row order:
shuffled rows, descending frames and exact duplicate rows."""

from __future__ import annotations

import random
import shutil

import duckdb
import polars as pl
import pytest

from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
from pipelines.synth import writers
from pipelines.synth.api import period_seed, simulate_periods
from pipelines.synth.sites import SITES
from schemas.features import GRID_COLUMNS
from schemas.warehouse import Warehouse

pytestmark = pytest.mark.slow
KEY = ["dataset_id", "vehicle_id", "frame_id"]


@pytest.fixture(scope="module")
def traffic(tmp_path_factory):
    """One simulated minute of the six periods, as the six FHWA .txt files and as one combined CSV."""
    jobs = [(site, p.index) for site, s in SITES.items() for p in s.periods]
    frames = simulate_periods([(s, p, period_seed(0, s, p)) for s, p in jobs], minutes=1.0)
    root = tmp_path_factory.mktemp("traffic")
    (root / "fhwa").mkdir()
    (root / "csv").mkdir()
    for df, (site, p) in zip(frames, jobs):
        writers.write_fhwa_txt(df, root / "fhwa" / SITES[site].periods[p].file_name)
    writers.write_datagov_csv([(df, site) for df, (site, _) in zip(frames, jobs)], root / "csv" / writers.DATAGOV_FILE)
    return root


def _etl(raw, wh):
    run_sequence(raw, wh, EtlConfig())
    return Warehouse(wh)


def _grid(wh: Warehouse) -> pl.DataFrame:
    con = duckdb.connect(str(wh.db_path), read_only=True)
    try:
        return con.sql(
            "select s.dataset_id, s.vehicle_id, s.frame_id, g.* exclude (dataset_id, vehicle_id, frame_id, line_number) "
            "from staging.trajectories s join features.neighbour_grid g using (dataset_id, line_number) order by all"
        ).pl()
    finally:
        con.close()


def _reordered(src, dst, how: str) -> None:
    """The combined CSV with its data lines shuffled, or in descending frame order, plus exact duplicates."""
    header, *lines = src.read_text().splitlines(keepends=True)
    rng = random.Random(7)
    if how == "shuffled":
        rng.shuffle(lines)
    else:  # descending Frame_ID (field 2), the way parts of the real export run
        lines.sort(key=lambda line: -int(line.split(",", 2)[1].replace('"', "")))
    lines += rng.sample(lines, len(lines) // 20)  # 5 % exact duplicates, appended out of order
    dst.mkdir()
    (dst / src.name).write_text(header + "".join(lines))


@pytest.fixture(scope="module")
def reference(traffic, tmp_path_factory):
    return _etl(traffic / "fhwa", tmp_path_factory.mktemp("fhwa") / "wh")


@pytest.mark.parametrize("order", ["as written", "shuffled", "descending frames"])
def test_the_combined_csv_gives_the_fhwa_grid_and_splits(traffic, reference, tmp_path, order):
    raw = traffic / "csv"
    if order != "as written":
        _reordered(raw / writers.DATAGOV_FILE, tmp_path / "raw", order)
        raw = tmp_path / "raw"
    ours = _etl(raw, tmp_path / "wh")
    want, got = _grid(reference), _grid(ours)
    assert got.height == want.height
    differing = got.join(want, on=KEY, suffix="_fhwa").filter(
        pl.any_horizontal(pl.col(c) != pl.col(f"{c}_fhwa") for c in GRID_COLUMNS))
    assert differing.height == 0, differing.head(5)
    occupied = want.select(pl.sum_horizontal(pl.col(c) > 0 for c in GRID_COLUMNS).sum()).item()
    assert occupied > 1000  # the grid is not trivially empty
    for split in ("train", "val", "test"):
        for name in ("samples", "tracks", "vehicles"):
            a = pl.read_parquet(reference.current_splits() / split / f"{name}.parquet")
            b = pl.read_parquet(ours.current_splits() / split / f"{name}.parquet")
            assert b.equals(a), (split, name)
    shutil.rmtree(tmp_path / "wh")
