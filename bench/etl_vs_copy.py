"""The whole ngsim ETL (raw files -> validated Parquet splits -> TrainSet/ValSet/TestSet.mat) against a plain
DuckDB typed CSV -> Parquet copy of the same raw files, measured in the same run.

    .venv/bin/python bench/etl_vs_copy.py [--minutes 15] [--seed 0] [--format fhwa-txt] [--raw DIR]

Six simulator files of ``--minutes`` each (NGSIM files are 15 min) are generated once into ``--raw`` (not
timed). Each measured step runs in its own child process so that its peak RSS is its own; the copy runs before
and after the ETL and their mean is the baseline. Last, the ETL runs again on the same files and warehouse with
nothing changed (its time, the steps skipped, and whether ngsim.duckdb was rewritten are printed).
Goal (issue 11): ETL + export <= 2x the copy, peak RSS <= 6 GB.
``--prefect``: also the path a user runs, ``ngsim etl`` from the command line (the ngsim-etl Prefect flow) into a
fresh warehouse, against a warm Prefect server: one is started first (untimed, its own PREFECT_HOME, on 127.0.0.1)
and named by PREFECT_API_URL. Printed beside the ETL child's wall (both include the interpreter and the imports),
with the ``ngsim etl`` process's peak RSS (``os.wait4``) and the load average before and after this part; off by
default, so the headline ratio stays the plain run_etl's, comparable with every figure below.
The 1-minute load average is printed before and after the headline runs (the machine is shared); with
``--prefect`` the "after" is read before the Prefect part starts.

Bytecode: the children run as Python runs on a user's machine by default, writing and reusing compiled bytecode:
PYTHONDONTWRITEBYTECODE is removed from their environment and PYTHONPYCACHEPREFIX points at one folder owned by
this bench (``--pycache``, default ``<tmp>/ngsim-bench-pycache``; nothing is written into .venv or the checkout).
One untimed warm-up child first imports what the timed ones import (pipelines.etl, pipelines.export_mat, duckdb,
and pandera's Polars backend, which the first validation registers and which imports hypothesis), so no timed
child compiles source. (Our shells set PYTHONDONTWRITEBYTECODE=1 and the locked .venv holds no bytecode; every
figure below from before 2026-12-17 04:00 was taken that way, compiling every import from source.)

Last measured (2 cores, `flock /work/coord/timing.lock .venv/bin/python bench/etl_vs_copy.py --minutes 15`,
10,037,098 rows, 1,576 MB):
- 2026-12-16 18:24, before this session's changes, load 0.22 before / 2.02 after: ETL 59.5 s + export 7.6 s
  vs copy 20.5 s (19.5 / 21.6 s): ratio 3.27, peak RSS 3.07 GB.
- 2026-12-16 19:11-19:17, after (parallel parse, each raw file hashed once, export deflated on 2 threads), at
  load 11.1 before / 6.3 after (other members' jobs at nice 19): ETL 163.2 s + export 13.2 s vs copy 77.3 s
  (78.2 / 76.4 s): ratio 2.28, peak RSS 2.83 GB. Load inflates the copy (DuckDB on both cores) more than the
  ETL, so this ratio is not comparable with the quiet 3.27; the previous session's 2.57 was at load 12-14.
- 2026-12-16 19:32-19:35, same code, load 1.31 before / 2.10 after: ETL 72.2 s + export 8.3 s vs copy 25.0 s
  (23.8 / 26.2 s): ratio 3.22, peak RSS 2.96 GB. The goal (<= 2) is not met; the changes did not move the ratio
  beyond the run-to-run noise (the copy itself was 22 % slower than at 18:24).
- 2026-12-16 22:36-22:42, quiet window, both codes one after the other on the same raw files:
  * main d7edfab (publish by line-number gather, one audit query with integer sorts, grid argsort and blocked
    transpose, raw key check in the parse, uncompressed work files, hashing on threads), load 0.00 before / 1.86
    after: ETL 52.8 s + export 7.4 s vs copy 24.8 s (24.8 / 24.8 s): ratio 2.43, peak RSS 3.04 GB. Re-run with
    nothing changed: 2.8 s, 7 of 7 steps skipped, ngsim.duckdb not rewritten.
  * session start db3eb74, load 1.40 / 2.51: ETL 65.0 s + export 8.2 s vs copy 21.2 s (20.4 / 22.1 s): ratio
    3.45, peak RSS 3.17 GB.
  ETL + export 73.1 -> 60.2 s (-18 %); the goal (<= 2) is still not met.
- 2026-12-17 05:46-06:02, bytecode reused, `--raw warehouse/bench/raw-fhwa-txt-15min-seed0`, NOT quiet (other
  members' nice-19 jobs; the two runs are not comparable with each other):
  * bd38a97, load 0.73 before / 7.11 after: ETL 44.1 s + export 8.8 s vs copy 22.2 s (23.3 / 21.2 s): ratio
    2.38, peak RSS 3.23 GB; re-run 2.5 s.
  * 3add6b0 with 368e2e3's ingest (parsed frames loaded from memory, constant columns as SQL parameters), load
    11.60 / 12.62: ETL 43.6 s + export 6.1 s vs copy 23.0 s (24.1 / 21.9 s): ratio 2.16, peak RSS 3.12 GB;
    re-run 2.2 s.
  The ingest step alone, alternating in one window (three pairs, load 9.1-11.0, /tmp/etl13/ingab.py): bd38a97
  19.58 / 17.68 / 18.31 s, 368e2e3 16.64 / 16.36 / 15.87 s.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

COPY_SCRIPT = r"""
import json, sys, time, duckdb
from pathlib import Path
sys.path.insert(0, {repo!r})
from schemas.raw import FHWA_HEADER, SOURCE_COLUMNS
files, out, fmt = {files!r}, {out!r}, {fmt!r}
names = [c for c in SOURCE_COLUMNS if c.lower() in {{h.lower() for h in FHWA_HEADER}}]
types = [SOURCE_COLUMNS[c] for c in names]
t0 = time.perf_counter()
con = duckdb.connect()
con.execute("set enable_progress_bar = false")
if fmt == "fhwa-txt":
    # whitespace-padded columns: one VARCHAR per line, split on runs of blanks, cast to the typed columns
    typed = ", ".join(f"cast(f[{{i + 1}}] as {{t}}) as {{n}}" for i, (n, t) in enumerate(zip(names, types)))
    select = (f"select {{typed}} from (select string_split_regex(trim(line), '\\s+') as f from read_csv($files, "
              "columns = {{'line': 'VARCHAR'}}, delim = '\\x1f', header = false, quote = '', escape = ''))")
else:
    cols = dict(zip([h for h in FHWA_HEADER], types))
    select = "select * from read_csv($files, header = true, columns = $cols, delim = ',')"
con.execute(f"copy ({{select}}) to '{{out}}' (format parquet, compression zstd)",
            {{"files": files, **({{"cols": cols}} if fmt != "fhwa-txt" else {{}})}})
rows = con.execute(f"select count(*) from read_parquet('{{out}}')").fetchall()[0][0]
import resource
print(json.dumps({{"seconds": time.perf_counter() - t0, "rows": rows,
                  "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""

ETL_SCRIPT = r"""
import json, sys, time
from pathlib import Path
sys.path.insert(0, {repo!r})
from pipelines.etl import run_etl
from pipelines.export_mat import export_mat_command
t0 = time.perf_counter()
reports = run_etl(Path({raw!r}), Path({wh!r}))
t1 = time.perf_counter()
export_mat_command(Path({wh!r}), Path({wh!r}) / "mat")
t2 = time.perf_counter()
import resource
print(json.dumps({{"etl_s": t1 - t0, "export_s": t2 - t1, "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "reports": [(r.stage, r.rows_out, round(r.duration_s, 2)) for r in reports]}}))
"""

RERUN_SCRIPT = r"""
import json, sys, time
from pathlib import Path
sys.path.insert(0, {repo!r})
from pipelines.etl import run_sequence
from pipelines.config import EtlConfig
db = Path({wh!r}) / "ngsim.duckdb"
before = db.stat().st_mtime_ns, db.stat().st_ino
t0 = time.perf_counter()
result = run_sequence(Path({raw!r}), Path({wh!r}), EtlConfig())
t1 = time.perf_counter()
import resource
print(json.dumps({{"seconds": t1 - t0, "skipped": result.skipped, "steps": [s.name for s in result.steps],
                  "db_rewritten": (db.stat().st_mtime_ns, db.stat().st_ino) != before,
                  "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


WARMUP_SCRIPT = r"""
import json, sys
sys.path.insert(0, {repo!r})
import duckdb, polars
import pipelines.etl, pipelines.export_mat, schemas.raw
from pandera.backends.polars.register import register_polars_backends
register_polars_backends()  # what the first Pandera validation of a Polars frame does (imports hypothesis)
print(json.dumps({{"rss_kb": 0}}))
"""

PREFECT_WARMUP = r"""
import json, sys
sys.path.insert(0, {repo!r})
import pipelines.cli, pipelines.orchestration.etl_flow, pipelines.orchestration.server
print(json.dumps({{"rss_kb": 0}}))
"""

CHILD_ENV: dict[str, str] = {}
"""The children's environment: this one with bytecode written and reused under the bench's own folder (main)."""


def child(code: str, env: dict[str, str] | None = None) -> tuple[dict, float, float]:
    """Runs ``code`` in a fresh interpreter (environment ``env``, default :data:`CHILD_ENV`); returns its last JSON
    line, wall seconds and its own peak RSS (GB, ``ru_maxrss`` of the child itself, which reports it)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env or CHILD_ENV or None)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"child failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return out, wall, out["rss_kb"] / 1024**2


def prefect_etl(raw: Path, work: Path) -> tuple[float, float]:
    """Wall seconds and peak RSS (GB, ``ru_maxrss`` from ``os.wait4`` on it) of ``ngsim etl --raw raw --warehouse
    work/wh-flow`` against a Prefect server started here first (untimed) and stopped after."""
    home = work / "prefect-home"
    env = {k: v for k, v in CHILD_ENV.items() if k not in ("PREFECT_API_URL", "PREFECT_PROFILE")}
    env["PREFECT_HOME"] = str(home)
    child(PREFECT_WARMUP.format(repo=str(REPO)), env)  # untimed: compiles the flow's imports (Prefect) into --pycache
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    url = f"http://127.0.0.1:{port}/api"
    with open(work / "prefect-server.log", "w") as log:
        server = subprocess.Popen([str(REPO / ".venv" / "bin" / "prefect"), "server", "start", "--host", "127.0.0.1",
                                   "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            started = time.perf_counter()
            while True:
                try:
                    urllib.request.urlopen(url + "/health", timeout=2).close()
                    break
                except OSError:
                    if server.poll() is not None or time.perf_counter() - started > 600:
                        sys.exit(f"the Prefect server did not start; see {work / 'prefect-server.log'}")
                    time.sleep(0.5)
            with open(work / "ngsim-etl.out", "w") as out, open(work / "ngsim-etl.err", "w+") as err:
                t0 = time.perf_counter()
                proc = subprocess.Popen([str(REPO / ".venv" / "bin" / "ngsim"), "etl", "--raw", str(raw),
                                         "--warehouse", str(work / "wh-flow")],
                                        env={**env, "PREFECT_API_URL": url}, stdout=out, stderr=err)
                _, status, usage = os.wait4(proc.pid, 0)  # its own rusage, which subprocess.run does not return
                wall = time.perf_counter() - t0
                # os.wait4 reaped the child: record its status, or Popen.__del__ would take it as still running
                proc.returncode = os.waitstatus_to_exitcode(status)
                if proc.returncode != 0:
                    err.seek(0)
                    sys.exit(f"ngsim etl failed ({proc.returncode}):\n{err.read()[-4000:]}")
            return wall, usage.ru_maxrss / 1024**2
        finally:
            server.terminate()
            server.wait(60)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", default="fhwa-txt", choices=["fhwa-txt", "fhwa-csv"])
    ap.add_argument("--raw", type=Path, default=None, help="folder of the six raw files (generated if empty)")
    ap.add_argument("--keep", action="store_true", help="keep the warehouse written by the ETL")
    ap.add_argument("--prefect", action="store_true",
                    help="also time `ngsim etl` (the Prefect flow) against a warm server, after the rest")
    ap.add_argument("--pycache", type=Path, default=Path(tempfile.gettempdir()) / "ngsim-bench-pycache",
                    help="the children's bytecode folder (PYTHONPYCACHEPREFIX)")
    args = ap.parse_args()
    CHILD_ENV.update({k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"})
    CHILD_ENV["PYTHONPYCACHEPREFIX"] = str(args.pycache.resolve())

    raw = args.raw or REPO / "warehouse" / "bench" / f"raw-{args.format}-{args.minutes:g}min-seed{args.seed}"
    ext = ".txt" if args.format == "fhwa-txt" else ".csv"
    files = sorted(str(p) for p in raw.glob(f"*{ext}")) if raw.is_dir() else []
    if len(files) != 6:
        print(f"simulating six {args.minutes:g}-minute files into {raw} (not timed) ...", flush=True)
        sys.path.insert(0, str(REPO))
        from pipelines.synth import write_dataset

        write_dataset(raw, seed=args.seed, minutes=args.minutes, fmt=args.format)
        files = sorted(str(p) for p in raw.glob(f"*{ext}"))
    size_mb = sum(Path(f).stat().st_size for f in files) / 1e6

    work = Path(tempfile.mkdtemp(prefix="etl-bench-", dir=REPO / "warehouse" if (REPO / "warehouse").is_dir() else None))
    try:
        child(WARMUP_SCRIPT.format(repo=str(REPO)))  # untimed: compiles the children's imports into --pycache
        print(f"children: bytecode written and reused in {CHILD_ENV['PYTHONPYCACHEPREFIX']} (PYTHONDONTWRITEBYTECODE "
              "unset), after one untimed warm-up child")
        load_before = os.getloadavg()[0]
        # copy, ETL, copy again: the mean of the two copies brackets the ETL against other load on the machine
        copy1, copy1_wall, copy_rss = child(COPY_SCRIPT.format(repo=str(REPO), files=files,
                                                               out=str(work / "copy1.parquet"), fmt=args.format))
        etl, etl_wall, etl_rss = child(ETL_SCRIPT.format(repo=str(REPO), raw=str(raw), wh=str(work / "wh")))
        copy2, copy2_wall, _ = child(COPY_SCRIPT.format(repo=str(REPO), files=files,
                                                        out=str(work / "copy2.parquet"), fmt=args.format))
        # the same ETL again with nothing changed: every step skipped, the published files left as they are
        rerun, _, _ = child(RERUN_SCRIPT.format(repo=str(REPO), raw=str(raw), wh=str(work / "wh")))
        load_after = os.getloadavg()[0]  # before the Prefect part, whose server's services run in the background
        flow_wall, flow_rss, load_flow = None, None, None
        if args.prefect:
            flow_wall, flow_rss = prefect_etl(raw, work)
            load_flow = os.getloadavg()[0]
        copy_s = (copy1["seconds"] + copy2["seconds"]) / 2
        total = etl["etl_s"] + etl["export_s"]
        mats = {p.name: p.stat().st_size / 1e6 for p in (work / "wh" / "mat").glob("*.mat")}
        print(f"raw: 6 files, {size_mb:,.0f} MB, {copy1['rows']:,} rows ({args.format}, {args.minutes:g} min each)")
        print(f"plain DuckDB typed copy -> Parquet: {copy1['seconds']:.1f} s and {copy2['seconds']:.1f} s "
              f"(mean {copy_s:.1f} s), peak RSS {copy_rss:.2f} GB")
        print(f"ETL run_etl: {etl['etl_s']:.1f} s; export-mat: {etl['export_s']:.1f} s; total {total:.1f} s "
              f"(child wall {etl_wall:.1f} s incl. imports), peak RSS {etl_rss:.2f} GB")
        print("  stage reports (stage, rows out, s):")
        for stage, rows, secs in etl["reports"]:
            print(f"    {stage:40s} {rows:>12,} {secs:>8.2f}")
        step_sum = sum(secs for stage, _, secs in etl["reports"] if not stage.startswith("ingest:"))
        print(f"  sum of the non-ingest steps {step_sum:.1f} s (the ingest files' parse times overlap: "
              "one more file at a time than there are cores)")
        print(f"re-run with nothing changed: {rerun['seconds']:.1f} s, {len(rerun['skipped'])} of "
              f"{len(rerun['steps'])} steps skipped, ngsim.duckdb rewritten: {rerun['db_rewritten']}")
        print("  .mat sizes (MB): " + ", ".join(f"{k} {v:,.1f}" for k, v in sorted(mats.items())))
        if flow_wall is not None:
            etl_wall_no_export = etl_wall - etl["export_s"]
            print(f"ngsim etl (the Prefect flow, warm server, from the command line): {flow_wall:.1f} s wall, against "
                  f"the run_etl child's {etl_wall_no_export:.1f} s without the export "
                  f"(+{flow_wall - etl_wall_no_export:.1f} s), peak RSS {flow_rss:.2f} GB; load average "
                  f"(1 min) {load_after:.2f} before this part, {load_flow:.2f} after")
        ratio = total / copy_s
        print(f"RATIO (ETL + export) / copy = {ratio:.2f}  [goal <= 2]")
        print(f"checks: ratio<=2 {'OK' if ratio <= 2 else 'FAIL'}; peak RSS<=6GB {'OK' if etl_rss <= 6 else 'FAIL'}")
        print(f"load average (1 min): {load_before:.2f} before, {load_after:.2f} after, {os.cpu_count()} cores")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")


if __name__ == "__main__":
    main()
