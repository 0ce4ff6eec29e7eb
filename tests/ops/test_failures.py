"""Every failure mode of the commands ends in one clear line and exit code 1, never a traceback."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from schemas.warehouse import Warehouse
from tests.ingest.helpers import download_name, sample_rows, write_txt
from tests.ops.helpers import free_port, ngsim, ops_env


def _run(args, env, timeout=120):
    return subprocess.run(ngsim(*args), env=env, capture_output=True, text=True, timeout=timeout)


def test_an_unreachable_prefect_server_is_named(tmp_path):
    dead = f"http://127.0.0.1:{free_port()}/api"
    env = dict(ops_env(dead, tmp_path / "home"), NGSIM_PREFECT_CONNECT_TIMEOUT_S="3")
    (tmp_path / "raw").mkdir()
    write_txt(tmp_path / "raw" / download_name(1), sample_rows(1))  # a raw folder that passes its check
    for args in (["etl", "--raw", str(tmp_path / "raw"), "--warehouse", str(tmp_path / "wh")],
                 ["serve", "--raw", str(tmp_path / "raw"), "--warehouse", str(tmp_path / "wh")]):
        res = _run(args, env)
        assert res.returncode == 1, (args, res.stdout, res.stderr)
        assert f"Prefect server at PREFECT_API_URL={dead} is not reachable" in res.stderr.replace("\n", " ")
        assert "retrying for up to 3 s" in res.stderr
        assert "Traceback" not in res.stderr


def test_a_missing_or_empty_raw_folder_is_named_and_no_server_is_started(tmp_path):
    """The raw folder is listed before anything starts: no Prefect server is launched (its home and log would
    be under the warehouse) and the one error comes at once."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".hidden").write_text("not raw data")
    for raw, says in (("nope", "does not exist"), ("empty", "holds no files")):
        res = _run(["etl", "--raw", str(tmp_path / raw), "--warehouse", str(tmp_path / "wh")],
                   ops_env(None, tmp_path / "home"))
        assert res.returncode == 1
        assert f"raw folder {tmp_path / raw} {says}" in res.stderr.replace("\n", "")
        assert res.stderr.count("error:") == 1 and "Traceback" not in res.stderr
        assert "Prefect server" not in res.stderr
        assert not (tmp_path / "wh" / ".prefect").exists(), "a Prefect server was launched"


def test_a_raw_folder_of_other_files_is_named_and_no_server_is_started(tmp_path):
    """The files' layouts are told from their first bytes with the standard library, before anything starts:
    the error is the one the ingest gives (file, line, what was expected)."""
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "README.txt").write_text("These are my notes about the data.\n")
    (raw / "sales.csv").write_text("region,month,total\nwest,1,100\n")
    res = _run(["etl", "--raw", str(raw), "--warehouse", str(tmp_path / "wh")], ops_env(None, tmp_path / "home"))
    assert res.returncode == 1
    err = res.stderr.replace("\n", "")
    assert "README.txt: unknown layout: line 1 starts 'These are my notes about the data.'" in err, err
    assert "expected one of: fhwa-txt (FHWA .txt" in err
    assert res.stderr.count("error:") == 1 and "Traceback" not in res.stderr
    assert "Prefect server" not in res.stderr
    assert not (tmp_path / "wh" / ".prefect").exists(), "a Prefect server was launched"
    (raw / "README.txt").unlink()
    res = _run(["etl", "--raw", str(raw), "--warehouse", str(tmp_path / "wh")], ops_env(None, tmp_path / "home"))
    assert res.returncode == 1 and "sales.csv: unknown layout: line 1 is a header of 3 columns" in res.stderr
    assert not (tmp_path / "wh" / ".prefect").exists(), "a Prefect server was launched"


@pytest.mark.slow
def test_a_second_concurrent_etl_run_is_refused(clean_warehouse, raw_dir, prefect_server, tmp_path):
    wh = shutil.copytree(clean_warehouse, tmp_path / "wh")
    before = (wh / "ngsim.duckdb").stat().st_mtime_ns
    with Warehouse(wh).lock("ngsim.duckdb", wait=False):  # what a running ETL holds
        res = _run(["etl", "--raw", str(raw_dir), "--warehouse", str(wh)], ops_env(prefect_server, tmp_path / "h"))
    assert res.returncode == 1, res.stdout + res.stderr
    assert "another ETL run is in progress" in res.stderr.replace("\n", " ")
    assert "Traceback" not in res.stderr
    assert (wh / "ngsim.duckdb").stat().st_mtime_ns == before


def test_sql_on_a_missing_warehouse_and_a_bad_query(clean_warehouse, tmp_path):
    env = ops_env(None, tmp_path / "home")
    res = _run(["sql", "select 1", "--warehouse", str(tmp_path / "none")], env)
    assert res.returncode == 1 and "does not exist" in res.stderr and "Traceback" not in res.stderr
    res = _run(["sql", "select nope from raw.trajectories", "--warehouse", str(clean_warehouse)], env)
    assert res.returncode == 1 and "nope" in res.stdout + res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_a_bad_value_in_a_raw_file_is_named_through_the_flow(raw_dir, prefect_server, tmp_path):
    """The Prefect flow path (parse tasks in pool workers, then the load task): before e54c2ba the load task
    waited on the failed parse future and `ngsim etl` ended in an UnfinishedRun traceback."""
    raw = shutil.copytree(raw_dir, tmp_path / "raw")
    path = sorted(raw.glob("*.txt"))[0]
    lines = path.read_text().splitlines(keepends=True)
    fields = lines[6].split()
    fields[5] = "1e300"  # Local_Y of data line 7
    lines[6] = " ".join(fields) + "\n"
    path.write_text("".join(lines))
    res = _run(["etl", "--raw", str(raw), "--warehouse", str(tmp_path / "wh")],
               ops_env(prefect_server, tmp_path / "h"), timeout=600)
    err = res.stderr.replace("\n", " ")
    assert res.returncode == 1, res.stdout + res.stderr
    assert path.name in err and "line 7" in err and "Local_Y" in err, err
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "wh" / "splits").exists()


def test_an_fhwa_file_under_another_periods_name_is_named_and_no_server_is_started(tmp_path):
    """The US-101 07:50 file under the I-80 16:00 name is told before anything starts, naming the right name."""
    raw = tmp_path / "raw"
    raw.mkdir()
    write_txt(raw / download_name(4), sample_rows(1))
    res = _run(["etl", "--raw", str(raw), "--warehouse", str(tmp_path / "wh")], ops_env(None, tmp_path / "home"))
    assert res.returncode == 1
    err = res.stderr.replace("\n", "")
    assert (f"{download_name(4)}: line 1, columns Global_Time and Frame_ID: its rows' period starts at 2005-06-15 "
            "07:50:29 PDT") in err, err
    assert f"rename it to {download_name(1)}" in err
    assert res.stderr.count("error:") == 1 and "Traceback" not in res.stderr
    assert "Prefect server" not in res.stderr
    assert not (tmp_path / "wh" / ".prefect").exists(), "a Prefect server was launched"
