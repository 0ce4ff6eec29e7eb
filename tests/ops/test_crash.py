"""Crash safety: kill -9 of the flow process in the middle of a stage leaves nothing published and nothing
running; a re-run completes and its warehouse equals a clean run's, table by table."""

from __future__ import annotations

import signal
import subprocess
import time

import psutil
import pytest

from pipelines.etl import run_etl
from pipelines.stages import STAGES
from schemas.warehouse import Warehouse
from tests.ops.helpers import alive, ngsim, ops_env, split_contents, stop, table_contents, wait_for


@pytest.mark.slow
def test_kill_9_mid_stage_then_rerun_equals_a_clean_run(clean_warehouse, raw_dir, prefect_server, tmp_path):
    wh = tmp_path / "wh"
    log = tmp_path / "etl.log"
    first_stage = STAGES[0].name
    with open(log, "wb") as fh:
        flow = subprocess.Popen(ngsim("etl", "--raw", str(raw_dir), "--warehouse", str(wh)),
                                env=ops_env(prefect_server, tmp_path / "home"), stdout=fh, stderr=subprocess.STDOUT)
    try:
        # the first feature stage finished: the next one is running now
        wait_for(lambda: f"Task run '{first_stage}' - Finished" in log.read_text(errors="replace"), 180,
                 "first stage done", flow, log)
        workers = [p.pid for p in psutil.Process(flow.pid).children(recursive=True)]
        flow.send_signal(signal.SIGKILL)
        flow.wait(10)
    finally:
        stop(flow)
    assert flow.returncode == -signal.SIGKILL
    assert not (wh / "ngsim.duckdb").exists(), "the run was published before the kill; the test saw no crash"
    assert list((wh / ".build").glob("ngsim.duckdb.*")), "the crash left no work copy: no stage was in progress"
    deadline = time.monotonic() + 15
    while alive(workers) and time.monotonic() < deadline:  # pool workers notice within ~1 s
        time.sleep(0.5)
    assert alive(workers) == [], "task-runner workers outlived the killed flow process"

    run_etl(raw_dir, wh)  # the re-run: takes the released writer lock, sweeps the dead run's copy
    assert [p.name for p in (wh / ".build").iterdir()] == ["ngsim.duckdb.lock"]
    assert table_contents(wh / "ngsim.duckdb") == table_contents(clean_warehouse / "ngsim.duckdb")
    assert split_contents(wh) == split_contents(clean_warehouse)
    assert Warehouse(wh).splits_manifest()["splits"] == Warehouse(clean_warehouse).splits_manifest()["splits"]
