"""The trimming of the authors' figure scripts, reproduced, and what it does under H0.

The authors' figure scripts (github rominamir/sensorylevel, commit 52b379e,
``SensoryLevel/Experiments/handtest-rot_task1_Figs.py`` and
``handtest-rot_task2_Figs.py``) load every Monte Carlo run, take each run's
*last-episode* return as its final reward, sort the runs of each sensing level by
that value, drop a fixed number of the lowest and highest runs per level, and
compute their "clean" p-values on what is left. The levels are ``sensory_0``,
``sensory_1``, ``sensory_2`` = 'No Force', '1D Force', '3D Force' (task1 file line
63; task2 line 64), i.e. our ``none``, ``touch``, ``force``.

Task 1 (``handtest-rot_task1_Figs.py``):
  - line 29: ``total_MC_runs = 55`` runs per level;
  - line 115: final reward = ``episode_displacement_all[:, sensory_value, -1]``,
    the last training episode (line 49: reward x 1);
  - lines 138-140: ``np.sort`` of each level's final rewards;
  - line 141: ``index = [0, 1, 2, 3, 4, N-1, N-2, N-3, N-4]``;
    line 143: ``index2 = [0, ..., 8]``;
  - lines 144-148: ``np.delete(Ns0, index)``, ``np.delete(Ns1, index)``,
    ``np.delete(Ns2, index2)``: none and 1D lose their 5 lowest and 4 highest runs,
    3D only its 9 lowest;
  - lines 175-185: ``stats.f_oneway`` on each pair of trimmed levels.
Task 2 (``handtest-rot_task2_Figs.py``):
  - line 30: ``total_MC_runs = 75``; line 117: the last episode again;
  - lines 165-168: sorted; line 169: ``index`` = 5 lowest and 4 highest;
    line 170: ``index1`` = the 5 highest;
  - lines 172-174: none and 1D lose their 5 highest runs (``index1``), 3D its 5
    lowest and 4 highest (``index``);
  - lines 221-231: ``stats.f_oneway`` on each pair of trimmed levels.

A one-way ANOVA of two groups is the two-sided Student t-test (F = t^2, the same
p-value), so the "clean" p-values are Student p-values of the trimmed runs.

We apply the same rule to the last-episode measure of ``roll``, ``roll_damped`` and
``roll_authors`` (Task 1) and ``roll_spring`` (Task 2). When a level has the authors' number of runs
the counts are exactly theirs; otherwise they are scaled to the level's N
(round(count x N / N_authors)) and the report says so.
"""

import dataclasses
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy import stats as scipy_stats

import hand_suite
from results import measures as measures_lib
from results import tables

ALPHA = 0.05


@dataclasses.dataclass(frozen=True)
class Rule:
  """The authors' trimming for one task: runs per level, (lowest, highest) dropped."""
  name: str
  source: str  # file:lines
  n_runs: int
  drop: Dict[str, Tuple[int, int]]


TASK1 = Rule('Task 1', 'handtest-rot_task1_Figs.py:29,115,138-148,175-185', 55,
             {'none': (5, 4), 'touch': (5, 4), 'force': (9, 0)})
TASK2 = Rule('Task 2', 'handtest-rot_task2_Figs.py:30,117,165-174,221-231', 75,
             {'none': (0, 5), 'touch': (0, 5), 'force': (5, 4)})
RULES = {'roll': TASK1, 'roll_damped': TASK1, 'roll_authors': TASK1, 'roll_spring': TASK2}
LEVELS = hand_suite.SENSING_LEVELS  # none, touch, force: the authors' three levels
MEASURE = 'last_episode'  # what the authors sort and test


def rule_for(domain: str, task: str) -> Optional[Rule]:
  """The authors' rule for a hand task, or None (no rule: not one of their tasks)."""
  return RULES.get(task) if domain == hand_suite.DOMAIN else None


def scaled_counts(rule: Rule, level: str, n: int) -> Tuple[int, int]:
  """(lowest, highest) runs to drop from a level of ``n`` runs.

  Args:
    rule: The task's rule.
    level: One of none, touch, force.
    n: The level's number of runs.

  Returns:
    The authors' counts when n equals their N, else each count scaled by
    n / N and rounded half up (at most 9/55 of the runs, so some are always kept).
  """
  low, high = rule.drop[level]
  if n != rule.n_runs:
    low = math.floor(low * n / rule.n_runs + 0.5)
    high = math.floor(high * n / rule.n_runs + 0.5)
  return low, high


def trim(values: np.ndarray, low: int, high: int) -> Tuple[np.ndarray, np.ndarray]:
  """Sorts the values and drops the ``low`` lowest and ``high`` highest.

  Args:
    values: One level's values, shape (..., n); trimmed along the last axis.
    low: Runs dropped from the bottom.
    high: Runs dropped from the top.

  Returns:
    (kept values sorted ascending, indices into ``values`` of the dropped runs
    along the last axis; the latter only for 1-D input, else an empty array).
  """
  values = np.asarray(values, dtype=np.float64)
  order = np.argsort(values, axis=-1, kind='stable')
  n = values.shape[-1]
  kept = np.take_along_axis(values, order[..., low:n - high], axis=-1)
  dropped = (np.concatenate([order[:low], order[n - high:]]) if values.ndim == 1
             else np.array([], dtype=np.int64))
  return kept, dropped


def apply(rule: Rule, values: Dict[str, np.ndarray], run_names: Dict[str, List[str]]
          ) -> dict:
  """Applies the rule to observed last-episode values.

  Args:
    rule: The task's rule.
    values: {level: last-episode return per run}; levels outside none, touch,
      force are ignored.
    run_names: {level: run directory names, in the order of ``values``}.

  Returns:
    Dict with ``levels`` (rows: level, n, low, high, kept, dropped run names with
    their values, mean untrimmed and trimmed), ``pairs`` (rows: level_x,
    level_y, Student p untrimmed and trimmed), ``exact`` (every level has the
    authors' N) and ``kept`` ({level: kept values}).
  """
  levels, kept = [], {}
  for lv in LEVELS:
    if lv not in values:
      continue
    v = values[lv]
    low, high = scaled_counts(rule, lv, v.size)
    k, dropped = trim(v, low, high)
    kept[lv] = k
    levels.append({'level': lv, 'n': int(v.size), 'low': low, 'high': high,
                   'kept': int(k.size),
                   'dropped': [(run_names[lv][i], float(v[i])) for i in dropped],
                   'mean': float(v.mean()), 'mean_trimmed': float(k.mean())})
  pairs = []
  present = [lv for lv in LEVELS if lv in kept]
  for i, y in enumerate(present):
    for x in present[i + 1:]:
      pairs.append({'level_x': x, 'level_y': y,
                    'p_student': _student_p(values[x], values[y]),
                    'p_student_trimmed': _student_p(kept[x], kept[y]),
                    'mean_diff': float(values[x].mean() - values[y].mean()),
                    'mean_diff_trimmed': float(kept[x].mean() - kept[y].mean())})
  exact = all(row['n'] == rule.n_runs for row in levels)
  return {'levels': levels, 'pairs': pairs, 'exact': exact, 'kept': kept}


def _student_p(x: np.ndarray, y: np.ndarray):
  if x.size + y.size < 3 or (np.ptp(x) == 0 and np.ptp(y) == 0):
    return float('nan')
  return float(scipy_stats.ttest_ind(x, y, equal_var=True).pvalue)


def null_false_positive_rate(rule: Rule, pooled: Sequence[float],
                             replicates: int = 10_000,
                             rng: Optional[np.random.Generator] = None) -> dict:
  """How often the trimming alone yields p < 0.05 when no level differs.

  Each replicate draws ``rule.n_runs`` runs per level (none, touch, force) with
  replacement from one pooled sample (so all three levels share one
  distribution), applies the authors' trimming with their exact counts, and
  runs their test (two-sided Student t, = their one-way ANOVA of two groups)
  on each pair; the untrimmed test of the same draws is the control (its rate
  should be near 0.05).

  Args:
    rule: The task's rule.
    pooled: The observed values of every level, pooled.
    replicates: Number of simulated studies.
    rng: A numpy Generator (default seed 0).

  Returns:
    Dict with ``replicates``, ``n_runs``, ``pool_size`` and ``pairs``: per pair
    (level_x, level_y) the rates of p < 0.05 ``trimmed`` and ``untrimmed``,
    ``trimmed_x_better`` (p < 0.05 and the x level's trimmed mean higher) and
    ``se`` (the Monte Carlo standard error of the trimmed rate).

  Raises:
    ValueError: If the pool has fewer than 2 distinct values or replicates < 1.
  """
  pooled = np.asarray(pooled, dtype=np.float64)
  if pooled.size < 2 or np.ptp(pooled) == 0:
    raise ValueError('the null simulation needs at least 2 distinct pooled values')
  if replicates < 1:
    raise ValueError(f'replicates must be >= 1, got {replicates}')
  rng = np.random.default_rng(0) if rng is None else rng
  n = rule.n_runs
  draws = {lv: pooled[rng.integers(0, pooled.size, size=(replicates, n))]
           for lv in LEVELS}
  kept = {lv: trim(draws[lv], *rule.drop[lv])[0] for lv in LEVELS}
  pairs = []
  for i, y in enumerate(LEVELS):
    for x in LEVELS[i + 1:]:
      with np.errstate(invalid='ignore', divide='ignore'):
        p_t = scipy_stats.ttest_ind(kept[x], kept[y], axis=-1, equal_var=True).pvalue
        p_u = scipy_stats.ttest_ind(draws[x], draws[y], axis=-1, equal_var=True).pvalue
      sig = np.nan_to_num(p_t, nan=1.0) < ALPHA
      better = kept[x].mean(axis=-1) > kept[y].mean(axis=-1)
      rate = float(sig.mean())
      pairs.append({'level_x': x, 'level_y': y, 'trimmed': rate,
                    'untrimmed': float((np.nan_to_num(p_u, nan=1.0) < ALPHA).mean()),
                    'trimmed_x_better': float((sig & better).mean()),
                    'se': math.sqrt(rate * (1 - rate) / replicates)})
  return {'replicates': replicates, 'n_runs': n, 'pool_size': int(pooled.size),
          'pairs': pairs}


# ---------------------------------------------------------------------------- tables


def markdown(cond: measures_lib.Condition, applied: dict, rule, null: Optional[dict]
             ) -> str:
  """The authors' trimming applied to a condition (`apply`), and its null
  false-positive rate (`null_false_positive_rate`), in Markdown."""
  lines = ['| level | N | dropped lowest | dropped highest | kept | dropped runs '
           '(last-episode return) | mean, all runs | mean, trimmed |',
           '|---|---:|---:|---:|---:|---|---:|---:|']
  for r in applied['levels']:
    dropped = ', '.join(f'{name} ({tables.fmt(v)})' for name, v in r['dropped']) or '—'
    lines.append(f'| {r["level"]} | {r["n"]} | {r["low"]} | {r["high"]} | {r["kept"]} | '
                 f'{dropped} | {tables.fmt(r["mean"])} | {tables.fmt(r["mean_trimmed"])} |')
  lines += ['', '| X vs Y | X − Y, all runs | Student p, all runs | X − Y, trimmed | '
            'Student p, trimmed (the authors\' "clean" p) |',
            '|---|---:|---:|---:|---:|']
  for r in applied['pairs']:
    lines.append(f'| {r["level_x"]} vs {r["level_y"]} | {tables.fmt(r["mean_diff"])} | '
                 f'{tables.fmt_p(r["p_student"])} | {tables.fmt(r["mean_diff_trimmed"])} | '
                 f'{tables.fmt_p(r["p_student_trimmed"])} |')
  if null is not None:
    lines += ['', f'Under no true difference ({null["replicates"]} simulated studies, '
              f'{null["n_runs"]} runs per level drawn with replacement from the '
              f'{null["pool_size"]} pooled observed last-episode returns of '
              f'{cond.name}, the authors\' exact counts):', '',
              '| X vs Y | P(p < 0.05), trimmed | … and X better | P(p < 0.05), '
              'untrimmed (control) |', '|---|---:|---:|---:|']
    for r in null['pairs']:
      lines.append(f'| {r["level_x"]} vs {r["level_y"]} | {r["trimmed"]:.3f} '
                   f'(± {r["se"]:.3f}) | {r["trimmed_x_better"]:.3f} | '
                   f'{r["untrimmed"]:.3f} |')
  return '\n'.join(lines) + '\n'


def csv_rows(applied: dict, null: Optional[dict]) -> List[dict]:
  """Rows of ``<condition>_trim_authors.csv``: one per level, one per pair."""
  rows = []
  for r in applied['levels']:
    rows.append({'kind': 'level', 'level': r['level'], 'n': r['n'], 'low': r['low'],
                 'high': r['high'], 'kept': r['kept'],
                 'dropped_runs': ';'.join(name for name, _ in r['dropped']),
                 'mean': r['mean'], 'mean_trimmed': r['mean_trimmed']})
  null_pairs = {(p['level_x'], p['level_y']): p for p in (null or {}).get('pairs', [])}
  for r in applied['pairs']:
    row = {'kind': 'pair', **{k: r[k] for k in ('level_x', 'level_y', 'mean_diff',
                                               'mean_diff_trimmed', 'p_student',
                                               'p_student_trimmed')}}
    p = null_pairs.get((r['level_x'], r['level_y']))
    if p is not None:
      row.update({'null_rate_trimmed': p['trimmed'],
                  'null_rate_trimmed_x_better': p['trimmed_x_better'],
                  'null_rate_untrimmed': p['untrimmed'],
                  'null_replicates': null['replicates'], 'null_n_runs': null['n_runs']})
    rows.append(row)
  return rows


CSV_COLUMNS = ('kind', 'level', 'level_x', 'level_y', 'n', 'low', 'high', 'kept',
               'dropped_runs', 'mean', 'mean_trimmed', 'mean_diff', 'mean_diff_trimmed',
               'p_student', 'p_student_trimmed', 'null_rate_trimmed',
               'null_rate_trimmed_x_better', 'null_rate_untrimmed', 'null_replicates',
               'null_n_runs')
