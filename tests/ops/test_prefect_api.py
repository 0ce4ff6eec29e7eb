"""pipelines.orchestration.server: the user's Prefect profile is respected, and a server that is slow to answer
is waited for with backoff and progress lines, within a stated limit."""

from __future__ import annotations

import time

import pytest

from pipelines.orchestration import server
from schemas.warehouse import WarehouseError
from tests.ops.conftest import health_api


def test_the_active_profile_api_url_is_the_configured_one(tmp_path, monkeypatch):
    url = "http://127.0.0.1:4299/api"
    (tmp_path / "profiles.toml").write_text(f'active = "mine"\n\n[profiles.mine]\nPREFECT_API_URL = "{url}"\n')
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.delenv("PREFECT_PROFILE", raising=False)
    monkeypatch.delenv("PREFECT_PROFILES_PATH", raising=False)
    assert server.configured_api_url() == url
    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:4300/api")  # the environment wins over the profile
    assert server.configured_api_url() == "http://127.0.0.1:4300/api"
    (tmp_path / "profiles.toml").write_text('active = "bare"\n\n[profiles.bare]\n')
    monkeypatch.delenv("PREFECT_API_URL")
    assert server.configured_api_url() is None


@pytest.fixture
def late_server():
    """An HTTP server whose /api/health answers 503 for its first 1.5 s, then 200."""
    with health_api(ready_after_s=1.5) as url:
        yield url


def test_a_server_slow_to_answer_is_waited_for_with_progress(late_server, monkeypatch):
    monkeypatch.setattr(server, "PROGRESS_EVERY_S", 0.5)
    said: list[str] = []
    t0 = time.monotonic()
    server.wait_healthy(late_server, 30.0, "the test server", said.append)
    assert 1.5 < time.monotonic() - t0 < 10
    assert said and all(f"still waiting for the test server at {late_server}/health" in s for s in said)
    assert "of at most 30 s" in said[0]


def test_a_server_that_never_answers_fails_at_the_stated_limit(monkeypatch):
    dead = f"http://127.0.0.1:{server.free_port()}/api"
    t0 = time.monotonic()
    with pytest.raises(WarehouseError, match=r"the test server did not answer on .*/health within 2 s"):
        server.wait_healthy(dead, 2.0, "the test server", lambda s: None)
    assert 2.0 <= time.monotonic() - t0 < 8


def test_a_configured_server_that_does_not_answer_is_named_with_the_remedy(monkeypatch):
    dead = f"http://127.0.0.1:{server.free_port()}/api"
    monkeypatch.setenv(server.CONNECT_TIMEOUT_ENV, "1")
    said: list[str] = []
    with pytest.raises(WarehouseError, match="is not reachable: no answer within 1 s") as err:
        server.require_api(dead, said.append)
    assert "prefect config unset PREFECT_API_URL" in str(err.value)
    assert said == [f"the Prefect server at PREFECT_API_URL={dead} does not answer yet; retrying for up to 1 s ..."]
    monkeypatch.setenv(server.CONNECT_TIMEOUT_ENV, "soon")
    with pytest.raises(WarehouseError, match="NGSIM_PREFECT_CONNECT_TIMEOUT_S='soon': expected a positive number"):
        server.require_api(dead, said.append)
