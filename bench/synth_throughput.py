"""Throughput of `ngsim synth`: rows per second and peak memory for writing the six NGSIM files.

    uv run python bench/synth_throughput.py                 # full NGSIM size: 15 minutes per file
    uv run python bench/synth_throughput.py --minutes 1 --format datagov-csv --workers 1

Prints one line per file and a total: rows, seconds (simulation + writing), rows/s, and the peak resident set
size of this process and of its worker processes (ru_maxrss; the workers' figure is the largest single worker),
and the load average, since on a shared machine the figure depends on what else runs.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipelines.synth.cli import FORMATS, run_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--format", default="fhwa-txt", choices=FORMATS)
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: one per site if cores allow)")
    ap.add_argument("--out", type=Path, default=None, help="keep the files here (default: a temporary folder)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        t0 = time.perf_counter()
        cpu0 = os.times()
        paths, summaries = run_dataset(out, seed=args.seed, minutes=args.minutes, fmt=args.format, workers=args.workers)
        wall = time.perf_counter() - t0
        cpu1 = os.times()
        size = sum(p.stat().st_size for p in paths)
    rows = sum(s.rows for s in summaries)
    for s in summaries:
        print(f"{s.site:7s} {s.file:40.40s} rows {s.rows:>9,} vehicles {s.vehicles:>6,} lanes {s.lanes:15s} "
              f"mean {s.mean_speed_mph:5.1f} mph")
    self_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    cpu = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system) + (cpu1.children_user - cpu0.children_user) + (
        cpu1.children_system - cpu0.children_system)
    print(f"total: {rows:,} rows in {wall:.1f} s wall ({cpu:.1f} s CPU) = {rows / wall:,.0f} rows/s; "
          f"{size / 1e6:,.0f} MB written ({args.format}, {args.minutes:g} min per file, {os.cpu_count()} cores)")
    print(f"peak RSS: main process {self_rss:,.0f} MiB, largest worker {child_rss:,.0f} MiB")
    load = os.getloadavg()
    print(f"load average (1/5/15 min) at the end: {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
          f"on {os.cpu_count()} cores (other work on the machine slows the figure down)")


if __name__ == "__main__":
    main()
