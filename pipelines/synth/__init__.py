"""`ngsim synth`: a microscopic traffic simulator that writes NGSIM-format US-101 and I-80 data.

The embedded default data source of the project: real NGSIM files are too large to ship, so the ETL and the
models run on simulated traffic in the exact formats of the real downloads. See :mod:`pipelines.synth.sim` for
the traffic model, :mod:`pipelines.synth.frame` for the data conventions and :mod:`pipelines.synth.writers`
for the three file layouts. Calibration targets: ``shared/spec/ngsim-traffic-facts.md``.

Python API::

    simulate_period(site, period, minutes, seed, noise_ft=DEFAULT_NOISE_FT) -> polars.DataFrame  # one file's rows
    write_dataset(out, seed=0, minutes=15.0, fmt="fhwa-txt", noise_ft=DEFAULT_NOISE_FT, progress=False) -> list[Path]
"""

from __future__ import annotations

from pipelines.synth.api import FORMATS, period_seed, simulate_period
from pipelines.synth.cli import write_dataset
from pipelines.synth.frame import SCHEMA
from pipelines.synth.sites import SITES, get_period

__all__ = ["FORMATS", "SCHEMA", "SITES", "get_period", "period_seed", "simulate_period", "write_dataset"]
