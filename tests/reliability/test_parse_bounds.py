"""Every bad value is refused at parse time with file, line, column and what was expected: out-of-range and
non-finite numbers (1e300 included), impossible lanes, frame ids, lengths and widths, in every layout."""

from __future__ import annotations

import pytest

from pipelines.config import EtlConfig
from pipelines.ingest import IngestError, parse_file
from pipelines.rawfolder import raw_layouts
from schemas.raw import FHWA_HEADER, RANGES
from tests.ingest.helpers import download_name, sample_rows, txt_line, write_datagov, write_fhwa_csv

SPELLED = {c.lower(): c for c in FHWA_HEADER}


def _num(v) -> str:
    return (f"{v:.3f}" if abs(v) < 1e12 else repr(v)) if isinstance(v, float) else str(v)


def write_txt(path, rows):
    """An FHWA .txt, fields separated by two blanks whatever their width."""
    path.write_text("".join("  " + "  ".join(_num(r[c.lower()]) for c in FHWA_HEADER) + "\n" for r in rows))
    return path
# (column, bad value, a fragment the message must hold)
CASES = [
    ("local_y", 1e300, "1e+300"),
    ("local_y", -5000.0, "-5000.0"),
    ("local_x", 1e6, "1000000.0"),
    ("global_x", 12.0, "12.0"),
    ("global_y", -1.0, "-1.0"),
    ("lane_id", -1, "-1"),
    ("lane_id", 0, "0"),
    ("lane_id", 12, "12"),
    ("frame_id", -3, "-3"),
    ("vehicle_id", 0, "0"),
    ("total_frames", 0, "0"),
    ("global_time", 5, "5"),
    ("v_length", 0.0, "0.0"),
    ("v_length", 900.0, "900.0"),
    ("v_width", -2.0, "-2.0"),
    ("v_width", 31.0, "31.0"),
    ("v_class", 4, "4"),
    ("v_vel", -1.0, "-1.0"),
    ("v_vel", 1e5, "100000.0"),
    ("v_acc", 1e12, "1000000000000.0"),
    ("preceding", -7, "-7"),
    ("following", 10**6, "1000000"),
    ("space_headway", -0.5, "-0.5"),
    ("time_headway", 1e9, "1000000000.0"),
]


def _refused(path, *needles):
    before = sorted(path.parent.rglob("*"))
    with pytest.raises(IngestError) as e:
        parse_file(path, EtlConfig())
    msg = str(e.value)
    for n in (path.name, *needles):
        assert n in msg, f"{n!r} not in {msg!r}"
    assert sorted(path.parent.rglob("*")) == before  # nothing written
    return msg


def test_every_source_column_has_a_bound():
    assert set(RANGES) == {c.lower() for c in FHWA_HEADER}


@pytest.mark.parametrize(("column", "value", "shown"), CASES, ids=[f"{c}={v}" for c, v, _ in CASES])
def test_an_out_of_range_value_names_file_line_column_and_range(tmp_path, column, value, shown):
    rows = sample_rows(1)
    rows[6][column] = value
    path = write_txt(tmp_path / download_name(1), rows)
    low, high, _ = RANGES[column]
    msg = _refused(path, "line 7", f"column {SPELLED[column]}", shown, "expected", "1 of 12 data lines")
    assert f"{low:,}"[:3] in msg or f"{low:.0f}"[:3] in msg


@pytest.mark.parametrize("text", ["1e300", "1E+300", "-1e308"])
def test_huge_local_y_in_the_csv_layouts(tmp_path, text):
    rows = sample_rows(2)
    path = write_fhwa_csv(tmp_path / download_name(2, "csv"), rows)
    lines = path.read_text().splitlines()
    fields = lines[3].split(",")
    fields[5] = text  # Local_Y
    lines[3] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    _refused(path, "line 4", "column Local_Y", "expected -100 to 3,000")

    combined = tmp_path / "combined.csv"
    rows4 = sample_rows(4)
    rows4[2]["local_y"] = float(text)
    write_datagov(combined, [(rows4, "i-80")])
    _refused(combined, "line 4", "column Local_Y", "expected -100 to 3,000")


@pytest.mark.parametrize("text", ["nan", "inf", "-inf"])
def test_non_finite_numbers_are_refused_with_their_line(tmp_path, text):
    rows = sample_rows(3)
    path = write_txt(tmp_path / download_name(3), rows)
    lines = path.read_text().splitlines()
    fields = lines[4].split()
    fields[4] = text  # Local_X
    lines[4] = "  ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    _refused(path, "line 5", "column Local_X", "expected a number")


def test_many_bad_lines_are_counted_and_the_first_named(tmp_path):
    rows = sample_rows(5, vehicles=4, frames=10)
    for r in rows[10:]:
        r["lane_id"] = 11
    path = write_txt(tmp_path / download_name(5), rows)
    msg = _refused(path, "30 of 40 data lines", "line 11, column Lane_ID: 11", "more on 25 other lines")
    assert "line 16" not in msg


def test_a_file_that_opens_with_more_blank_lines_than_the_head_is_recognised_and_parsed(tmp_path):
    """The layout is told from the first 64 KiB after the blank lines that open a file, before any server starts
    (raw_layouts) and in the parse: not 'empty'."""
    rows = sample_rows(1)
    path = tmp_path / download_name(1)
    path.write_text("\n" * 100_000 + "".join(txt_line(r) + "\n" for r in rows))
    assert raw_layouts([path])[path].name == "fhwa-txt"
    parsed = parse_file(path, EtlConfig())
    assert parsed.layout == "fhwa-txt" and parsed.rows_loaded == len(rows)
    blank = tmp_path / download_name(2)
    blank.write_text(" \n" * 100_000)
    with pytest.raises(IngestError, match=rf"{blank.name}: the file is empty \(200,000 bytes, blank or none\)"):
        raw_layouts([blank])
