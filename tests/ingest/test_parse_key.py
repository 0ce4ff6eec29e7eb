"""parse_file checks raw.trajectories' key (source_file, line_number) itself, as one file name and distinct line
numbers, instead of Pandera's hash of the pairs; with ParsedTrajectory (RawTrajectory less that check) it is
the whole RawTrajectory contract, and a parsed file's rows pass the full schema."""

from __future__ import annotations

import polars as pl
import pytest

from pipelines.ingest import IngestError, ParsedTrajectory, _require_unique_lines, parse_file
from schemas.raw import RawTrajectory
from tests.ingest.helpers import download_name, sample_rows, write_txt


def test_parsed_schema_is_raw_trajectory_less_only_the_key_check():
    raw, parsed = RawTrajectory.to_schema(), ParsedTrajectory.to_schema()
    assert raw.unique == ["source_file", "line_number"] and parsed.unique is None
    assert (parsed.strict, parsed.ordered, parsed.coerce) == (raw.strict, raw.ordered, raw.coerce)
    assert parsed.columns.keys() == raw.columns.keys()
    assert all(repr(parsed.columns[c]) == repr(raw.columns[c]) for c in raw.columns)
    assert [c.name for c in parsed.checks] == [c.name for c in raw.checks]


@pytest.fixture
def parsed_rows(tmp_path) -> pl.DataFrame:
    path = write_txt(tmp_path / download_name(2), sample_rows(2, vehicles=3, frames=5))
    rows = parse_file(path).table_rows().collect()
    RawTrajectory.validate(rows)  # what parse_file wrote passes the full schema, key check included
    return rows


def test_repeated_line_numbers_are_named(parsed_rows):
    name = parsed_rows["source_file"][0]
    _require_unique_lines(parsed_rows, name)
    twice = parsed_rows.with_columns(pl.when(pl.col("line_number") == 4).then(3).otherwise(pl.col("line_number"))
                                     .alias("line_number"))
    with pytest.raises(IngestError, match=r"line numbers \[3\] occur more than once"):
        _require_unique_lines(twice, name)


def test_two_file_names_in_one_parse_are_refused(parsed_rows):
    other = parsed_rows.with_columns(pl.when(pl.col("line_number") == 1).then(pl.lit("other.txt"))
                                     .otherwise(pl.col("source_file")).alias("source_file"))
    name = parsed_rows["source_file"][0]
    with pytest.raises(IngestError, match=r"file names \['other.txt', .*expected only"):
        _require_unique_lines(other, name)


def test_rows_named_for_another_file_are_refused(parsed_rows):
    with pytest.raises(IngestError, match=r"f\.txt: the parsed rows carry the file names .*expected only 'f\.txt'"):
        _require_unique_lines(parsed_rows, "f.txt")
