"""The ngsim-etl flow as the Prefect UI shows it: one named task per step, each waiting for the one before it,
a log line of rows in and out per step, and a table artifact per step beside the run report; damaged splits are
written again by one task, the database left as it is."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from pipelines.integrity import verify_warehouse
from pipelines.stages import STAGES
from schemas.warehouse import Warehouse
from tests.ops.helpers import ngsim, ops_env


def _post(api: str, path: str, body: dict) -> list[dict]:
    res = httpx.post(f"{api}/{path}", json=body, timeout=30)
    res.raise_for_status()
    return res.json()


@pytest.mark.slow
def test_the_etl_flow_has_one_task_per_step_in_order(raw_dir, prefect_server, tmp_path):
    wh = tmp_path / "wh"
    res = subprocess.run(ngsim("etl", "--raw", str(raw_dir), "--warehouse", str(wh)),
                         env=ops_env(prefect_server, tmp_path / "home"), capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    runs = _post(prefect_server, "flow_runs/filter", {"flows": {"name": {"any_": ["ngsim-etl"]}}, "limit": 50})
    (run,) = [r for r in runs if r["parameters"].get("warehouse_dir") == str(wh.resolve())]
    tasks = _post(prefect_server, "task_runs/filter",
                  {"flow_runs": {"id": {"any_": [run["id"]]}}, "sort": "EXPECTED_START_TIME_ASC"})
    by_name = {t["name"]: t for t in tasks}
    parses = [t for t in tasks if t["name"].startswith("parse ")]
    assert sorted(t["name"] for t in parses) == sorted(f"parse {p.name}" for p in raw_dir.iterdir())
    chain = ["load raw files", *(s.name for s in STAGES), "publish splits"]
    assert set(chain) <= set(by_name), sorted(by_name)
    load_inputs = {i["id"] for i in by_name["load raw files"]["task_inputs"]["parsed"]}
    assert load_inputs == {t["id"] for t in parses}  # the parsed files are its inputs: edges to each parse
    for before, after in zip(chain, chain[1:]):
        waits = {i["id"] for i in by_name[after]["task_inputs"].get("wait_for", [])}
        assert waits == {by_name[before]["id"]}, (after, before)
    logs = _post(prefect_server, "logs/filter", {"logs": {"flow_run_id": {"any_": [run["id"]]}}, "limit": 200})
    messages = "\n".join(entry["message"] for entry in logs)
    for stage in STAGES:
        assert f"{stage.name} -> {stage.table}: " in messages and "rows in" in messages, stage.name
    artifacts = _post(prefect_server, "artifacts/filter", {"artifacts": {"flow_run_id": {"any_": [run["id"]]}}})
    keys = {a["key"] for a in artifacts}
    assert {"ngsim-etl-report", "ngsim-etl-staging", "ngsim-etl-neighbour-grid", "ngsim-etl-publish-splits"} <= keys


@pytest.mark.slow
def test_the_flow_writes_damaged_splits_again_in_one_task_without_rewriting_the_database(
        clean_warehouse, raw_dir, prefect_server, code_root, tmp_path):
    wh = Path(shutil.copytree(clean_warehouse, tmp_path / "wh"))
    (Warehouse(wh).current_splits() / "test" / "samples.parquet").unlink()
    before = (wh / "ngsim.duckdb").stat()
    # run from the code snapshot the clean warehouse was keyed with (others may edit the tree meanwhile)
    res = subprocess.run([sys.executable, "-m", "pipelines.cli", "etl", "--raw", str(raw_dir), "--warehouse", str(wh)],
                         cwd=code_root, env=ops_env(prefect_server, tmp_path / "home"), capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "damaged, published again" in res.stdout and "test/samples.parquet is missing" in res.stdout
    after = (wh / "ngsim.duckdb").stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    assert verify_warehouse(wh).ok
    runs = _post(prefect_server, "flow_runs/filter", {"flows": {"name": {"any_": ["ngsim-etl"]}}, "limit": 50})
    (run,) = [r for r in runs if r["parameters"].get("warehouse_dir") == str(wh.resolve())]
    tasks = _post(prefect_server, "task_runs/filter", {"flow_runs": {"id": {"any_": [run["id"]]}}})
    assert [t["name"] for t in tasks] == ["publish splits"]
