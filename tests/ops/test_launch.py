"""pipelines.orchestration.launch: ngsim etl launches its local server before Prefect is imported, and the
user's Prefect configuration still decides: a launched server that is not used is stopped."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

from pipelines.orchestration import launch, server
from schemas.warehouse import WarehouseError
from tests.ops.conftest import health_api


@pytest.fixture
def healthy_api():
    """An HTTP server whose /api/health answers 200."""
    with health_api() as url:
        yield url


def stand_in(tmp_path) -> launch.LocalServer:
    """A launched 'server' that never answers (a sleeping process in its own session, as launch makes it)."""
    proc = subprocess.Popen(["sleep", "60"], start_new_session=True)
    return launch.LocalServer(proc, f"http://127.0.0.1:{launch.free_port()}/api", tmp_path, time.monotonic())


def test_nothing_is_launched_when_the_environment_names_an_api(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4299/api")
    assert launch.launch_early(tmp_path / "wh") is None
    assert not (tmp_path / "wh").exists()


def test_nothing_is_launched_when_the_active_profile_names_an_api(tmp_path, monkeypatch):
    (tmp_path / "profiles.toml").write_text('active = "mine"\n\n[profiles.mine]\n'
                                            'PREFECT_API_URL = "http://127.0.0.1:4299/api"\n')
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    for name in ("PREFECT_API_URL", "PREFECT_PROFILE", "PREFECT_PROFILES_PATH"):
        monkeypatch.delenv(name, raising=False)
    assert launch.launch_early(tmp_path / "wh") is None
    assert not (tmp_path / "wh").exists()
    monkeypatch.setenv("PREFECT_PROFILE", "other")  # a profile without an API: the local server is needed
    assert launch.profile_api_url() is None


def test_the_profile_api_wins_and_the_launched_server_is_stopped(tmp_path, monkeypatch, healthy_api):
    (tmp_path / "profiles.toml").write_text(f'active = "mine"\n\n[profiles.mine]\nPREFECT_API_URL = "{healthy_api}"\n')
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_PROFILE", raising=False)
    monkeypatch.delenv("PREFECT_PROFILES_PATH", raising=False)
    launched = stand_in(tmp_path)
    try:
        with server.prefect_api(tmp_path / "wh", lambda line: None, launched=launched) as url:
            assert url == healthy_api
            assert launched.proc.poll() is not None, "the unused launched server still runs"
    finally:
        launch.stop_process(launched.proc)


def test_a_launched_server_that_dies_is_named_with_its_log(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    (tmp_path / "server.log").write_text("boom: the port is taken\n")
    proc = subprocess.Popen(["false"], start_new_session=True)
    dead = launch.LocalServer(proc, f"http://127.0.0.1:{launch.free_port()}/api", tmp_path, time.monotonic())
    said: list[str] = []
    with pytest.raises(WarehouseError, match=r"exited with code 1; its log .* ends with:\nboom"):
        server.start_server(tmp_path, said.append, launched=dead)
    assert said[0].startswith(f"starting a local Prefect server on {dead.url}")


def _db(path, rows: int = 3, migrated: bool = True) -> None:
    """A small SQLite database in WAL mode with Alembic's version table, as Prefect keeps its own."""
    con = sqlite3.connect(path)
    con.execute("pragma journal_mode = wal")
    con.execute("create table t (n integer, pad text)")
    con.executemany("insert into t values (?, ?)", [(i, "x" * 200) for i in range(rows)])
    if migrated:
        con.execute("create table alembic_version (version_num varchar(32) not null)")
        con.execute("insert into alembic_version values ('27d8f4e1a6c9')")
    con.commit()
    con.close()


def _rows(path) -> list[tuple]:
    con = sqlite3.connect(path)
    try:
        return con.execute("select n from t order by n").fetchall()
    finally:
        con.close()


def _environ(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(item.decode().split("=", 1) for item in raw if b"=" in item)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(launch.CACHE_ENV, str(tmp_path / "cache" / "ngsim-warehouse"))
    for name in launch.DB_URL_SETTINGS:
        monkeypatch.delenv(name, raising=False)
    return tmp_path / "cache"


def test_the_template_is_kept_in_ngsim_cache_dir_else_in_the_users_cache(tmp_path, monkeypatch):
    assert launch.cache_dir() == Path(os.environ[launch.CACHE_ENV])  # the session's folder (tests/conftest.py)
    assert Path.home() not in launch.template_db().parents
    monkeypatch.delenv(launch.CACHE_ENV)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert launch.template_db().parent == tmp_path / ".cache" / "ngsim-warehouse"  # the user's default
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert launch.template_db().parent == tmp_path / "xdg" / "ngsim-warehouse"


def test_a_run_server_starts_trimmed_from_the_template_and_a_fresh_one_saves_it(tmp_path, cache):
    first = launch.launch(tmp_path / "home1", for_one_run=True)  # no template yet: it will save one
    try:
        assert first.save_template and not (first.home / launch.DB_NAME).exists()
        env = _environ(first.proc.pid)
        assert {k: env.get(k) for k in launch.RUN_SERVER_SETTINGS} == launch.RUN_SERVER_SETTINGS
    finally:
        launch.stop_process(first.proc)
    _db(first.home / launch.DB_NAME)  # what the server leaves once it has migrated its database
    launch.save_template_db(first)
    template = launch.template_db()
    assert template.parent.parent == cache and _rows(template) == [(0,), (1,), (2,)]
    assert sorted(p.name for p in template.parent.iterdir()) == [template.name]  # one file, no -wal left
    second = launch.launch(tmp_path / "home2", for_one_run=True)
    try:
        assert not second.save_template
        assert _rows(second.home / launch.DB_NAME) == [(0,), (1,), (2,)]  # copied before the server started
    finally:
        launch.stop_process(second.proc)


def test_no_template_for_a_used_database_the_users_database_or_ngsim_serve(tmp_path, cache, monkeypatch):
    _db(tmp_path / "t.db", rows=1)
    launch.template_db().parent.mkdir(parents=True)
    launch._copy_db(tmp_path / "t.db", launch.template_db())

    def launched(home: str, for_one_run: bool = True) -> tuple[launch.LocalServer, dict]:
        server = launch.launch(tmp_path / home, for_one_run=for_one_run)
        try:
            return server, _environ(server.proc.pid)
        finally:
            launch.stop_process(server.proc)

    (tmp_path / "used").mkdir()
    _db(tmp_path / "used" / launch.DB_NAME, rows=5)  # a warehouse whose server ran before: kept as it is
    used, _ = launched("used")
    assert not used.save_template and _rows(used.home / launch.DB_NAME) == [(i,) for i in range(5)]
    serve, env = launched("serve", for_one_run=False)  # `ngsim serve`: every service, its own migrations
    assert not serve.save_template and not (serve.home / launch.DB_NAME).exists()
    assert not set(launch.RUN_SERVER_SETTINGS) & set(env)
    monkeypatch.setenv(launch.DB_URL_SETTINGS[0], f"sqlite+aiosqlite:///{tmp_path / 'mine.db'}")
    users, _ = launched("users-db")
    assert not users.save_template and not (users.home / launch.DB_NAME).exists()


@pytest.mark.slow
def test_a_server_from_the_template_answers(tmp_path, cache):
    """Prefect takes the copy: a first run server saves the template once it answers, a second starts on a copy."""
    for home in ("home1", "home2"):
        proc, _ = server.start_server(tmp_path / home, lambda line: None, for_one_run=True)
        launch.stop_process(proc)
        assert launch.template_db().is_file()
        # blocks neither registered nor recorded as registered: `ngsim serve` on this home registers them
        assert not (tmp_path / home / "memo_store.toml").exists()
    assert (tmp_path / "home2" / launch.DB_NAME).is_file()


def _truncated(path) -> None:
    _db(path, rows=2000)
    con = sqlite3.connect(path)
    con.execute("pragma wal_checkpoint(truncate)")
    con.execute("pragma journal_mode = delete")
    con.close()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize("damage", ["garbage", "truncated", "not migrated", "empty"])
def test_a_damaged_template_is_not_used_and_is_saved_anew(tmp_path, cache, damage):
    template = launch.template_db()
    template.parent.mkdir(parents=True)
    if damage == "garbage":
        template.write_bytes(b"SQLite format 3\0" + b"\x17" * 5000)
    elif damage == "truncated":
        _truncated(template)
    elif damage == "not migrated":
        _db(template, migrated=False)
    else:
        template.write_bytes(b"")
    server = launch.launch(tmp_path / "home", for_one_run=True)
    launch.stop_process(server.proc)
    assert not (server.home / launch.DB_NAME).exists(), "a damaged template was copied"
    assert server.save_template  # the server's freshly migrated database replaces it
    assert [p.name for p in server.home.iterdir() if p.name.startswith(launch.DB_NAME)] == []


def test_a_damaged_database_is_not_saved_as_the_template(tmp_path, cache):
    home = tmp_path / "home"
    home.mkdir()
    _truncated(home / launch.DB_NAME)
    launch.save_template_db(launch.LocalServer(None, "", home, 0.0))
    assert not launch.template_db().exists()
    assert not any(launch.template_db().parent.iterdir())  # no temporary copy left either


@pytest.mark.parametrize("folder", ["my#wh", "a?b", "100%"])
def test_a_database_whose_path_reads_as_a_uri_is_copied_and_nothing_is_left_beside_it(tmp_path, folder):
    (tmp_path / folder).mkdir()
    _db(tmp_path / folder / "prefect.db")
    launch._copy_db(tmp_path / folder / "prefect.db", tmp_path / "copy.db")
    assert _rows(tmp_path / "copy.db") == [(0,), (1,), (2,)]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([folder, "copy.db"])  # no stray database
