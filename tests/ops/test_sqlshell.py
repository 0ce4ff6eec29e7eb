"""`ngsim sql` never blocks and is never blocked: it shows the last completed run's tables, whole, while a
writer builds the next one, and an open session does not stop a writer from publishing."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time

import duckdb
import pytest

from pipelines.sqlshell import Inspector
from schemas.warehouse import Warehouse
from tests.ops.helpers import ngsim, ops_env, stop, wait_for

COUNT = "select count(*) from staging.trajectories"


def _count(insp: Inspector) -> int:
    return insp.query(COUNT).rows[0][0]


def test_a_session_sees_the_published_snapshot_while_a_writer_works_and_the_new_one_after(clean_warehouse, tmp_path):
    wh = Warehouse(shutil.copytree(clean_warehouse, tmp_path / "wh"))
    with Inspector(wh.root) as insp:
        before = _count(insp)
        assert before > 0
        with wh.building() as db:  # the session stays open all the while: it must not block the writer
            con = duckdb.connect(str(db))
            con.execute("delete from staging.trajectories where vehicle_id % 2 = 0")
            half = con.sql(COUNT).fetchall()[0][0]
            con.close()
            assert 0 < half < before
            assert _count(insp) == before  # the half-written table is invisible
        assert _count(insp) == half  # published: the next statement sees it


def test_one_session_shows_the_warehouse_and_the_eval_tables(clean_warehouse, tmp_path):
    from trajmodel.runs import upsert_run

    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    upsert_run(wh, {"run_id": "cv-test", "model": "cv", "protocol": "sta", "status": "finished",
                    "data_version": Warehouse(wh).splits_manifest()["data_version"]})
    with Inspector(wh) as insp:
        tables = insp.tables()
        assert {"eval.runs", "eval.results", "raw.trajectories", "staging.trajectories"} <= set(tables)
        res = insp.query("select r.model, count(*) from eval.runs r, raw.ingest_log l group by r.model")
        assert res.rows == [("cv", 6)]
        res = insp.query("select * from raw.trajectories", max_rows=3)
        assert len(res.rows) == 3 and res.truncated


@pytest.mark.slow
def test_sql_cli_and_a_running_flow_do_not_block_each_other(clean_warehouse, raw_dir, prefect_server, tmp_path):
    """A flow rebuilds the warehouse (one raw file changed) while a session queries it in a loop: every
    statement succeeds and sees either the old or the new complete table, and the flow completes."""
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    raw = shutil.copytree(raw_dir, tmp_path / "raw")
    victim = sorted(raw.iterdir())[0]
    lines = victim.read_text().splitlines(keepends=True)
    victim.write_text("".join(lines[: len(lines) // 2]))
    with Inspector(wh) as insp:
        old = _count(insp)
        seen: list[int] = []
        errors: list[BaseException] = []
        done = threading.Event()

        def reader() -> None:
            while not done.is_set():
                try:
                    seen.append(_count(insp))
                except BaseException as exc:  # noqa: BLE001 - the test reports any failure
                    errors.append(exc)
                time.sleep(0.05)

        log = tmp_path / "etl.log"
        with open(log, "wb") as fh:
            flow = subprocess.Popen(ngsim("etl", "--raw", str(raw), "--warehouse", str(wh)),
                                    env=ops_env(prefect_server, tmp_path / "home"), stdout=fh, stderr=subprocess.STDOUT)
        thread = threading.Thread(target=reader, daemon=True)
        thread.start()
        try:
            wait_for(lambda: any((wh / ".build").glob("ngsim.duckdb.*")), 120, "flow building", flow, log)
            during = subprocess.run(ngsim("sql", COUNT, "--warehouse", str(wh)), capture_output=True, text=True,
                                    env=ops_env(None, tmp_path / "home"), timeout=120)
            assert flow.wait(240) == 0, log.read_text()[-3000:]
        finally:
            done.set()
            thread.join(10)
            stop(flow)
        new = _count(insp)
    assert not errors, errors[:3]
    assert during.returncode == 0, during.stderr
    assert str(old) in during.stdout or str(new) in during.stdout, during.stdout
    assert new < old
    assert set(seen) <= {old, new} and old in seen


def test_statements_piped_into_ngsim_sql(clean_warehouse, tmp_path):
    res = subprocess.run(ngsim("sql", "--warehouse", str(clean_warehouse)), input="select count(*) as files\n"
                         "from raw.ingest_log;\n", capture_output=True, text=True, timeout=120,
                         env=ops_env(None, tmp_path / "home"))
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["files", "-----", "6"]  # piped: plain rows, no box, no footer
