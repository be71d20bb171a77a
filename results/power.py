"""Power of the two-sided two-sample Student t-test, from the noncentral t.

Pure scipy, no I/O. Used by the report's power section: per pair of sensing levels,
the power at the observed effect, the runs per level needed for 80% power, and the
smallest difference detectable at the current number of runs. The power formula is
written out over ``scipy.stats.nct`` because scipy has no closed-form t-test power
(``scipy.stats.power`` estimates power by Monte Carlo simulation).

Reference:
  Cohen, J. (1988). Statistical Power Analysis for the Behavioral Sciences, 2nd ed.
    Erlbaum. (power of the two-sample t-test, ch. 2)
"""

import math
from typing import Tuple

from scipy import optimize
from scipy import stats as scipy_stats

MAX_RUNS = 10 ** 7  # runs per level beyond which "needed" is reported as inf


def t_test_power(effect: float, n_x: float, n_y: float,
                 alpha: float = 0.05) -> float:
  """Power of the two-sided two-sample Student t-test (noncentral t).

  With the standardised difference d = (mu_x - mu_y) / sigma, df = n_x + n_y
  - 2, noncentrality delta = d sqrt(n_x n_y / (n_x + n_y)) and the critical
  value c = t_{1 - alpha/2, df}, the power is
  P(T' > c) + P(T' < -c) for T' ~ noncentral t(df, delta) (Cohen 1988, ch. 2;
  R's ``power.t.test(strict = TRUE)``).

  Args:
    effect: Standardised difference d (its sign does not matter).
    n_x: Runs of the first level (> 1; may be fractional when solving).
    n_y: Runs of the second level (> 1).
    alpha: Two-sided significance level, in (0, 1).

  Returns:
    The probability of p < alpha.

  Raises:
    ValueError: If alpha is not in (0, 1) or n_x + n_y <= 2.
  """
  if not 0 < alpha < 1:
    raise ValueError(f'alpha must be in (0, 1), got {alpha}')
  df = n_x + n_y - 2
  if df <= 0:
    raise ValueError(f'need n_x + n_y > 2, got {n_x} + {n_y}')
  ncp = abs(effect) * math.sqrt(n_x * n_y / (n_x + n_y))
  c = scipy_stats.t.ppf(1 - alpha / 2, df)
  upper = scipy_stats.nct.sf(c, df, ncp)
  if math.isnan(upper):  # scipy's series fails far in the tail: power is ~1 there
    upper = scipy_stats.norm.sf(c - ncp)
  lower = scipy_stats.nct.cdf(-c, df, ncp)  # the wrong-sign tail, tiny for ncp >> 0
  return float(upper + (0.0 if math.isnan(lower) else lower))



def runs_for_power(effect: float, power: float = 0.8,
                   alpha: float = 0.05) -> Tuple[float, float]:
  """Runs per level a two-sided Student t-test needs to reach ``power``.

  Solves `t_test_power`(effect, n, n, alpha) = power for n (equal groups).

  Args:
    effect: Standardised difference d = difference / sigma.
    power: Target power, in (alpha, 1).
    alpha: Two-sided significance level.

  Returns:
    (n, the continuous solution as R's ``power.t.test`` reports it;
    ceil(n), the runs per level to plan). Both are inf when d = 0 or n would
    exceed `MAX_RUNS`.

  Raises:
    ValueError: If power is not in (alpha, 1), alpha not in (0, 1) or the
      effect is not finite.
  """
  if not 0 < alpha < 1:
    raise ValueError(f'alpha must be in (0, 1), got {alpha}')
  if not alpha < power < 1:
    raise ValueError(f'power must be in (alpha, 1), got {power}')
  if not math.isfinite(effect):
    raise ValueError(f'effect must be finite, got {effect}')
  f = lambda n: t_test_power(effect, n, n, alpha) - power
  if effect == 0:
    return float('inf'), float('inf')
  lo = 1.5  # df = 1: the smallest sample the test is defined for
  if f(lo) >= 0:
    return lo, 2.0
  hi = 2.0
  while f(hi) < 0:
    lo, hi = hi, 2 * hi
    if hi > MAX_RUNS:
      return float('inf'), float('inf')
  n = optimize.brentq(f, lo, hi, xtol=1e-10, rtol=1e-12)
  return float(n), float(math.ceil(n - 1e-9))


def detectable_effect(n_x: int, n_y: int, power: float = 0.8,
                      alpha: float = 0.05) -> float:
  """Smallest standardised difference detected with ``power`` at these sizes.

  Solves `t_test_power`(d, n_x, n_y, alpha) = power for d > 0; multiply by the
  pooled SD for the smallest detectable difference in the measure's units.

  Args:
    n_x: Runs of the first level.
    n_y: Runs of the second level (n_x + n_y > 2).
    power: Target power, in (alpha, 1).
    alpha: Two-sided significance level.

  Returns:
    d (> 0).

  Raises:
    ValueError: If the sizes, power or alpha are out of range.
  """
  if not 0 < alpha < 1:
    raise ValueError(f'alpha must be in (0, 1), got {alpha}')
  if not alpha < power < 1:
    raise ValueError(f'power must be in (alpha, 1), got {power}')
  if n_x + n_y <= 2:
    raise ValueError(f'need n_x + n_y > 2, got {n_x} + {n_y}')
  f = lambda d: t_test_power(d, n_x, n_y, alpha) - power
  hi = 1.0
  while f(hi) < 0:
    hi *= 2
  return float(optimize.brentq(f, 0.0, hi, xtol=1e-12, rtol=1e-12))
