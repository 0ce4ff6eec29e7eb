"""Suspicious raw data is counted with its first file:line examples and kept by default (as the reference
does); ``strict`` refuses it. Clean simulated data has none of the four kinds."""

from __future__ import annotations

import pytest

from pipelines.audit import REUSE_GAP_FRAMES, SuspiciousData, audit_database, audit_step
from tests.ingest.helpers import download_name, ingest, sample_rows, write_txt

NAME = download_name(4)


def _audit(tmp_path, rows):
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / NAME, rows)
    db = tmp_path / "w.duckdb"
    ingest(raw, db)
    return db, {f.kind.split(" (")[0]: f for f in audit_database(db).findings}


def test_clean_rows_have_no_findings(tmp_path):
    _, found = _audit(tmp_path, sample_rows(4, vehicles=3, frames=20))
    assert {k: f.count for k, f in found.items()} == {
        "conflicting rows on one": 0, "vehicle id reused in one file": 0, "frame gap inside a track": 0,
        "overlapping vehicles": 0}


def test_each_kind_is_counted_with_its_first_lines(tmp_path):
    rows = sample_rows(4, vehicles=3, frames=20)  # vehicle v: lines 20(v-1)+1 .. 20v, frames 10..29
    conflict = dict(rows[2], local_x=rows[2]["local_x"] + 3.0)  # vehicle 1, frame 12, other position
    exact = dict(rows[3])  # an exact duplicate: staging's business, not a conflict
    reused = [dict(r, frame_id=r["frame_id"] + REUSE_GAP_FRAMES + 500) for r in rows[20:23]]  # vehicle 2 again
    del rows[45]  # vehicle 3 loses frame 15: a gap of 2 frames
    rider = dict(rows[50], vehicle_id=9, local_y=rows[50]["local_y"] - 1.0)  # 1 ft behind vehicle 3's front
    rows += [conflict, exact, *reused, rider]
    db, found = _audit(tmp_path, rows)
    assert found["conflicting rows on one"].count == 1
    assert found["conflicting rows on one"].examples == [f"{NAME}:3"]
    assert found["vehicle id reused in one file"].count == 1
    assert found["vehicle id reused in one file"].examples == [f"{NAME}:{len(rows) - 3}"]
    assert found["frame gap inside a track"].count == 1
    assert found["frame gap inside a track"].examples == [f"{NAME}:46"]
    assert found["overlapping vehicles"].count == 1
    assert found["overlapping vehicles"].examples == [f"{NAME}:{len(rows)}"]

    report = audit_step(db, strict=False)  # kept by default, reported
    assert report.rows_in == report.rows_out == len(rows)
    assert any("frame gap" in k and f"{NAME}:46" in k for k in report.notes)
    with pytest.raises(SuspiciousData) as e:
        audit_step(db, strict=True)
    msg = str(e.value)
    assert "--strict" in msg and f"{NAME}:3" in msg and "overlapping vehicles" in msg and "1 (first at" in msg


def test_simulated_tracks_have_no_conflicts_reuse_or_gaps(built_warehouse):
    """The simulator writes one row per vehicle and frame over one unbroken span; overlapping bodies may occur
    (a lane change switches Lane_ID while the car is still beside its new leader) and are only counted."""
    result = audit_database(built_warehouse / "ngsim.duckdb")
    assert result.rows > 10_000
    found = {f.kind.split(" (")[0]: f.count for f in result.findings}
    assert found["conflicting rows on one"] == found["vehicle id reused in one file"] == 0, result.summary()
    assert found["frame gap inside a track"] == 0, result.summary()
