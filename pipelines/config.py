"""Options of the ngsim-etl flow. Defaults reproduce the reference preprocessing; every deviation is an
explicit, named option (spec section 10)."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class EtlConfig:
    max_reject_fraction: float = 0.0
    """Combined CSV only: the fraction of unparsable rows tolerated; FHWA-layout files tolerate none."""
    protocol: str = "reference"
    """Sample eligibility: 'reference' = preprocess_data.m (3 s history, >= 1 future step)."""

    def as_dict(self) -> dict:
        return asdict(self)


DEFAULT_WAREHOUSE = "warehouse"
"""The warehouse folder every command uses unless told otherwise (relative to the working directory)."""
DEFAULT_RAW = "warehouse/raw"
"""The raw folder of `ngsim etl`, `ngsim synth` and `ngsim serve` unless told otherwise."""
