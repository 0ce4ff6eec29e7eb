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
    allow_partial: bool = False
    """Publish even when fewer than the six datasets, or fewer than the published warehouse has, are present."""
    strict: bool = False
    """Refuse suspicious raw data (pipelines.audit) instead of counting it in the report."""

    def as_dict(self) -> dict:
        """The options that change what is built (they enter the step keys and the data version); the run's
        guards (:data:`GUARDS`) do not."""
        return {k: v for k, v in asdict(self).items() if k not in GUARDS}


GUARDS = ("allow_partial", "strict")
"""EtlConfig fields that only decide whether a run may go on, never what it builds."""


DEFAULT_WAREHOUSE = "warehouse"
"""The warehouse folder every command uses unless told otherwise (relative to the working directory)."""
DEFAULT_RAW = "warehouse/raw"
"""The raw folder of `ngsim etl`, `ngsim synth` and `ngsim serve` unless told otherwise."""
