"""A combined CSV loaded under a loose --max-reject-fraction is checked again when the fraction is tightened:
the allowance is part of a file's "unchanged" test, not only of the step key."""

from __future__ import annotations

import pytest

from pipelines.config import EtlConfig
from pipelines.rawfolder import IngestError
from tests.ingest.helpers import ingest, sample_rows, write_datagov

BAD_LINE = "1,99,10,1118847010000,x1,2,3,4,5,6,2,1,1,1,,,,,,,0,0,0,0,us-101"  # Local_X 'x1': one reject


@pytest.fixture
def raw(tmp_path):
    folder = tmp_path / "raw"
    folder.mkdir()
    write_datagov(folder / "combined.csv", [(sample_rows(1), "us-101")], extra=[BAD_LINE])  # 1 of 13 lines bad
    return folder


def _unchanged(report) -> bool:
    return any("unchanged" in note for note in report.notes)


def test_a_tightened_fraction_refuses_a_file_loaded_under_a_looser_one(raw, tmp_path):
    db = tmp_path / "w.duckdb"
    (loaded,) = ingest(raw, db, EtlConfig(max_reject_fraction=0.5))
    assert loaded.dropped == {"unparsable (raw.rejects)": 1} and not _unchanged(loaded)
    (kept,) = ingest(raw, db, EtlConfig(max_reject_fraction=0.1))  # 1/13 is still allowed: not parsed again
    assert _unchanged(kept) and kept.rows_out == 12
    with pytest.raises(IngestError, match=r"combined.csv: 1 of 13 data lines .*allowed 5\.000%"):
        ingest(raw, db, EtlConfig(max_reject_fraction=0.05))
    with pytest.raises(IngestError, match=r"allowed 0\.000%.*line 14, column Local_X: 'x1'"):
        ingest(raw, db, EtlConfig())
