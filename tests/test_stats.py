"""Tests of results.stats against scipy and hand-computed answers."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from results import stats


def _samples(seed=0):
  rng = np.random.default_rng(seed)
  return rng.normal(1.0, 1.0, 12), rng.normal(0.2, 2.5, 9)


def test_student_and_welch_match_scipy():
  x, y = _samples()
  ref_s = scipy_stats.ttest_ind(x, y, equal_var=True)
  ref_w = scipy_stats.ttest_ind(x, y, equal_var=False)
  assert stats.student_t(x, y) == pytest.approx(
      (ref_s.statistic, ref_s.pvalue), rel=1e-12)
  assert stats.welch_t(x, y) == pytest.approx(
      (ref_w.statistic, ref_w.pvalue), rel=1e-12)
  # Student and Welch differ when variances and sizes differ.
  assert stats.student_t(x, y)[1] != pytest.approx(stats.welch_t(x, y)[1])


def test_student_t_hand_computed():
  x = np.array([1.0, 2.0, 3.0, 4.0])
  y = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
  # Pooled variance: (3 * 5/3 + 4 * 10) / 7 = 45 / 7.
  sp2 = 45.0 / 7.0
  t = (2.5 - 6.0) / math.sqrt(sp2 * (1 / 4 + 1 / 5))
  p = 2 * scipy_stats.t.sf(abs(t), df=7)
  assert stats.student_t(x, y) == pytest.approx((t, p), rel=1e-12)
  # Welch: Satterthwaite degrees of freedom.
  vx, vy = (5 / 3) / 4, 10.0 / 5
  tw = (2.5 - 6.0) / math.sqrt(vx + vy)
  df = (vx + vy) ** 2 / (vx ** 2 / 3 + vy ** 2 / 4)
  assert stats.welch_t(x, y) == pytest.approx(
      (tw, 2 * scipy_stats.t.sf(abs(tw), df)), rel=1e-12)


def test_holm_hand_computed():
  # Sorted: 0.005*4=0.02, 0.01*3=0.03, 0.03*2=0.06, 0.04*1=0.04 -> 0.06.
  p = [0.01, 0.04, 0.03, 0.005]
  np.testing.assert_allclose(stats.holm(p), [0.03, 0.06, 0.06, 0.02])
  np.testing.assert_allclose(stats.holm([0.5, 0.6]), [1.0, 1.0])  # capped
  np.testing.assert_allclose(stats.holm([0.2]), [0.2])
  out = stats.holm([0.01, float('nan'), 0.02])
  assert math.isnan(out[1])
  np.testing.assert_allclose(out[[0, 2]], [0.02, 0.02])


def test_holm_properties_random():
  rng = np.random.default_rng(3)
  for _ in range(20):
    p = rng.uniform(0, 0.2, size=rng.integers(1, 8))
    adj = stats.holm(p)
    assert np.all(adj >= p - 1e-15) and np.all(adj <= 1)
    order = np.argsort(p)
    assert np.all(np.diff(adj[order]) >= -1e-15)  # monotone in raw p
    # Rejections at 0.05 equal the sequential procedure's.
    m, reject = p.size, np.zeros(p.size, bool)
    for i, j in enumerate(order):
      if p[j] <= 0.05 / (m - i):
        reject[j] = True
      else:
        break
    np.testing.assert_array_equal(adj <= 0.05, reject)


def test_holm_rejects_bad_pvalues():
  with pytest.raises(ValueError, match=r'\[0, 1\]'):
    stats.holm([0.1, 1.5])


def test_bootstrap_ci_covers_true_mean_at_nominal_rate():
  rng = np.random.default_rng(12345)
  trials, hits = 200, 0
  for _ in range(trials):
    x = rng.normal(3.0, 2.0, size=30)
    lo, hi = stats.bootstrap_ci_mean(x, n_resamples=1000, rng=rng)
    hits += lo <= 3.0 <= hi
  assert 0.90 <= hits / trials <= 0.99, hits / trials


def test_bootstrap_columns_share_resamples_and_match_scalar():
  rng = np.random.default_rng(0)
  x = rng.normal(size=20)
  lo, hi = stats.bootstrap_ci_mean_columns(np.stack([x, x + 5], axis=1),
                                           n_resamples=2000, rng=7)
  assert hi[1] - lo[1] == pytest.approx(hi[0] - lo[0])
  assert lo[1] - lo[0] == pytest.approx(5.0)
  assert stats.bootstrap_ci_mean(x, n_resamples=2000, rng=7) == pytest.approx(
      (lo[0], hi[0]))
  assert lo[0] < x.mean() < hi[0]


def test_bootstrap_ci_rejects_bad_input():
  with pytest.raises(ValueError, match='empty'):
    stats.bootstrap_ci_mean([])
  with pytest.raises(ValueError, match='confidence'):
    stats.bootstrap_ci_mean([1.0, 2.0], confidence=1.5)
  with pytest.raises(ValueError, match='NaN'):
    stats.bootstrap_ci_mean([1.0, float('nan')])


@pytest.mark.parametrize('n', [1, 2, 3, 4, 5, 8, 10, 11, 100])
def test_iqm_matches_scipy_trim_mean(n):
  x = np.random.default_rng(n).exponential(size=n)
  assert stats.iqm(x) == pytest.approx(scipy_stats.trim_mean(x, 0.25))
  m = np.random.default_rng(n + 1).normal(size=(4, n))
  np.testing.assert_allclose(stats.iqm(m, axis=-1),
                             scipy_stats.trim_mean(m, 0.25, axis=1))


def test_iqm_known_value():
  assert stats.iqm([100.0, 1, 2, 3, 4, 5, 6, -100]) == pytest.approx(3.5)


def test_stratified_bootstrap_keeps_strata_sizes():
  # Two constant strata: every stratified resample has five 0s and five 10s,
  # so the interval of the pooled mean is exactly 5; an unstratified bootstrap
  # of the pooled sample would spread.
  point, lo, hi = stats.stratified_bootstrap_ci(
      [np.zeros(5), np.full(5, 10.0)], statistic=np.mean, n_resamples=500)
  assert (point, lo, hi) == (5.0, 5.0, 5.0)
  lo_u, hi_u = stats.bootstrap_ci_mean(
      np.r_[np.zeros(5), np.full(5, 10.0)], n_resamples=500)
  assert hi_u - lo_u > 2.0


def test_stratified_bootstrap_iqm_interval_contains_point():
  x = np.random.default_rng(5).normal(10, 3, 40)
  point, lo, hi = stats.stratified_bootstrap_ci([x], n_resamples=2000)
  assert point == pytest.approx(scipy_stats.trim_mean(x, 0.25))
  assert lo < point < hi


def test_hedges_g():
  x, y = _samples(1)
  nx, ny = x.size, y.size
  df = nx + ny - 2
  sp = math.sqrt(((nx - 1) * x.var(ddof=1) + (ny - 1) * y.var(ddof=1)) / df)
  d = (x.mean() - y.mean()) / sp
  g = stats.hedges_g(x, y)
  # The common approximation of the exact correction.
  assert g == pytest.approx(d * (1 - 3 / (4 * df - 1)), rel=1e-3)
  assert abs(g) < abs(d)
  assert stats.hedges_g(y, x) == pytest.approx(-g)
  # Exact J(df) for df = 2: Gamma(1) / (1 * Gamma(1/2)) = 1 / sqrt(pi).
  assert stats.hedges_g([0.0, 2.0], [1.0, 3.0]) == pytest.approx(
      (-1 / math.sqrt(2)) / math.sqrt(math.pi))


def test_probability_of_improvement():
  assert stats.probability_of_improvement([2.0, 3.0], [2.0]) == 0.75  # (½ + 1) / 2
  assert stats.probability_of_improvement([1.0, 2.0], [2.0]) == 0.25
  x, y = np.array([1, 2, 2, 3, 5.0]), np.array([2, 2, 4, 0.0])
  u = scipy_stats.mannwhitneyu(x, y).statistic
  assert stats.probability_of_improvement(x, y) == pytest.approx(
      u / (x.size * y.size))
  assert (stats.probability_of_improvement(x, y)
          + stats.probability_of_improvement(y, x)) == pytest.approx(1.0)


def test_describe_and_compare():
  x, y = _samples(2)
  d = stats.describe(x, n_resamples=500)
  assert d['n'] == x.size and d['mean'] == pytest.approx(x.mean())
  assert d['std'] == pytest.approx(x.std(ddof=1))
  assert d['median'] == pytest.approx(np.median(x))
  assert d['mean_ci_low'] < d['mean'] < d['mean_ci_high']
  assert d['iqm_ci_low'] <= d['iqm'] <= d['iqm_ci_high']
  c = stats.compare(x, y)
  assert c['p_student'] == pytest.approx(
      scipy_stats.ttest_ind(x, y).pvalue, rel=1e-12)
  assert set(c) == {'t_student', 'p_student', 't_welch', 'p_welch',
                    'hedges_g', 'prob_improvement'}
