"""Tests of results.stats and results.power against published and hand-computed values.

The published values are R's outputs for its built-in ``sleep`` data (Cushny and
Peebles 1905, as used by Student 1908), widely reproduced:

  t.test(extra ~ group, data = sleep, var.equal = TRUE)
      t = -1.8608, df = 18, p-value = 0.07919
  t.test(extra ~ group, data = sleep)
      t = -1.8608, df = 17.776, p-value = 0.07939, 95% CI -3.3654832 0.2054832
  wilcox.test(extra ~ group, data = sleep)
      W = 25.5, p-value = 0.06933   (normal approximation, ties, continuity)
  t.test(extra ~ group, data = sleep, var.equal = TRUE)
      95% CI -3.363874 0.203874
  power.t.test(delta = 0.5, sd = 1, power = 0.8)      n = 63.76576
  power.t.test(n = 30, delta = 2, sd = 2)             power = 0.9677083
  pwr::pwr.t.test(d = 0.2, power = 0.8)               n = 393.4057
  pwr::pwr.t.test(d = 0.6, power = 0.8)               n = 44.58577

Proportions: Newcombe, R. G. (1998a), Two-sided confidence intervals for the single
proportion: comparison of seven methods, Statistics in Medicine 17, 857-872, Table I,
method 3 (Wilson's score interval); and Newcombe (1998b), Interval estimation for the
difference between independent proportions: comparison of eleven methods, Statistics
in Medicine 17, 873-890, Table II, method 10 (the hybrid score interval).
"""

import itertools
import math
import os

import numpy as np
import pytest

from results import power
from results import stats

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SLEEP_1 = [0.7, -1.6, -0.2, -1.2, -0.1, 3.4, 3.7, 0.8, 0.0, 2.0]
SLEEP_2 = [1.9, 0.8, 1.1, 0.1, -0.1, 4.4, 5.5, 1.6, 4.6, 3.4]


def test_student_and_welch_match_r_on_sleep_data():
  t, p = stats.student_t(SLEEP_1, SLEEP_2)
  assert t == pytest.approx(-1.8608, abs=5e-5)
  assert p == pytest.approx(0.07919, abs=5e-6)
  t, p = stats.welch_t(SLEEP_1, SLEEP_2)
  assert t == pytest.approx(-1.8608, abs=5e-5)
  assert p == pytest.approx(0.07939, abs=5e-6)
  lo, hi = stats.welch_ci(SLEEP_1, SLEEP_2)
  assert (lo, hi) == pytest.approx((-3.3654832, 0.2054832), abs=5e-8)
  # The sign follows mean(x) - mean(y).
  assert stats.student_t(SLEEP_2, SLEEP_1)[0] == pytest.approx(1.8608, abs=5e-5)


def test_student_t_hand_computed():
  x = np.array([1.0, 2.0, 3.0, 4.0])
  y = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
  # Pooled variance: (3 * 5/3 + 4 * 10) / 7 = 45 / 7.
  assert stats.pooled_std(x, y) == pytest.approx(math.sqrt(45 / 7), rel=1e-14)
  t = (2.5 - 6.0) / math.sqrt(45 / 7 * (1 / 4 + 1 / 5))
  assert stats.student_t(x, y)[0] == pytest.approx(t, rel=1e-12)
  # Welch: t with the separate variances.
  tw = (2.5 - 6.0) / math.sqrt((5 / 3) / 4 + 10.0 / 5)
  assert stats.welch_t(x, y)[0] == pytest.approx(tw, rel=1e-12)


def test_mann_whitney_matches_r_on_sleep_data():
  u, p = stats.mann_whitney_u(SLEEP_1, SLEEP_2)
  assert u == 25.5
  assert p == pytest.approx(0.06933, abs=5e-6)


def _exact_two_sided_u_p(x, y):
  """The exact Mann-Whitney p by enumerating every split of the pooled ranks."""
  pooled = list(x) + list(y)
  u_obs = sum((a > b) + 0.5 * (a == b) for a in x for b in y)
  mean_u = len(x) * len(y) / 2
  extreme = total = 0
  for idx in itertools.combinations(range(len(pooled)), len(x)):
    xs = [pooled[i] for i in idx]
    ys = [pooled[i] for i in range(len(pooled)) if i not in idx]
    u = sum((a > b) + 0.5 * (a == b) for a in xs for b in ys)
    extreme += abs(u - mean_u) >= abs(u_obs - mean_u)
    total += 1
  return u_obs, extreme / total


def test_mann_whitney_exact_small_samples_by_enumeration():
  x, y = [19, 22, 16, 29, 24], [20, 11, 17, 12]  # Mann & Whitney's setting, no ties
  u, p = stats.mann_whitney_u(x, y)
  u_ref, p_ref = _exact_two_sided_u_p(x, y)
  assert (u, u_ref) == (17.0, 17.0)
  assert p_ref == pytest.approx(14 / 126)  # 7 splits at least as extreme per tail
  assert p == pytest.approx(p_ref, rel=1e-12)
  # Complete separation, 3 vs 4: U = 0 and p = 2 / C(7, 3) = 2/35.
  u, p = stats.mann_whitney_u([1.1, 2.2, 3.3], [4.4, 5.5, 6.6, 7.7])
  assert u == 0.0 and p == pytest.approx(2 / 35, rel=1e-12)


def test_holm_hand_computed():
  # Sorted: 0.005*4=0.02, 0.01*3=0.03, 0.03*2=0.06, 0.04*1=0.04 -> 0.06.
  p = [0.01, 0.04, 0.03, 0.005]
  np.testing.assert_allclose(stats.holm(p), [0.03, 0.06, 0.06, 0.02])
  np.testing.assert_allclose(stats.holm([0.5, 0.6]), [1.0, 1.0])  # capped
  np.testing.assert_allclose(stats.holm([0.2]), [0.2])
  out = stats.holm([0.01, float('nan'), 0.02])
  assert math.isnan(out[1])
  np.testing.assert_allclose(out[[0, 2]], [0.02, 0.02])


def test_holm_rejections_equal_the_sequential_procedure():
  rng = np.random.default_rng(3)
  for _ in range(20):
    p = rng.uniform(0, 0.2, size=rng.integers(1, 8))
    adj = stats.holm(p)
    assert np.all(adj >= p - 1e-15) and np.all(adj <= 1)
    order = np.argsort(p)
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


def test_power_matches_published_values():
  # R's power.t.test counts only the upper tail (strict = FALSE); we count both,
  # which adds ~1e-7 of power at n ~ 64 and moves n by 1.5e-4. R solves for n with
  # uniroot (tolerance 1.2e-4), so its printed n is good to about 1e-4.
  n, planned = power.runs_for_power(0.5)
  assert n == pytest.approx(63.76576, abs=3e-4) and planned == 64
  n, planned = power.runs_for_power(0.2)
  assert n == pytest.approx(393.4057, abs=1.2e-4) and planned == 394
  assert power.runs_for_power(0.6)[0] == pytest.approx(44.58577, abs=1.2e-4)
  assert power.runs_for_power(0.8)[1] == 26  # Cohen (1988) Table 2.4.1
  assert power.t_test_power(1.0, 30, 30) == pytest.approx(0.9677083, abs=5e-8)
  assert power.t_test_power(0.0, 10, 10) == pytest.approx(0.05, abs=1e-12)
  assert power.runs_for_power(0.0) == (math.inf, math.inf)


def test_detectable_effect_inverts_runs_for_power():
  n, _ = power.runs_for_power(0.5)
  assert power.detectable_effect(n, n) == pytest.approx(0.5, rel=1e-8)
  d = power.detectable_effect(10, 14)
  assert power.t_test_power(d, 10, 14) == pytest.approx(0.8, abs=1e-10)
  assert power.detectable_effect(20, 20) < power.detectable_effect(10, 10)
  with pytest.raises(ValueError, match='power'):
    power.runs_for_power(0.5, power=1.2)


def test_hedges_g_exact_correction():
  # df = 2: J = Gamma(1) / (1 * Gamma(1/2)) = 1 / sqrt(pi); d = -1 / sqrt(2).
  assert stats.hedges_g([0.0, 2.0], [1.0, 3.0]) == pytest.approx(
      (-1 / math.sqrt(2)) / math.sqrt(math.pi))
  # Sleep data, df = 18: d = -1.58 / s_p; J(18) = Gamma(9) / (3 Gamma(8.5)).
  sp = stats.pooled_std(SLEEP_1, SLEEP_2)
  j = math.gamma(9) / (3 * math.gamma(8.5))
  assert stats.hedges_g(SLEEP_1, SLEEP_2) == pytest.approx(j * -1.58 / sp, rel=1e-12)
  assert j == pytest.approx(1 - 3 / (4 * 18 - 1), rel=1e-3)  # the usual approximation


def test_probability_of_improvement():
  assert stats.probability_of_improvement([2.0, 3.0], [2.0]) == 0.75  # (½ + 1) / 2
  assert stats.probability_of_improvement([1.0, 2.0], [2.0]) == 0.25
  # Sleep data: U = 25.5 of 100 pairs.
  assert stats.probability_of_improvement(SLEEP_1, SLEEP_2) == 0.255
  assert stats.probability_of_improvement(SLEEP_2, SLEEP_1) == 0.745


def test_compare_fields():
  c = stats.compare(SLEEP_2, SLEEP_1)
  assert c['p_student'] == pytest.approx(0.07919, abs=5e-6)
  assert c['p_welch'] == pytest.approx(0.07939, abs=5e-6)
  assert c['u_mannwhitney'] == 74.5 and c['prob_improvement'] == 0.745
  assert c['p_mannwhitney'] == pytest.approx(0.06933, abs=5e-6)


def test_benchmark_non_inferiority_verdict_by_hand():
  """benchmarks/ppo_vs_sb3.compare: Welch interval and the -10% margin, by hand."""
  from benchmarks import ppo_vs_sb3  # pylint: disable=g-import-not-at-top
  # ours 9, 10, 11 (mean 10, var 1); SB3 10, 10, 10, 10 -> diff 0, se = sqrt(1/3),
  # df = (1/3)^2 / ((1/3)^2 / 2) = 2, half-width t(0.975, 2) * se = 4.303 * 0.5774.
  c = ppo_vs_sb3.compare([9, 10, 11], [10, 10, 10, 10.0])
  assert c['diff'] == 0.0
  assert c['lo'] == pytest.approx(-4.302653 * math.sqrt(1 / 3), rel=1e-6)
  assert c['verdict'] == 'not shown non-inferior'  # -2.48 < -1.0 (10% of 10)
  assert ppo_vs_sb3.compare([100, 101, 99], [100, 100.0])['verdict'] == 'non-inferior'
  # A solved task: every seed of both learners at 1000 -> an exact zero difference.
  solved = ppo_vs_sb3.compare([1000.0] * 3, [1000.0] * 3)
  assert (solved['lo'], solved['hi'], solved['verdict']) == (0.0, 0.0, 'non-inferior')


def test_benchmark_failed_seeds_and_seeds_needed_by_hand():
  """benchmarks/ppo_vs_sb3: failed-seed counts with Fisher's p, and the seeds needed."""
  from benchmarks import ppo_vs_sb3  # pylint: disable=g-import-not-at-top
  # Failed: below half the best score (1000 -> below 500). 4 of 4 against 0 of 4:
  # Fisher's two-sided p = 2 / C(8, 4) = 2 / 70 (the two most extreme tables).
  fo, fs, p = ppo_vs_sb3.failed_seeds([100, 200, 300, 499], [500, 900, 1000, 950])
  assert (fo, fs) == (4, 0) and p == pytest.approx(2 / 70, rel=1e-9)
  # SD 14.14 each (var 200), margin 10% of 100: d = 10 / 14.14 = 0.707; the normal
  # approximation 2 (1.960 + 0.842)^2 / d^2 = 31.4, Student's t a little more.
  n = ppo_vs_sb3.seeds_for_power([90.0, 110.0], [90.0, 110.0])
  assert 31 <= n <= 34
  assert ppo_vs_sb3.seeds_for_power([1000.0] * 3, [1000.0] * 4) == 2.0  # solved


def test_welch_contrast_of_two_is_welchs_interval_and_test():
  """welch_contrast with weights (1, -1): R's t.test(var.equal = FALSE) on the sleep data."""
  c = stats.welch_contrast([SLEEP_1, SLEEP_2], [1.0, -1.0])
  assert (c['lo'], c['hi']) == pytest.approx((-3.3654832, 0.2054832), abs=5e-8)
  assert c['p'] == pytest.approx(0.07939, abs=5e-6)
  assert c['df'] == pytest.approx(17.776, abs=5e-4)
  # Both variances 0: the contrast is exact (welch_ci says nan: no interval).
  exact = stats.welch_contrast([[2.0, 2.0], [1.0, 1.0, 1.0]], [1.0, -1.0])
  assert (exact['lo'], exact['diff'], exact['hi']) == (1.0, 1.0, 1.0)
  assert all(math.isnan(v) for v in stats.welch_ci([2.0, 2.0], [1.0, 1.0, 1.0]))
  # One run in a sample: no variance to estimate, no interval (a 1-run study's report).
  single = stats.welch_contrast([[2.0], [1.0, 3.0]], [1.0, -1.0])
  assert single['diff'] == 0.0
  assert all(math.isnan(single[k]) for k in ('lo', 'hi', 'p', 'df'))


def _inverts(ci, test, seed, sd_b, n_b):
  """Whether `ci` excludes 0 exactly when `test`'s p < 0.05, on 200 random pairs."""
  rng = np.random.default_rng(seed)
  for _ in range(200):
    a, b = rng.normal(0, 1, 12), rng.normal(0.8, sd_b, n_b)
    lo, hi = ci(a, b)
    if (lo > 0 or hi < 0) != (test(a, b)[1] < 0.05):
      return False
  return True


def test_student_ci_matches_r_on_sleep_data_and_inverts_the_test():
  """Student's interval is R's t.test(var.equal = TRUE) and excludes 0 iff p < 0.05."""
  assert stats.student_ci(SLEEP_1, SLEEP_2) == pytest.approx((-3.363874, 0.203874),
                                                             abs=5e-7)
  # By hand: diff -/+ t(0.975, 7) * s_p * sqrt(1/4 + 1/5), s_p^2 = 45/7 (as above).
  x, y = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
  half = 2.364624251592785 * math.sqrt(45 / 7 * (1 / 4 + 1 / 5))
  assert stats.student_ci(x, y) == pytest.approx((-3.5 - half, -3.5 + half), rel=1e-12)
  assert _inverts(stats.student_ci, stats.student_t, seed=5, sd_b=1, n_b=9)
  assert all(math.isnan(v) for v in stats.student_ci([1.0], [2.0]))  # no df


def test_welch_ci_inverts_welchs_test():
  """Welch's interval excludes 0 iff Welch's p < 0.05; no interval without variance."""
  assert _inverts(stats.welch_ci, stats.welch_t, seed=7, sd_b=3, n_b=6)
  assert all(math.isnan(v) for v in stats.welch_ci([1.0], [2.0, 3.0]))


def test_wilson_ci_matches_newcombe_table_and_the_formula():
  """Newcombe (1998a) Table I, method 3, to the 4 decimals printed there."""
  published = {(81, 263): (0.2553, 0.3662), (15, 148): (0.0624, 0.1605),
               (0, 20): (0.0, 0.1611), (1, 29): (0.0061, 0.1718)}
  for (k, n), ci in published.items():
    assert stats.wilson_ci(k, n) == pytest.approx(ci, abs=5e-5), (k, n)
  # Wilson's closed form: (2k + z^2 -/+ z sqrt(z^2 + 4k(n - k)/n)) / (2(n + z^2)).
  z = 1.959963984540054
  for k, n in ((3, 7), (0, 5), (12, 12), (37, 50)):
    root = z * math.sqrt(z * z + 4 * k * (n - k) / n)
    expected = ((2 * k + z * z - root) / (2 * (n + z * z)),
                (2 * k + z * z + root) / (2 * (n + z * z)))
    assert stats.wilson_ci(k, n) == pytest.approx(expected, abs=1e-12), (k, n)
  with pytest.raises(ValueError, match='0 <= k <= n'):
    stats.wilson_ci(6, 5)


def test_newcombe_ci_matches_newcombe_table():
  """Newcombe (1998b) Table II, method 10: his eight worked examples (a)-(h)."""
  published = {
      (56, 70, 48, 80): (0.0524, 0.3339), (9, 10, 3, 10): (0.1705, 0.8090),
      (6, 7, 2, 7): (0.0582, 0.8062), (5, 56, 0, 29): (-0.0381, 0.1926),
      (0, 10, 0, 20): (-0.1611, 0.2775), (0, 10, 0, 10): (-0.2775, 0.2775),
      (10, 10, 0, 20): (0.6791, 1.0), (10, 10, 0, 10): (0.6075, 1.0)}
  for counts, ci in published.items():
    assert stats.newcombe_ci(*counts) == pytest.approx(ci, abs=5e-5), counts
  # Swapping the samples mirrors the interval.
  lo, hi = stats.newcombe_ci(56, 70, 48, 80)
  assert stats.newcombe_ci(48, 80, 56, 70) == pytest.approx((-hi, -lo), abs=1e-15)


def _fisher_by_enumeration(kx, nx, ky, ny):
  """Two-sided Fisher p: the hypergeometric tables no likelier than the observed one."""
  k = kx + ky
  prob = lambda a: math.comb(nx, a) * math.comb(ny, k - a) / math.comb(nx + ny, k)
  observed = prob(kx)
  return sum(prob(a) for a in range(max(0, k - ny), min(k, nx) + 1)
             if prob(a) <= observed * (1 + 1e-7))


def test_fisher_exact_by_enumeration():
  # Fisher's tea-tasting table: 3 of 4 against 1 of 4, p = 34/70.
  assert stats.fisher_exact(3, 4, 1, 4) == pytest.approx(34 / 70, rel=1e-12)
  assert stats.fisher_exact(4, 4, 0, 4) == pytest.approx(2 / 70, rel=1e-12)
  for counts in ((6, 50, 1, 50), (4, 50, 1, 50), (50, 50, 48, 50), (0, 5, 0, 5),
                 (7, 10, 2, 12)):
    assert stats.fisher_exact(*counts) == pytest.approx(
        _fisher_by_enumeration(*counts), rel=1e-9), counts
  # The reference study's roll_damped counts (force 6/50, none 1/50): p = 0.112.
  assert stats.fisher_exact(6, 50, 1, 50) == pytest.approx(0.1117, abs=5e-5)


def test_smallest_n_holding_the_nominal_level_by_hand():
  from benchmarks import nominal_level  # pylint: disable=g-import-not-at-top
  ns = [2, 3, 4, 5, 6]
  assert nominal_level.smallest_holding(ns, [0.01, 0.03, 0.02, 0.03, 0.05]) == 5
  assert nominal_level.smallest_holding(ns, [0.03, 0.03, 0.03, 0.03, 0.04]) == 2
  assert nominal_level.smallest_holding(ns, [0.03, 0.03, 0.03, 0.03, 0.08]) == math.inf


def test_min_runs_is_where_student_holds_its_level_on_roll_damped():
  """The reports' MIN_RUNS against a smaller run of benchmarks/nominal_level.py.

  On the committed roll_damped outcome, Student's t rejects far less often than 5%
  under no difference at N = MIN_RUNS - 6 and within Bradley's bounds at
  MIN_RUNS + 4 (the full run: 0.0171 and 0.0306, Monte Carlo SE 0.0004); so the rate
  crosses the lower bound between them. Mann-Whitney holds its level at both.
  """
  from benchmarks import nominal_level  # pylint: disable=g-import-not-at-top
  from results import tables  # pylint: disable=g-import-not-at-top
  data = nominal_level.pool(os.path.join(REPO, 'results', 'reference', 'roll_damped'))
  assert data['values'].size == 150 and int(data['learned'].sum()) == 11
  ns = [tables.MIN_RUNS - 6, tables.MIN_RUNS + 4]
  rates = nominal_level.rejection_rates(data['values'], data['learned'], ns, 20_000,
                                        np.random.default_rng(1))
  low, high = nominal_level.BRADLEY
  assert rates['student'][0] < low - 0.004  # 0.0171 +- 0.0009 at 20000 studies
  assert low + 0.002 < rates['student'][1] < high
  assert low < rates['mannwhitney'][0] < high and low < rates['mannwhitney'][1] < high
