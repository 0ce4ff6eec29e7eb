"""The warehouse-local Prefect server's process, started before Prefect is imported.

A Prefect server takes most of a small run's time to come up (its own imports, then the SQLite migrations of
a fresh database). ``ngsim etl`` therefore launches it first, with nothing but the standard library loaded, and
imports Prefect and the pipeline while it starts: on 2 cores both proceed at once. Whether that server is
used is decided afterwards by :func:`pipelines.orchestration.server.prefect_api`, from Prefect's own settings
(the user's ``PREFECT_API_URL`` or profile first); a launched server that is not used is stopped there.
This module imports nothing from Prefect, so that the launch costs no import time.

What a server for one run does not need is not started (:data:`RUN_SERVER_SETTINGS`: no UI, no block
registration, none of the scheduling and clean-up services; a long-lived `ngsim serve` server keeps them all),
and its SQLite database need not be migrated from nothing: a fresh database takes about as long to migrate as
the server takes to import (6 CPU-seconds each on the 2-core VM). The first run server with a fresh database
saves it, migrated and still empty, as a template in the user's cache (:func:`template_db`, one per Prefect
version; ``$NGSIM_CACHE_DIR`` names another folder); a later fresh warehouse starts from a copy, and Prefect's own migrations then have nothing or little
left to do.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import tomllib
import urllib.request
from dataclasses import dataclass
from importlib.metadata import version as package_version
from pathlib import Path

from pipelines.versions import sql_text  # standard library only, like this module

SERVE_URL_FILE = "ngsim-serve.url"
"""Written into ``<warehouse>/.prefect`` by `ngsim serve` while its local server runs, so `ngsim etl` uses it."""
DB_NAME = "prefect.db"
"""The server's SQLite database in its PREFECT_HOME (Prefect's default connection URL)."""
DB_URL_SETTINGS = ("PREFECT_API_DATABASE_CONNECTION_URL", "PREFECT_SERVER_DATABASE_CONNECTION_URL")
"""A database named by one of these is the user's: no template is copied into it or made from it."""
RUN_SERVER_SETTINGS = {
    "PREFECT_SERVER_UI_ENABLED": "false",
    "PREFECT_SERVER_REGISTER_BLOCKS_ON_START": "false",  # the flows use no blocks; `ngsim serve` registers them
    # else Prefect still hashes the block registry and records it as registered, and `ngsim serve` would skip it
    "PREFECT_SERVER_MEMOIZE_BLOCK_AUTO_REGISTRATION": "false",
    **{f"PREFECT_SERVER_SERVICES_{name}_ENABLED": "false" for name in (
        "SCHEDULER", "LATE_RUNS", "FOREMAN", "REPOSSESSOR", "PAUSE_EXPIRATIONS", "CANCELLATION_CLEANUP",
        "CLEANUP_RECONCILER", "TRIGGERS")},
}
"""The settings of a server that lives for one in-process flow run (`ngsim etl`, `ngsim demo`): it records the
run (API, events, task runs) and nothing else."""


@dataclass
class LocalServer:
    """A `prefect server start` process launched on 127.0.0.1, not yet known to answer."""

    proc: subprocess.Popen
    url: str
    """Its API URL (``http://127.0.0.1:<port>/api``)."""
    home: Path
    """Its PREFECT_HOME: the SQLite database and ``server.log``."""
    launched_at: float
    """``time.monotonic()`` at launch."""
    save_template: bool = False
    """Its database was fresh and no template exists yet: :func:`save_template_db` once it answers."""

    @property
    def log_path(self) -> Path:
        return self.home / "server.log"


def local_home(warehouse_dir: Path) -> Path:
    """Where a warehouse-local server keeps its SQLite database and log."""
    return Path(warehouse_dir).resolve() / ".prefect"


def api_healthy(url: str, timeout: float = 3.0) -> bool:
    try:
        with urllib.request.urlopen(url.rstrip("/") + "/health", timeout=timeout) as r:
            return r.status == 200
    except Exception:  # noqa: BLE001 - any failure means "not answering yet"
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """In the child: receive SIGTERM if the parent dies, even by SIGKILL (Linux prctl)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


CACHE_ENV = "NGSIM_CACHE_DIR"
"""Names the folder of ngsim's cached files (the Prefect database template) instead of the user's cache;
the tests point it at a temporary folder."""


def cache_dir() -> Path:
    """ngsim's cache folder: ``$NGSIM_CACHE_DIR`` when set, else ``ngsim-warehouse`` in the user's cache folder
    (``$XDG_CACHE_HOME``, default ``~/.cache``)."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser() / "ngsim-warehouse"


def template_db() -> Path:
    """Where the migrated, empty database of this Prefect version is kept, in :func:`cache_dir`."""
    return cache_dir() / f"prefect-{package_version('prefect')}.db"


def _copy_db(source: Path, target: Path) -> None:
    """A consistent copy of the SQLite database ``source`` (SQLite's backup API, so a live one is fine) as one
    file ``target`` in rollback-journal mode (Prefect sets its own journal mode when it opens it). sqlite3.Error
    unless the copy passes SQLite's integrity check and holds a migrated Prefect database (its alembic_version):
    a damaged or truncated file is never passed on."""
    src = sqlite3.connect(Path(source).resolve().as_uri() + "?mode=ro", uri=True)  # %, #, ? escaped
    try:
        dst = sqlite3.connect(target)
        try:
            src.backup(dst)
            dst.execute("pragma journal_mode = delete")
            check = dst.execute("pragma integrity_check").fetchall()
            if check != [("ok",)]:
                raise sqlite3.DatabaseError(f"{source}: integrity check: {check[:3]}")
            if not dst.execute(sql_text("queries/prefect_migration")).fetchall():
                raise sqlite3.DatabaseError(f"{source}: no migration recorded")
        finally:
            dst.close()
    finally:
        src.close()


def _install_copy(source: Path, target: Path) -> bool:
    """:func:`_copy_db` into a temporary name beside ``target``, then renamed, so ``target`` is whole or as it
    was; False (and no temporary file left) when the source is unreadable or fails the checks."""
    tmp = target.with_name(f"{target.name}.{os.getpid()}.tmp")
    try:
        _copy_db(source, tmp)
        os.replace(tmp, target)
        return True
    except (OSError, sqlite3.Error):
        tmp.unlink(missing_ok=True)
        return False


def _from_template(db: Path) -> bool:
    """Puts a copy of the template at ``db`` (a fresh home); False when there is no usable template. The copy
    is made with SQLite's backup API into a temporary name and renamed, so ``db`` is whole or absent."""
    template = template_db()
    # an unreadable or damaged template: the server migrates its database itself and saves a new one
    return template.is_file() and _install_copy(template, db)


def save_template_db(server: LocalServer) -> None:
    """Saves ``server``'s database, migrated and still empty (it has just answered, nothing has run on it), as
    the template; best effort: a cache that cannot be written only costs the next fresh warehouse its
    migrations."""
    template = template_db()
    try:
        template.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        return
    _install_copy(server.home / DB_NAME, template)


def launch(home: Path, port: int | None = None, for_one_run: bool = False) -> LocalServer:
    """Starts `prefect server start` on 127.0.0.1 (a free port unless ``port``) with its SQLite database and
    log in ``home``; returns at once. The server ignores the caller's PREFECT_API_URL and profile: it is a
    server, not a client. ``for_one_run``: a server for one in-process flow run (:data:`RUN_SERVER_SETTINGS`),
    whose fresh database starts from the template (:func:`template_db`) when there is one."""
    port = port or free_port()
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    env.pop("PREFECT_PROFILE", None)
    save = False
    if for_one_run:
        env.update(RUN_SERVER_SETTINGS)
        db = home / DB_NAME
        if not db.exists() and not any(os.environ.get(k) for k in DB_URL_SETTINGS):
            save = not _from_template(db)
    prefect_bin = Path(sys.executable).with_name("prefect")
    cmd = [str(prefect_bin) if prefect_bin.exists() else "prefect", "server", "start",
           "--host", "127.0.0.1", "--port", str(port)]
    with open(home / "server.log", "ab") as log:
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, preexec_fn=_die_with_parent)
    return LocalServer(proc, f"http://127.0.0.1:{port}/api", home, time.monotonic(), save_template=save)


def serve_url(warehouse_dir: Path) -> str | None:
    """The API URL of a running `ngsim serve` for this warehouse, if one answers."""
    marker = local_home(warehouse_dir) / SERVE_URL_FILE
    if marker.exists():
        url = marker.read_text().strip()
        if url and api_healthy(url, timeout=1.0):
            return url
    return None


def profile_api_url() -> str | None:
    """The PREFECT_API_URL of the active profile in ``$PREFECT_PROFILES_PATH`` or ``$PREFECT_HOME/profiles.toml``
    (default ``~/.prefect``),
    read with the standard library; None when there is none or the file cannot be read (Prefect's own settings,
    read later by :func:`pipelines.orchestration.server.prefect_api`, have the last word either way)."""
    home = Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()
    path = Path(os.environ.get("PREFECT_PROFILES_PATH") or home / "profiles.toml").expanduser()
    try:
        profiles = tomllib.loads(path.read_text())
    except (OSError, ValueError):
        return None
    active = os.environ.get("PREFECT_PROFILE") or profiles.get("active")
    entry = (profiles.get("profiles") or {}).get(active) if isinstance(active, str) else None
    url = entry.get("PREFECT_API_URL") if isinstance(entry, dict) else None
    return url if isinstance(url, str) and url else None


def launch_early(warehouse_dir: Path) -> LocalServer | None:
    """The local server for a command on ``warehouse_dir``, launched before Prefect is imported; None when
    PREFECT_API_URL is in the environment or the active profile, or an `ngsim serve` for this warehouse answers
    (Prefect's settings are read later and may still stop it, e.g. for a ``prefect.toml`` that names an API)."""
    if os.environ.get("PREFECT_API_URL") or profile_api_url() or serve_url(warehouse_dir):
        return None
    return launch(local_home(warehouse_dir), for_one_run=True)


def stop_process(proc: subprocess.Popen, grace_s: float = 20.0) -> None:
    """SIGTERM to the child's process group, SIGKILL after ``grace_s``; reaps it."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
