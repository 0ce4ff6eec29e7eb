"""Which Prefect API a command uses, and the warehouse-local server started when none is configured.

The user's Prefect configuration comes first: ``PREFECT_API_URL`` in the environment or in the active Prefect
profile (``prefect config set``, ``prefect cloud login``), read by Prefect's own settings loader. Only when none
is configured does a command look for the server of a running ``ngsim serve`` for the same warehouse, and
failing that start a local server (127.0.0.1, a free port, SQLite under ``<warehouse>/.prefect``), saying so
while it starts, and stop it on exit. `ngsim etl` launches that server before it imports Prefect
(:mod:`pipelines.orchestration.launch`) and hands it to :func:`prefect_api`, which uses it only when neither
of the above is configured and stops it otherwise. Not Prefect's ephemeral mode: its task-runner worker processes would each
start one more temporary server.

A server that is slow to start is waited for, not given up on: the health check is retried with a growing
pause (0.25 s doubling to 5 s), a line says what is awaited every 15 s, and the limit is long and stated
(``NGSIM_PREFECT_START_TIMEOUT_S``, default 600 s; a configured server that does not answer is retried
for ``NGSIM_PREFECT_CONNECT_TIMEOUT_S``, default 60 s; a Prefect server takes 13-36 s on an idle 2-core machine and
minutes under heavy load).
"""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from prefect.events.worker import EventsWorker
from prefect.logging.handlers import APILogWorker
from prefect.context import refresh_global_settings_context
from prefect.settings import Settings

from pipelines.orchestration.launch import (  # SERVE_URL_FILE and free_port: also used from here (serve, tests)
    SERVE_URL_FILE,
    LocalServer,
    api_healthy,
    free_port,
    launch,
    local_home,
    save_template_db,
    serve_url,
    stop_process,
)
from schemas.warehouse import WarehouseError

START_TIMEOUT_ENV = "NGSIM_PREFECT_START_TIMEOUT_S"
START_TIMEOUT_S = 600.0
"""How long a starting local server is waited for (override: NGSIM_PREFECT_START_TIMEOUT_S)."""
CONNECT_TIMEOUT_ENV = "NGSIM_PREFECT_CONNECT_TIMEOUT_S"
CONNECT_TIMEOUT_S = 60.0
"""How long a configured server that does not answer is retried before the command gives up (override:
NGSIM_PREFECT_CONNECT_TIMEOUT_S)."""
PROGRESS_EVERY_S = 15.0


def configured_api_url() -> str | None:
    """PREFECT_API_URL from the environment or the active Prefect profile (None when neither sets one)."""
    return Settings().api.url or None


def wait_healthy(url: str, limit_s: float, what: str, say: Callable[[str], None],
                 alive: Callable[[], str | None] = lambda: None) -> None:
    """Polls ``url``/health with a growing pause until it answers. Every PROGRESS_EVERY_S, ``say`` tells what
    is awaited. WarehouseError after ``limit_s`` or as soon as ``alive()`` returns a reason it never will."""
    start = time.monotonic()
    pause, next_note = 0.25, start + PROGRESS_EVERY_S
    while not api_healthy(url, timeout=min(5.0, max(1.0, pause))):
        dead = alive()
        if dead:
            raise WarehouseError(dead)
        now = time.monotonic()
        if now - start > limit_s:
            raise WarehouseError(f"{what} did not answer on {url}/health within {limit_s:.0f} s")
        if now >= next_note:
            say(f"still waiting for {what} at {url}/health ({now - start:.0f} s of at most {limit_s:.0f} s)")
            next_note = now + PROGRESS_EVERY_S
        time.sleep(pause)
        pause = min(5.0, pause * 2)


def _seconds(env: str, default: float) -> float:
    raw = os.environ.get(env)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise WarehouseError(f"{env}={raw!r}: expected a positive number of seconds")
    return value


def start_server(home: Path, say: Callable[[str], None], port: int | None = None,
                 launched: LocalServer | None = None, for_one_run: bool = False) -> tuple[subprocess.Popen, str]:
    """Starts `prefect server start` on 127.0.0.1 with its SQLite database in ``home`` (or adopts ``launched``,
    one started already by :func:`pipelines.orchestration.launch.launch`); waits until it is healthy.
    ``for_one_run``: a server for one in-process flow run (launch's settings and database template)."""
    server = launched or launch(home, port, for_one_run=for_one_run)
    limit = _seconds(START_TIMEOUT_ENV, START_TIMEOUT_S)
    say(f"starting a local Prefect server on {server.url} (SQLite in {server.home}, log {server.log_path}); "
        f"waiting up to {limit:.0f} s for it to answer ...")
    proc, log_path = server.proc, server.log_path

    def exited() -> str | None:
        if proc.poll() is None:
            return None
        tail = log_path.read_text(errors="replace")[-2000:]
        return f"the local Prefect server exited with code {proc.returncode}; its log ({log_path}) ends with:\n{tail}"

    try:
        wait_healthy(server.url, limit, "the local Prefect server", say, exited)
    except WarehouseError as exc:
        stop_process(proc)
        raise WarehouseError(f"{exc}\n(server log: {log_path}; on a loaded machine allow more time with "
                             f"{START_TIMEOUT_ENV}=SECONDS)") from None
    except BaseException:
        stop_process(proc)
        raise
    say(f"local Prefect server ready after {time.monotonic() - server.launched_at:.0f} s")
    if server.save_template:
        save_template_db(server)  # migrated, nothing run on it yet: the next fresh warehouse starts from it
    return proc, server.url


def require_api(url: str, say: Callable[[str], None]) -> None:
    """Fails with a clear message when the configured server at ``url`` does not answer within the connect
    limit (retried with backoff meanwhile)."""
    if api_healthy(url):
        return
    limit = _seconds(CONNECT_TIMEOUT_ENV, CONNECT_TIMEOUT_S)
    say(f"the Prefect server at PREFECT_API_URL={url} does not answer yet; retrying for up to {limit:.0f} s ...")
    try:
        wait_healthy(url, limit, "the configured Prefect server", say)
    except WarehouseError:
        raise WarehouseError(
            f"the Prefect server at PREFECT_API_URL={url} is not reachable: no answer within {limit:.0f} s "
            f"({CONNECT_TIMEOUT_ENV}); PREFECT_API_URL comes from the environment or the active Prefect profile; "
            "start that server (`prefect server start` or `ngsim serve`), or unset PREFECT_API_URL "
            "(`prefect config unset PREFECT_API_URL`) to let ngsim start a local one"
        ) from None


def _drain_prefect_workers() -> None:
    """Sends the logs and events still queued to the server before it stops (else they fail at exit)."""
    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=10)
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass


@contextmanager
def prefect_api(warehouse_dir: Path, say: Callable[[str], None],
                launched: LocalServer | None = None) -> Iterator[str]:
    """The Prefect API for a command that runs a flow in this process: the configured one, else a running
    `ngsim serve`'s for this warehouse, else a local server started here (or ``launched``, the one
    :func:`pipelines.orchestration.launch.launch_early` started before Prefect was imported) and stopped on
    exit. A launched server that is not used is stopped at once."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    configured = configured_api_url()
    url = configured or serve_url(warehouse_dir)
    if url and launched is not None:
        stop_process(launched.proc)
        launched = None
    if configured:
        require_api(configured, say)
        yield configured
        return
    proc = None
    if url is None:
        proc, url = start_server(local_home(warehouse_dir), say, launched=launched, for_one_run=True)
    use_api(url)
    try:
        yield url
        if proc is not None:
            _drain_prefect_workers()
    finally:
        del os.environ["PREFECT_API_URL"]  # the process's settings keep the URL: nothing starts an ephemeral server
        if proc is not None:
            stop_process(proc)


def use_api(url: str) -> None:
    """Points this process (its settings, also those read at exit) and its subprocesses at ``url``."""
    os.environ["PREFECT_API_URL"] = url
    refresh_global_settings_context()
