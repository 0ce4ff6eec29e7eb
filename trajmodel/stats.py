"""Confidence intervals for the benchmark: a cluster bootstrap over test vehicles, with the training seeds.

Why clusters: the samples of one vehicle are 0.1 s apart and overlap in history and future, so their errors are
strongly correlated; resampling samples as if independent gives intervals far too narrow. The unit resampled is
the test vehicle (dataset, vehicle id): a replicate draws as many vehicles as the test split has, with
replacement, and keeps all samples of each drawn vehicle.

Every statistic here is a ratio of sums over samples (RMSE = sqrt(sum of squared errors / count); ADE, FDE, the
rates of a breakdown = sum / count), so a run is reduced once to per-vehicle sums and a replicate is a weighted sum
over vehicles (weights = how often each vehicle was drawn): ``(B, C) @ (C, ...)``.

Seeds (several training runs of one model): the point estimate is the mean over seeds of each seed's statistic.
Its interval resamples the seeds too (a replicate averages K seeds drawn with replacement, on the same drawn
vehicles), so it covers both the test sample and the training run's randomness. A paired difference between two
models uses the same drawn vehicles for both (the samples are paired) and draws each model's seeds
independently (they are separate training runs). Intervals are percentile intervals (2.5 %, 97.5 %).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

DEFAULT_BOOT = 1000
LEVEL = 0.95


def cluster_codes(keys: np.ndarray) -> tuple[np.ndarray, int]:
    """(cluster number 0..C-1 of each sample, C) from any per-sample cluster key."""
    uniq, codes = np.unique(np.asarray(keys), return_inverse=True)
    return codes.astype(np.int64), int(uniq.size)


def cluster_sums(values: np.ndarray, codes: np.ndarray, n_clusters: int) -> np.ndarray:
    """Per-cluster sums of ``values`` (N, ...) -> (C, ...) float64."""
    values = np.asarray(values, dtype=np.float64)
    flat = values.reshape(values.shape[0], -1)
    out = np.zeros((n_clusters, flat.shape[1]), np.float64)
    np.add.at(out, codes, flat)
    return out.reshape((n_clusters, *values.shape[1:]))


def vehicle_weights(n_clusters: int, n_boot: int = DEFAULT_BOOT, seed: int = 0) -> np.ndarray:
    """(n_boot, C) how often each cluster is drawn in each replicate (C draws with replacement)."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_clusters, np.full(n_clusters, 1.0 / n_clusters), size=n_boot).astype(np.float64)


def seed_draws(n_seeds: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(n_boot, K) seed indices drawn with replacement (all zeros for one seed)."""
    return rng.integers(0, n_seeds, size=(n_boot, n_seeds))


def _ratio(num: np.ndarray, den: np.ndarray, root: bool) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return np.sqrt(r) if root else r


@dataclass
class Estimate:
    """Point estimate (mean over seeds), percentile CI, the spread over seeds (sample SD; 0 for one seed), and
    the replicates (kept for paired differences)."""

    value: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seed_sd: np.ndarray
    replicates: np.ndarray  # (B, ...)


def per_seed(num: np.ndarray, den: np.ndarray, root: bool) -> np.ndarray:
    """The statistic of each seed on the full test set: num (K, C, ...), den (C, ...) -> (K, ...)."""
    return _ratio(num.sum(1), den.sum(0)[None], root)


def replicates(num: np.ndarray, den: np.ndarray, weights: np.ndarray, draws: np.ndarray, root: bool) -> np.ndarray:
    """(B, ...) bootstrap replicates of the seed-mean statistic: num (K, C, ...), den (C, ...), weights (B, C),
    draws (B, K) the seeds averaged in each replicate."""
    k, c = num.shape[:2]
    tail = num.shape[2:]
    w_num = np.einsum("bc,kcx->kbx", weights, num.reshape(k, c, -1))  # (K, B, X)
    w_den = weights @ den.reshape(c, -1)  # (B, X)
    stat = _ratio(w_num, w_den[None], root)  # (K, B, X)
    b = weights.shape[0]
    picked = stat[draws.T, np.arange(b)[None, :]]  # (K, B, X): seed draws[b, j] for replicate b
    rep = picked.mean(0)  # NaN where a group has no sample in the drawn vehicles
    return rep.reshape((b, *tail))


def interval(rep: np.ndarray, level: float = LEVEL) -> tuple[np.ndarray, np.ndarray]:
    lo = (1 - level) / 2
    with warnings.catch_warnings():  # all-NaN columns (a group without samples) give NaN, as they should
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanquantile(rep, lo, axis=0), np.nanquantile(rep, 1 - lo, axis=0)


def estimate(num: np.ndarray, den: np.ndarray, weights: np.ndarray, *, root: bool, seed: int = 0,
             level: float = LEVEL) -> Estimate:
    """Seed-mean statistic with its cluster-and-seed bootstrap interval (see the module docstring)."""
    num = np.asarray(num, np.float64)
    den = np.asarray(den, np.float64)
    each = per_seed(num, den, root)
    draws = seed_draws(num.shape[0], weights.shape[0], np.random.default_rng(seed))
    rep = replicates(num, den, weights, draws, root)
    low, high = interval(rep, level)
    sd = each.std(0, ddof=1) if num.shape[0] > 1 else np.zeros(each.shape[1:])
    return Estimate(value=each.mean(0), low=low, high=high, seed_sd=sd, replicates=rep)


@dataclass
class Difference:
    """a - b: the difference of the point estimates, its paired-bootstrap CI, and whether the CI excludes 0."""

    value: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @property
    def significant(self) -> np.ndarray:
        return (self.low > 0) | (self.high < 0)


def difference(a: Estimate, b: Estimate, level: float = LEVEL) -> Difference:
    """Paired difference of two estimates made with the SAME vehicle weights (and independent seed draws)."""
    if a.replicates.shape != b.replicates.shape:
        raise ValueError("paired difference: the two estimates have different replicate shapes")
    low, high = interval(a.replicates - b.replicates, level)
    return Difference(value=a.value - b.value, low=low, high=high)
