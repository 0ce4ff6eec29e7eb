"""`ngsim synth --minutes 1` traffic (pipelines.synth), written once in each of the three layouts by the
simulator's own writers, ingests to exactly one row per data line and to identical raw rows in every layout."""

from __future__ import annotations

import random

import polars as pl
import pytest

from ingest.helpers import FHWA_COLS, ingest, table
from schemas.raw import SOURCE_COLUMNS

pytestmark = pytest.mark.slow
LAYOUTS = ("fhwa-txt", "fhwa-csv", "datagov-csv")


@pytest.fixture(scope="module")
def warehouses(tmp_path_factory):
    from pipelines.synth import writers
    from pipelines.synth.api import period_seed, simulate_periods
    from pipelines.synth.sites import SITES

    jobs = [(site, p.index) for site, s in SITES.items() for p in s.periods]
    frames = simulate_periods([(s, p, period_seed(0, s, p)) for s, p in jobs], minutes=1.0)
    root = tmp_path_factory.mktemp("synth")
    out = {}
    for layout in LAYOUTS:
        raw = root / layout
        raw.mkdir()
        if layout == "datagov-csv":
            writers.write_datagov_csv([(df, site) for df, (site, _) in zip(frames, jobs)], raw / writers.DATAGOV_FILE)
        for df, (site, p) in zip(frames, jobs):
            name = SITES[site].periods[p].file_name
            if layout == "fhwa-txt":
                writers.write_fhwa_txt(df, raw / name)
            elif layout == "fhwa-csv":
                writers.write_fhwa_csv(df, raw / name.replace(".txt", ".csv"))
        db = root / f"{layout}.duckdb"
        out[layout] = (raw, db, ingest(raw, db))
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
def test_every_data_line_is_one_row(warehouses, layout):
    raw, db, reports = warehouses[layout]
    loaded = dict(table(db, "select source_file, count(*) as n from raw.trajectories group by all").rows())
    for path in sorted(raw.iterdir()):
        lines = path.read_bytes().count(b"\n") - (0 if layout == "fhwa-txt" else 1)
        assert loaded[path.name] == lines, path.name
        r = next(r for r in reports if r.stage == f"ingest:{path.name}")
        assert r.rows_in == r.rows_out == lines and not r.dropped
    expected_ids = list(range(1, 7))
    assert table(db, "select distinct dataset_id from raw.trajectories order by 1")["dataset_id"].to_list() == expected_ids


@pytest.mark.parametrize("layout", ["fhwa-txt", "fhwa-csv"])
def test_line_numbers_point_at_their_lines(warehouses, layout):
    raw, db, _ = warehouses[layout]
    path = sorted(raw.iterdir())[0]
    lines = path.read_text().splitlines()
    picks = random.Random(1).sample(range(2, len(lines) + 1), 25)
    got = table(
        db,
        f"select * from raw.trajectories where source_file = '{path.name}' and line_number in ({','.join(map(str, picks))})",
    )
    assert got.height == 25
    for row in got.iter_rows(named=True):
        text = lines[row["line_number"] - 1]
        fields = text.split() if layout == "fhwa-txt" else text.split(",")
        for c, v in zip(FHWA_COLS, fields, strict=True):
            want = float(v) if SOURCE_COLUMNS[c] == "DOUBLE" else int(v)
            assert row[c] == want, (path.name, row["line_number"], c)


def test_the_three_layouts_give_identical_rows(warehouses):
    key = ["dataset_id", "vehicle_id", "frame_id"]
    frames = {
        layout: table(db, "select * exclude (source_file, line_number) from raw.trajectories").sort(key)
        for layout, (_, db, _) in warehouses.items()
    }
    base = frames["fhwa-txt"]
    assert base.height > 100_000 and base.null_count().select(list(SOURCE_COLUMNS)[:14]).sum_horizontal()[0] == 0
    for layout in ("fhwa-csv", "datagov-csv"):
        assert frames[layout].equals(base), layout
    # the combined CSV's periods were split by Global_Time alone: each maps to the dataset of its FHWA file
    per_ds = base.group_by("dataset_id").agg(pl.col("period").first(), pl.len()).sort("dataset_id")
    assert per_ds["period"].to_list() == [
        "0750am-0805am", "0805am-0820am", "0820am-0835am", "0400-0415", "0500-0515", "0515-0530"
    ]
