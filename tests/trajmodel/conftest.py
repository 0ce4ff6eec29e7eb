"""Fixtures of the trajmodel tests: one small simulated warehouse per session (built in about 3 s), and one
warehouse built by the real simulator and the real ETL (about 10 s), whose manifest is the real publisher's."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import torch

from pipelines.etl import run_etl
from pipelines.synth import write_dataset

sys.path.insert(0, str(Path(__file__).parent))

from simwarehouse import build_warehouse  # noqa: E402

# as trajmodel.train.pick_device does for the CLI: on a busy 2-core machine two OpenMP threads were 30x slower
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def sim_warehouse_master(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("wh") / "warehouse"
    build_warehouse(root)
    return root


@pytest.fixture(scope="session")
def etl_warehouse_master(tmp_path_factory) -> Path:
    """`ngsim synth` (seed 1, 0.25 simulated minutes per file) then the plain ETL runner: the published splits
    and manifest (with its provenance) exactly as the pipeline writes them. Never modified by a test."""
    base = tmp_path_factory.mktemp("etl")
    write_dataset(base / "raw", seed=1, minutes=0.25)
    run_etl(base / "raw", base / "warehouse")
    return base / "warehouse"


@pytest.fixture
def etl_warehouse(etl_warehouse_master, tmp_path) -> Path:
    """A private copy of :func:`etl_warehouse_master`."""
    root = tmp_path / "etl-warehouse"
    shutil.copytree(etl_warehouse_master, root, symlinks=True)
    return root


@pytest.fixture
def sim_warehouse(sim_warehouse_master, tmp_path) -> Path:
    """A private copy (tests write models/, reports/ and eval.duckdb into it)."""
    root = tmp_path / "warehouse"
    shutil.copytree(sim_warehouse_master, root, symlinks=True)
    return root
