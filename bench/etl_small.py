"""`ngsim etl` on six small files (about 64,000 rows in all), wall clock from the command line, the start of
its own local Prefect server included: the bound is 30 s on a quiet 2-core machine.

    .venv/bin/python bench/etl_small.py [--rows 64000] [--minutes 0.25] [--seed 3] [--runs 2]

The six simulator files (``--minutes`` each, every n-th vehicle kept, n chosen for about ``--rows`` data lines
in all, as the ops tests' fixture) are written once (not timed). Each run is ``ngsim etl`` into a fresh warehouse, in a fresh PREFECT_HOME with no
PREFECT_API_URL, so it starts (and stops) its own server. ngsim's cache folder (NGSIM_CACHE_DIR) is a fresh
folder of the bench: run 1 is a machine's first run (its server migrates a fresh database and saves it as the template,
pipelines/orchestration/launch.py), later runs are a fresh warehouse on a machine that ran ngsim before (their
database starts from the template). Printed: rows, wall seconds per run, the server's own start time as ngsim
reports it, whether a template was there, and the 1-minute load average before and after (the machine is shared).

Bytecode: ``ngsim etl`` (and the server it starts) run as Python runs on a user's machine by default, writing and
reusing compiled bytecode: PYTHONDONTWRITEBYTECODE is removed from their environment and PYTHONPYCACHEPREFIX
points at a folder of the bench (nothing is written into .venv or the checkout). That folder is empty for run 1,
a machine's first run, which compiles every module it imports; later runs reuse it. (Our shells set
PYTHONDONTWRITEBYTECODE=1 and the locked .venv holds no bytecode, so before 2026-12-17 04:00 every run compiled
everything it imported from source, the Prefect server included.)

Last measured (2 cores, `flock /work/coord/timing.lock .venv/bin/python bench/etl_small.py --runs 2`, 62,391
data lines):
- 2026-12-16 18:10-18:15, before this session's changes (process-pool parse tasks, server started after the
  imports), load 1.18: 40.3 s and 33.8 s wall, of which the server start 23 s and 18 s.
- 2026-12-16 19:09-19:11, after (parse tasks on threads, server launched before the imports), at load 5.7
  before / 11.0 after (other members' jobs), 66,973 lines (simulator 2.1): 58.8 s and 58.3 s, of which the server
  start 43 s and 42 s. Not a quiet-machine figure.
- 2026-12-16 19:25-19:26, same code, load 1.67 before / 1.33 after, 66,973 lines: 29.8 s and 30.5 s wall, of
  which the server start (counted from its launch, now before the imports) 21 s and 22 s. An untimed run at load 2.2-2.5 (thread runner only, 18:40)
  took 30.3 s, server start 18 s; the parse tasks then ended 1.4 s after the flow began (24 s with the process
  pool at load 5).
- 2026-12-16 22:38-22:40, after tidy11's server changes (one-run server settings, database template) and
  etl11's stage speed-ups, load 1.86 before / 1.39 after (etl11's full-scale bench was preparing beside it),
  62,456 lines (simulator 2.2): run 1 (no template: migrates, saves it) 23.2 s wall, server start 17 s; run 2
  (fresh warehouse, database from the template) 13.1 s, server start 7 s. Same slot, one fixed 59,458-line raw
  folder (/tmp/tidy11/ab.py): the session-start code db3eb74 28.9 s (server 21 s) vs this code with the
  template 15.1 s (server 8 s).
- 2026-12-17 03:44, the checkout at 17dfa33 (plus others' uncommitted work), compiling from source, load 11.2 ->
  11.35, 59,736 lines: run 1 25.4 s (server start 16 s), run 2 17.2 s (server 8 s). 03:56, the checkout at
  1b878d0, with bytecode as above, load 8.3 -> 7.5, 62,531 lines (simulator 2.4): run 1 19.9 s (server 12 s),
  run 2 12.7 s (server 5 s). Both under other members' load; not an A/B of the bytecode alone.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from pipelines.synth import write_dataset

REPO = Path(__file__).resolve().parents[1]
NGSIM = REPO / ".venv" / "bin" / "ngsim"


def small_raw(out: Path, minutes: float, rows: int, seed: int) -> tuple[int, int]:
    """The six files with every n-th vehicle, n chosen for about ``rows`` lines; returns (lines, n)."""
    full = out.with_name(out.name + "-full")
    write_dataset(full, seed=seed, minutes=minutes)
    files = {src.name: src.read_text().splitlines(keepends=True) for src in sorted(full.glob("*.txt"))}
    stride = max(1, round(sum(len(lines) for lines in files.values()) / rows))
    out.mkdir(parents=True)
    written = 0
    for name, lines in files.items():
        kept = [line for line in lines if int(line.split(None, 1)[0]) % stride == 0]
        (out / name).write_text("".join(kept))
        written += len(kept)
    shutil.rmtree(full)
    return written, stride


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=0.25)
    ap.add_argument("--rows", type=int, default=64_000)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--runs", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="etl-small-") as tmp:
        raw = Path(tmp) / "raw"
        rows, stride = small_raw(raw, args.minutes, args.rows, args.seed)
        print(f"raw: 6 files, {rows:,} data lines ({args.minutes} min each, every {stride}th vehicle)")
        pycache = Path(tmp) / "pycache"  # empty for run 1: a machine's first run compiles what it imports
        print(f"bytecode: written and reused in {pycache} (PYTHONDONTWRITEBYTECODE unset), empty for run 1")
        for run in range(1, args.runs + 1):
            wh, home = Path(tmp) / f"wh{run}", Path(tmp) / f"prefect-home{run}"
            env = {k: v for k, v in os.environ.items()
                   if k not in ("PREFECT_API_URL", "PREFECT_PROFILE", "PYTHONDONTWRITEBYTECODE")}
            env["PYTHONPYCACHEPREFIX"] = str(pycache)
            env["PREFECT_HOME"] = str(home)
            env["NGSIM_CACHE_DIR"] = str(Path(tmp) / "cache")
            template = any((Path(tmp) / "cache").rglob("prefect-*.db"))
            load_before = os.getloadavg()[0]
            t0 = time.perf_counter()
            res = subprocess.run([str(NGSIM), "etl", "--raw", str(raw), "--warehouse", str(wh)], env=env,
                                 capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if res.returncode != 0:
                raise SystemExit(f"ngsim etl failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}")
            ready = re.search(r"local Prefect server ready after (\d+) s", res.stderr)
            print(f"run {run}: ngsim etl {wall:.1f} s wall (server start {ready.group(1) if ready else '?'} s, "
                  f"{'database from the template' if template else 'fresh database migrated'}), "
                  f"load average {load_before:.2f} before, {os.getloadavg()[0]:.2f} after, {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
