"""pipelines.orchestration.launch: ngsim etl launches its local server before Prefect is imported, and the
user's Prefect configuration still decides: a launched server that is not used is stopped."""

from __future__ import annotations

import subprocess
import time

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
