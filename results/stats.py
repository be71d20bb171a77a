"""Statistics for comparing Monte Carlo runs of the sensing levels.

Pure numpy / scipy functions, no I/O: two-sample tests, each with its interval,
proportions of runs that learn, Holm's adjustment and effect sizes. Bootstrap
intervals and the IQM are `results.bootstrap`.

References:
  Agarwal, R., Schwarzer, M., Castro, P. S., Courville, A. and Bellemare, M. G.
    (2021). Deep reinforcement learning at the edge of the statistical
    precipice. NeurIPS. (probability of improvement; the `rliable` library)
  Student (1908). The probable error of a mean. Biometrika 6(1).
  Welch, B. L. (1947). The generalization of "Student's" problem when several
    different population variances are involved. Biometrika 34(1/2).
  Holm, S. (1979). A simple sequentially rejective multiple test procedure.
    Scandinavian Journal of Statistics 6(2).
  Hedges, L. V. (1981). Distribution theory for Glass's estimator of effect
    size and related estimators. Journal of Educational Statistics 6(2).
  Mann, H. B. and Whitney, D. R. (1947). On a test of whether one of two
    random variables is stochastically larger than the other. Annals of
    Mathematical Statistics 18(1).
  Fisher, R. A. (1935). The Design of Experiments. Oliver & Boyd. (the exact
    test of a 2 x 2 table)
  Wilson, E. B. (1927). Probable inference, the law of succession, and
    statistical inference. Journal of the American Statistical Association
    22(158).
  Newcombe, R. G. (1998). Interval estimation for the difference between
    independent proportions: comparison of eleven methods. Statistics in
    Medicine 17(8). (method 10, the hybrid score interval)
"""

import math
from typing import Sequence, Tuple

import numpy as np
from scipy import special
from scipy import stats as scipy_stats

DEFAULT_CONFIDENCE = 0.95


def as_sample(x, name: str = 'x') -> np.ndarray:
  """``x`` as a one-dimensional float64 sample; ValueError if empty, not 1-D or not finite."""
  arr = np.asarray(x, dtype=np.float64)
  if arr.ndim != 1:
    raise ValueError(f'{name} must be one-dimensional, got shape {arr.shape}')
  if arr.size == 0:
    raise ValueError(f'{name} is empty')
  if not np.all(np.isfinite(arr)):
    raise ValueError(f'{name} contains NaN or infinite values')
  return arr


def check_confidence(confidence: float) -> None:
  """ValueError unless 0 < confidence < 1."""
  if not 0.0 < confidence < 1.0:
    raise ValueError(f'confidence must be in (0, 1), got {confidence}')


def student_t(x: Sequence[float], y: Sequence[float]) -> Tuple[float, float]:
  """Two-sided two-sample Student's t-test with pooled (equal) variance.

  The paper's test (Student 1908); ``scipy.stats.ttest_ind(equal_var=True)``.

  Args:
    x: First sample (at least 2 values together with ``y``'s).
    y: Second sample.

  Returns:
    (t statistic, two-sided p-value); the sign of t is that of
    mean(x) - mean(y). NaN when there are no degrees of freedom (scipy's
    behaviour for degenerate input).

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  res = scipy_stats.ttest_ind(as_sample(x, 'x'), as_sample(y, 'y'), equal_var=True)
  return float(res.statistic), float(res.pvalue)


def welch_t(x: Sequence[float], y: Sequence[float]) -> Tuple[float, float]:
  """Two-sided Welch's t-test (unequal variances; Welch 1947).

  ``scipy.stats.ttest_ind(equal_var=False)``.

  Args:
    x: First sample.
    y: Second sample.

  Returns:
    (t statistic, two-sided p-value); the sign of t is that of
    mean(x) - mean(y).

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  res = scipy_stats.ttest_ind(as_sample(x, 'x'), as_sample(y, 'y'), equal_var=False)
  return float(res.statistic), float(res.pvalue)


def mann_whitney_u(x: Sequence[float],
                   y: Sequence[float]) -> Tuple[float, float]:
  """Two-sided Mann-Whitney U test (Mann & Whitney 1947).

  ``scipy.stats.mannwhitneyu(x, y, alternative='two-sided')``: the exact null
  distribution for small samples without ties, else the normal approximation
  with tie correction and continuity correction (R's ``wilcox.test``).

  Args:
    x: First sample.
    y: Second sample.

  Returns:
    (U statistic of ``x``: the number of pairs with x > y, ties counting
    one half; two-sided p-value).

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  res = scipy_stats.mannwhitneyu(as_sample(x, 'x'), as_sample(y, 'y'),
                                 alternative='two-sided')
  return float(res.statistic), float(res.pvalue)


def student_ci(x: Sequence[float], y: Sequence[float],
               confidence: float = DEFAULT_CONFIDENCE) -> Tuple[float, float]:
  """Student (pooled-variance) confidence interval of mean(x) - mean(y).

  The interval that inverts `student_t`: it excludes 0 exactly when Student's
  two-sided p < 1 - confidence. ``scipy.stats.ttest_ind(equal_var=True)
  .confidence_interval()``.

  Args:
    x: First sample.
    y: Second sample (at least 3 values in all).
    confidence: Coverage of the interval, in (0, 1).

  Returns:
    (low, high); (nan, nan) with fewer than 3 values in all (no degrees of
    freedom) or both samples constant.

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite, or the
      confidence is out of range.
  """
  x, y = as_sample(x, 'x'), as_sample(y, 'y')
  check_confidence(confidence)
  if x.size + y.size < 3 or (np.ptp(x) == 0 and np.ptp(y) == 0):
    return float('nan'), float('nan')
  ci = scipy_stats.ttest_ind(x, y, equal_var=True).confidence_interval(confidence)
  return float(ci.low), float(ci.high)


def welch_ci(x: Sequence[float], y: Sequence[float],
             confidence: float = DEFAULT_CONFIDENCE) -> Tuple[float, float]:
  """Welch confidence interval of mean(x) - mean(y) (unequal variances).

  mean(x) - mean(y) +- t_{(1+confidence)/2, df} sqrt(s_x^2/n_x + s_y^2/n_y),
  with the Welch-Satterthwaite degrees of freedom df (Welch 1947):
  ``scipy.stats.ttest_ind(equal_var=False).confidence_interval()``, the
  interval that inverts `welch_t`.

  Args:
    x: First sample (at least 2 values).
    y: Second sample (at least 2 values).
    confidence: Coverage of the interval, in (0, 1).

  Returns:
    (low, high); (nan, nan) if a sample has fewer than 2 values or both
    variances are 0.

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite, or the
      confidence is out of range.
  """
  x, y = as_sample(x, 'x'), as_sample(y, 'y')
  check_confidence(confidence)
  if x.size < 2 or y.size < 2 or (np.ptp(x) == 0 and np.ptp(y) == 0):
    return float('nan'), float('nan')
  ci = scipy_stats.ttest_ind(x, y, equal_var=False).confidence_interval(confidence)
  return float(ci.low), float(ci.high)


def welch_contrast(samples: Sequence[Sequence[float]], weights: Sequence[float],
                   confidence: float = DEFAULT_CONFIDENCE) -> dict:
  """A contrast sum_i w_i mean_i of independent samples, Welch-style.

  Standard error sqrt(sum_i w_i^2 s_i^2 / n_i) and Welch-Satterthwaite degrees
  of freedom; with weights (1, -1) this is Welch's interval and t-test of
  mean(x) - mean(y), and with (1, -1, -1, 1) a difference of two differences.
  Written out because scipy's t-tests compare two means, not a contrast of k.

  Args:
    samples: Independent samples, each with at least 2 values.
    weights: One weight per sample.
    confidence: Coverage of the interval, in (0, 1).

  Returns:
    Dict with diff (the contrast), lo, hi, p (two-sided) and df. If every
    sample has variance 0 the contrast is exact: lo = hi = diff, p and df nan.
    If a sample has fewer than 2 values there is no variance to estimate: lo,
    hi, p and df are nan.
  """
  check_confidence(confidence)
  xs = [as_sample(x, f'samples[{i}]') for i, x in enumerate(samples)]
  est = sum(w * float(x.mean()) for x, w in zip(xs, weights))
  if any(x.size < 2 for x in xs):
    nan = float('nan')
    return {'diff': est, 'lo': nan, 'hi': nan, 'p': nan, 'df': nan}
  parts = [w * w * float(x.var(ddof=1)) / x.size for x, w in zip(xs, weights)]
  se2 = sum(parts)
  if se2 == 0:
    return {'diff': est, 'lo': est, 'hi': est, 'p': float('nan'), 'df': float('nan')}
  df = se2 ** 2 / sum(v * v / (x.size - 1) for v, x in zip(parts, xs))
  se = math.sqrt(se2)
  half = float(scipy_stats.t.ppf(0.5 + confidence / 2, df)) * se
  p = float(2 * scipy_stats.t.sf(abs(est) / se, df))
  return {'diff': est, 'lo': est - half, 'hi': est + half, 'p': p, 'df': df}


def wilson_ci(k: int, n: int,
              confidence: float = DEFAULT_CONFIDENCE) -> Tuple[float, float]:
  """Wilson score interval of a proportion k / n (Wilson 1927; no continuity correction).

  ``scipy.stats.binomtest(k, n).proportion_ci(method='wilson')``: the p with
  |k/n - p| <= z sqrt(p (1 - p) / n), z the normal quantile.

  Args:
    k: Successes, 0 <= k <= n.
    n: Trials, >= 1.
    confidence: Coverage of the interval, in (0, 1).

  Returns:
    (low, high), within [0, 1].

  Raises:
    ValueError: If the counts or the confidence are out of range.
  """
  _check_counts(k, n)
  check_confidence(confidence)
  ci = scipy_stats.binomtest(int(k), int(n)).proportion_ci(confidence, method='wilson')
  return float(ci.low), float(ci.high)


def newcombe_ci(k_x: int, n_x: int, k_y: int, n_y: int,
                confidence: float = DEFAULT_CONFIDENCE) -> Tuple[float, float]:
  """Newcombe's hybrid score interval of k_x / n_x - k_y / n_y (Newcombe 1998, method 10).

  With p the two proportions and (l, u) their Wilson intervals (`wilson_ci`):
  low = p_x - p_y - sqrt((p_x - l_x)^2 + (u_y - p_y)^2) and
  high = p_x - p_y + sqrt((u_x - p_x)^2 + (p_y - l_y)^2). Written out here
  because scipy has no interval for a difference of two proportions. It is
  not the inversion of Fisher's exact test: at the margin one can exclude 0
  while the other has p >= 1 - confidence.

  Args:
    k_x: Successes of the first sample.
    n_x: Its trials (>= 1).
    k_y: Successes of the second sample.
    n_y: Its trials (>= 1).
    confidence: Coverage of the interval, in (0, 1).

  Returns:
    (low, high), within [-1, 1].

  Raises:
    ValueError: If the counts or the confidence are out of range.
  """
  lx, ux = wilson_ci(k_x, n_x, confidence)
  ly, uy = wilson_ci(k_y, n_y, confidence)
  px, py = k_x / n_x, k_y / n_y
  low = px - py - math.sqrt((px - lx) ** 2 + (uy - py) ** 2)
  high = px - py + math.sqrt((ux - px) ** 2 + (py - ly) ** 2)
  return max(-1.0, low), min(1.0, high)


def fisher_exact(k_x: int, n_x: int, k_y: int, n_y: int) -> float:
  """Two-sided p of Fisher's exact test that two proportions are equal (Fisher 1935).

  ``scipy.stats.fisher_exact([[k_x, n_x - k_x], [k_y, n_y - k_y]])``: conditional
  on the margins, the probability of a table no more likely than the one observed.

  Args:
    k_x: Successes of the first sample.
    n_x: Its trials (>= 1).
    k_y: Successes of the second sample.
    n_y: Its trials (>= 1).

  Returns:
    The two-sided p-value.

  Raises:
    ValueError: If the counts are out of range.
  """
  _check_counts(k_x, n_x)
  _check_counts(k_y, n_y)
  table = [[int(k_x), int(n_x - k_x)], [int(k_y), int(n_y - k_y)]]
  return float(scipy_stats.fisher_exact(table)[1])


def _check_counts(k: int, n: int) -> None:
  if not (n >= 1 and 0 <= k <= n) or int(k) != k or int(n) != n:
    raise ValueError(f'need whole counts 0 <= k <= n, n >= 1; got k={k}, n={n}')


def pooled_std(x: Sequence[float], y: Sequence[float]) -> float:
  """Pooled standard deviation sqrt(((n_x-1) s_x^2 + (n_y-1) s_y^2) / df).

  Args:
    x: First sample.
    y: Second sample.

  Returns:
    The pooled SD; NaN when df = n_x + n_y - 2 < 1.

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  x, y = as_sample(x, 'x'), as_sample(y, 'y')
  df = x.size + y.size - 2
  if df < 1:
    return float('nan')
  ss = ((x.size - 1) * np.var(x, ddof=1) if x.size > 1 else 0.0) + (
      (y.size - 1) * np.var(y, ddof=1) if y.size > 1 else 0.0)
  return float(math.sqrt(ss / df))


def holm(pvalues: Sequence[float]) -> np.ndarray:
  """Holm's step-down adjusted p-values (Holm 1979).

  With the m p-values sorted ascending, p_(1) <= ... <= p_(m), the adjusted
  value of the i-th is max over j <= i of min(1, (m - j + 1) p_(j)); a
  hypothesis is rejected at level alpha when its adjusted p-value is <= alpha.
  Controls the family-wise error rate under any dependence. NaN p-values are
  left NaN and do not count towards m. Written out because scipy has no Holm
  (``scipy.stats.false_discovery_control`` offers Benjamini-Hochberg and
  Benjamini-Yekutieli only, which control the false discovery rate instead).

  Args:
    pvalues: The raw p-values, each in [0, 1] or NaN.

  Returns:
    Adjusted p-values in the input order.

  Raises:
    ValueError: If a p-value is outside [0, 1] or the input is not 1-D.
  """
  p = np.asarray(pvalues, dtype=np.float64)
  if p.ndim != 1:
    raise ValueError(f'pvalues must be one-dimensional, got shape {p.shape}')
  finite = ~np.isnan(p)
  if np.any((p[finite] < 0) | (p[finite] > 1)):
    raise ValueError(f'p-values must lie in [0, 1], got {p[finite]}')
  out = np.full_like(p, np.nan)
  idx = np.flatnonzero(finite)
  m = idx.size
  if m == 0:
    return out
  order = idx[np.argsort(p[idx], kind='stable')]
  scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
  out[order] = np.maximum.accumulate(scaled)
  return out


def hedges_g(x: Sequence[float], y: Sequence[float]) -> float:
  """Hedges' g: the bias-corrected standardised mean difference.

  g = J(df) * (mean(x) - mean(y)) / s_pooled with df = n_x + n_y - 2,
  s_pooled^2 = ((n_x - 1) s_x^2 + (n_y - 1) s_y^2) / df, and the exact
  small-sample correction J(df) = Gamma(df/2) / (sqrt(df/2) Gamma((df-1)/2))
  (Hedges 1981), which the familiar 1 - 3 / (4 df - 1) approximates.
  Written out because scipy has no standardised mean difference.

  Args:
    x: First sample.
    y: Second sample (df must be >= 2, i.e. at least 4 values in all).

  Returns:
    g (positive when x has the larger mean). NaN when df < 2 or both samples
    are constant with equal means; +-inf when they are constant and differ.

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  x, y = as_sample(x, 'x'), as_sample(y, 'y')
  df = x.size + y.size - 2
  if df < 2:
    return float('nan')
  s = pooled_std(x, y)
  diff = x.mean() - y.mean()
  if s == 0:
    return float('nan') if diff == 0 else float(np.sign(diff) * np.inf)
  j = np.exp(special.gammaln(df / 2) - special.gammaln((df - 1) / 2)) / np.sqrt(
      df / 2)
  return float(j * diff / s)


def probability_of_improvement(x: Sequence[float],
                               y: Sequence[float]) -> float:
  """Probability of improvement P(X > Y) + 0.5 P(X = Y).

  The probability that a random run of X beats a random run of Y, ties
  counting one half: the Mann-Whitney U statistic of x
  (``scipy.stats.mannwhitneyu``) divided by n_x n_y (Agarwal et al. 2021, who
  average it over tasks).

  Args:
    x: Sample of the candidate.
    y: Sample of the baseline.

  Returns:
    A probability in [0, 1].

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  u, _ = mann_whitney_u(x, y)
  return u / (np.size(x) * np.size(y))


def compare(x: Sequence[float], y: Sequence[float]) -> dict:
  """Pairwise comparison of two groups of runs (x against y).

  Args:
    x: One value per run of the candidate level.
    y: One value per run of the baseline level.

  Returns:
    Dict with t_student, p_student, t_welch, p_welch, u_mannwhitney,
    p_mannwhitney, hedges_g (x - y) and prob_improvement P(x > y).
    Multiple-comparison adjustment is the caller's job (`holm` across the
    pairs).

  Raises:
    ValueError: If a sample is empty, not 1-D or not finite.
  """
  t_s, p_s = student_t(x, y)
  t_w, p_w = welch_t(x, y)
  u, p_u = mann_whitney_u(x, y)
  return {
      't_student': t_s,
      'p_student': p_s,
      't_welch': t_w,
      'p_welch': p_w,
      'u_mannwhitney': u,
      'p_mannwhitney': p_u,
      'hedges_g': hedges_g(x, y),
      'prob_improvement': probability_of_improvement(x, y),
  }
