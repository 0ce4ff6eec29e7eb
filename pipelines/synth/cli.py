"""`ngsim synth`: simulate the six periods, write them, show a progress bar and a summary table.

    ngsim synth --out warehouse/raw --minutes 1                 # a one-minute smoke set (seconds)
    ngsim synth --out warehouse/raw                             # full NGSIM size: 15 min per file
    ngsim synth --out raw --format datagov-csv --seed 7 --noise-ft 0
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import polars as pl

import pipelines.synth.writers as writers
from pipelines.synth.api import period_seed
from pipelines.synth.frame import DEFAULT_NOISE_FT, MeasurementErrors, build_frame
from pipelines.synth.sim import SIM_VERSION, Simulation
from pipelines.synth.sites import SITES, get_period
from pipelines.synth.writers import FORMATS

PARALLEL_FROM_MINUTES = 3.0
"""From this many minutes per file on, the two sites are simulated in two worker processes (if cores allow)."""


@dataclass
class PeriodSummary:
    """What one simulated period produced."""

    site: str
    period: int
    file: str
    rows: int
    vehicles: int
    lanes: str
    mean_speed_mph: float
    seconds: float


def _jobs() -> list[tuple[str, int]]:
    return [(site, p.index) for site, s in SITES.items() for p in s.periods]


def _part_name(site: str, period: int) -> str:
    return f".{SITES[site].periods[period].file_name}.datagov-part"


def _write_group(args: tuple[list[tuple[str, int]], float, int, float, str, Path, object]) -> list[PeriodSummary]:
    """Simulate a group of periods in one vectorised run and write each file as soon as its frame is built
    (a worker process's share of the six; only the summaries travel back)."""
    group, minutes, seed, noise_ft, fmt, out, report = args
    t0 = time.perf_counter()
    specs = [(*get_period(s, p), period_seed(seed, s, p)) for s, p in group]
    traces = Simulation(specs, minutes).run(report)
    secs = time.perf_counter() - t0
    summaries = []
    for i, ((site, period), (s, p, pseed)) in enumerate(zip(group, specs)):
        t1 = time.perf_counter()
        df = build_frame(traces[i], s, p, noise_ft, pseed)
        traces[i] = None  # free the trace
        if fmt == "fhwa-txt":
            name = writers.write_fhwa_txt(df, out / p.file_name).name
        elif fmt == "fhwa-csv":
            name = writers.write_fhwa_csv(df, out / Path(p.file_name).with_suffix(".csv")).name
        else:
            writers.write_datagov_part(df, site, out / _part_name(site, period), writers.Disorder(seed),
                                       _jobs().index((site, period)))
            name = f"{writers.DATAGOV_FILE} [{site} {p.label}]"
        summaries.append(_summary(site, period, name, df, secs + time.perf_counter() - t1))
        del df
    return summaries


def _summary(site: str, period: int, file: str, df: pl.DataFrame, seconds: float) -> PeriodSummary:
    lanes = sorted(df["lane_id"].unique().to_list()) if df.height else []
    mph = float(df["v_vel"].mean() * 3600 / 5280) if df.height else 0.0
    return PeriodSummary(site, period, file, df.height, df["vehicle_id"].n_unique() if df.height else 0,
                         ",".join(map(str, lanes)), round(mph, 1), round(seconds, 1))


def write_dataset(out: Path, seed: int = 0, minutes: float = 15.0, fmt: str = "fhwa-txt",
                  noise_ft: float = DEFAULT_NOISE_FT, progress: bool = False) -> list[Path]:
    """Simulate the six periods (derived seeds, see period_seed) and write them under `out` in layout `fmt`:
    'fhwa-txt' (six .txt, the real download names), 'fhwa-csv' (six .csv with the 18-name header) or
    'datagov-csv' (one data.transportation.gov combined CSV, with the real export's disorder and duplicates),
    plus the hidden provenance sidecar (SIDECAR). Returns the data files written."""
    return run_dataset(Path(out), seed=seed, minutes=minutes, fmt=fmt, noise_ft=noise_ft, progress=progress)[0]


def run_dataset(out: Path, seed: int = 0, minutes: float = 15.0, fmt: str = "fhwa-txt", noise_ft: float = DEFAULT_NOISE_FT,
                progress: bool = False, workers: int | None = None) -> tuple[list[Path], list[PeriodSummary]]:
    """Simulate the six periods and write them in layout `fmt`. With several cores the two sites run in two
    worker processes that write their own files (the output is the same either way). Returns the paths written
    and a summary per period; a period's seconds are those of the run it was part of plus its writing."""

    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if minutes <= 0:
        raise ValueError(f"minutes must be positive, got {minutes}")
    if noise_ft < 0:
        raise ValueError(f"noise_ft must be >= 0, got {noise_ft}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs()
    if workers is None:
        # Worker processes pay off for the larger sets only (each one starts a fresh interpreter).
        workers = min(os.cpu_count() or 1, len(SITES)) if minutes >= PARALLEL_FROM_MINUTES else 1
    # One group per worker: the periods of a site share a vectorised run (see pipelines.synth.sim).
    groups = [[j for j in jobs if j[0] == site] for site in SITES] if workers > 1 else [jobs]
    bar = None
    tasks: dict[int, object] = {}
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        bar = Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                       TimeElapsedColumn())
        bar.start()
        for k, g in enumerate(groups):
            tasks[k] = bar.add_task("simulating " + ", ".join(f"{s} {SITES[s].periods[p].label}" for s, p in g),
                                    total=1.0)

    def on_progress(k: int, f: float) -> None:
        if bar is not None:
            bar.update(tasks[k], completed=f)

    results: dict[int, list[PeriodSummary]] = {}
    try:
        if len(groups) == 1:
            report = (lambda f: on_progress(0, 0.95 * f)) if bar is not None else None
            results[0] = _write_group((groups[0], minutes, seed, noise_ft, fmt, out, report))
            on_progress(0, 1.0)
        else:
            try:
                _run_pool(groups, minutes, seed, noise_ft, fmt, out, bar is not None, on_progress, results)
            except (BrokenProcessPool, EOFError, OSError, RuntimeError) as e:
                # e.g. a caller's __main__ that a spawned interpreter cannot import: do the work here instead
                warnings.warn(f"ngsim synth: worker processes failed ({e!r}); simulating in this process")
                for k, g in enumerate(groups):
                    if k not in results:
                        results[k] = _write_group((g, minutes, seed, noise_ft, fmt, out, None))
                        on_progress(k, 1.0)
    finally:
        if bar is not None:
            bar.stop()

    by_job = {(s.site, s.period): s for k in results for s in results[k]}
    summaries = [by_job[j] for j in jobs]
    if fmt == "datagov-csv":
        paths = [out / writers.DATAGOV_FILE]
        writers.join_datagov_parts([out / _part_name(*j) for j in jobs], paths[0])
    else:
        suffix = ".txt" if fmt == "fhwa-txt" else ".csv"
        paths = [out / Path(SITES[s].periods[p].file_name).with_suffix(suffix) for s, p in jobs]
    write_sidecar(out, paths, seed=seed, minutes=minutes, fmt=fmt, noise_ft=noise_ft)
    return paths, summaries


SIDECAR = ".ngsim-synth.json"
"""The hidden provenance file `ngsim synth` writes beside its data files (hidden files are not raw data)."""


def sidecar_record(paths: list[Path], seed: int, minutes: float, fmt: str, noise_ft: float) -> dict:
    """What the sidecar holds: generator, simulator version, seed, minutes, format, the measurement-error and (for
    the combined CSV) disorder settings, and the sha256 of each data file."""
    record = {"generator": "ngsim synth", "version": SIM_VERSION, "seed": int(seed), "minutes": float(minutes),
              "format": fmt, "noise": MeasurementErrors(noise_ft).settings() | {"on": noise_ft > 0}}
    if fmt == "datagov-csv":
        record["disorder"] = writers.Disorder(seed).settings()
    record["files"] = {p.name: _sha256(p) for p in paths}
    return record


def write_sidecar(out: Path, paths: list[Path], **settings) -> Path:
    """Writes SIDECAR atomically (a temporary file, then a rename), after the data files."""
    target = Path(out) / SIDECAR
    tmp = target.with_name(f"{SIDECAR}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(sidecar_record(paths, **settings), indent=2, sort_keys=True) + "\n")
    os.replace(tmp, target)
    return target


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _run_pool(groups, minutes, seed, noise_ft, fmt, out, with_progress, on_progress, results) -> None:
    ctx = get_context("spawn")
    manager = ctx.Manager() if with_progress else None
    try:
        queue = manager.Queue() if manager is not None else None
        with ProcessPoolExecutor(len(groups), mp_context=ctx) as pool:
            futures = {}
            for k, g in enumerate(groups):
                report = _QueueReport(queue, k) if queue is not None else None
                futures[pool.submit(_write_group, (g, minutes, seed, noise_ft, fmt, out, report))] = k
            pending = set(futures)
            while pending:
                done = {f for f in pending if f.done()}
                for f in done:
                    results[futures[f]] = f.result()
                    on_progress(futures[f], 1.0)
                pending -= done
                while queue is not None and not queue.empty():
                    on_progress(*queue.get())
                if pending:
                    time.sleep(0.05)
    finally:
        if manager is not None:
            manager.shutdown()


class _QueueReport:
    """A picklable progress callback that forwards (group, fraction) to the parent through a queue."""

    def __init__(self, queue, k: int):
        self.queue, self.k = queue, k

    def __call__(self, f: float) -> None:
        self.queue.put((self.k, 0.95 * f))


def _compact(lanes: str) -> str:
    """'1,2,3,4,5,6,7,8' -> '1-8' (a contiguous set), else unchanged."""
    ids = [int(x) for x in lanes.split(",") if x]
    return f"{ids[0]}-{ids[-1]}" if ids and ids == list(range(ids[0], ids[-1] + 1)) and len(ids) > 2 else lanes


def synth_command(out: Path, seed: int, minutes: float, fmt: str, noise_ft: float | None) -> None:
    """`ngsim synth`: write the dataset with a progress bar and print a summary table (``noise_ft`` None: the
    fitted DEFAULT_NOISE_FT)."""
    from rich.console import Console
    from rich.table import Table

    import typer

    if noise_ft is None:
        noise_ft = DEFAULT_NOISE_FT
    for ok, name, msg in ((fmt in FORMATS, "--format", f"must be one of {', '.join(FORMATS)}"),
                          (minutes > 0, "--minutes", "must be positive"), (noise_ft >= 0, "--noise-ft", "must be >= 0")):
        if not ok:
            raise typer.BadParameter(msg, param_hint=name)
    t0 = time.perf_counter()
    paths, summaries = run_dataset(Path(out), seed=seed, minutes=minutes, fmt=fmt, noise_ft=noise_ft, progress=True)
    table = Table(title=f"ngsim synth: seed {seed}, {minutes:g} min per file, {fmt}, noise {noise_ft:g} ft")
    table.add_column("file" if fmt != "datagov-csv" else f"{paths[0].name}: period", no_wrap=True)
    for col in ("rows", "vehicles", "lanes", "mean speed\nmph", "seconds"):
        table.add_column(col, justify="left" if col == "lanes" else "right", no_wrap=True)
    for s in summaries:
        first = s.file if fmt != "datagov-csv" else f"{s.site} {SITES[s.site].periods[s.period].label}"
        table.add_row(first, f"{s.rows:,}", f"{s.vehicles:,}", _compact(s.lanes), f"{s.mean_speed_mph:.1f}",
                      f"{s.seconds:.1f}")
    console = Console(width=max(Console().width, 100))
    console.print(table)
    console.print(f"wrote {len(paths)} file(s) to {out} in {time.perf_counter() - t0:.1f} s")
