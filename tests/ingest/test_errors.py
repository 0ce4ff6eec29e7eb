"""Bad input: each case fails with a message naming the file, the line, the column and what was expected, and
leaves the published warehouse as it was."""

from __future__ import annotations

import pytest

from ingest.helpers import download_name, ingest, sample_rows, table, txt_line, write_datagov, write_fhwa_csv, write_txt
from pipelines.config import EtlConfig
from pipelines.ingest import IngestError, list_raw_files, parse_file
from schemas.warehouse import Warehouse

NAME = download_name(1)


def _txt_with(tmp_path, edit) -> tuple:
    raw = tmp_path / "raw"
    raw.mkdir(exist_ok=True)
    lines = [txt_line(r) for r in sample_rows(1)]
    text = edit(lines)
    path = raw / NAME
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return raw, path


def _fails(path, *needles, config=EtlConfig()):
    before = sorted(path.parent.rglob("*"))
    with pytest.raises(IngestError) as e:
        parse_file(path, config)
    msg = str(e.value)
    for n in (path.name, *needles):
        assert n in msg, f"{n!r} not in {msg!r}"
    assert sorted(path.parent.rglob("*")) == before  # nothing written
    return msg


def test_truncated_line(tmp_path):
    # a write cut short: the last line ends mid-field, without a newline
    _, path = _txt_with(tmp_path, lambda ls: "\n".join(ls[:-1]) + "\n" + ls[-1][:60])
    _fails(path, "line 12", "column Local_X", "4 fields, expected 18", "truncated")


def test_wrong_column_count(tmp_path):
    _, path = _txt_with(tmp_path, lambda ls: "\n".join(ls[:4] + [ls[4] + "   7"] + ls[5:]) + "\n")
    _fails(path, "line 5", "(field 19)", "19 fields, expected 18")


def test_text_in_a_numeric_column(tmp_path):
    def edit(ls):
        f = ls[2].split()
        f[4] = "abc"  # Local_X
        return "\n".join(ls[:2] + ["  ".join(f)] + ls[3:]) + "\n"

    _, path = _txt_with(tmp_path, edit)
    _fails(path, "line 3", "column Local_X", "'abc'", "expected a number (DOUBLE)")


def test_fraction_and_out_of_range_integers_in_a_csv(tmp_path):
    path = write_fhwa_csv(tmp_path / download_name(2, "csv"), sample_rows(2))
    lines = path.read_text().splitlines()
    f = lines[3].split(",")
    f[13] = "2.5"  # Lane_ID
    f[10] = "300"  # v_Class: TINYINT
    lines[3] = ",".join(f)
    path.write_text("\n".join(lines) + "\n")
    msg = _fails(path, "line 4", "column Lane_ID", "not an integer", "column v_Class", "out of range")
    assert "2 of 12" not in msg and "1 of 12 lines" in msg  # one line, two rejects


def test_empty_file(tmp_path):
    _, path = _txt_with(tmp_path, lambda ls: b"")
    _fails(path, "empty")
    _, path = _txt_with(tmp_path, lambda ls: b"\n  \n")
    _fails(path, "empty")


def test_header_without_rows(tmp_path):
    path = write_fhwa_csv(tmp_path / download_name(3, "csv"), [])
    _fails(path, "no data rows")


def test_non_utf8_bytes(tmp_path):
    def edit(ls):
        return ("\n".join(ls[:6]) + "\n").encode() + ls[6][:30].encode() + b"\xff\xfe" + ls[6][30:].encode() + b"\n"

    _, path = _txt_with(tmp_path, edit)
    _fails(path, "line 7", "column Total_Frames", "not valid UTF-8")


def test_non_utf8_header(tmp_path):
    path = tmp_path / "x.csv"
    path.write_bytes(b"Vehicle_ID,Fr\xe9me_ID\n1,2\n")
    _fails(path, "line 1", "byte 14", "not valid UTF-8", "fhwa-txt", "datagov-csv")


def test_missing_folder(tmp_path):
    with pytest.raises(IngestError, match="raw folder .*nope does not exist"):
        list_raw_files(tmp_path / "nope")
    with pytest.raises(IngestError, match="does not exist"):
        ingest(tmp_path / "nope", tmp_path / "w.duckdb")
    (tmp_path / "empty").mkdir()
    with pytest.raises(IngestError, match="holds no files"):
        ingest(tmp_path / "empty", tmp_path / "w.duckdb")


@pytest.mark.parametrize(
    "content, seen",
    [
        (b"a,b,c\n1,2,3\n", "header of 3 columns (a, b, c)"),
        (b"1 2 3 4\n5 6 7 8\n", "4 whitespace-separated fields"),
        (b"\x89PNG\r\n\x1a\n\x00\x00", "not valid UTF-8"),
    ],
)
def test_unknown_layout(tmp_path, content, seen):
    path = tmp_path / "mystery.dat"
    path.write_bytes(content)
    msg = _fails(path, seen)
    for layout in ("fhwa-txt", "fhwa-csv", "datagov-csv"):
        assert layout in msg


def test_fhwa_file_names_must_be_the_download_names(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / "us101-morning.txt", sample_rows(1))
    with pytest.raises(IngestError, match="us101-morning.txt: an FHWA-layout file must carry its download name"):
        ingest(raw, tmp_path / "w.duckdb")
    (raw / "us101-morning.txt").unlink()
    write_txt(raw / download_name(1), sample_rows(1))
    write_fhwa_csv(raw / download_name(1, "csv"), sample_rows(1))
    with pytest.raises(IngestError, match="trajectories-0750am-0805am.csv and trajectories-0750am-0805am.txt both hold dataset 1"):
        ingest(raw, tmp_path / "w.duckdb")


def test_a_combined_csv_period_that_an_fhwa_file_also_holds(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / download_name(5), sample_rows(5))
    write_datagov(raw / "combined.csv", [(sample_rows(4), "i-80"), (sample_rows(5), "i-80")])
    with pytest.raises(IngestError, match="combined.csv and trajectories-0500-0515.txt both hold dataset 5"):
        ingest(raw, tmp_path / "w.duckdb")


def test_a_period_far_from_every_nominal_start(tmp_path):
    rows = sample_rows(1)
    for r in rows:
        r["global_time"] -= 3_600_000  # an hour early
    path = write_datagov(tmp_path / "combined.csv", [(rows, "us-101")])
    _fails(path, "us-101 period", "more than 10 min from every nominal start", "2005-06-15 07:50 PDT")


def test_combined_csv_rejects_within_and_beyond_the_allowed_fraction(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    bad = "1,99,10,1118847010000,x1,2,3,4,5,6,2,1,1,1,,,,,,,0,0,0,0,us-101"
    path = write_datagov(raw / "combined.csv", [(sample_rows(1), "us-101")], extra=[bad])
    _fails(path, "1 of 13 data lines", "line 14, column Local_X: 'x1'", "allowed 0.000%", "--max-reject-fraction")
    reports = ingest(raw, tmp_path / "w.duckdb", EtlConfig(max_reject_fraction=0.1))
    assert reports[0].rows_out == 12 and reports[0].dropped == {"unparsable (raw.rejects)": 1}
    rej = table(tmp_path / "w.duckdb", "select * from raw.rejects")
    assert rej.select("source_file", "line_number", "column_name", "value").rows() == [("combined.csv", 14, "Local_X", "x1")]
    assert "expected a number" in rej["reason"][0] and rej["line"][0] == bad


def test_a_failed_ingest_leaves_the_published_warehouse_untouched(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / download_name(1), sample_rows(1))
    wh = Warehouse(tmp_path / "wh")
    with wh.building() as db:
        ingest(raw, db)
    before = wh.db_path.read_bytes()
    write_txt(raw / download_name(2), sample_rows(2, vehicles=5))
    with open(raw / download_name(3), "w") as fh:
        fh.write(txt_line(sample_rows(3)[0]) + "\n" + "1 2 3\n")
    with pytest.raises(IngestError, match="trajectories-0820am-0835am.txt: 1 of 2 lines"):
        with wh.building() as db:
            ingest(raw, db)
    assert wh.db_path.read_bytes() == before
    assert sorted(p.name for p in wh.build_dir.iterdir()) == ["ngsim.duckdb.lock"]
    assert table(wh.db_path, "select distinct source_file from raw.trajectories")["source_file"].to_list() == [download_name(1)]


def test_a_fraction_in_an_integer_column_of_a_clean_looking_csv(tmp_path):
    # a file whose only flaw is "2.5" in Lane_ID: no reader may round it to 3 silently
    path = write_fhwa_csv(tmp_path / download_name(6, "csv"), sample_rows(6))
    lines = path.read_text().splitlines()
    f = lines[2].split(",")
    f[13] = "2.5"
    lines[2] = ",".join(f)
    path.write_text("\n".join(lines) + "\n")
    _fails(path, "line 3", "column Lane_ID", "'2.5'", "not an integer")
