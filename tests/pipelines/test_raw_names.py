"""An FHWA file must carry the download name of the period it holds: one under another period's name (the
US-101 07:50 file named as an I-80 one, two adjacent periods swapped) or under a name that is none of the six
is refused from its first bytes (pipelines.rawfolder.raw_layouts, which `ngsim etl` calls before any server
starts), naming the file, the line, the time its rows' period starts and the name to give it. The period is told
from the rows' time base, Global_Time - 100 * Frame_ID, so a file cut anywhere in its period passes, and a time
base far from every period (one's own) is taken by the file's name, as before the check existed."""

from __future__ import annotations

import pytest

from pipelines.rawfolder import IngestError, raw_layouts
from tests.ingest.helpers import download_name, sample_rows, write_fhwa_csv, write_txt


@pytest.mark.parametrize("holds, named", [(1, 4), (2, 3), (3, 2), (5, 6), (6, 5), (4, 5)])
def test_a_file_under_another_periods_name_is_refused_naming_the_right_one(tmp_path, holds, named):
    path = write_txt(tmp_path / download_name(named), sample_rows(holds))
    with pytest.raises(IngestError) as e:
        raw_layouts([path])
    msg = str(e.value)
    assert msg.startswith(f"{download_name(named)}: line 1, columns Global_Time and Frame_ID: its rows' period starts "
                          "at "), msg
    assert f"rename it to {download_name(holds)}" in msg, msg


def test_files_under_their_own_names_pass_in_both_fhwa_layouts(tmp_path):
    paths = [write_txt(tmp_path / download_name(ds), sample_rows(ds)) for ds in (1, 2, 3)]
    paths += [write_fhwa_csv(tmp_path / download_name(ds, "csv"), sample_rows(ds)) for ds in (4, 5, 6)]
    assert [layout.name for layout in raw_layouts(paths).values()] == ["fhwa-txt"] * 3 + ["fhwa-csv"] * 3


def test_an_fhwa_csv_under_another_name_is_refused_and_a_time_base_far_from_every_period_is_taken_by_name(tmp_path):
    path = write_fhwa_csv(tmp_path / download_name(2, "csv"), sample_rows(6))
    with pytest.raises(IngestError, match="rename it to trajectories-0515-0530.txt"):
        raw_layouts([path])
    rows = sample_rows(4)
    for r in rows:
        r["global_time"] += 3 * 3_600_000  # 19:00 PDT: no period starts near it
    path = write_txt(tmp_path / download_name(4), rows)
    assert raw_layouts([path])[path].name == "fhwa-txt"


@pytest.mark.parametrize("ds", [1, 4, 6])
def test_a_file_cut_late_in_its_period_passes_and_its_time_base_still_tells_a_misname(tmp_path, ds):
    # the rows of minutes 12-12.4 of the period: Global_Time and Frame_ID move together, the base stays
    rows = sample_rows(ds, first_frame=10 + 7_200)
    for r in rows:
        r["global_time"] += 12 * 60_000
    whole = sample_rows(ds)[0]
    assert rows[0]["global_time"] - 100 * rows[0]["frame_id"] == whole["global_time"] - 100 * whole["frame_id"]
    path = write_txt(tmp_path / download_name(ds), rows)
    assert raw_layouts([path])[path].name == "fhwa-txt"
    other = {1: 2, 4: 5, 6: 5}[ds]
    (tmp_path / "wrong").mkdir()
    wrong = write_txt(tmp_path / "wrong" / download_name(other), rows)
    with pytest.raises(IngestError, match=f"rename it to {download_name(ds)}"):
        raw_layouts([wrong])


def test_a_renamed_file_is_refused_and_a_value_out_of_bounds_is_left_to_the_parser(tmp_path):
    path = write_txt(tmp_path / "us101-morning.txt", sample_rows(1))
    with pytest.raises(IngestError, match="us101-morning.txt: an FHWA-layout file must carry its download name"):
        raw_layouts([path])
    rows = sample_rows(1)
    rows[0]["global_time"] = 5  # the parser's bounds check names this line and column
    path = write_txt(tmp_path / download_name(1), rows)
    assert raw_layouts([path])[path].name == "fhwa-txt"
