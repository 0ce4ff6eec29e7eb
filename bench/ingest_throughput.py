"""Throughput and peak memory of the simulator and of raw ingestion at full scale.

    .venv/bin/python bench/ingest_throughput.py                     # six 15-minute files, fhwa-txt
    .venv/bin/python bench/ingest_throughput.py --minutes 15 --keep /tmp/ngsim-raw --format datagov-csv

Each phase runs in its own child process, and its peak RSS is that child's ru_maxrss:
1. synth: `pipelines.synth.write_dataset` writes the six files (skipped when --keep DIR already holds them);
2. copy: the baseline, a plain DuckDB CSV -> Parquet copy of the same files (typed columns for the CSV layouts;
   one VARCHAR per line for the whitespace .txt, which DuckDB's CSV reader cannot split);
3. ingest: the ETL's ingest step (`pipelines.etl.ingest_step`) into a fresh DuckDB file. Since the step also
   writes the datasets-present row and the raw-data audit (pipelines.audit), its time includes them; figures
   from before that (the old `ingest_folder`) are parse + load only and not comparable.
Prints rows/s, seconds and peak RSS per phase, and ingest time over the baseline's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _child(args: list[str]) -> tuple[dict, float]:
    """Runs this script as a child for one phase; returns (its JSON result with its CPU seconds added, its peak
    RSS in MiB)."""
    proc = subprocess.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, cwd=REPO)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"phase {args[1]} failed with exit code {proc.returncode}")
    result = json.loads(out.decode().strip().splitlines()[-1])
    result["cpu_s"] = usage.ru_utime + usage.ru_stime  # wall time on a shared machine says little alone
    return result, usage.ru_maxrss / 1024  # ru_maxrss is KiB on Linux


def _phase_synth(out: Path, minutes: float, fmt: str) -> dict:
    from pipelines.synth import write_dataset

    t0 = time.perf_counter()
    paths = write_dataset(out, seed=0, minutes=minutes, fmt=fmt)
    seconds = time.perf_counter() - t0
    rows = sum(p.read_bytes().count(b"\n") - (0 if fmt == "fhwa-txt" else 1) for p in paths)
    return {"rows": rows, "seconds": seconds, "bytes": sum(p.stat().st_size for p in paths)}


def _phase_copy(raw: Path, fmt: str, work: Path) -> dict:
    import duckdb

    from schemas.raw import DATAGOV_HEADER, FHWA_HEADER, SOURCE_COLUMNS

    files = sorted(str(p) for p in raw.iterdir())
    t0 = time.perf_counter()
    with duckdb.connect() as con:
        if fmt == "fhwa-txt":
            src = "read_csv($files, columns = {'line': 'VARCHAR'}, delim = '\\0', header = false, quote = '', escape = '')"
            params = {"files": files}
        else:
            header = FHWA_HEADER if fmt == "fhwa-csv" else DATAGOV_HEADER
            cols = {h: SOURCE_COLUMNS.get(h.lower(), "VARCHAR") for h in header}
            src = "read_csv($files, header = true, columns = $cols, thousands = ',', quote = '\"')"
            params = {"files": files, "cols": cols}
        target = work / "copy.parquet"
        con.execute(f"copy (select * from {src}) to '{target}' (format parquet)", params)
        rows = con.sql(f"select count(*) from '{target}'").fetchall()[0][0]
    return {"rows": rows, "seconds": time.perf_counter() - t0}


def _phase_ingest(raw: Path, work: Path) -> dict:
    from pipelines.config import EtlConfig
    from pipelines.etl import ingest_step
    from pipelines.rawfolder import list_raw_files

    db = work / "bench.duckdb"
    t0 = time.perf_counter()
    step = ingest_step(list_raw_files(raw), db, EtlConfig(), key="bench")
    reports = [r for r in step.reports if r.stage.startswith("ingest:")]
    seconds = time.perf_counter() - t0
    return {"rows": sum(r.rows_out for r in reports), "seconds": seconds,
            "parse_s": {r.stage.removeprefix("ingest:"): round(r.duration_s, 2) for r in reports}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0, help="minutes of traffic per file (NGSIM: 15)")
    ap.add_argument("--format", default="fhwa-txt", choices=["fhwa-txt", "fhwa-csv", "datagov-csv"])
    ap.add_argument("--keep", type=Path, help="folder for the raw files, kept (and reused when it has files)")
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    ap.add_argument("--raw", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))

    if a.phase == "synth":
        print(json.dumps(_phase_synth(a.raw, a.minutes, a.format)))
        return
    if a.phase == "copy":
        print(json.dumps(_phase_copy(a.raw, a.format, a.work)))
        return
    if a.phase == "ingest":
        print(json.dumps(_phase_ingest(a.raw, a.work)))
        return

    tmp = Path(tempfile.mkdtemp(prefix="ingest-bench-"))
    raw = a.keep or tmp / "raw"
    try:
        common = ["--minutes", str(a.minutes), "--format", a.format, "--raw", str(raw), "--work", str(tmp)]
        if raw.is_dir() and any(raw.iterdir()):
            print(f"synth:  reusing the files in {raw}")
        else:
            raw.mkdir(parents=True, exist_ok=True)
            res, rss = _child(["--phase", "synth", *common])
            print(f"synth:  {res['rows']:,} rows ({res['bytes'] / 2**20:,.0f} MiB) in {res['seconds']:.1f} s = "
                  f"{res['rows'] / res['seconds']:,.0f} rows/s, {res['cpu_s']:.0f} CPU s, peak RSS {rss:,.0f} MiB")
        copy, copy_rss = _child(["--phase", "copy", *common])
        print(f"copy:   {copy['rows']:,} rows in {copy['seconds']:.1f} s = {copy['rows'] / copy['seconds']:,.0f} rows/s, "
              f"{copy['cpu_s']:.0f} CPU s, peak RSS {copy_rss:,.0f} MiB (DuckDB CSV -> Parquet baseline)")
        ing, ing_rss = _child(["--phase", "ingest", *common])
        print(f"ingest: {ing['rows']:,} rows in {ing['seconds']:.1f} s = {ing['rows'] / ing['seconds']:,.0f} rows/s, "
              f"{ing['cpu_s']:.0f} CPU s, peak RSS {ing_rss:,.0f} MiB; {ing['seconds'] / copy['seconds']:.1f}x the baseline's "
              f"wall time, {ing['cpu_s'] / copy['cpu_s']:.1f}x its CPU time")
        print(f"        load average now {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        print(f"        parse seconds per file: {ing['parse_s']}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
