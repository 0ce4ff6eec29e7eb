"""A re-run of the ETL whose only damage is one flipped byte of one published Parquet file: its wall time, the
steps skipped, whether ngsim.duckdb was rewritten (its inode or modification time changed) and whether the
warehouse verifies against its manifest afterwards. Issue 11: such a re-run must not copy and publish the whole
DuckDB file again.

    .venv/bin/python bench/etl_damaged_rerun.py [--raw DIR] [--code DIR] [--runs 2] [--warehouse DIR]

``--raw``: the six raw files (default: bench/etl_vs_copy.py's full-scale folder
``warehouse/bench/raw-fhwa-txt-15min-seed0``, simulated first if it is not there, not timed). ``--code``: the
folder whose ``pipelines/``, ``schemas/`` and ``sql/`` run (default: this checkout; a ``git archive`` of another
commit gives a before/after in one slot). The warehouse is built once, not timed, in a temporary folder (or in
``--warehouse``, kept, and used as it is when it holds ngsim.duckdb already: build it beforehand); each run
flips a byte of ``train/tracks.parquet`` and runs the ETL again in a fresh interpreter. The 1-minute load
average is printed beside each run (the machine is shared).

Bytecode: the children run as Python runs on a user's machine by default, writing and reusing compiled bytecode:
PYTHONDONTWRITEBYTECODE is removed from their environment and PYTHONPYCACHEPREFIX points at one folder of this
bench (``--pycache``; nothing is written into .venv or the checkout), and one untimed warm-up child first imports
what a re-run imports (pipelines.etl, duckdb, polars, the Pandera Polars backend that the first validation
registers). Before 2026-12-17 04:00 every child compiled from source what it imported (our shells set
PYTHONDONTWRITEBYTECODE=1 and the locked .venv holds no bytecode), inside the timed re-run for the Pandera backend.

Last measured (2 cores, ``flock /work/coord/timing.lock``, 10,037,098 rows, 1,576 MB), the machine loaded by
other members' nice-19 jobs, children compiling from source (before the bytecode change):
- 2026-12-17 03:40, load 10.5-11.2: 57c747a 11.6 s and 9.9 s (every split file written again); ef3dbd0 4.7 s and
  4.9 s (train/tracks.parquet alone); ngsim.duckdb not rewritten, verified after, both.
- 2026-12-17 03:55, with bytecode as above, load 7.2-8.5: 57c747a 9.1 s and 9.3 s (every split file); ef3dbd0
  4.2 s and 4.3 s (train/tracks.parquet alone); ngsim.duckdb not rewritten, verified after, both.
- 2026-12-17 04:05, with bytecode, load 1.5-3.2: 57c747a 9.3 s and 8.4 s (every split file); ef3dbd0 4.1 s and
  3.7 s (train/tracks.parquet alone); ngsim.duckdb not rewritten, verified after, both.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipelines.synth import write_dataset  # noqa: E402 - after the checkout is on the path

BUILD = r"""
import sys
sys.path.insert(0, {code!r})
from pathlib import Path
from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
run_sequence(Path({raw!r}), Path({wh!r}), EtlConfig(), code_root=Path({code!r}))
"""

WARMUP = r"""
import sys
sys.path.insert(0, {code!r})
import duckdb, polars
import pipelines.etl, pipelines.integrity
from pandera.backends.polars.register import register_polars_backends
register_polars_backends()  # what the first Pandera validation of a Polars frame does (imports hypothesis)
"""

RERUN = r"""
import json, os, sys, time
sys.path.insert(0, {code!r})
from pathlib import Path
from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
from pipelines.integrity import verify_warehouse
from schemas.warehouse import Warehouse
wh = Warehouse(Path({wh!r}))
victim = wh.current_splits() / "train" / "tracks.parquet"
data = bytearray(victim.read_bytes())
data[len(data) // 2] ^= 0xFF
victim.write_bytes(bytes(data))
before = wh.db_path.stat()
load = os.getloadavg()[0]
t0 = time.perf_counter()
result = run_sequence(Path({raw!r}), wh.root, EtlConfig(), code_root=Path({code!r}))
seconds = time.perf_counter() - t0
after = wh.db_path.stat()
notes = [n for r in result.reports if r.stage == "publish splits" for n in r.notes]
rewritten = [n.split(": ", 1)[1] for n in notes if n.startswith("written again: ")] or ["every file"]
print(json.dumps({{"seconds": seconds, "skipped": len(result.skipped), "steps": len(result.steps), "files": rewritten,
                  "rewritten": (before.st_ino, before.st_mtime_ns) != (after.st_ino, after.st_mtime_ns),
                  "verified": verify_warehouse(wh.root).ok, "load_before": load, "load_after": os.getloadavg()[0]}}))
"""


CHILD_ENV: dict[str, str] = {}
"""The children's environment: this one with bytecode written and reused under the bench's own folder (main)."""


def child(code: str, report: bool) -> dict:
    """Runs ``code`` in a fresh interpreter; its last stdout line (JSON) when ``report``."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=CHILD_ENV)
    if proc.returncode != 0:
        sys.exit(f"child failed ({proc.returncode}):\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    if not report:
        return {}
    lines = proc.stdout.strip().splitlines()
    try:
        return json.loads(lines[-1])
    except (IndexError, ValueError):
        sys.exit(f"child printed no JSON report:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--raw", type=Path, default=REPO / "warehouse" / "bench" / "raw-fhwa-txt-15min-seed0")
    ap.add_argument("--code", type=Path, default=REPO)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--warehouse", type=Path, default=None, help="build into (or reuse) this warehouse, kept")
    ap.add_argument("--pycache", type=Path, default=Path(tempfile.gettempdir()) / "ngsim-bench-pycache",
                    help="the children's bytecode folder (PYTHONPYCACHEPREFIX)")
    args = ap.parse_args()
    CHILD_ENV.update({k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"})
    CHILD_ENV["PYTHONPYCACHEPREFIX"] = str(args.pycache.resolve())
    code, raw = str(args.code.resolve()), args.raw.resolve()
    if len(list(raw.glob("*.txt"))) != 6:
        print(f"simulating six 15-minute files into {raw} (not timed) ...", flush=True)
        write_dataset(raw, seed=0, minutes=15.0)
    work = Path(tempfile.mkdtemp(prefix="etl-damaged-", dir=REPO / "warehouse" if (REPO / "warehouse").is_dir() else None))
    try:
        wh = str(args.warehouse.resolve() if args.warehouse else work / "wh")
        if not (Path(wh) / "ngsim.duckdb").exists():
            child(BUILD.format(code=code, raw=str(raw), wh=wh), report=False)
        child(WARMUP.format(code=code), report=False)  # untimed: compiles the re-run's imports into --pycache
        print(f"code {code}, raw {raw} ({sum(p.stat().st_size for p in raw.glob('*.txt')) / 1e6:,.0f} MB)")
        print(f"children: bytecode written and reused in {CHILD_ENV['PYTHONPYCACHEPREFIX']} (PYTHONDONTWRITEBYTECODE "
              "unset), after one untimed warm-up child")
        for run in range(1, args.runs + 1):
            out = child(RERUN.format(code=code, raw=str(raw), wh=wh), report=True)
            print(f"run {run}: re-run with one split file damaged {out['seconds']:.1f} s, {out['skipped']} of "
                  f"{out['steps']} steps skipped, split files written again: {', '.join(out['files'])}, "
                  f"ngsim.duckdb rewritten: {out['rewritten']}, verified after: "
                  f"{out['verified']}; load average {out['load_before']:.2f} before, {out['load_after']:.2f} after, "
                  f"{os.cpu_count()} cores")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
