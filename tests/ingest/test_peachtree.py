"""The real data.transportation.gov sample (Peachtree, tests/data/README.md): every quirk parses, and the file is
skipped as a non-freeway location with its rows counted."""

from __future__ import annotations

import math

import polars as pl

from ingest.helpers import PEACHTREE, ingest, oracle_csv_rows, sample_rows, table, write_datagov
from pipelines.config import EtlConfig
from pipelines.ingest import _parse_by_line, parse_file
from pipelines.layouts import read_clean
from pipelines.rawfolder import detect_layout


def _typed(path) -> tuple[pl.DataFrame, pl.DataFrame]:
    data = path.read_bytes()
    layout = detect_layout(path.name, data[:65536])
    assert layout.name == "datagov-csv"
    fast = read_clean(data, path, layout)
    slow, rejects, n = _parse_by_line(data, path.name, layout)
    assert rejects.height == 0 and n == slow.height
    return fast, slow


def test_every_line_parses_as_the_stdlib_oracle_reads_it():
    raw = PEACHTREE.read_bytes()
    assert raw.startswith(b"\xef\xbb\xbf") and b"\r\n" in raw and b'"1,' in raw
    fast, slow = _typed(PEACHTREE)
    assert fast is not None, "a clean real file must take the one-pass reader"
    assert fast.equals(slow), "the one-pass reader and the line-by-line parser disagree"
    expected = oracle_csv_rows(PEACHTREE)
    assert fast.height == len(expected)
    got = fast.to_dicts()
    for e, g in zip(expected, got, strict=True):
        for k, v in e.items():
            assert g[k] == v or (isinstance(v, float) and math.isclose(g[k], v)), (e["line_number"], k, g[k], v)
    # the quirks, spelled out: "1,156" in Total_Frames, "9,999.99" in Time_Headway, 10-digit Global_Time
    first = got[0]
    assert (first["line_number"], first["vehicle_id"], first["total_frames"]) == (2, 352, 1156)
    assert fast.filter(pl.col("time_headway") == 9999.99).height > 0
    # ids reused across periods: the same (vehicle, frame) with another Total_Frames and Global_Time
    reused = fast.filter(pl.struct("vehicle_id", "frame_id").is_duplicated())
    assert reused.height >= 12 and reused["total_frames"].n_unique() >= 2


def test_peachtree_is_skipped_and_counted(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / PEACHTREE.name).write_bytes(PEACHTREE.read_bytes())
    n = len(oracle_csv_rows(PEACHTREE))
    reports = ingest(raw, tmp_path / "w.duckdb", EtlConfig())
    assert len(reports) == 1
    r = reports[0]
    assert (r.rows_in, r.rows_out) == (n, 0)
    assert r.dropped == {"location peachtree (not US-101/I-80)": n}
    log = table(tmp_path / "w.duckdb", "select * from raw.ingest_log")
    assert log.select("rows_read", "rows_skipped", "rows_loaded", "skipped_locations").row(0) == (n, n, 0, f"peachtree:{n}")
    assert table(tmp_path / "w.duckdb", "select count(*) as n from raw.trajectories")["n"][0] == 0


def test_mixed_locations_keep_only_the_freeway_rows(tmp_path):
    rows = sample_rows(1, vehicles=2, frames=3)
    path = write_datagov(
        tmp_path / "combined.csv",
        [(rows[:3], "us-101"), (sample_rows(4, vehicles=1, frames=2), "I-80"), (rows[3:], "us-101")],
        header_case=str.upper,
        extra=PEACHTREE.read_text(encoding="utf-8-sig").splitlines()[1:6] + ["1,1,10,1,1,1,1,1,1,1,1,1,1,1,,,,,,,0,0,0,0,lankershim"],
    )
    p = parse_file(path, EtlConfig())
    assert dict(p.skipped_locations) == {"lankershim": 1, "peachtree": 5}
    assert (p.rows_read, p.rows_skipped, p.rows_loaded, p.rows_rejected) == (14, 6, 8, 0)
    assert p.dataset_ids == (1, 4)
    out = p.table_rows().collect()
    assert out["location"].to_list() == ["us-101"] * 3 + ["i-80"] * 2 + ["us-101"] * 3
    assert out["line_number"].to_list() == [2, 3, 4, 5, 6, 7, 8, 9]
    assert out["space_headway"].to_list()[6] == 1234.5  # quoted "1,234.50"
    assert out["time_headway"].to_list()[0] == 9999.99  # quoted "9,999.99"
