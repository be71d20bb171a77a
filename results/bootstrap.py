"""Percentile bootstrap intervals and the interquartile mean of Monte Carlo runs.

Pure numpy / scipy functions, no I/O: ``scipy.stats.bootstrap(method='percentile')``
for every interval, ``scipy.stats.trim_mean`` for the IQM. Every bootstrap takes an
explicit ``rng`` (a ``numpy.random.Generator`` or an integer seed) so that figures and
tables regenerate bit-for-bit from the same raw files. The tests, their intervals and
the effect sizes are `results.stats`.

References:
  Efron, B. and Tibshirani, R. J. (1993). An Introduction to the Bootstrap.
    Chapman & Hall. (percentile bootstrap interval, ch. 13)
  Agarwal, R., Schwarzer, M., Castro, P. S., Courville, A. and Bellemare, M. G.
    (2021). Deep reinforcement learning at the edge of the statistical
    precipice. NeurIPS. (interquartile mean, stratified bootstrap; the `rliable`
    library)
"""

from typing import Callable, Sequence, Tuple, Union

import numpy as np
from scipy import stats as scipy_stats

from results import stats

RngLike = Union[None, int, np.random.Generator]

DEFAULT_CONFIDENCE = stats.DEFAULT_CONFIDENCE
DEFAULT_RESAMPLES = 10_000


def _rng(rng: RngLike) -> np.random.Generator:
  if isinstance(rng, np.random.Generator):
    return rng
  return np.random.default_rng(rng)


# Rows x columns x resamples held at once by a batch of `bootstrap_ci_mean_columns`
# (scipy materialises each resample; 2**23 float64 values = 64 MB).
_BATCH_VALUES = 2 ** 23


def bootstrap_ci_mean(x: Sequence[float],
                      confidence: float = DEFAULT_CONFIDENCE,
                      n_resamples: int = DEFAULT_RESAMPLES,
                      rng: RngLike = 0) -> Tuple[float, float]:
  """Percentile bootstrap confidence interval of the mean.

  Resamples the values with replacement ``n_resamples`` times and returns the
  (1 - confidence) / 2 and (1 + confidence) / 2 quantiles of the resampled
  means (Efron & Tibshirani 1993, ch. 13): ``scipy.stats.bootstrap(
  method='percentile')``.

  Args:
    x: One-dimensional sample, finite values.
    confidence: Coverage of the interval, in (0, 1).
    n_resamples: Number of bootstrap resamples (>= 1).
    rng: A numpy Generator or an integer seed.

  Returns:
    (low, high) bounds of the interval; (x, x) for a single value.

  Raises:
    ValueError: If ``x`` is empty, not 1-D or not finite, or the confidence
      or the number of resamples is out of range.
  """
  x = stats.as_sample(x)
  lo, hi = bootstrap_ci_mean_columns(x[:, None], confidence, n_resamples, rng)
  return float(lo[0]), float(hi[0])


def bootstrap_ci_mean_columns(values: np.ndarray,
                              confidence: float = DEFAULT_CONFIDENCE,
                              n_resamples: int = DEFAULT_RESAMPLES,
                              rng: RngLike = 0
                              ) -> Tuple[np.ndarray, np.ndarray]:
  """Percentile bootstrap CI of the mean of every column, resampling rows.

  Rows are the independent units (runs) and columns the repeated measures
  (episodes of a learning curve). One resample of the rows is shared by all
  columns, so the band of a learning curve is the band of whole curves:
  ``scipy.stats.bootstrap(method='percentile', axis=0)``, in batches that hold
  at most ``_BATCH_VALUES`` resampled values.

  Args:
    values: Array of shape (n_rows, n_columns), finite values.
    confidence: Coverage of the interval, in (0, 1).
    n_resamples: Number of bootstrap resamples (>= 1).
    rng: A numpy Generator or an integer seed.

  Returns:
    (low, high), two arrays of shape (n_columns,); with one row, that row.

  Raises:
    ValueError: If ``values`` is not a non-empty finite 2-D array, or the
      confidence or number of resamples is out of range.
  """
  values = np.asarray(values, dtype=np.float64)
  if values.ndim != 2 or values.shape[0] == 0 or values.shape[1] == 0:
    raise ValueError(
        f'values must be a non-empty 2-D array, got shape {values.shape}')
  if not np.all(np.isfinite(values)):
    raise ValueError('values contain NaN or infinite values')
  stats.check_confidence(confidence)
  if n_resamples < 1:
    raise ValueError(f'n_resamples must be >= 1, got {n_resamples}')
  if values.shape[0] == 1:  # scipy needs two rows; every resample is the one row
    return values[0].copy(), values[0].copy()
  batch = max(1, _BATCH_VALUES // values.size)
  res = scipy_stats.bootstrap((values,), np.mean, n_resamples=n_resamples,
                              batch=batch if batch < n_resamples else None,
                              vectorized=True, axis=0, confidence_level=confidence,
                              method='percentile', rng=_rng(rng))
  ci = res.confidence_interval
  return np.atleast_1d(ci.low), np.atleast_1d(ci.high)


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
  """Interquartile mean: the mean of the middle 50% of the values.

  ``scipy.stats.trim_mean(x, 0.25)``: drops ``floor(0.25 n)`` values from each
  end of the sorted sample and averages the rest, as the `rliable` library
  (Agarwal et al. 2021) does. Robust to the outlier runs that the paper's
  authors removed by hand.

  Args:
    x: Array of values; reduced along ``axis``.
    axis: Axis to reduce.

  Returns:
    The IQM (a numpy scalar for 1-D input).

  Raises:
    ValueError: If the reduced axis is empty.
  """
  x = np.asarray(x, dtype=np.float64)
  if x.shape[axis] == 0:
    raise ValueError('iqm of an empty sample')
  return scipy_stats.trim_mean(x, 0.25, axis=axis)


def stratified_bootstrap_ci(
    strata: Sequence[Sequence[float]],
    statistic: Callable[..., np.ndarray] = iqm,
    confidence: float = DEFAULT_CONFIDENCE,
    n_resamples: int = DEFAULT_RESAMPLES,
    rng: RngLike = 0) -> Tuple[float, float, float]:
  """Stratified percentile bootstrap CI of a statistic of pooled strata.

  Each stratum (in Agarwal et al. 2021: the runs of one task) is resampled
  with replacement independently, keeping its size; the resampled strata are
  pooled and the statistic of the pool is recorded: ``scipy.stats.bootstrap``
  with one sample per stratum (``paired=False``, ``method='percentile'``). With
  a single stratum this is the ordinary percentile bootstrap. A stratum of one
  value enters every resample as itself.

  Args:
    strata: One or more one-dimensional samples.
    statistic: Vectorised statistic ``f(array, axis=-1)``; default `iqm`.
    confidence: Coverage of the interval, in (0, 1).
    n_resamples: Number of bootstrap resamples (>= 1).
    rng: A numpy Generator or an integer seed.

  Returns:
    (point estimate on the pooled data, low, high).

  Raises:
    ValueError: If there is no stratum, a stratum is empty or not finite, or
      the confidence or number of resamples is out of range.
  """
  if len(strata) == 0:
    raise ValueError('stratified_bootstrap_ci needs at least one stratum')
  arrays = [stats.as_sample(s, f'stratum {i}') for i, s in enumerate(strata)]
  stats.check_confidence(confidence)
  if n_resamples < 1:
    raise ValueError(f'n_resamples must be >= 1, got {n_resamples}')
  point = float(statistic(np.concatenate(arrays), axis=-1))
  varied = [s for s in arrays if s.size > 1]  # scipy resamples only these
  if not varied:
    return point, point, point

  def pooled(*resampled, axis=-1):
    parts, it = [], iter(resampled)
    for s in arrays:
      parts.append(next(it) if s.size > 1 else
                   np.broadcast_to(s, resampled[0].shape[:-1] + (1,)))
    return statistic(np.concatenate(parts, axis=axis), axis=axis)

  res = scipy_stats.bootstrap(varied, pooled, n_resamples=n_resamples,
                              vectorized=True, paired=False,
                              confidence_level=confidence, method='percentile',
                              rng=_rng(rng))
  ci = res.confidence_interval
  return point, float(ci.low), float(ci.high)


def describe(x: Sequence[float],
             confidence: float = DEFAULT_CONFIDENCE,
             n_resamples: int = DEFAULT_RESAMPLES,
             rng: RngLike = 0) -> dict:
  """Summary of one group of runs.

  Args:
    x: One value per run.
    confidence: Coverage of the bootstrap intervals.
    n_resamples: Bootstrap resamples.
    rng: A numpy Generator or an integer seed.

  Returns:
    Dict with n, mean, mean_ci_low, mean_ci_high, std (ddof=1; NaN for one
    run), median, iqm, iqm_ci_low, iqm_ci_high.

  Raises:
    ValueError: If ``x`` is empty, not 1-D or not finite.
  """
  x = stats.as_sample(x)
  gen = _rng(rng)
  mean_lo, mean_hi = bootstrap_ci_mean(x, confidence, n_resamples, gen)
  point, iqm_lo, iqm_hi = stratified_bootstrap_ci([x], iqm, confidence,
                                                  n_resamples, gen)
  return {
      'n': int(x.size),
      'mean': float(x.mean()),
      'mean_ci_low': mean_lo,
      'mean_ci_high': mean_hi,
      'std': float(np.std(x, ddof=1)) if x.size > 1 else float('nan'),
      'median': float(np.median(x)),
      'iqm': point,
      'iqm_ci_low': iqm_lo,
      'iqm_ci_high': iqm_hi,
  }
