"""Fixtures shared by several test folders."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session", autouse=True)
def private_ngsim_cache(tmp_path_factory):
    """ngsim's cache folder (the Prefect database template, pipelines.orchestration.launch.cache_dir) is one of
    this session's, for the tests and every process they start: never the user's ~/.cache/ngsim-warehouse."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("NGSIM_CACHE_DIR", str(tmp_path_factory.mktemp("ngsim-cache")))
        yield


@pytest.fixture(scope="session")
def code_root(tmp_path_factory) -> Path:
    """A snapshot of the code that versions the ETL steps (pipelines/, schemas/, sql/), taken once: the step keys
    of this session's runs are derived from it, so a tree that others edit meanwhile does not change them
    between two runs of one test."""
    root = tmp_path_factory.mktemp("code")
    for folder in ("pipelines", "schemas", "sql"):
        shutil.copytree(REPO / folder, root / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return root
