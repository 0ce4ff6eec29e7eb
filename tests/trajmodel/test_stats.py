"""The cluster bootstrap of trajmodel.stats on synthetic cases whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from trajmodel import stats


def _clustered_errors(rng, n_clusters=40, size=30, between=1.0, within=0.3):
    """Per-sample errors with a strong per-cluster component: e = u_c + eps, u ~ N(0, between^2),
    eps ~ N(0, within^2); cluster sizes vary. The population RMSE is sqrt(between^2 + within^2)."""
    sizes = rng.integers(size // 2, size * 3 // 2, n_clusters)
    codes = np.repeat(np.arange(n_clusters), sizes)
    e = rng.normal(0, between, n_clusters)[codes] + rng.normal(0, within, codes.size)
    return e, codes


def _rmse_interval(e, codes, n_clusters, weights):
    sq = stats.cluster_sums((e**2)[:, None], codes, n_clusters)[None]  # one seed
    cnt = stats.cluster_sums(np.ones((e.size, 1)), codes, n_clusters)
    return stats.estimate(sq, cnt, weights, root=True)


def test_cluster_bootstrap_covers_the_true_rmse_and_a_per_sample_bootstrap_does_not():
    rng = np.random.default_rng(1)
    truth = np.sqrt(1.0**2 + 0.3**2)
    reps, hit_cluster, hit_naive = 200, 0, 0
    for r in range(reps):
        e, codes = _clustered_errors(rng)
        c = 40
        est = _rmse_interval(e, codes, c, stats.vehicle_weights(c, 400, seed=r))
        hit_cluster += bool(est.low[0] <= truth <= est.high[0])
        each = np.arange(e.size)  # every sample its own cluster: the mistake the cluster bootstrap avoids
        naive = _rmse_interval(e, each, e.size, stats.vehicle_weights(e.size, 400, seed=r))
        hit_naive += bool(naive.low[0] <= truth <= naive.high[0])
    # 95 % nominal; with 40 clusters the percentile interval is a little narrow; binomial sd over 200 reps ~ 1.5 %
    assert 0.88 <= hit_cluster / reps <= 0.99
    assert hit_naive / reps < 0.6


def test_bootstrap_standard_error_of_a_cluster_mean_matches_the_analytic_one():
    # equal cluster sizes, values constant within a cluster: the mean's SE is sd(cluster values) / sqrt(C)
    rng = np.random.default_rng(2)
    c, size = 200, 10
    vals = rng.normal(5.0, 2.0, c)
    codes = np.repeat(np.arange(c), size)
    num = stats.cluster_sums(vals[codes][:, None], codes, c)[None]
    den = stats.cluster_sums(np.ones((codes.size, 1)), codes, c)
    est = stats.estimate(num, den, stats.vehicle_weights(c, 4000, seed=0), root=False)
    assert est.value[0] == pytest.approx(vals.mean())
    se = est.replicates[:, 0].std()
    assert se == pytest.approx(vals.std() / np.sqrt(c), rel=0.06)


def _two_models(rng, scale_b, n_clusters=60):
    """Errors of two models on the same samples: a = u_c + eps_a, b = scale_b * u_c + eps_b, with the per-vehicle
    component u shared (the samples are paired) and independent per-sample noise of the same spread; for
    scale_b = 1 the two models' population RMSE are equal."""
    sizes = rng.integers(15, 45, n_clusters)
    codes = np.repeat(np.arange(n_clusters), sizes)
    u = rng.normal(0, 1.0, n_clusters)[codes]
    a = u + rng.normal(0, 0.3, codes.size)
    b = scale_b * u + rng.normal(0, 0.3, codes.size)
    w = stats.vehicle_weights(n_clusters, 500, seed=int(rng.integers(1 << 30)))
    cnt = stats.cluster_sums(np.ones((codes.size, 1)), codes, n_clusters)
    est = [stats.estimate(stats.cluster_sums((x**2)[:, None], codes, n_clusters)[None], cnt, w, root=True, seed=i)
           for i, x in enumerate((a, b))]
    return stats.difference(est[1], est[0]), est


def test_paired_difference_finds_a_real_gap_that_unpaired_intervals_would_miss():
    rng = np.random.default_rng(3)
    d, (a, b) = _two_models(rng, scale_b=1.05)  # b is 5 % worse on every vehicle
    assert d.value[0] > 0 and d.low[0] > 0 and bool(d.significant[0])
    # unpaired, the two intervals overlap: the gap is smaller than the vehicle-to-vehicle spread
    assert a.high[0] > b.low[0]


def test_paired_difference_of_equal_models_is_rarely_significant():
    rng = np.random.default_rng(4)
    sig = 0
    for _ in range(100):
        d, _ = _two_models(rng, scale_b=1.0)  # no real difference
        sig += bool(d.significant[0])
        assert d.low[0] <= d.high[0]
    assert sig / 100 <= 0.12  # nominal 5 %


def test_seed_mean_and_its_interval_include_the_seed_spread():
    # three seeds whose RMSE differ much more than the test-sample noise: the interval must cover all three
    rng = np.random.default_rng(5)
    c = 400
    e, codes = _clustered_errors(rng, n_clusters=c, between=0.2, within=0.05)
    cnt = stats.cluster_sums(np.ones((e.size, 1)), codes, c)
    sq = np.stack([stats.cluster_sums(((e * s) ** 2)[:, None], codes, c) for s in (1.0, 1.5, 2.0)])
    est = stats.estimate(sq, cnt, stats.vehicle_weights(c, 1000, seed=0), root=True)
    each = stats.per_seed(sq, cnt, root=True)[:, 0]
    assert est.value[0] == pytest.approx(each.mean())
    assert est.seed_sd[0] == pytest.approx(each.std(ddof=1))
    one = stats.estimate(sq[1:2], cnt, stats.vehicle_weights(c, 1000, seed=0), root=True)
    assert (est.high[0] - est.low[0]) > 3 * (one.high[0] - one.low[0])
