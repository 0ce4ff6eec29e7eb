"""Fixtures shared by several test folders."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def code_root(tmp_path_factory) -> Path:
    """A snapshot of the code that versions the ETL steps (pipelines/, schemas/, sql/), taken once: the step keys
    of this session's runs are derived from it, so a tree that others edit meanwhile does not change them
    between two runs of one test."""
    root = tmp_path_factory.mktemp("code")
    for folder in ("pipelines", "schemas", "sql"):
        shutil.copytree(REPO / folder, root / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return root
