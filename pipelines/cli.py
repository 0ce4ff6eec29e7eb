"""`ngsim`: the data side. Each command delegates to the module that owns it; imports are lazy so that
`ngsim --help` stays fast (Prefect alone takes seconds to import)."""

from __future__ import annotations

from enum import Enum
from importlib.metadata import version as package_version
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    help="NGSIM warehouse: simulate NGSIM-format traffic, run the ngsim-etl flow, export, inspect, serve.",
    no_args_is_help=True,
    add_completion=True,
)

DEFAULT_WAREHOUSE = Path("warehouse")
DEFAULT_RAW = Path("warehouse/raw")


class SqlFormat(str, Enum):
    """`ngsim sql --format`: table, csv, json, markdown on stdout; csv, parquet, json with --out."""

    table = "table"
    csv = "csv"
    json = "json"
    markdown = "markdown"
    parquet = "parquet"


class SynthFormat(str, Enum):
    """`ngsim synth --format`: pipelines.synth.writers.FORMATS."""

    fhwa_txt = "fhwa-txt"
    fhwa_csv = "fhwa-csv"
    datagov_csv = "datagov-csv"


class DownloadSource(str, Enum):
    """`ngsim download --source`: the keys of pipelines.download.SOURCES."""

    fhwa = "fhwa"
    datagov = "datagov"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"ngsim {package_version('ngsim-warehouse')}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the installed version and exit.")) -> None:
    """NGSIM warehouse: simulate NGSIM-format traffic, run the ngsim-etl flow, export, inspect, serve."""


@app.command()
def synth(
    out: Path = typer.Option(DEFAULT_RAW, help="Folder to write the six NGSIM files into."),
    seed: int = typer.Option(0, help="Random seed; the output is identical for a seed."),
    minutes: float = typer.Option(15.0, help="Minutes of traffic per file (NGSIM files are 15)."),
    format: SynthFormat = typer.Option(SynthFormat.fhwa_txt, help="Layout of the files written."),
    noise_ft: Optional[float] = typer.Option(None, help="Amplitude (ft) of NGSIM's measurement-error model: correlated position errors, derived v_Vel/v_Acc, Lane_ID flicker; 0 = exact columns (default: the fitted pipelines.synth.frame.DEFAULT_NOISE_FT)."),
) -> None:
    """Simulate US-101 and I-80 traffic and write it as NGSIM files (10 Hz, feet)."""
    from pipelines.synth.cli import synth_command

    synth_command(out=out, seed=seed, minutes=minutes, fmt=format.value, noise_ft=noise_ft)


@app.command()
def etl(
    raw: Path = typer.Option(DEFAULT_RAW, help="Folder of raw NGSIM files."),
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    max_reject_fraction: float = typer.Option(
        0.0, help="Combined CSV only: fraction of unparsable rows tolerated (FHWA files never tolerate one)."
    ),
    dask_address: Optional[str] = typer.Option(None, help="Run per-file tasks on this Dask scheduler."),
    allow_partial: bool = typer.Option(
        False, help="Publish even when fewer than the six datasets (or fewer than the warehouse has) are present."
    ),
    strict: bool = typer.Option(
        False, help="Refuse suspicious raw data (conflicting rows, id reuse, frame gaps, overlaps) instead of counting it."
    ),
) -> None:
    """Run the ngsim-etl flow in-process: ingest, stages, validated Parquet splits."""
    from pipelines.orchestration.launch import launch_early, stop_process
    from pipelines.rawfolder import IngestError, list_raw_files, raw_layouts

    # the raw folder is listed once, before anything starts (a missing, empty or unreadable one, or a file in no
    # NGSIM layout, is told at once); the local Prefect server (if one is needed) starts next, while Prefect and
    # the pipeline are imported
    try:
        files = list_raw_files(raw)
        raw_layouts(files)
    except IngestError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    launched = launch_early(warehouse)
    try:
        from pipelines.orchestration.common import EXPECTED_ERRORS
        from pipelines.orchestration.etl_flow import print_report, run_etl_flow
        from pipelines.orchestration.server import prefect_api

        try:
            with prefect_api(warehouse, say=lambda line: typer.echo(line, err=True), launched=launched):
                out = run_etl_flow(raw, warehouse, max_reject_fraction, dask_address, allow_partial=allow_partial,
                                   strict=strict, raw_files=files)
        except EXPECTED_ERRORS as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1)
    finally:
        if launched is not None:
            stop_process(launched.proc)  # already stopped unless the run ended before prefect_api took it
    print_report(out, warehouse)


@app.command("export-mat")
def export_mat(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    out: Path = typer.Option(Path("warehouse/mat"), help="Folder for TrainSet.mat, ValSet.mat, TestSet.mat."),
) -> None:
    """Write the splits as the reference's TrainSet/ValSet/TestSet.mat (traj N×47, tracks 6×max-id)."""
    from pipelines.export_mat import export_mat_command

    export_mat_command(warehouse=warehouse, out=out)


@app.command()
def sql(
    query: Optional[str] = typer.Argument(None, help="A query; without one, an interactive prompt."),
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    out: Optional[Path] = typer.Option(None, help="Write the query's rows to this file (outside the warehouse)."),
    format: Optional[SqlFormat] = typer.Option(
        None, help="stdout: table (default; plain text when piped) | csv | json | markdown; "
                   "--out: csv (default) | parquet | json."),
    max_rows: Optional[int] = typer.Option(
        None, min=0, help="Print at most this many rows (default: 200 on a terminal, all when piped)."),
) -> None:
    """Query the last published warehouse, read-only; never blocks and is never blocked by a running flow."""
    from pipelines.sqlshell import sql_command

    sql_command(query=query, warehouse=warehouse, out=out, fmt=format.value if format else None, max_rows=max_rows)


@app.command()
def check(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    require_published: bool = typer.Option(
        False, help="Also exit 1 unless the sample counts are the published 5,922,867 / 859,769 / 1,505,756."),
) -> None:
    """Verify a warehouse against its manifest's checksums and name what is damaged (exit 1 if anything is); on
    real data, compare the sample counts with the published ones (FHWA files) and say which way each differs."""
    from pipelines.integrity import check_command

    check_command(warehouse, require_published=require_published)


@app.command()
def serve(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder (default parameter of the deployments)."),
    raw: Path = typer.Option(DEFAULT_RAW, help="Raw folder (default parameter of ngsim-etl)."),
    eval_cron: str = typer.Option("0 3 * * *", help="Cron schedule of trajmodel-eval (UTC)."),
) -> None:
    """Serve the ngsim-etl and trajmodel-eval deployments (starts a local Prefect server unless PREFECT_API_URL is set)."""
    from pipelines.orchestration.serve import serve_command

    serve_command(warehouse=warehouse, raw=raw, eval_cron=eval_cron)


@app.command()
def download(
    raw: Path = typer.Option(..., help="Raw folder to fill (created if missing); then `ngsim etl --raw` it."),
    source: DownloadSource = typer.Option(DownloadSource.fhwa, help="fhwa: the six FHWA .txt files (from the two "
                                          "location zips); datagov: one combined-layout CSV per freeway from the CSV API."),
    mirror: Optional[str] = typer.Option(None, help="Fetch the same file names from this http(s) folder instead."),
    progress: bool = typer.Option(True, help="Show the progress bars."),
) -> None:
    """Download the real NGSIM US-101 and I-80 data (data.transportation.gov 8ect-6jqj): resumable, verified."""
    from pipelines.download import DownloadError, download_command

    try:
        report = download_command(raw=raw, source=source.value, mirror=mirror, progress=progress)
    except DownloadError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    for name, action, size in report.actions:
        typer.echo(f"{action:>10}  {size:>14,} bytes  {name}")
    for line in report.warnings:
        typer.echo(f"warning: {line}", err=True)
    mb = report.bytes_transferred / 1e6
    typer.echo(f"{mb:,.1f} MB transferred in {report.seconds:.1f} s; manifest {raw / '.ngsim-download.json'}; "
               f"next: ngsim etl --raw {raw}")


@app.command()
def demo(
    warehouse: Path = typer.Option(DEFAULT_WAREHOUSE, help="Warehouse folder."),
    minutes: float = typer.Option(3.0, help="Minutes of simulated traffic per file."),
    seed: int = typer.Option(0, help="Simulator seed."),
) -> None:
    """The embedded default end to end: simulate, run the ETL, and print what was generated and loaded."""
    from pipelines.demo import demo_command

    demo_command(warehouse=warehouse, minutes=minutes, seed=seed)


if __name__ == "__main__":
    app()
