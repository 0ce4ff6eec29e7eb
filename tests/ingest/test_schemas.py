"""The Pandera models of the raw tables match the column contracts and refuse what raw must never hold."""

from __future__ import annotations

import dataclasses

import duckdb
import polars as pl
import pytest
from pandera.errors import SchemaError, SchemaErrors

from ingest.helpers import download_name, ingest, sample_rows, write_datagov, write_txt
from pipelines.ingest import IngestError, _split_constants, load_parsed, parse_file
from pipelines.layouts import POLARS_TYPES
from pipelines.stages.common import sql_text
from schemas.raw import INGEST_LOG_COLUMNS, RAW_COLUMNS, REJECT_COLUMNS, IngestLog, RawReject, RawTrajectory


@pytest.mark.parametrize(
    "model, contract",
    [(RawTrajectory, RAW_COLUMNS), (RawReject, REJECT_COLUMNS), (IngestLog, INGEST_LOG_COLUMNS)],
)
def test_models_follow_the_column_contracts(model, contract):
    schema = model.to_schema()
    assert list(schema.columns) == list(contract)
    for name, duck in contract.items():
        want = pl.Datetime("us") if duck == "TIMESTAMP" else POLARS_TYPES[duck]
        assert schema.columns[name].dtype.type == want, name


@pytest.mark.parametrize(
    "table, contract",
    [("raw.trajectories", RAW_COLUMNS), ("raw.rejects", REJECT_COLUMNS), ("raw.ingest_log", INGEST_LOG_COLUMNS)],
)
def test_the_ddl_in_sql_raw_follows_the_column_contracts(table, contract):
    # sql/raw/<table>.sql is what ingestion runs; schemas/raw.py's columns are what it writes and checks
    schema, name = table.split(".")
    with duckdb.connect() as con:
        con.execute(sql_text(f"{schema}/{name}"))
        got = con.execute(
            "select column_name, data_type from information_schema.columns "
            "where table_schema = ? and table_name = ? order by ordinal_position", [schema, name]).fetchall()
    assert got == list(contract.items())


@pytest.fixture
def parsed(tmp_path):
    path = write_txt(tmp_path / download_name(4), sample_rows(4))
    return parse_file(path).table_rows().collect()


def test_parsed_rows_pass(parsed):
    RawTrajectory.validate(parsed, lazy=True)
    assert parsed.columns == list(RAW_COLUMNS)


@pytest.mark.parametrize(
    "edit",
    [
        pl.col("v_class").replace(2, 7),  # unknown vehicle class
        pl.col("lane_id").replace(2, 0),  # lanes are 1-based
        pl.col("v_length") * -1,
        pl.col("dataset_id").replace(4, 1),  # an I-80 row labelled as US-101 dataset 1
        pl.col("line_number").replace(3, 2),  # duplicate key (source_file, line_number)
    ],
)
def test_bad_rows_fail(parsed, edit):
    with pytest.raises((SchemaError, SchemaErrors)):
        RawTrajectory.validate(parsed.with_columns(edit), lazy=True)


ZONE_COLUMNS = ("o_zone", "d_zone", "int_id", "section_id", "direction", "movement")


def test_a_files_constant_columns_are_carried_as_values_and_checked(tmp_path):
    path = write_txt(tmp_path / download_name(4), sample_rows(4))
    p = parse_file(path)
    assert p.constants == (("dataset_id", 4), ("location", "i-80"), ("period", "0400-0415"),
                           ("source_file", path.name), *((c, None) for c in ZONE_COLUMNS))
    assert p.varying.columns == [c for c in RAW_COLUMNS if c not in dict(p.constants)]
    combined = parse_file(write_datagov(tmp_path / "combined.csv", [(sample_rows(2, vehicles=2), "us-101"),
                                                                     (sample_rows(6, vehicles=2), "i-80")]))
    assert combined.constants == (("source_file", "combined.csv"),)  # dataset, location and period vary
    assert combined.table_rows().collect()["dataset_id"].unique().sort().to_list() == [2, 6]
    # a column said to be constant that is not: refused, naming the file and the column
    rows = p.table_rows().collect().with_columns(pl.when(pl.col("line_number") == 3).then(pl.lit("us-101"))
                               .otherwise(pl.col("location")).alias("location"))
    with pytest.raises(IngestError, match="trajectories-0400-0415.txt: the parsed rows' column location holds other"):
        _split_constants(rows, path.name, [c for c in RAW_COLUMNS if c not in ZONE_COLUMNS], 4)
    rows = p.table_rows().collect().with_columns(pl.when(pl.col("line_number") == 2).then(pl.lit(3, pl.Int16))
                               .otherwise(pl.col("movement")).alias("movement"))
    with pytest.raises(IngestError, match="column movement holds other values than None"):
        _split_constants(rows, path.name, [c for c in RAW_COLUMNS if c not in ZONE_COLUMNS], 4)


def test_an_implausible_value_stops_the_ingest(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    rows = sample_rows(1)
    rows[5]["v_class"] = 9
    write_txt(raw / download_name(1), rows)
    with pytest.raises(IngestError, match=r"trajectories-0750am-0805am.txt: .*line 6, column v_Class: 9, expected 1 to 3"):
        ingest(raw, tmp_path / "w.duckdb")


def test_load_parsed_refuses_rows_of_another_schema(tmp_path):
    path = write_txt(tmp_path / download_name(4), sample_rows(4))
    parsed = parse_file(path)
    parsed = dataclasses.replace(parsed, varying=parsed.varying.with_columns(pl.col("v_class").cast(pl.Int64)))
    with pytest.raises(IngestError, match="trajectories-0400-0415.txt: rows fail the raw.trajectories schema"):
        load_parsed(tmp_path / "w.duckdb", [parsed], [path.name])
