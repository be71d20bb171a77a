r"""Figures, statistics and a report from the raw per-run files of a sweep.

Usage::

  python -m results.analyze --results_dir=DIR [--n_resamples=10000]
      [--smooth_window=1] [--seed=0]

or, from Python (the sweep runner calls this at its end)::

  from results import analyze
  summary = analyze.analyze('DIR')

Input layout (written by ``run_experiment.py``)::

  DIR/manifest.json                             flags, versions, git commit
  DIR/<task>/<sensing>/run_<k>/episodes.csv     episode,steps,return,rotation_rad,wall_time_s
  DIR/<task>/<sensing>/run_<k>/eval.csv         episode,return,rotation_rad
  DIR/<task>/<sensing>/run_<k>/config.json

A run is complete when its ``episodes.csv``, ``eval.csv`` and ``config.json``
exist; incomplete runs (still training) are skipped with a warning. Every
complete run is kept: unlike the authors' scripts, no extreme run is dropped.

Outputs, for each task ``T`` found (``T`` is the task directory name, e.g.
``roll``, ``roll_spring`` or ``cartpole_balance``)::

  DIR/figures/T_learning_curve.{png,pdf}      Fig. 2: mean return per episode with
                                              a 95% bootstrap band, against episode
                                              and against samples
  DIR/figures/T_final_last_episode.{png,pdf}  Fig. 3 (a): return of the last training
                                              episode (the paper's measure)
  DIR/figures/T_final_eval.{png,pdf}          Fig. 3 (b): mean return of the final
                                              policy over the eval.csv episodes
  DIR/T_stats.csv, DIR/T_stats.md             per-level and per-pair statistics
  DIR/REPORT.md                               one page embedding all of the above

``T_stats.csv`` is one tidy table: a row per (measure, level) with
``kind=level`` and a row per (measure, pair) with ``kind=pair``. Columns that do
not apply to a kind are empty. Measures are ``last_episode`` and ``eval``. For a
pair, ``level_x`` is the level with more sensing (later in none, touch, force),
``level_y`` the other; t statistics, Hedges' g and ``prob_improvement`` =
P(X > Y) are oriented so that positive means x is better. Holm's adjustment is
across the pairs of one measure and one test. Floats are written with full
precision (``repr``).

The ``steps`` column is the cumulative sample count at the end of each
episode (what the sweep writes); a column of per-episode lengths is detected
(not strictly increasing) and accumulated. ``rotation_rad`` may be NaN (the
sweep writes NaN for dm_control domains); the rotation axes are then omitted.

Runs of unequal length (e.g. an extended sweep) are analysed over their common
first L episodes, and the last-episode measure then uses episode L; a warning
is printed. All files are written atomically (temporary file + ``os.replace``).
"""

import csv
import dataclasses
import io
import itertools
import json
import math
import os
import sys
import tempfile
import warnings
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

# matplotlib (Agg backend) and scipy (via results.stats) are imported on first
# use, so that bad input is reported in well under a second.
DEFAULT_RESAMPLES = 10_000

KNOWN_LEVELS = ('none', 'touch', 'force')
LEVEL_LABELS = {
    'none': 'none (no touch)',
    'touch': 'touch (1D normal force)',
    'force': 'force (3D force vector)',
}
LEVEL_COLORS = {'none': 'tab:blue', 'touch': 'tab:orange', 'force': 'tab:green'}
EXTRA_COLORS = ('tab:red', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:olive',
                'tab:cyan', 'tab:gray')

EPISODE_COLUMNS = ('episode', 'steps', 'return', 'rotation_rad', 'wall_time_s')
EVAL_COLUMNS = ('episode', 'return', 'rotation_rad')
RUN_FILES = ('episodes.csv', 'eval.csv', 'config.json')
FIGURES_SUBDIR = 'figures'
DPI = 200
ALPHA = 0.05

MEASURES = (
    ('last_episode', 'Return of the last training episode (the paper\'s measure)'),
    ('eval', 'Mean return of the final policy over the deterministic '
             'evaluation episodes (eval.csv)'),
)

STATS_COLUMNS = (
    'measure', 'kind', 'level', 'level_x', 'level_y', 'n', 'n_x', 'n_y',
    'mean', 'mean_ci_low', 'mean_ci_high', 'std', 'median', 'iqm',
    'iqm_ci_low', 'iqm_ci_high', 'rotation_rad_mean', 'mean_diff',
    't_student', 'p_student', 'p_student_holm', 't_welch', 'p_welch',
    'p_welch_holm', 'hedges_g', 'prob_improvement')

LAYOUT_HINT = ('expected DIR/<task>/<sensing>/run_<k>/ with '
               + ', '.join(RUN_FILES) + ' (as written by run_experiment.py)')


class AnalysisWarning(UserWarning):
  """Something in the results directory deserves attention (not fatal)."""


def _warn(message: str, collected: List[str]) -> None:
  collected.append(message)
  warnings.warn(message, AnalysisWarning, stacklevel=3)


# ---------------------------------------------------------------------------
# Reading the raw files.


@dataclasses.dataclass
class Run:
  """One complete Monte Carlo run."""
  path: str
  level: str
  config: dict
  episodes: Dict[str, np.ndarray]  # column -> values, ordered by episode
  eval: Dict[str, np.ndarray]


def _read_csv(path: str, required: Sequence[str]) -> Dict[str, np.ndarray]:
  """Reads a numeric CSV into column arrays; checks the required columns."""
  try:
    with open(path, newline='') as f:
      reader = csv.DictReader(f)
      fields = reader.fieldnames or []
      missing = [c for c in required if c not in fields]
      if missing:
        raise ValueError(
            f'{path}: missing column(s) {missing}; expected at least '
            f'{list(required)}, found {fields}')
      rows = list(reader)
  except OSError as e:
    raise ValueError(f'cannot read {path}: {e}') from e
  out = {}
  for c in required:
    try:
      out[c] = np.array([float(r[c]) for r in rows], dtype=np.float64)
    except (TypeError, ValueError) as e:
      raise ValueError(f'{path}: column {c!r} is not numeric ({e})') from e
  if rows:
    order = np.argsort(out['episode'], kind='stable')
    out = {c: v[order] for c, v in out.items()}
  return out


def _level_order(levels: Sequence[str]) -> List[str]:
  known = [lv for lv in KNOWN_LEVELS if lv in levels]
  return known + sorted(lv for lv in levels if lv not in KNOWN_LEVELS)


def _run_sort_key(name: str):
  suffix = name[len('run_'):]
  return (0, int(suffix), name) if suffix.isdigit() else (1, 0, name)


def discover(results_dir: str) -> Tuple[Dict[str, Dict[str, List[str]]], int]:
  """Finds the complete runs in a results directory.

  Args:
    results_dir: The sweep's output directory.

  Returns:
    ({task: {level: [run_dir, ...]}}, number of incomplete runs skipped).
    Tasks are sorted by name, levels in the order none, touch, force, then
    any other sorted by name; runs by their index.

  Raises:
    ValueError: If ``results_dir`` is not a directory.
  """
  if not os.path.isdir(results_dir):
    raise ValueError(f'results_dir {results_dir!r} is not a directory')
  found: Dict[str, Dict[str, List[str]]] = {}
  incomplete = 0
  for task in sorted(os.listdir(results_dir)):
    task_dir = os.path.join(results_dir, task)
    if task == FIGURES_SUBDIR or task.startswith('.') or not os.path.isdir(
        task_dir):
      continue
    levels: Dict[str, List[str]] = {}
    for level in os.listdir(task_dir):
      level_dir = os.path.join(task_dir, level)
      if level.startswith('.') or not os.path.isdir(level_dir):
        continue
      runs = []
      for name in sorted(os.listdir(level_dir), key=_run_sort_key):
        run_dir = os.path.join(level_dir, name)
        if not name.startswith('run_') or not os.path.isdir(run_dir):
          continue
        if all(os.path.isfile(os.path.join(run_dir, f)) for f in RUN_FILES):
          runs.append(run_dir)
        else:
          incomplete += 1
      if runs:
        levels[level] = runs
    if levels:
      found[task] = {lv: levels[lv] for lv in _level_order(list(levels))}
  return found, incomplete


def load_run(run_dir: str, level: str) -> Run:
  """Reads one complete run.

  Args:
    run_dir: Directory holding episodes.csv, eval.csv and config.json.
    level: The sensing level (directory name) it belongs to.

  Returns:
    The `Run`.

  Raises:
    ValueError: If a file is unreadable, malformed or has no rows.
  """
  config = read_json(os.path.join(run_dir, 'config.json'))
  episodes = _read_csv(os.path.join(run_dir, 'episodes.csv'), EPISODE_COLUMNS)
  if episodes['episode'].size == 0:
    raise ValueError(f'{run_dir}/episodes.csv has no episodes')
  evals = _read_csv(os.path.join(run_dir, 'eval.csv'), EVAL_COLUMNS)
  return Run(run_dir, level, config if isinstance(config, dict) else {},
             episodes, evals)


def read_json(path: str):
  """Reads a JSON file; ValueError (naming the file) if unreadable or malformed."""
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise ValueError(f'{path}: not a readable JSON file ({e})') from e


# ---------------------------------------------------------------------------
# Helpers: atomic writes, formatting.


def atomic_write(path: str, write: Callable[[str], None]) -> None:
  """Calls ``write(tmp)`` on a temporary file beside ``path``, then renames it.

  The file gets the permissions of the umask (mkstemp creates 0600); nothing is
  left behind if ``write`` raises.
  """
  directory = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(dir=directory, prefix='.' + os.path.basename(path),
                             suffix='.tmp')
  os.close(fd)
  try:
    write(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def _atomic_write_text(path: str, text: str) -> None:
  def write(tmp):
    with open(tmp, 'w', newline='', encoding='utf-8') as f:
      f.write(text)
  atomic_write(path, write)


def _matplotlib():
  """Imports matplotlib with the Agg backend; returns (Figure, Line2D)."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  if 'matplotlib.pyplot' not in sys.modules:  # leave a user's pyplot alone
    matplotlib.use('Agg')
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  from matplotlib.lines import Line2D  # pylint: disable=g-import-not-at-top
  return Figure, Line2D


def _stats():
  from results import stats  # pylint: disable=g-import-not-at-top
  return stats


def _atomic_savefig(fig, path_stem: str) -> List[str]:
  """Saves ``fig`` as path_stem.png (DPI dots per inch) and path_stem.pdf."""
  written = []
  for fmt in ('png', 'pdf'):
    path = f'{path_stem}.{fmt}'
    atomic_write(path, lambda tmp, fmt=fmt: fig.savefig(
        tmp, format=fmt, dpi=DPI, bbox_inches='tight',
        metadata={'CreationDate': None} if fmt == 'pdf' else None))
    written.append(path)
  return written


def _fmt(v, digits: int = 3) -> str:
  """About ``digits`` significant figures, fixed-point for usual magnitudes."""
  if v is None or (isinstance(v, float) and math.isnan(v)):
    return 'n/a'
  if isinstance(v, (int, np.integer)):
    return str(int(v))
  if math.isinf(v):
    return '∞' if v > 0 else '−∞'
  a = abs(v)
  if a != 0 and (a < 1e-3 or a >= 1e6):
    return f'{v:.{digits}g}'
  decimals = max(digits - 1 - (int(math.floor(math.log10(a))) if a else 0), 0)
  return f'{v:.{min(decimals, digits)}f}'


def _fmt_p(p) -> str:
  if p is None or (isinstance(p, float) and math.isnan(p)):
    return 'n/a'
  return f'{p:.2g}' if p < 0.001 else f'{p:.3g}'  # 0.0496 stays below 0.05


def _level_color(level: str, i: int) -> str:
  return LEVEL_COLORS.get(level, EXTRA_COLORS[i % len(EXTRA_COLORS)])


def _level_label(level: str) -> str:
  return LEVEL_LABELS.get(level, level)


def _rotation_per_return(runs: Sequence[Run]) -> Optional[float]:
  """rad per unit of return if rotation_rad is proportional to return.

  For the hand tasks the per-step reward is rad/s, so rotation = return x
  control timestep; the factor is recovered from the data rather than assumed,
  and None is returned for domains where the columns are unrelated.
  """
  ret = np.concatenate([r.episodes['return'] for r in runs])
  rot = np.concatenate([r.episodes['rotation_rad'] for r in runs])
  if ret.size == 0 or not (np.all(np.isfinite(ret)) and
                           np.all(np.isfinite(rot))):
    return None
  denom = float(ret @ ret)
  if denom == 0:
    return None
  k = float(ret @ rot) / denom
  scale = max(float(np.abs(rot).max()), 1e-12)
  if k > 0 and np.allclose(rot, k * ret, rtol=1e-4, atol=1e-6 * scale):
    return k
  return None


def _add_rotation_axis(ax, k: Optional[float]) -> None:
  if k is None:
    return
  sec = ax.secondary_yaxis('right', functions=(lambda v: v * k,
                                               lambda v: v / k))
  sec.set_ylabel('ball rotation (rad)')


# ---------------------------------------------------------------------------
# Per-task analysis.


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
  """Trailing moving average along the last axis (shorter window at start)."""
  if window <= 1:
    return x
  c = np.cumsum(x, axis=-1)
  out = np.empty_like(x)
  n = x.shape[-1]
  idx = np.arange(n)
  lo = idx - window
  prev = np.where(lo[None, :] >= 0, np.take(c, np.maximum(lo, 0), axis=-1), 0)
  out[...] = (c - prev) / np.minimum(idx + 1, window)
  return out


def _cumulative_samples(steps: np.ndarray) -> np.ndarray:
  """Samples seen by the end of each episode.

  The sweep writes ``steps`` as the cumulative sample count at the episode's
  end (strictly increasing); a column of per-episode lengths (not strictly
  increasing, e.g. constant 1000) is accumulated instead.
  """
  if steps.size < 2 or np.all(np.diff(steps) > 0):
    return steps
  return np.cumsum(steps)


def _learning_curve_figure(task: str, curves: dict, length: int,
                           k_rot: Optional[float], smooth_window: int,
                           confidence: float):
  figure_cls, _ = _matplotlib()
  fig = figure_cls(figsize=(10, 4))
  ax_ep, ax_s = fig.subplots(1, 2, sharey=True)
  episodes = np.arange(1, length + 1)
  for i, (level, c) in enumerate(curves.items()):
    color = _level_color(level, i)
    label = f'{_level_label(level)}, N={c["n"]}'
    for ax, x in ((ax_ep, episodes), (ax_s, c['samples'])):
      ax.plot(x, c['mean'], color=color, lw=1.4, label=label)
      ax.fill_between(x, c['lo'], c['hi'], color=color, alpha=0.22, lw=0)
  ax_ep.set_xlabel('training episode')
  ax_s.set_xlabel('samples (environment steps)')
  ax_ep.set_ylabel('episode return')
  ax_s.ticklabel_format(axis='x', style='sci', scilimits=(0, 3))
  _add_rotation_axis(ax_s, k_rot)
  for ax in (ax_ep, ax_s):
    ax.grid(alpha=0.3)
  ax_ep.legend(loc='best', fontsize=8)
  smooth = ('' if smooth_window <= 1 else
            f'; trailing moving average over {smooth_window} episodes')
  fig.suptitle(f'{task}: learning curves, mean over runs with '
               f'{confidence:.0%} bootstrap CI{smooth}', fontsize=10)
  return fig


def _final_box_figure(task: str, measure_title: str,
                      values: Dict[str, np.ndarray], pairs: List[dict],
                      k_rot: Optional[float], seed: int):
  figure_cls, line_cls = _matplotlib()
  levels = list(values)
  fig = figure_cls(figsize=(1.6 * len(levels) + 2.2, 4.8))
  ax = fig.subplots()
  data = [values[lv] for lv in levels]
  positions = np.arange(1, len(levels) + 1)
  ax.boxplot(data, positions=positions, widths=0.5, showmeans=True,
             showfliers=False,  # every point is drawn below
             meanprops=dict(marker='D', markerfacecolor='white',
                            markeredgecolor='black', markersize=6),
             medianprops=dict(color='black'))
  jitter_rng = np.random.default_rng(seed)
  for i, (pos, v) in enumerate(zip(positions, data)):
    xs = pos + jitter_rng.uniform(-0.15, 0.15, size=v.size)
    ax.scatter(xs, v, s=14, alpha=0.75, color=_level_color(levels[i], i),
               edgecolors='none', zorder=3)
  ax.set_xticks(positions)
  ax.set_xticklabels([f'{lv}\nN={values[lv].size}' for lv in levels])
  ax.set_xlabel('sensing level')
  ax.set_ylabel('episode return')
  _add_rotation_axis(ax, k_rot)
  # Brackets with the pairwise p-values, shortest spans lowest.
  all_v = np.concatenate(data)
  top, span = float(all_v.max()), float(np.ptp(all_v)) or 1.0
  step = 0.09 * span
  index = {lv: i for i, lv in enumerate(levels)}
  ordered = sorted(pairs, key=lambda p: (abs(index[p['level_x']] -
                                             index[p['level_y']]),
                                         min(index[p['level_x']],
                                             index[p['level_y']])))
  for j, p in enumerate(ordered):
    a, b = sorted((positions[index[p['level_x']]],
                   positions[index[p['level_y']]]))
    y = top + step * (j + 0.6)
    ax.plot([a, a, b, b], [y, y + 0.25 * step, y + 0.25 * step, y], lw=1,
            color='black')
    ax.text((a + b) / 2, y + 0.3 * step,
            f'p={_fmt_p(p["p_student"])} (Holm {_fmt_p(p["p_student_holm"])})',
            ha='center', va='bottom', fontsize=8)
  ax.set_ylim(top=top + step * (len(ordered) + 0.8))
  ax.grid(axis='y', alpha=0.3)
  legend_handles = [
      line_cls([], [], marker='D', ls='none',
                              markerfacecolor='white', markeredgecolor='black',
                              label='mean'),
      line_cls([], [], color='black', label='median'),
  ]
  ax.legend(handles=legend_handles, loc='lower right', fontsize=8)
  fig.suptitle(f'{task}: {measure_title}\nall runs shown; two-sided Student\'s '
               f't p-values (Holm-adjusted across pairs)', fontsize=9)
  return fig


def _stats_rows(measure: str, values: Dict[str, np.ndarray],
                rotation: Dict[str, np.ndarray], n_resamples: int,
                confidence: float, rng: np.random.Generator
                ) -> Tuple[List[dict], List[dict]]:
  stats = _stats()
  level_rows = []
  for level, v in values.items():
    row = {'measure': measure, 'kind': 'level', 'level': level}
    row.update(stats.describe(v, confidence, n_resamples, rng))
    row['rotation_rad_mean'] = float(np.mean(rotation[level]))
    level_rows.append(row)
  pair_rows = []
  for y_level, x_level in itertools.combinations(list(values), 2):
    x, y = values[x_level], values[y_level]
    row = {'measure': measure, 'kind': 'pair', 'level_x': x_level,
           'level_y': y_level, 'n_x': int(x.size), 'n_y': int(y.size),
           'mean_diff': float(x.mean() - y.mean())}
    if x.size + y.size > 2:
      with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)  # constant samples
        row.update(stats.compare(x, y))
    else:
      row.update({k: float('nan') for k in (
          't_student', 'p_student', 't_welch', 'p_welch', 'hedges_g')})
      row['prob_improvement'] = stats.probability_of_improvement(x, y)
    pair_rows.append(row)
  for test in ('student', 'welch'):
    adjusted = stats.holm([r[f'p_{test}'] for r in pair_rows])
    for r, p in zip(pair_rows, adjusted):
      r[f'p_{test}_holm'] = float(p)
  return level_rows, pair_rows


def _stats_csv(rows: Sequence[dict]) -> str:
  buf = io.StringIO()
  writer = csv.DictWriter(buf, fieldnames=STATS_COLUMNS, lineterminator='\n')
  writer.writeheader()
  for row in rows:
    out = {}
    for c in STATS_COLUMNS:
      v = row.get(c, '')
      out[c] = repr(float(v)) if isinstance(v, (float, np.floating)) else v
    writer.writerow(out)
  return buf.getvalue()


def _stats_md(task: str, measures: Dict[str, dict], confidence: float) -> str:
  ci = f'{confidence:.0%} CI'
  lines = []
  for measure, title in MEASURES:
    m = measures[measure]
    lines += [f'### {task} — {title}', '',
              f'| level | N | mean [{ci}] | std | median | IQM [{ci}] | '
              'rotation (rad, mean) |',
              '|---|---:|---:|---:|---:|---:|---:|']
    for r in m['levels']:
      lines.append(
          f'| {r["level"]} | {r["n"]} | {_fmt(r["mean"])} '
          f'[{_fmt(r["mean_ci_low"])}, {_fmt(r["mean_ci_high"])}] | '
          f'{_fmt(r["std"])} | {_fmt(r["median"])} | {_fmt(r["iqm"])} '
          f'[{_fmt(r["iqm_ci_low"])}, {_fmt(r["iqm_ci_high"])}] | '
          f'{_fmt(r["rotation_rad_mean"])} |')
    lines += ['', '| X vs Y | mean X − Y | Student t | p | p (Holm) | '
              'Welch t | p | p (Holm) | Hedges\' g | P(X>Y) |',
              '|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|']
    for r in m['pairs']:
      lines.append(
          f'| {r["level_x"]} vs {r["level_y"]} | {_fmt(r["mean_diff"])} | '
          f'{_fmt(r["t_student"])} | {_fmt_p(r["p_student"])} | '
          f'{_fmt_p(r["p_student_holm"])} | {_fmt(r["t_welch"])} | '
          f'{_fmt_p(r["p_welch"])} | {_fmt_p(r["p_welch_holm"])} | '
          f'{_fmt(r["hedges_g"])} | {_fmt(r["prob_improvement"], 2)} |')
    lines.append('')
  lines += [
      f'All complete runs are kept (none dropped). Intervals are percentile '
      f'bootstrap {ci}s over runs; IQM = mean of the middle 50% of runs. '
      'Two-sided tests; Holm adjusts across the pairs of one measure and one '
      'test. Hedges\' g and P(X>Y) (ties count ½) are positive/above ½ when X '
      'is better.', '']
  return '\n'.join(lines)


def _verdict(task: str, measure: str, title: str, m: dict) -> str:
  """Says in words which level is best and whether it is significant."""
  levels = m['levels']
  if len(levels) < 2:
    return (f'- **{title}**: only one level ({levels[0]["level"]}) — '
            'nothing to compare.')
  best = max(levels, key=lambda r: r['mean'])
  parts = []
  for p in m['pairs']:
    if best['level'] not in (p['level_x'], p['level_y']):
      continue
    other = p['level_y'] if p['level_x'] == best['level'] else p['level_x']
    raw, adj = p['p_student'], p['p_student_holm']
    if math.isnan(raw):
      sig = 'cannot be tested (too few runs)'
    elif adj <= ALPHA:
      sig = 'is significant at 0.05 both raw and Holm-adjusted'
    elif raw <= ALPHA:
      sig = 'is significant at 0.05 raw but not after Holm adjustment'
    else:
      sig = 'is not significant at 0.05'
    welch = ''
    if not math.isnan(p['p_welch']) and (p['p_welch'] <= ALPHA) != (
        raw <= ALPHA):
      welch = f'; Welch\'s test disagrees (p={_fmt_p(p["p_welch"])})'
    parts.append(
        f'over {other} (mean {_fmt(next(r["mean"] for r in levels if r["level"] == other))}) '
        f'it {sig} (Student p={_fmt_p(raw)}, Holm {_fmt_p(adj)}; '
        f'P(better)={_fmt(p["prob_improvement"], 2)}{welch})')
  return (f'- **{title}**: `{best["level"]}` has the highest mean '
          f'({_fmt(best["mean"])}, IQM {_fmt(best["iqm"])}, '
          f'N={best["n"]}); ' + '; '.join(parts) + '.')


def _analyze_task(results_dir: str, task: str, level_dirs: Dict[str, List[str]],
                  n_resamples: int, smooth_window: int, confidence: float,
                  seed: int, warned: List[str]) -> dict:
  stats = _stats()
  runs = {lv: [load_run(d, lv) for d in dirs] for lv, dirs in level_dirs.items()}
  all_runs = [r for rs in runs.values() for r in rs]
  lengths = [r.episodes['episode'].size for r in all_runs]
  length = min(lengths)
  task_warnings = []
  if len(set(lengths)) > 1:
    msg = (f'{task}: runs have unequal lengths ({min(lengths)} to '
           f'{max(lengths)} episodes); analysing the common first {length} '
           f'episodes, and the last-episode measure uses episode {length}.')
    _warn(msg, warned)
    task_warnings.append(msg)
  rng = np.random.default_rng(seed)
  k_rot = _rotation_per_return(all_runs)

  curves = {}
  for lv, rs in runs.items():
    returns = np.stack([r.episodes['return'][:length] for r in rs])
    samples = np.stack([_cumulative_samples(r.episodes['steps'])[:length]
                        for r in rs])
    smoothed = _moving_average(returns, smooth_window)
    lo, hi = stats.bootstrap_ci_mean_columns(
        smoothed, confidence, min(n_resamples, 2000), rng)
    curves[lv] = {'n': len(rs), 'mean': smoothed.mean(axis=0), 'lo': lo,
                  'hi': hi, 'samples': samples.mean(axis=0)}

  finals = {'last_episode': {}, 'eval': {}}
  rotations = {'last_episode': {}, 'eval': {}}
  for lv, rs in runs.items():
    finals['last_episode'][lv] = np.array(
        [r.episodes['return'][length - 1] for r in rs])
    rotations['last_episode'][lv] = np.array(
        [r.episodes['rotation_rad'][length - 1] for r in rs])
    with_eval = [r for r in rs if r.eval['return'].size > 0]
    if len(with_eval) < len(rs):
      msg = (f'{task}/{lv}: {len(rs) - len(with_eval)} run(s) have an empty '
             'eval.csv and are left out of the eval measure.')
      _warn(msg, warned)
      task_warnings.append(msg)
    if with_eval:
      finals['eval'][lv] = np.array([r.eval['return'].mean()
                                     for r in with_eval])
      rotations['eval'][lv] = np.array([r.eval['rotation_rad'].mean()
                                        for r in with_eval])
  eval_k = sorted({int(r.eval['return'].size) for r in all_runs})

  measures = {}
  rows = []
  for measure, _ in MEASURES:
    level_rows, pair_rows = _stats_rows(measure, finals[measure],
                                        rotations[measure], n_resamples,
                                        confidence, rng)
    measures[measure] = {'levels': level_rows, 'pairs': pair_rows}
    rows += level_rows + pair_rows

  fig_dir = os.path.join(results_dir, FIGURES_SUBDIR)
  os.makedirs(fig_dir, exist_ok=True)
  files = []
  figures = {}
  stem = os.path.join(fig_dir, f'{task}_learning_curve')
  files += _atomic_savefig(_learning_curve_figure(
      task, curves, length, k_rot, smooth_window, confidence), stem)
  figures['learning_curve'] = stem
  titles = dict(MEASURES)
  titles['eval'] = (f'Mean return of the final policy over K={"/".join(map(str, eval_k))} '
                    'deterministic evaluation episodes')
  for measure, _ in MEASURES:
    if not finals[measure]:
      continue
    stem = os.path.join(fig_dir, f'{task}_final_{measure}')
    files += _atomic_savefig(_final_box_figure(
        task, titles[measure], finals[measure], measures[measure]['pairs'],
        k_rot, seed), stem)
    figures[measure] = stem
  csv_path = os.path.join(results_dir, f'{task}_stats.csv')
  md_path = os.path.join(results_dir, f'{task}_stats.md')
  _atomic_write_text(csv_path, _stats_csv(rows))
  md = _stats_md(task, measures, confidence)
  _atomic_write_text(md_path, md)
  files += [csv_path, md_path]
  return {
      'levels': list(runs),
      'n_runs': {lv: len(rs) for lv, rs in runs.items()},
      'episodes': length,
      'eval_episodes': eval_k,
      'rotation_per_return': k_rot,
      'measures': measures,
      'figures': figures,
      'stats_md': md,
      'files': files,
      'warnings': task_warnings,
      'titles': titles,
  }


def _report(results_dir: str, tasks: Dict[str, dict], manifest: Optional[dict],
            incomplete: int, smooth_window: int, confidence: float,
            n_resamples: int, seed: int) -> str:
  lines = ['# Results report', '']
  if manifest is not None:
    commit = manifest.get('git_commit', 'unknown')
    host = manifest.get('host', 'unknown')
    lines.append(f'Sweep: git commit `{commit}`, host `{host}`. '
                 'Flags and package versions are in `manifest.json`.')
  else:
    lines.append('No `manifest.json` found: the provenance of these runs is '
                 'unknown.')
  lines += [
      '',
      'Every complete run is kept: unlike the original authors\' scripts, no '
      'extreme run is dropped. Two final-reward measures are reported: '
      '**(a)** the return of the last training episode (the paper\'s '
      'measure), and **(b)** the mean return of the final policy over the '
      'deterministic evaluation episodes in `eval.csv`. Significance uses '
      'the paper\'s two-sided Student\'s t-test at 0.05, raw and '
      'Holm-adjusted across the pairs of levels; Welch\'s test is in the '
      f'tables. Bands and intervals are percentile bootstrap {confidence:.0%} '
      f'CIs over runs ({n_resamples} resamples, seed {seed}).',
      '']
  if incomplete:
    lines += [f'{incomplete} incomplete run(s) (no eval.csv, episodes.csv or '
              'config.json yet) were skipped.', '']
  lines += ['## Summary', '']
  for task, t in tasks.items():
    lines.append(f'**{task}** ({", ".join(f"{lv}: N={n}" for lv, n in t["n_runs"].items())}; '
                 f'{t["episodes"]} training episodes):')
    lines.append('')
    for measure, _ in MEASURES:
      if t['measures'][measure]['levels']:
        lines.append(_verdict(task, measure, t['titles'][measure],
                              t['measures'][measure]))
    lines.append('')
  for task, t in tasks.items():
    lines += [f'## {task}', '']
    for w in t['warnings']:
      lines += [f'> Warning: {w}', '']
    k_rot = t['rotation_per_return']
    if k_rot is not None:
      lines += [f'Rotation in radians = return × {k_rot:.4g} (right-hand '
                'axes).', '']
    rel = lambda stem: os.path.relpath(stem, results_dir).replace(os.sep, '/')
    smooth = ('raw per-episode returns' if smooth_window <= 1 else
              f'trailing moving average over {smooth_window} episodes')
    lines += [f'![{task} learning curves]({rel(t["figures"]["learning_curve"])}.png)',
              '',
              f'*Learning curves ({smooth}): mean episode return over runs '
              f'with a {confidence:.0%} bootstrap band, against training '
              'episode (left) and samples (right). '
              f'[PDF]({rel(t["figures"]["learning_curve"])}.pdf)*', '']
    for measure, label in (('last_episode', '(a)'), ('eval', '(b)')):
      if measure not in t['figures']:
        continue
      stem = rel(t['figures'][measure])
      lines += [f'![{task} final reward {label}]({stem}.png)', '',
                f'*{label} {t["titles"][measure]}. Boxes: quartiles and '
                'median; diamond: mean; dots: every run; brackets: Student\'s '
                f't p-values with Holm-adjusted values. [PDF]({stem}.pdf)*', '']
    lines += [t['stats_md'], f'Machine-readable: `{task}_stats.csv`.', '']
  return '\n'.join(lines)


def analyze(results_dir: str, n_resamples: int = DEFAULT_RESAMPLES,
            smooth_window: int = 1, confidence: float = 0.95,
            seed: int = 0) -> dict:
  """Regenerates every figure, table and the report of a sweep.

  Args:
    results_dir: The sweep's output directory (see the module docstring).
    n_resamples: Bootstrap resamples for the final-reward intervals (the
      learning-curve bands use min(n_resamples, 2000)).
    smooth_window: Trailing moving-average window (episodes) applied to each
      run's learning curve before averaging; 1 plots raw returns.
    confidence: Coverage of every confidence interval, in (0, 1).
    seed: Seed of the bootstrap and of the jitter of the box-plot points.

  Returns:
    A dict: ``tasks`` maps each task to its levels, ``n_runs``, number of
    ``episodes`` analysed, ``measures`` (per-level and per-pair statistics
    rows), ``figures`` and ``files``; ``report`` is the REPORT.md path,
    ``files`` every file written and ``warnings`` the warnings issued.

  Raises:
    ValueError: If the directory does not exist, holds no complete run, a raw
      file is malformed, or an argument is out of range.
  """
  if n_resamples < 1:
    raise ValueError(f'n_resamples must be >= 1, got {n_resamples}')
  if smooth_window < 1:
    raise ValueError(f'smooth_window must be >= 1, got {smooth_window}')
  if not 0 < confidence < 1:
    raise ValueError(f'confidence must be in (0, 1), got {confidence}')
  found, incomplete = discover(results_dir)
  if not found:
    extra = (f' ({incomplete} incomplete run(s) found: missing one of '
             f'{", ".join(RUN_FILES)})' if incomplete else '')
    raise ValueError(f'no complete runs in {results_dir!r}{extra}; '
                     f'{LAYOUT_HINT}')
  warned: List[str] = []
  if incomplete:
    _warn(f'skipping {incomplete} incomplete run(s) in {results_dir} '
          f'(missing one of {", ".join(RUN_FILES)})', warned)
  manifest = None
  manifest_path = os.path.join(results_dir, 'manifest.json')
  if os.path.isfile(manifest_path):
    try:
      with open(manifest_path) as f:
        manifest = json.load(f)
      if not isinstance(manifest, dict):
        raise ValueError('not a JSON object')
    except (OSError, ValueError) as e:
      _warn(f'{manifest_path} is unreadable ({e}); ignoring it', warned)
      manifest = None
  tasks = {}
  for task, level_dirs in found.items():
    tasks[task] = _analyze_task(results_dir, task, level_dirs, n_resamples,
                                smooth_window, confidence, seed, warned)
  report_path = os.path.join(results_dir, 'REPORT.md')
  _atomic_write_text(report_path, _report(results_dir, tasks, manifest,
                                          incomplete, smooth_window,
                                          confidence, n_resamples, seed))
  files = [f for t in tasks.values() for f in t['files']] + [report_path]
  return {'tasks': tasks, 'report': report_path, 'files': files,
          'warnings': warned}


def _define_flags():
  # Flags are defined only when run as a script, so that importing this module
  # (the sweep calls `analyze()`) never clashes with run_experiment's flags.
  from absl import flags  # pylint: disable=g-import-not-at-top
  flags.DEFINE_string('results_dir', None, 'Sweep output directory.',
                      required=True)
  flags.DEFINE_integer('n_resamples', DEFAULT_RESAMPLES,
                       'Bootstrap resamples.', lower_bound=1)
  flags.DEFINE_integer('smooth_window', 1, 'Moving-average window (episodes) '
                       'for the learning curves; 1 = raw.', lower_bound=1)
  flags.DEFINE_float('confidence', 0.95, 'Coverage of the intervals.')
  flags.DEFINE_integer('seed', 0, 'Bootstrap and jitter seed.')
  return flags.FLAGS


def main(argv):
  """CLI entry point: prints the files written, or a one-line error."""
  if len(argv) > 1:
    raise SystemExit(f'analyze: unexpected arguments {argv[1:]}')
  flags_ = _FLAGS
  warnings.simplefilter('always', AnalysisWarning)
  warnings.formatwarning = lambda msg, cat, *a, **k: f'WARNING: {msg}\n'
  try:
    summary = analyze(flags_.results_dir, flags_.n_resamples,
                      flags_.smooth_window, flags_.confidence, flags_.seed)
  except ValueError as e:
    raise SystemExit(f'analyze: error: {e}') from None
  for task, t in summary['tasks'].items():
    print(f'{task}: ' + ', '.join(f'{lv} N={n}' for lv, n in t['n_runs'].items())
          + f', {t["episodes"]} episodes')
  for f in summary['files']:
    print(f'wrote {f}')


if __name__ == '__main__':
  from absl import app  # pylint: disable=g-import-not-at-top
  _FLAGS = _define_flags()
  app.run(main)
