"""Tests of results.bootstrap: percentile intervals drawn as scipy.stats.bootstrap draws,
checked by hand, and the IQM against scipy's trimmed mean."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from results import bootstrap


def test_bootstrap_ci_covers_true_mean_at_nominal_rate():
  rng = np.random.default_rng(12345)
  trials, hits = 200, 0
  for _ in range(trials):
    x = rng.normal(3.0, 2.0, size=30)
    lo, hi = bootstrap.bootstrap_ci_mean(x, n_resamples=1000, rng=rng)
    hits += lo <= 3.0 <= hi
  assert 0.90 <= hits / trials <= 0.99, hits / trials


def test_bootstrap_columns_share_resamples_and_match_scalar():
  rng = np.random.default_rng(0)
  x = rng.normal(size=20)
  lo, hi = bootstrap.bootstrap_ci_mean_columns(np.stack([x, x + 5], axis=1),
                                               n_resamples=2000, rng=7)
  assert hi[1] - lo[1] == pytest.approx(hi[0] - lo[0])
  assert lo[1] - lo[0] == pytest.approx(5.0)
  assert bootstrap.bootstrap_ci_mean(x, n_resamples=2000, rng=7) == pytest.approx(
      (lo[0], hi[0]))
  assert lo[0] < x.mean() < hi[0]


def _percentile_bootstrap_by_hand(strata, statistic, n_resamples, seed):
  """Efron & Tibshirani's percentile interval, resampling each stratum as scipy does:
  one rng.integers(0, n, (n_resamples, n)) draw per stratum, in order."""
  gen = np.random.default_rng(seed)
  resampled = [s[gen.integers(0, s.size, size=(n_resamples, s.size))] for s in strata]
  boot = statistic(np.concatenate(resampled, axis=1), axis=-1)
  return np.quantile(boot, [0.025, 0.975])


def test_bootstrap_ci_is_the_percentile_interval_of_the_resampled_means():
  """Percentile (not BCa or basic) intervals, drawn as scipy.bootstrap.bootstrap draws."""
  rng = np.random.default_rng(4)
  for n in (2, 3, 7, 40):
    x = rng.lognormal(2.0, 1.5, size=n)  # skewed: BCa and basic would move the bounds
    by_hand = _percentile_bootstrap_by_hand([x], np.mean, 3000, 11)
    assert bootstrap.bootstrap_ci_mean(x, n_resamples=3000, rng=11) == pytest.approx(
        tuple(by_hand), rel=1e-12)
  x = rng.lognormal(2.0, 1.5, size=15)
  lo, hi = bootstrap.bootstrap_ci_mean(x, confidence=0.8, n_resamples=3000, rng=2)
  gen = np.random.default_rng(2)
  boot = x[gen.integers(0, x.size, size=(3000, x.size))].mean(axis=1)
  assert (lo, hi) == pytest.approx(tuple(np.quantile(boot, [0.1, 0.9])), rel=1e-12)


def test_bootstrap_of_two_runs_is_their_range_and_of_one_the_run():
  # 2 runs: each extreme alone is 1/4 of the resamples, so the 2.5% and 97.5%
  # quantiles are the two runs (to rounding).
  assert bootstrap.bootstrap_ci_mean([0.1, 0.7]) == pytest.approx((0.1, 0.7), rel=1e-12)
  assert bootstrap.bootstrap_ci_mean([3.5]) == (3.5, 3.5)
  lo, hi = bootstrap.bootstrap_ci_mean_columns(np.array([[1.0, -2.0]]))
  np.testing.assert_array_equal(np.r_[lo, hi], [1.0, -2.0, 1.0, -2.0])
  assert bootstrap.stratified_bootstrap_ci([[3.5]]) == (3.5, 3.5, 3.5)


def test_bootstrap_columns_in_batches_share_each_row_resample(monkeypatch):
  """A band too large for one batch: each column's interval is its percentile
  interval over the same row resamples, drawn batch after batch."""
  rng = np.random.default_rng(8)
  values = rng.normal(size=(6, 7))
  monkeypatch.setattr(bootstrap, '_BATCH_VALUES', 6 * 7 * 10)  # batches of 10 resamples
  lo, hi = bootstrap.bootstrap_ci_mean_columns(values, n_resamples=200, rng=3)
  gen = np.random.default_rng(3)
  idx = np.concatenate([gen.integers(0, 6, size=(10, 6)) for _ in range(20)])
  boot = values[idx].mean(axis=1)  # (200, 7)
  np.testing.assert_allclose(np.stack([lo, hi]), np.quantile(boot, [0.025, 0.975], axis=0),
                             rtol=1e-12)


def test_bootstrap_ci_rejects_bad_input():
  with pytest.raises(ValueError, match='empty'):
    bootstrap.bootstrap_ci_mean([])
  with pytest.raises(ValueError, match='confidence'):
    bootstrap.bootstrap_ci_mean([1.0, 2.0], confidence=1.5)
  with pytest.raises(ValueError, match='NaN'):
    bootstrap.bootstrap_ci_mean([1.0, float('nan')])


def test_iqm_known_values():
  # n = 8: drop 2 from each end, mean of (2, 3, 4, 5).
  assert bootstrap.iqm([100.0, 1, 2, 3, 4, 5, 6, -100]) == pytest.approx(3.5)
  # n = 5: floor(1.25) = 1 from each end, mean of (2, 3, 4).
  assert bootstrap.iqm([5.0, 1, 4, 2, 3]) == pytest.approx(3.0)
  # n = 3: nothing dropped.
  assert bootstrap.iqm([1.0, 2, 9]) == pytest.approx(4.0)
  np.testing.assert_allclose(bootstrap.iqm(np.array([[100.0, 1, 2, 3, 4, 5, 6, -100],
                                                     [1.0, 1, 1, 1, 9, 9, 9, 9]])),
                             [3.5, 5.0])


def test_iqm_is_scipys_trimmed_mean():
  rng = np.random.default_rng(6)
  for n in (1, 2, 3, 4, 5, 9, 50, 101):
    x = rng.normal(size=(3, n))
    np.testing.assert_allclose(bootstrap.iqm(x), scipy_stats.trim_mean(x, 0.25, axis=-1),
                               rtol=1e-15)
  with pytest.raises(ValueError, match='empty'):
    bootstrap.iqm([])


def test_stratified_bootstrap_resamples_each_stratum_by_itself():
  rng = np.random.default_rng(9)
  strata = [rng.normal(0, 1, 8), rng.normal(5, 3, 5)]
  point, lo, hi = bootstrap.stratified_bootstrap_ci(strata, bootstrap.iqm, n_resamples=2000,
                                                    rng=4)
  assert point == pytest.approx(scipy_stats.trim_mean(np.concatenate(strata), 0.25))
  assert (lo, hi) == pytest.approx(
      tuple(_percentile_bootstrap_by_hand(strata, bootstrap.iqm, 2000, 4)), rel=1e-12)
  # A stratum of one value enters every resample as itself and draws nothing.
  point, lo, hi = bootstrap.stratified_bootstrap_ci([[100.0]] + strata, np.mean,
                                                    n_resamples=2000, rng=4)
  by_hand = _percentile_bootstrap_by_hand(strata, lambda a, axis: (
      a.sum(axis=axis) + 100.0) / 14, 2000, 4)
  assert (lo, hi) == pytest.approx(tuple(by_hand), rel=1e-12)


def test_stratified_bootstrap_keeps_strata_sizes():
  # Two constant strata: every stratified resample has five 0s and five 10s,
  # so the interval of the pooled mean is exactly 5; an unstratified bootstrap
  # of the pooled sample would spread.
  point, lo, hi = bootstrap.stratified_bootstrap_ci(
      [np.zeros(5), np.full(5, 10.0)], statistic=np.mean, n_resamples=500)
  assert (point, lo, hi) == (5.0, 5.0, 5.0)
  lo_u, hi_u = bootstrap.bootstrap_ci_mean(
      np.r_[np.zeros(5), np.full(5, 10.0)], n_resamples=500)
  assert hi_u - lo_u > 2.0


def test_describe_fields():
  d = bootstrap.describe([1.0, 2.0, 3.0, 4.0, 10.0], n_resamples=500)
  assert d['n'] == 5 and d['mean'] == 4.0 and d['median'] == 3.0
  assert d['std'] == pytest.approx(math.sqrt(50 / 4))  # deviations -3,-2,-1,0,6
  assert d['iqm'] == pytest.approx(3.0)
  assert d['mean_ci_low'] < d['mean'] < d['mean_ci_high']
