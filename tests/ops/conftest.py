"""Fixtures of the operations tests: simulated raw files, a clean warehouse built once, and one real Prefect
server per session, started by `ngsim serve` itself (starting one costs 15-35 s on 2 cores, so the tests share
it)."""

from __future__ import annotations

import hashlib
import shutil
import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from pipelines.config import EtlConfig
from pipelines.etl import run_sequence
from tests.ops.helpers import REPO, SIM_MINUTES, VENV_BIN, stop, wait_for

VEHICLE_STRIDE = 3


@pytest.fixture(scope="session")
def raw_dir(request, tmp_path_factory) -> Path:
    """The six NGSIM files of the simulator (fhwa-txt layout, seed 3), every third vehicle kept.

    Simulating costs 30-60 s here (its warm-up dominates), so the files are kept in pytest's cache, keyed by
    the simulator's code: a fresh machine pays once.
    """
    from pipelines.synth import write_dataset

    code = hashlib.sha256(b"".join(p.read_bytes() for p in sorted((REPO / "pipelines" / "synth").glob("*.py"))))
    cached = Path(request.config.cache.mkdir(f"ops-raw-{SIM_MINUTES}-{code.hexdigest()[:16]}"))
    if len(list(cached.glob("*.txt"))) != 6:
        for p in cached.iterdir():
            p.unlink()
        write_dataset(cached, seed=3, minutes=SIM_MINUTES)
    out = tmp_path_factory.mktemp("raw") / "raw"
    out.mkdir()
    for src in sorted(cached.glob("*.txt")):
        # every third vehicle (field 1 of a FHWA line): a thinner road, the same formats, a faster ETL
        lines = src.read_text().splitlines(keepends=True)
        (out / src.name).write_text("".join(l for l in lines if int(l.split(None, 1)[0]) % VEHICLE_STRIDE == 0))
    return out


@pytest.fixture(scope="session")
def clean_warehouse(raw_dir, tmp_path_factory, code_root) -> Path:
    """A warehouse built by the plain runner from ``raw_dir``: the reference every other build must equal."""
    wh = tmp_path_factory.mktemp("clean") / "warehouse"
    run_sequence(raw_dir, wh, EtlConfig(), code_root=code_root)
    return wh


@pytest.fixture(scope="session")
def served(raw_dir, tmp_path_factory):
    """`ngsim serve` with its own local Prefect server (127.0.0.1, free port, SQLite in the warehouse), started
    once per session: its API serves every test that needs one. Teardown is Ctrl-C (SIGINT), and it checks that
    serve exits 0 and leaves no process behind (the server included)."""
    from tests.ops.helpers import alive, descendants, ops_env

    wh = tmp_path_factory.mktemp("served") / "warehouse"
    raw = tmp_path_factory.mktemp("served-raw") / "raw"
    shutil.copytree(raw_dir, raw)
    env = ops_env(None, wh)
    del env["PREFECT_HOME"]  # serve's default: <warehouse>/.prefect
    log = wh.parent / "serve.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([str(VENV_BIN / "ngsim"), "serve", "--warehouse", str(wh), "--raw", str(raw),
                                 "--eval-cron", "30 4 * * *"], env=env, stdout=fh, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "being served" in log.read_text(errors="replace"), 300, "ngsim serve ready", proc, log)
        url = (wh / ".prefect" / "ngsim-serve.url").read_text().strip()
        children = descendants(proc.pid)
        yield {"url": url, "warehouse": wh, "raw": raw, "log": log, "proc": proc}
        code = stop(proc, signal.SIGINT, timeout=90)
        assert code == 0, log.read_text()[-3000:]
        deadline = time.monotonic() + 10
        while alive(children) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert alive(children) == [], "ngsim serve left processes running (its Prefect server or a flow run)"
        assert not (wh / ".prefect" / "ngsim-serve.url").exists()
        assert "All deployments have been paused" in log.read_text()
    finally:
        stop(proc)


@pytest.fixture(scope="session")
def prefect_server(served) -> str:
    """The API URL of the session's real Prefect server (the one `ngsim serve` started)."""
    return served["url"]


@contextmanager
def health_api(ready_after_s: float = 0.0):
    """An HTTP server on 127.0.0.1 whose /api/health answers 503 for its first ``ready_after_s`` seconds, then
    200; yields its API URL (``http://127.0.0.1:<port>/api``)."""
    started = time.monotonic()

    class Health(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the http.server API
            if self.path != "/api/health":
                self.send_response(404)
            else:
                self.send_response(200 if time.monotonic() - started >= ready_after_s else 503)
            self.end_headers()

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Health)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/api"
    finally:
        httpd.shutdown()
