"""Every stage agrees with the per-row oracle (tests/stages/oracle.py), row for row: labels, the 39 grid ids,
split and eligibility, on random lattice traffic and on simulator output."""

from __future__ import annotations

import polars as pl
import pytest

from pipelines.synth import simulate_period
from tests.stages.helpers import mismatches, run_stages
from tests.stages.scenarios import random_traffic


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_lattice_traffic_matches_oracle(tmp_path, seed):
    rows = random_traffic(seed, datasets=(1, 2, 4, 6) if seed == 2 else (1, 4))
    reports = run_stages(tmp_path / "w.duckdb", rows)
    assert reports["staging"].rows_in - reports["staging"].rows_out == 25  # the appended exact copies
    assert reports["samples"].rows_out > 0
    problems = mismatches(tmp_path / "w.duckdb", rows)
    assert problems == [], "\n".join(problems[:20])


def test_simulator_output_matches_oracle(tmp_path):
    parts = []
    for site, ds in (("us-101", 1), ("i-80", 4)):
        parts.append(simulate_period(site, 0, 0.5, 7).with_columns(dataset_id=pl.lit(ds, pl.Int8)))
    rows = pl.concat(parts).with_columns(
        line_number=(pl.int_range(pl.len()).over("dataset_id") + 1).cast(pl.Int32)
    )
    reports = run_stages(tmp_path / "w.duckdb", rows)
    assert reports["samples"].rows_out > 1000
    assert reports["neighbour grid"].notes["occupied grid cells"] > 0
    problems = mismatches(tmp_path / "w.duckdb", rows)
    assert problems == [], "\n".join(problems[:20])
