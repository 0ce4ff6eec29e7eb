"""`ngsim demo`: the embedded default end to end. Simulated US-101/I-80 traffic is written as the six NGSIM
files into ``<warehouse>/raw``, the ngsim-etl flow loads it, and a summary says what was generated (rows and
vehicles per file) and what came out (samples per split)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.markdown import Markdown
from rich.table import Table

from pipelines.orchestration.common import EXPECTED_ERRORS
from pipelines.orchestration.etl_flow import run_etl_flow
from pipelines.orchestration.server import prefect_api
from pipelines.rawfolder import list_raw_files
from pipelines.report import StageReport, markdown_table
from pipelines.synth import write_dataset
from schemas.warehouse import Warehouse


def demo_command(warehouse: Path, minutes: float = 3.0, seed: int = 0) -> None:
    warehouse = Path(warehouse).resolve()
    raw = warehouse / "raw"
    console = Console()
    err = Console(stderr=True)
    console.print(f"simulating {minutes:g} min of traffic per file (seed {seed}) into {raw} ...")
    write_dataset(raw, seed=seed, minutes=minutes)
    try:
        files = list_raw_files(raw)  # the one listing: the flow gets the names, the summary below the same files
        with prefect_api(warehouse, say=lambda line: err.print(line, highlight=False, soft_wrap=True)):
            out = run_etl_flow(raw, warehouse, raw_files=files)
    except EXPECTED_ERRORS as exc:
        err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)

    reports = [StageReport(**r) for r in out["reports"]]
    loaded = {r.stage.removeprefix("ingest:"): r for r in reports if r.stage.startswith("ingest:")}
    manifest = Warehouse(warehouse).splits_manifest()
    ingested = {f["name"]: f for f in manifest["provenance"]["files"]}  # size and sha256 as the run hashed them
    generated = Table(title="generated raw files", header_style="bold")
    for col in ("file", "bytes", "rows read", "rows loaded", "sha256"):
        generated.add_column(col, justify="right" if col in ("bytes", "rows read", "rows loaded") else "left")
    for f in files:
        r, i = loaded.get(f.name), ingested.get(f.name)
        generated.add_row(f.name, f"{i['bytes']:,}" if i else "-", f"{r.rows_in:,}" if r else "-",
                          f"{r.rows_out:,}" if r else "-", i["sha256"][:12] if i else "-")
    console.print(generated)
    table = markdown_table(reports)
    console.print(Markdown(table) if console.is_terminal else table, soft_wrap=True)
    splits = Table(title=f"published splits (data version {manifest['data_version']})", header_style="bold")
    for col in ("split", "samples", "vehicles", "track rows"):
        splits.add_column(col, justify="right")
    for name, s in manifest["splits"].items():
        splits.add_row(name, f"{s['samples']:,}", f"{s['vehicles']:,}", f"{s['track_rows']:,}")
    console.print(splits)
    console.print(f"warehouse: {warehouse}   inspect it with: ngsim sql --warehouse {warehouse}")
