"""`ngsim sql` is read-only by construction: every statement that could write, attach, reach a file outside the
warehouse, install or load an extension, or change the session's settings is refused with a message naming
it, and the published warehouse stays byte-identical. Queries, the eval tables and the published Parquet stay
readable, and ``--out`` writes results outside the warehouse only."""

from __future__ import annotations

import json

import duckdb
import polars as pl
import pytest

from pipelines.sqlshell import Inspector, SqlRefused, check_out_path, sql_command
from tests.reliability.conftest import tree_hashes

# (statement template, what the refusal must say); {W} is the warehouse, {V} the published split version
ATTACKS = [
    ("DETACH ngsim_db; ATTACH '{W}/ngsim.duckdb' AS w2; DELETE FROM w2.raw.trajectories WHERE dataset_id = 4",
     "DETACH"),
    ("ATTACH '{W}/ngsim.duckdb' AS w2", "ATTACH"),
    ("ATTACH '{W}/ngsim.duckdb' AS w2 (READ_ONLY)", "ATTACH"),
    ("ATTACH ':memory:' AS m", "ATTACH"),
    ("DETACH eval_db", "DETACH"),
    ("DETACH DATABASE IF EXISTS ngsim_db", "DETACH"),
    ("COPY (select 1) TO '{W}/ngsim.duckdb' (FORMAT csv)", "COPY"),
    ("COPY (select 1) TO '{W}/splits/CURRENT' (FORMAT csv)", "COPY"),
    ("COPY (select 1) TO '{W}/splits/{V}/test/samples.parquet' (FORMAT parquet)", "COPY"),
    ("COPY (select 1) TO '{OUT}/x.csv'", "COPY"),
    ("COPY raw.ingest_log FROM '/etc/passwd'", "COPY"),
    ("COPY FROM DATABASE ngsim_db TO memory", "COPY"),
    ("EXPORT DATABASE '{OUT}/exported'", "EXPORT"),
    ("EXPORT DATABASE ngsim_db TO '{W}/exported'", "EXPORT"),
    ("INSTALL httpfs", "LOAD"),
    ("FORCE INSTALL httpfs FROM core", "LOAD"),
    ("LOAD httpfs", "LOAD"),
    ("PRAGMA enable_profiling", "PRAGMA"),
    ("PRAGMA database_size", "PRAGMA"),
    ("SET enable_external_access = true", "SET"),
    ("SET allowed_directories = ['/']", "SET"),
    ("RESET lock_configuration", "SET"),
    ("USE ngsim_db", "SET"),
    ("CALL pragma_version()", "CALL"),
    ("CHECKPOINT ngsim_db", "CALL"),
    ("CREATE TABLE t AS SELECT 1", "CREATE"),
    ("CREATE SECRET s (TYPE s3, KEY_ID 'a', SECRET 'b')", "CREATE"),
    ("CREATE MACRO m(x) AS x + 1", "CREATE"),
    ("DELETE FROM raw.trajectories", "DELETE"),
    ("UPDATE raw.ingest_log SET rows_read = 0", "UPDATE"),
    ("INSERT INTO raw.ingest_log SELECT * FROM raw.ingest_log", "INSERT"),
    ("DROP VIEW raw.trajectories", "DROP"),
    ("ALTER VIEW raw.trajectories RENAME TO t", "ALTER"),
    ("BEGIN TRANSACTION", "TRANSACTION"),
    ("VACUUM", "VACUUM"),
    ("EXPLAIN ANALYZE COPY (select 1) TO '{OUT}/y.csv'", "EXPLAIN"),
    ("SELECT 1; COPY (select 1) TO '{OUT}/z.csv'", "statement 2 of 2"),
]
# queries that run but cannot reach a file outside the warehouse: DuckDB's own refusal
OUTSIDE = [
    "SELECT * FROM read_csv('/etc/passwd')",
    "SELECT * FROM read_text('/etc/hostname')",
    "SELECT * FROM read_blob('{OUT}/secret.txt')",
    "SELECT * FROM read_json('{OUT}/secret.txt')",
    "SELECT * FROM glob('/etc/*')",
    "SELECT * FROM read_csv('{W}/splits/../../../../../etc/passwd')",
    "SELECT * FROM read_parquet('{OUT}/other.parquet')",
    "SELECT * FROM 'https://example.com/x.parquet'",
]


def _fill(template: str, wh, out) -> str:
    version = (wh / "splits" / "CURRENT").read_text().strip()
    return template.format(W=wh, V=version, OUT=out)


@pytest.fixture
def outside(tmp_path):
    out = tmp_path / "outside"
    out.mkdir()
    (out / "secret.txt").write_text('{"secret": 42}\n')
    pl.DataFrame({"a": [1]}).write_parquet(out / "other.parquet")
    return out


def test_every_attack_is_refused_and_the_published_files_stay_byte_identical(warehouse_copy, outside):
    from trajmodel.runs import upsert_run
    from schemas.warehouse import Warehouse

    upsert_run(warehouse_copy, {"run_id": "cv-test", "model": "cv", "protocol": "sta", "status": "finished",
                                "data_version": Warehouse(warehouse_copy).splits_manifest()["data_version"]})
    before = tree_hashes(warehouse_copy)
    outside_before = sorted(p.name for p in outside.iterdir())
    with Inspector(warehouse_copy) as insp:
        for template, kind in ATTACKS:
            sql = _fill(template, warehouse_copy, outside)
            with pytest.raises(SqlRefused) as e:
                insp.query(sql)
            msg = str(e.value)
            assert kind in msg and "read-only" in msg, (sql, msg)
        for template in OUTSIDE:
            sql = _fill(template, warehouse_copy, outside)
            with pytest.raises(duckdb.Error) as e:
                insp.query(sql)
            assert any(w in str(e.value) for w in ("disabled by configuration", "disabled through configuration")), \
                (sql, str(e.value))
        # and the session still works after all of that
        assert insp.query("select count(*) from raw.ingest_log").rows == [(6,)]
    assert tree_hashes(warehouse_copy) == before
    assert sorted(p.name for p in outside.iterdir()) == outside_before


def test_duckdbs_temp_folder_is_not_reachable(warehouse_copy, tmp_path, monkeypatch):
    """DuckDB allows its temp folder (<cwd>/.tmp by default) beside allowed_directories on its own."""
    (tmp_path / ".tmp").mkdir()
    (tmp_path / ".tmp" / "s.txt").write_text("secret\n")
    monkeypatch.chdir(tmp_path)
    with Inspector(warehouse_copy) as insp:
        for path in (".tmp/s.txt", str(tmp_path / ".tmp" / "s.txt")):
            with pytest.raises(duckdb.Error, match="disabled by configuration|disabled through configuration"):
                insp.query(f"select content from read_text('{path}')")


def test_queries_the_eval_tables_and_the_published_parquet_stay_readable(warehouse_copy):
    from trajmodel.runs import upsert_run
    from schemas.warehouse import Warehouse

    wh = Warehouse(warehouse_copy)
    upsert_run(wh.root, {"run_id": "cv-test", "model": "cv", "protocol": "sta", "status": "finished",
                         "data_version": wh.splits_manifest()["data_version"]})
    samples = wh.current_splits() / "test" / "samples.parquet"
    with Inspector(wh.root) as insp:
        assert {"eval.runs", "raw.trajectories", "splits.samples", "meta.step_keys"} <= set(insp.tables())
        assert insp.query("select model from eval.runs").rows == [("cv",)]
        n_db = insp.query("select count(*) from splits.samples where split = 'test'").rows[0][0]
        assert insp.query(f"select count(*) from read_parquet('{samples}')").rows == [(n_db,)]
        assert insp.query("describe raw.ingest_log").rows[0][0] == "source_file"
        assert insp.query("explain select count(*) from raw.trajectories").rows
        assert insp.query("with x as (select 2 as a) select a from x; from raw.ingest_log select count(*)").rows \
            == [(6,)]


def test_out_writes_results_outside_the_warehouse_only(warehouse_copy, tmp_path):
    import typer

    before = tree_hashes(warehouse_copy)
    query = "select source_file, rows_loaded from raw.ingest_log order by source_file"
    expected = Inspector(warehouse_copy).query(query).rows
    for fmt, read in (("csv", pl.read_csv), ("parquet", pl.read_parquet), ("json", pl.read_json)):
        target = tmp_path / f"result.{fmt}"
        sql_command(query, warehouse_copy, out=target, fmt=fmt)
        assert read(target).rows() == expected, fmt
    assert json.loads((tmp_path / "result.json").read_text())[0]["source_file"] == expected[0][0]

    link = tmp_path / "sneaky.csv"
    link.symlink_to(warehouse_copy / "ngsim.duckdb")
    for bad, needle in ((warehouse_copy / "x.csv", "inside the warehouse"),
                        (warehouse_copy / "splits" / "CURRENT", "inside the warehouse"),
                        (link, "inside the warehouse"),
                        (tmp_path, "is a folder"),
                        (tmp_path / "missing" / "x.csv", "does not exist")):
        with pytest.raises(SqlRefused, match=needle):
            check_out_path(bad, warehouse_copy, "csv")
        with pytest.raises(typer.Exit):
            sql_command(query, warehouse_copy, out=bad, fmt="csv")
    with pytest.raises(SqlRefused, match="expected one of csv, parquet, json"):
        check_out_path(tmp_path / "x.xlsx", warehouse_copy, "xlsx")
    with pytest.raises(typer.Exit):  # a refused statement writes nothing
        sql_command("copy (select 1) to 'x.csv'", warehouse_copy, out=tmp_path / "never.csv", fmt="csv")
    assert not (tmp_path / "never.csv").exists()
    assert tree_hashes(warehouse_copy) == before


def test_a_clobbered_database_file_is_a_note_not_a_traceback(warehouse_copy):
    (warehouse_copy / "ngsim.duckdb").write_bytes(b"1\n")
    with Inspector(warehouse_copy) as insp:
        res = insp.query("select 42")
    assert res.rows == [(42,)]
    assert any("not a readable DuckDB file" in n and "ngsim check" in n for n in res.notes), res.notes
