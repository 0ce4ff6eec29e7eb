"""`ngsim sql` is scriptable: --format table|csv|json|markdown on stdout, only the rows when piped (no box, no
footer), no row cap when piped unless --max-rows says so, and clear refusals for formats stdout cannot take."""

from __future__ import annotations

import io
import json
import subprocess
import sys

import duckdb
import polars as pl
import pytest
from typer.testing import CliRunner

from pipelines import sqlshell
from pipelines.cli import app

ROWS = 250  # more than the terminal cap (200)


@pytest.fixture
def warehouse(tmp_path):
    """A warehouse folder whose ngsim.duckdb holds one table of 250 rows (with a NULL, a '|' and a newline)."""
    wh = tmp_path / "warehouse"
    wh.mkdir()
    con = duckdb.connect(str(wh / "ngsim.duckdb"))
    con.execute("create schema raw")
    con.execute(f"create table raw.t as select i::integer as id, i / 2 as half, "
                f"case when i = 0 then null when i = 1 then 'a|b' when i = 2 then 'two\nlines' else 'x' || i end "
                f"as label from range({ROWS}) r(i)")
    con.close()
    return wh


def run(warehouse, *args):
    return CliRunner().invoke(app, ["sql", "select * from raw.t order by id", "--warehouse", str(warehouse), *args])


def test_piped_csv_and_json_have_every_row_and_nothing_else(warehouse):
    res = run(warehouse, "--format", "csv")
    assert res.exit_code == 0, res.output
    frame = pl.read_csv(io.StringIO(res.stdout))
    assert frame.height == ROWS and frame.columns == ["id", "half", "label"]
    assert frame["label"][1] == "a|b" and frame["label"][2] == "two\nlines" and frame["label"][0] is None
    res = run(warehouse, "--format", "json")
    rows = json.loads(res.stdout)
    assert len(rows) == ROWS and rows[0] == {"id": 0, "half": 0.0, "label": None} and rows[249]["half"] == 124.5


def test_piped_table_is_plain_text_without_a_box_or_a_footer(warehouse):
    res = run(warehouse)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert lines[0].split() == ["id", "half", "label"] and set(lines[1].replace(" ", "")) == {"-"}
    assert len(lines) == 2 + ROWS  # header, rule, every row (no cap, no "N rows" footer)
    assert lines[2].split() == ["0", "0.0", "NULL"] and lines[4].split() == ["2", "1.0", "two\\nlines"]
    assert not set(res.stdout) & set("│┃━─┏┗╇")


def test_markdown_and_max_rows(warehouse):
    res = run(warehouse, "--format", "markdown", "--max-rows", "3")
    assert res.exit_code == 0, res.output
    assert res.stdout.splitlines() == ["| id | half | label |", "|---:|---:|---|", "| 0 | 0.0 |  |",
                                       "| 1 | 0.5 | a\\|b |", "| 2 | 1.0 | two<br>lines |"]
    assert "only the first 3 rows" in res.stderr
    res = run(warehouse, "--format", "csv", "--max-rows", "0")
    assert res.stdout.strip() == "id,half,label"


def test_on_a_terminal_the_table_is_capped_at_200_rows(warehouse, monkeypatch):
    monkeypatch.setattr(sqlshell, "stdout_is_terminal", lambda: True)
    res = run(warehouse)
    assert res.exit_code == 0, res.output
    assert "200 rows (more rows not shown" in res.stdout and "│" in res.stdout
    res = run(warehouse, "--format", "csv")
    assert pl.read_csv(io.StringIO(res.stdout)).height == 200
    assert "only the first 200 rows" in res.stderr


def test_formats_stdout_cannot_take_are_refused_clearly(warehouse):
    res = run(warehouse, "--format", "parquet")
    assert res.exit_code == 1 and "parquet is written only to a file" in res.stderr
    assert "Traceback" not in res.output
    res = run(warehouse, "--format", "xml")
    assert res.exit_code == 2 and "markdown" in res.output and "xml" in res.output
    res = run(warehouse, "--max-rows", "-1")
    assert res.exit_code == 2


def test_a_real_pipe_into_head_exits_cleanly(warehouse):
    """A reader that closes the pipe early (`ngsim sql ... | head -1`) is not an error."""
    proc = subprocess.run(f"{sys.executable} -m pipelines.cli sql 'select * from range(200000)' --warehouse "
                          f"{warehouse} --format csv | head -1", shell=True, capture_output=True, text=True,
                          timeout=120)
    assert proc.stdout == "range\n"
    assert "Traceback" not in proc.stderr and "Broken pipe" not in proc.stderr, proc.stderr


@pytest.mark.slow
def test_the_publisher_writes_a_comment_on_every_table_and_column(tmp_path):
    """A warehouse built by the real ETL: DuckDB's catalog describes every table, view and column of
    ngsim.duckdb (from the schemas), and `ngsim sql` shows them."""
    from pipelines.etl import run_etl
    from pipelines.synth import write_dataset

    raw = tmp_path / "raw"
    write_dataset(raw, seed=5, minutes=0.05)
    wh = tmp_path / "warehouse"
    run_etl(raw, wh)
    con = duckdb.connect(str(wh / "ngsim.duckdb"), read_only=True)
    try:
        objects = con.execute(
            "select schema_name || '.' || table_name, comment from duckdb_tables() union all "
            "select schema_name || '.' || view_name, comment from duckdb_views() where not internal "
            "and schema_name not in ('information_schema', 'pg_catalog')").fetchall()
        missing = con.execute(
            "select table_name, column_name from duckdb_columns() where comment is null "
            "and schema_name not in ('main', 'information_schema', 'pg_catalog')").fetchall()
        lane = con.execute("select comment from duckdb_columns() where schema_name = 'raw' and "
                           "table_name = 'trajectories' and column_name = 'lane_id'").fetchall()[0][0]
    finally:
        con.close()
    names = {n for n, _ in objects}
    assert {"raw.trajectories", "raw.ingest_log", "staging.trajectories", "splits.samples", "splits.tracks",
            "meta.step_keys"} <= names
    assert all(c for _, c in objects), [n for n, c in objects if not c]
    assert not missing, missing[:5]
    assert lane.startswith("Int8; in [1, 9]") and "lanes 1-6" in lane
    res = CliRunner().invoke(app, ["sql", "select comment from duckdb_tables() where table_name = 'ingest_log'",
                                   "--warehouse", str(wh), "--format", "csv"])
    assert res.exit_code == 0 and "raw.ingest_log: one row per ingested file" in res.stdout, res.output
