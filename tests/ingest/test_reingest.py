"""The raw tables mirror the raw folder: unchanged files are not parsed again, a changed file replaces its own
rows, a removed file's rows go."""

from __future__ import annotations

import pytest

from ingest.helpers import PEACHTREE, download_name, ingest, sample_rows, table, write_datagov, write_fhwa_csv, write_txt
from pipelines.ingest import IngestError, file_sha256, load_parsed, parse_file


def _state(db):
    return (
        table(db, "select source_file, count(*) as n from raw.trajectories group by all order by all").rows(),
        table(db, "select source_file, sha256, rows_loaded from raw.ingest_log order by all").rows(),
    )


@pytest.fixture
def folder(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / download_name(1), sample_rows(1, vehicles=3))
    write_fhwa_csv(raw / download_name(4, "csv"), sample_rows(4, vehicles=2))
    peachtree = PEACHTREE.read_text(encoding="utf-8-sig").splitlines()[1:4]
    write_datagov(raw / "combined.csv", [(sample_rows(2), "us-101"), (sample_rows(6), "i-80")], extra=peachtree)
    return raw, tmp_path / "w.duckdb"


def test_unchanged_files_are_not_parsed_again(folder, monkeypatch):
    raw, db = folder
    first = ingest(raw, db)
    assert [r.rows_out for r in first] == [24, 8, 12]  # folder order: combined.csv, trajectories-0400, -0750am
    before = _state(db)
    unchanged = {p.name for p in raw.iterdir()}
    write_txt(raw / download_name(5), sample_rows(5, vehicles=2))  # a new file: the ingest step runs again

    def parse_only_new(path, *a, **k):
        assert path.name not in unchanged, f"{path.name} is unchanged and was parsed again"
        return parse_file(path, *a, **k)

    monkeypatch.setattr("pipelines.ingest.parse_file", parse_only_new)  # what ingest_step parses with
    again = {r.stage: r for r in ingest(raw, db)}
    rows, log = _state(db)
    assert [x for x in rows if x[0] in unchanged] == before[0]
    assert [x for x in log if x[0] in unchanged] == before[1]
    assert dict(rows)[download_name(5)] == 8
    for r in first:
        assert (again[r.stage].rows_in, again[r.stage].rows_out, again[r.stage].dropped) == (
            r.rows_in, r.rows_out, r.dropped)
        assert "unchanged since the last ingest (not parsed again)" in again[r.stage].notes
    assert "unchanged since the last ingest (not parsed again)" not in again[f"ingest:{download_name(5)}"].notes


def test_a_changed_file_replaces_its_rows(folder):
    raw, db = folder
    ingest(raw, db)
    rows_before, log_before = _state(db)
    write_txt(raw / download_name(1), sample_rows(1, vehicles=5))  # 20 rows instead of 12
    reports = ingest(raw, db)
    rows_after, log_after = _state(db)
    changed = {r.stage: r for r in reports}[f"ingest:{download_name(1)}"]
    assert changed.rows_out == 20 and changed.notes == {"rows of the previous version replaced": 12}
    assert dict(rows_after)[download_name(1)] == 20
    assert table(db, "select count(*) - count(distinct line_number) as d from raw.trajectories "
                     f"where source_file = '{download_name(1)}'")["d"][0] == 0
    assert {k: v for k, v in rows_after if k != download_name(1)} == {k: v for k, v in rows_before if k != download_name(1)}
    sha = {f: s for f, s, _ in log_after}
    assert sha[download_name(1)] == file_sha256(raw / download_name(1))
    assert sha[download_name(1)] != {f: s for f, s, _ in log_before}[download_name(1)]


def test_a_removed_file_loses_its_rows_and_is_reported(folder):
    raw, db = folder
    ingest(raw, db)
    (raw / "combined.csv").unlink()
    reports = ingest(raw, db)
    gone = {r.stage: r for r in reports}["ingest:combined.csv"]
    assert gone.dropped == {"file no longer in the raw folder": 24} and gone.rows_out == 0
    rows, log = _state(db)
    assert [f for f, _ in rows] == [download_name(4, "csv"), download_name(1)]
    assert [f for f, _, _ in log] == [download_name(4, "csv"), download_name(1)]


def test_load_parsed_is_all_or_nothing(folder, tmp_path):
    raw, db = folder
    ingest(raw, db)
    before = _state(db)
    good = parse_file(raw / download_name(1))
    clash = tmp_path / "other" / "trajectories-0805am-0820am.txt"  # dataset 2, also in combined.csv
    clash.parent.mkdir()
    write_txt(clash, sample_rows(2))
    bad = parse_file(clash)
    with pytest.raises(IngestError, match="both hold dataset 2"):
        load_parsed(db, [good, bad], [p.name for p in raw.iterdir()] + [clash.name])
    assert _state(db) == before


def test_exact_duplicate_rows_are_kept(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    rows = sample_rows(1, vehicles=2, frames=3)
    write_txt(raw / download_name(1), rows + rows[:2])  # the real US-101 export repeats whole rows
    write_datagov(raw / "combined.csv", [(sample_rows(5) * 2, "i-80")])
    reports = ingest(raw, tmp_path / "w.duckdb")
    assert [r.rows_out for r in reports] == [24, 8]
    dup = table(
        tmp_path / "w.duckdb",
        "select source_file, n, count(*) as groups from (select *, count(*) as n from "
        "(select * exclude (line_number) from raw.trajectories) group by all) group by all order by all",
    )
    # every repeated row is there twice, under two line numbers
    assert dup.rows() == [("combined.csv", 2, 12), (download_name(1), 1, 4), (download_name(1), 2, 2)]
