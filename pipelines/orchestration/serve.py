"""`ngsim serve`: one long-running process that serves the ``ngsim-etl/ngsim-etl`` and
``trajmodel-eval/trajmodel-eval`` deployments.

Without PREFECT_API_URL it first starts a local Prefect server on 127.0.0.1 (a free port, SQLite under
``<warehouse>/.prefect``) as its own child and stops it on exit; with PREFECT_API_URL it uses that server.
Each deployment run executes as a subprocess of this process. Ctrl-C or SIGTERM stops the runner (in-flight
runs are cancelled, deployments paused), then the server it started; nothing is left running.

    ngsim serve --warehouse warehouse --raw warehouse/raw &
    prefect deployment run ngsim-etl/ngsim-etl --watch      # in a shell with the PREFECT_API_URL it prints
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import typer
from prefect import serve
from prefect.client.schemas.objects import ConcurrencyLimitConfig, ConcurrencyLimitStrategy
from prefect.deployments.runner import EntrypointType
from prefect.schedules import Cron
from rich.console import Console

from pipelines.orchestration.etl_flow import ngsim_etl
from pipelines.orchestration.eval_flow import trajmodel_eval
from pipelines.orchestration.server import (
    SERVE_URL_FILE,
    configured_api_url,
    local_home,
    require_api,
    start_server,
    stop_process,
    use_api,
)
from schemas.warehouse import WarehouseError

ETL_DEPLOYMENT = "ngsim-etl/ngsim-etl"
EVAL_DEPLOYMENT = "trajmodel-eval/trajmodel-eval"


def deployments(warehouse: Path, raw: Path, eval_cron: str) -> list:
    """The two deployments, with the warehouse and raw folder (absolute) as default parameters."""
    try:
        schedule = Cron(eval_cron, timezone="UTC")
    except ValueError as exc:
        raise WarehouseError(f"--eval-cron {eval_cron!r} is not a cron expression ({exc})") from None
    etl = ngsim_etl.to_deployment(
        name="ngsim-etl",
        parameters={"raw_dir": str(raw), "warehouse_dir": str(warehouse)},
        concurrency_limit=ConcurrencyLimitConfig(limit=1, collision_strategy=ConcurrencyLimitStrategy.ENQUEUE),
        entrypoint_type=EntrypointType.MODULE_PATH,
        description="Raw NGSIM files -> DuckDB warehouse -> validated Parquet splits (one run at a time).",
        tags=["ngsim"],
    )
    ev = trajmodel_eval.to_deployment(
        name="trajmodel-eval",
        parameters={"warehouse_dir": str(warehouse)},
        schedules=[schedule],
        concurrency_limit=1,
        entrypoint_type=EntrypointType.MODULE_PATH,
        description="Re-evaluates the latest run of each model on the current test split.",
        tags=["ngsim"],
    )
    return [etl, ev]


def serve_command(warehouse: Path, raw: Path, eval_cron: str = "0 3 * * *") -> None:
    """`ngsim serve`: serve both deployments until Ctrl-C or SIGTERM."""
    err = Console(stderr=True)

    def say(line: str) -> None:
        err.print(line, highlight=False, soft_wrap=True)

    warehouse, raw = Path(warehouse).resolve(), Path(raw).resolve()
    home = local_home(warehouse)
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_RUNNER_POLL_FREQUENCY", "5")
    server: subprocess.Popen | None = None
    marker = home / SERVE_URL_FILE
    # SIGTERM before the runner installs its own handler still has to stop the server we started
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        url = configured_api_url()
        if url:
            require_api(url, say)
        else:
            server, url = start_server(home, say)
            use_api(url)  # for prefect.serve below and the flow-run subprocesses
            marker.write_text(url + "\n")
        say(f"Prefect API: {url}\n  export PREFECT_API_URL={url}\n"
            f"  prefect deployment run {ETL_DEPLOYMENT} --watch\n"
            f"  prefect deployment run {EVAL_DEPLOYMENT} --watch")
        serve(*deployments(warehouse, raw, eval_cron))
    except WarehouseError as exc:
        err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not interrupt the cleanup
        if server is not None:
            marker.unlink(missing_ok=True)
            err.print("stopping the local Prefect server ...")
            stop_process(server)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
