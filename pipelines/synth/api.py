"""simulate_period: one period's rows in memory (write_dataset, which writes files, is in pipelines.synth.cli)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import polars as pl

from pipelines.synth.frame import DEFAULT_NOISE_FT, build_frame
from pipelines.synth.sim import Simulation
from pipelines.synth.sites import get_period

from pipelines.synth.writers import FORMATS

__all__ = ["FORMATS", "period_seed", "simulate_period", "simulate_periods"]


def period_seed(seed: int, site: str, period: int) -> int:
    """The seed of one period, derived from the dataset seed (each of the six files gets its own stream)."""
    dataset_id = get_period(site, period)[1].dataset_id
    return (seed * 1_000_003 + dataset_id * 7919) % (2**63)


def simulate_period(site: str, period: int, minutes: float, seed: int, noise_ft: float = DEFAULT_NOISE_FT,
                    progress: Callable[[float], None] | None = None) -> pl.DataFrame:
    """Simulate one NGSIM period and return its rows as the 18 FHWA columns (schemas.raw.SOURCE_COLUMNS names,
    Polars types of the DuckDB types), sorted by vehicle_id then frame_id. Deterministic for (site, period,
    minutes, seed, noise_ft). `minutes` is the length of the recording window (NGSIM files are 15)."""
    if minutes <= 0:
        raise ValueError(f"minutes must be positive, got {minutes}")
    if noise_ft < 0:
        raise ValueError(f"noise_ft must be >= 0, got {noise_ft}")
    return simulate_periods([(site, period, seed)], minutes, noise_ft, progress)[0]


def simulate_periods(jobs: list[tuple[str, int, int]], minutes: float, noise_ft: float = DEFAULT_NOISE_FT,
                     progress: Callable[[float], None] | None = None) -> list[pl.DataFrame]:
    """Several (site, period, seed) simulated together in one vectorised run; each result is identical to
    simulate_period's for the same arguments."""
    specs = [(*get_period(site, period), seed) for site, period, seed in jobs]
    traces = Simulation(specs, minutes).run(progress)
    return [build_frame(tr, s, p, noise_ft, seed) for tr, (s, p, seed) in zip(traces, specs)]
