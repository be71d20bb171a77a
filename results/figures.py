"""Figures of a sweep: learning curves, final-reward box plots, the authors' trimming,
and the utility of sensing across conditions.

Every axis carries its unit; legends sit outside the axes, never on the data; a figure
of one sensing level claims no p-value. Figures are written as PNG (200 dpi) and PDF
through the one atomic writer (`experiment.layout.atomic_write`).
"""

import io
import sys
from typing import Dict, List, Optional, Sequence

import numpy as np

from experiment import layout
from results import bootstrap
from results import measures as measures_lib
from results import tables

DPI = 200
LEVEL_COLORS = {'none': 'tab:blue', 'touch': 'tab:orange', 'force': 'tab:green',
                'touch_null': 'tab:red', 'force_null': 'tab:purple',
                'touch_shift': 'tab:pink', 'force_shift': 'tab:brown',
                'touch_zeros': 'tab:gray', 'force_zeros': 'tab:olive'}
EXTRA_COLORS = ('tab:brown', 'tab:pink', 'tab:olive', 'tab:cyan', 'tab:gray')
# Units of the task keyword arguments (hand_suite.load's task_kwargs).
KWARG_UNITS = {
    'hinge_stiffness': 'N·m/rad', 'hinge_damping': 'N·m·s/rad',
    'hinge_springdamper': 'time constant s, damping ratio', 'ball_mass': 'kg',
    'ball_radius': 'm', 'ball_friction': 'sliding coefficient, 1',
    'control_timestep': 's', 'time_limit': 's', 'init_noise': 'rad and m',
    'sensor_noise': 'N',
}


def _figure_cls():
  import matplotlib  # pylint: disable=g-import-not-at-top
  if 'matplotlib.pyplot' not in sys.modules:  # leave a user's pyplot alone
    matplotlib.use('Agg')
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  return Figure


def color(level: str, i: int = 0) -> str:
  return LEVEL_COLORS.get(level, EXTRA_COLORS[i % len(EXTRA_COLORS)])


FORMATS = ('png', 'pdf')


def save(fig, stem: str, formats: Sequence[str] = FORMATS) -> List[str]:
  """Writes ``fig`` as stem.png and stem.pdf (or ``formats``) atomically.

  Returns:
    The paths written.
  """
  written = []
  for fmt in formats:
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=DPI, bbox_inches='tight',
                metadata={'CreationDate': None} if fmt == 'pdf' else None)
    path = f'{stem}.{fmt}'
    layout.atomic_write(path, buf.getvalue())
    written.append(path)
  return written


def return_label(timing: measures_lib.Timing, what: str = 'episode return') -> str:
  """'episode return (100 × rad)' for the hand tasks, else the reward's own units."""
  if timing.dt is None:
    return f'{what} (reward units)'
  return f'{what} ({tables.return_unit(timing)})'


def _rotation_axis(ax, timing: measures_lib.Timing, what: str) -> None:
  if timing.dt is None:
    return
  dt = timing.dt
  sec = ax.secondary_yaxis('right', functions=(lambda v: v * dt, lambda v: v / dt))
  sec.set_ylabel(f'{what} (rad)')


def _legend_below(fig, ax, handles=None, ncol: int = 3) -> None:
  handles, labels = (ax.get_legend_handles_labels() if handles is None
                     else (handles, [h.get_label() for h in handles]))
  fig.legend(handles, labels, loc='upper center', bbox_to_anchor=(0.5, 0.0),
             ncol=max(1, min(ncol, len(handles))), fontsize=8, frameon=False)


def learning_curves(cond: measures_lib.Condition, smooth: int, n_resamples: int,
                    seed: int):
  """Mean return per episode over runs, with a 95% bootstrap band, per level.

  Args:
    cond: The condition.
    smooth: Trailing moving-average window (episodes) applied to each run's curve
      before averaging; 1 = raw.
    n_resamples: Bootstrap resamples of the band.
    seed: Seed of the band's bootstrap (per level).

  Returns:
    A matplotlib Figure: against training episode (left) and samples (right).
  """
  fig = _figure_cls()(figsize=(10, 4))
  ax_ep, ax_s = fig.subplots(1, 2, sharey=True)
  episodes = np.arange(1, cond.length + 1)
  for i, (level, rs) in enumerate(cond.runs.items()):
    returns = measures_lib.moving_average(
        np.stack([r.episodes['return'][:cond.length] for r in rs]), smooth)
    samples = np.stack([measures_lib.cumulative_samples(r.episodes['steps'])
                        [:cond.length] for r in rs]).mean(axis=0)
    lo, hi = bootstrap.bootstrap_ci_mean_columns(
        returns, 0.95, n_resamples, tables.rng_for(seed, cond.name, 'curve', level))
    label = f'{measures_lib.level_label(level)}, N={len(rs)}'
    for ax, x in ((ax_ep, episodes), (ax_s, samples)):
      ax.plot(x, returns.mean(axis=0), color=color(level, i), lw=1.4,
              label=label if ax is ax_ep else None)
      ax.fill_between(x, lo, hi, color=color(level, i), alpha=0.22, lw=0)
  ax_ep.set_xlabel('training episode (count)')
  ax_s.set_xlabel('samples (environment steps)')
  ax_ep.set_ylabel(return_label(cond.timing))
  ax_s.ticklabel_format(axis='x', style='sci', scilimits=(0, 3))
  _rotation_axis(ax_s, cond.timing, 'ball rotation in the episode')
  for ax in (ax_ep, ax_s):
    ax.grid(alpha=0.3)
  _legend_below(fig, ax_ep)
  smooth_text = ('' if smooth <= 1 else
                 f'; trailing moving average over {smooth} episodes')
  fig.suptitle(f'{cond.name}: learning curves, mean over runs with 95% bootstrap '
               f'CI{smooth_text}', fontsize=10)
  return fig


def _brackets(ax, levels: Sequence[str], positions, pair_rows: Sequence[dict],
              top: float, span: float, key: str = 'p_student',
              holm_key: Optional[str] = 'p_student_holm') -> int:
  """Draws p-value brackets over the boxes; returns how many were drawn."""
  index = {lv: i for i, lv in enumerate(levels)}
  shown = [p for p in pair_rows
           if len(levels) <= 3 or measures_lib.BASELINE in (p['level_x'], p['level_y'])
           or measures_lib.real_level_of(p['level_x']) == p['level_y']]
  shown.sort(key=lambda p: (abs(index[p['level_x']] - index[p['level_y']]),
                            min(index[p['level_x']], index[p['level_y']])))
  step = 0.09 * span
  for j, p in enumerate(shown):
    a, b = sorted((positions[index[p['level_x']]], positions[index[p['level_y']]]))
    y = top + step * (j + 0.6)
    ax.plot([a, a, b, b], [y, y + 0.25 * step, y + 0.25 * step, y], lw=1,
            color='black')
    text = f'p={tables.fmt_p(p[key])}'
    if holm_key:
      text += f' (Holm {tables.fmt_p(p[holm_key])})'
    ax.text((a + b) / 2, y + 0.3 * step, text, ha='center', va='bottom', fontsize=7)
  ax.set_ylim(top=top + step * (len(shown) + 0.8))
  return len(shown)


def _box(ax, values: Dict[str, np.ndarray], seed_rng: np.random.Generator):
  from matplotlib.lines import Line2D  # pylint: disable=g-import-not-at-top
  levels = list(values)
  positions = np.arange(1, len(levels) + 1)
  data = [values[lv] for lv in levels]
  ax.boxplot(data, positions=positions, widths=0.5, showmeans=True,
             showfliers=False,  # every point is drawn
             meanprops=dict(marker='D', markerfacecolor='white',
                            markeredgecolor='black', markersize=6),
             medianprops=dict(color='black'))
  for i, (pos, v) in enumerate(zip(positions, data)):
    ax.scatter(pos + seed_rng.uniform(-0.15, 0.15, size=v.size), v, s=14, alpha=0.75,
               color=color(levels[i], i), edgecolors='none', zorder=3)
  ax.set_xticks(positions)
  ax.set_xticklabels([f'{lv}\nN={values[lv].size}' for lv in levels], fontsize=8)
  ax.set_xlabel('sensing level')
  ax.grid(axis='y', alpha=0.3)
  handles = [Line2D([], [], marker='D', ls='none', markerfacecolor='white',
                    markeredgecolor='black', label='mean'),
             Line2D([], [], color='black', label='median (box: quartiles)'),
             Line2D([], [], marker='o', ls='none', color='gray', label='one run')]
  all_v = np.concatenate(data)
  return levels, positions, handles, float(all_v.max()), float(np.ptp(all_v)) or 1.0


def final_box(cond: measures_lib.Condition, measure: str, title: str,
              pair_rows: Sequence[dict], seed: int):
  """Box plot of one measure per level, every run shown, Student p brackets.

  Args:
    cond: The condition.
    measure: The measure's name.
    title: The measure's title.
    pair_rows: Its pair rows (`tables.pair_rows`); brackets need two levels.
    seed: Seed of the horizontal jitter of the points.

  Returns:
    A matplotlib Figure.
  """
  values = cond.values[measure]
  fig = _figure_cls()(figsize=(1.6 * len(values) + 2.6, 4.8))
  ax = fig.subplots()
  levels, positions, handles, top, span = _box(
      ax, values, tables.rng_for(seed, cond.name, measure, 'jitter'))
  ax.set_ylabel(return_label(cond.timing, 'return per trial'))
  _rotation_axis(ax, cond.timing, 'ball rotation per trial')
  if len(levels) > 1:
    _brackets(ax, levels, positions, pair_rows, top, span)
    tests = ('; two-sided Student\'s t p-values (Holm-adjusted across pairs)'
             + ('; pairs with none (and each null with its level) shown'
                if len(levels) > 3 else ''))
  else:
    tests = '; one sensing level: no comparison'
  _legend_below(fig, ax, handles)
  fig.suptitle(f'{cond.name}: {title}\nall runs shown{tests}', fontsize=9)
  return fig


def trimmed_box(cond: measures_lib.Condition, applied: dict, rule, seed: int):
  """Box plot of the runs the authors' trimming keeps, with its Student p-values."""
  kept = applied['kept']
  fig = _figure_cls()(figsize=(1.6 * len(kept) + 2.6, 4.8))
  ax = fig.subplots()
  levels, positions, handles, top, span = _box(
      ax, kept, tables.rng_for(seed, cond.name, 'trimmed', 'jitter'))
  ax.set_ylabel(return_label(cond.timing, 'last-episode return'))
  _rotation_axis(ax, cond.timing, 'ball rotation per trial')
  if len(levels) > 1:
    _brackets(ax, levels, positions, applied['pairs'], top, span,
              key='p_student_trimmed', holm_key=None)
  _legend_below(fig, ax, handles)
  counts = ', '.join(f'{r["level"]} −{r["low"]} low −{r["high"]} high'
                     for r in applied['levels'])
  exact = ('the authors\' exact counts' if applied['exact'] else
           f'counts scaled from their N={rule.n_runs}')
  fig.suptitle(f'{cond.name}: THE AUTHORS\' TRIMMING ({rule.name}, {exact})\n'
               f'{counts}; Student p of the kept runs (not Holm-adjusted)', fontsize=9)
  return fig


def x_scale(values: Sequence[float]) -> str:
  """'log' (or 'symlog' when 0 is present) if the positive values span a decade."""
  positive = [v for v in values if v > 0]
  if min(values) < 0 or len(positive) < 2 or max(positive) / min(positive) < 10:
    return 'linear'
  return 'log' if len(positive) == len(values) else 'symlog'


def _dodge(x: np.ndarray, i: int, count: int, scale: str, span: float,
           linthresh: float) -> np.ndarray:
  """Shifts series i of count sideways so that their error bars do not overlap."""
  shift = i - (count - 1) / 2
  if scale == 'linear':
    return x + shift * 0.012 * (span or 1.0)
  return np.where(x > 0, x * 10 ** (0.012 * shift), x + shift * 0.05 * linthresh)


def utility_figure(sweep, rows: Sequence[dict], same_timing: bool):
  """The utility (level − none) of the primary measure along a swept parameter.

  Args:
    sweep: A `conditions.Sweep`.
    rows: Its `conditions.utility_rows`.
    same_timing: If every condition shares its timing, plot returns (rad on the
      right); otherwise mean angular velocity (rad/s), the comparable unit.

  Returns:
    A matplotlib Figure.
  """
  fig = _figure_cls()(figsize=(7.5, 4.5))
  ax = fig.subplots()
  numeric = sweep.numeric
  values = [v for v, _ in sweep.points]
  xs = ([float(v) for v in values] if numeric else list(range(len(values))))
  x_of = dict(zip(map(repr, values), xs))
  hand = sweep.points[0][1].timing.dt is not None
  use_rps = hand and not same_timing
  key, lo_key, hi_key = (('diff_rad_per_s', 'diff_rad_per_s_ci_low',
                          'diff_rad_per_s_ci_high') if use_rps else
                         ('diff', 'diff_ci_low', 'diff_ci_high'))
  levels = measures_lib.level_order(sorted({r['level'] for r in rows}))
  scale = x_scale(xs) if numeric else 'linear'
  linthresh = min([v for v in xs if v > 0], default=1.0)
  for i, level in enumerate(levels):
    rs = [r for r in rows if r['level'] == level]
    x = np.array([x_of[repr(r['value'])] for r in rs], dtype=float)
    x = _dodge(x, i, len(levels), scale, max(xs) - min(xs), linthresh)
    y = np.array([r[key] for r in rs])
    err = np.array([[r[key] - r[lo_key] for r in rs], [r[hi_key] - r[key] for r in rs]])
    ax.errorbar(x, y, yerr=np.nan_to_num(err), color=color(level, i), marker='o',
                capsize=3, lw=1.2, label=f'{level} − none')
  ax.axhline(0.0, color='black', lw=0.8)
  unit = KWARG_UNITS.get(sweep.key, 'as passed to hand_suite.load')
  ax.set_xlabel(f'{sweep.key} ({unit})')
  if scale == 'log':
    ax.set_xscale('log')
  elif scale == 'symlog':
    ax.set_xscale('symlog', linthresh=linthresh)
  ax.margins(x=0.06)  # in the scale's own coordinates: end points stay off the frame
  ax.autoscale_view()
  if not numeric:
    ax.set_xticks(xs)
    ax.set_xticklabels([str(v) for v in values])
  first = sweep.points[0][1]
  if use_rps:
    ax.set_ylabel('difference in mean angular velocity (rad/s)')
  else:
    ax.set_ylabel(return_label(first.timing, 'difference in mean return, last 10 '
                               'episodes'))
    _rotation_axis(ax, first.timing, 'difference in rotation per trial')
  ax.grid(alpha=0.3)
  _legend_below(fig, ax)
  fixed = ', '.join(f'{k}={layout.format_value(v)}' for k, v in sorted(sweep.fixed.items()))
  fig.suptitle(f'{sweep.task_dir}: utility of sensing along {sweep.key}'
               + (f' ({fixed})' if fixed else '')
               + '\nmean of the last 10 training episodes, level − none, with Welch '
               '95% CI', fontsize=9)
  return fig
