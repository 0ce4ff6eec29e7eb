"""Fixtures of the reliability tests: the simulator's six files (small) and a warehouse the real ETL built from
them, made once per session; tests that change a warehouse work on a copy (:func:`warehouse_copy`)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest


SIM_MINUTES = 0.05
SIM_SEED = 5
VEHICLE_STRIDE = 4


@pytest.fixture(scope="session")
def sim_output(tmp_path_factory) -> Path:
    """What `ngsim synth` writes (six fhwa-txt files and its sidecar, seed 5, 0.05 min each), once a session."""
    from pipelines.synth import write_dataset

    out = tmp_path_factory.mktemp("reliab-synth") / "raw"
    write_dataset(out, seed=SIM_SEED, minutes=SIM_MINUTES)
    return out


@pytest.fixture(scope="session")
def sim_raw(sim_output, tmp_path_factory) -> Path:
    """``sim_output`` with every fourth vehicle kept (a thinner road, a faster ETL) and the sidecar copied:
    files edited after the simulator wrote them, so their provenance is "real"."""
    out = tmp_path_factory.mktemp("reliab-raw") / "raw"
    out.mkdir()
    for src in sorted(sim_output.iterdir()):
        if src.suffix == ".txt":
            lines = src.read_text().splitlines(keepends=True)
            (out / src.name).write_text("".join(l for l in lines if int(l.split(None, 1)[0]) % VEHICLE_STRIDE == 0))
        else:
            shutil.copy(src, out / src.name)
    return out


@pytest.fixture(scope="session")
def built_warehouse(sim_raw, tmp_path_factory, code_root) -> Path:
    """A warehouse built by the plain ETL runner from ``sim_raw``; never modified by a test."""
    from pipelines.config import EtlConfig
    from pipelines.etl import run_sequence

    wh = tmp_path_factory.mktemp("reliab-wh") / "warehouse"
    run_sequence(sim_raw, wh, EtlConfig(), code_root=code_root)
    return wh


@pytest.fixture
def warehouse_copy(built_warehouse, tmp_path) -> Path:
    return Path(shutil.copytree(built_warehouse, tmp_path / "warehouse"))


def tree_hashes(root: Path) -> dict[str, str]:
    """sha256 of every file under ``root`` (the writer-lock files of .build excepted), by relative path."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.endswith(".lock")}
