r"""The reference study's report: the paper's claims, answered from the committed runs.

Usage::

  python -m results.study [--reference_dir=results/reference]

writes ``REFERENCE_DIR/REPORT.md``. Each sweep of the study is a results directory
under the reference directory (its own REPORT.md, from `results.analyze`, has every
table and figure); this report reads the same raw run files through
`experiment.layout` and `results.measures`, computes the comparisons the claims need
with `results.tables` (the same code, so the same numbers as the sweeps' tables) and
states a verdict for each claim by the rules written in the report. A sweep not yet
run is reported as such. The text is a function of the run files alone: two runs
write identical bytes.

The claims (Mir, Marjaninejad and Valero-Cuevas):
  C1: 3D force beats no sensing on Task 1;
  C2: 1D touch does not beat no sensing on Task 1;
  C3: 1D touch is worse than both on Task 2;
  C4: 3D force is close to significantly better on Task 2.
"""

import dataclasses
import math
import os
import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from experiment import layout
from results import analyze
from results import measures as measures_lib
from results import stats
from results import tables
from results import trimming

ALPHA = 0.05
NEAR = 0.10  # "close to significant": raw p below this
MEASURE = measures_lib.PRIMARY  # last10


@dataclasses.dataclass(frozen=True)
class Sweep:
  """One sweep of the study design."""
  directory: str  # under the reference directory
  what: str
  levels: Tuple[str, ...]
  n_planned: int
  samples: int
  preset: str = 'paper'
  n_conditions: int = 1  # planned conditions; more than one: a grid (the continuum)

  @property
  def grid(self) -> bool:
    """A grid of conditions, with no one main condition."""
    return self.n_conditions > 1


# The study's design (README "Reference results"): sweeps 1-6, and the authors'
# configuration (its pilot).
DESIGN = (
    Sweep('roll', '`roll`, Task 1 as the paper\'s text defines it (free hinge)',
          ('none', 'touch', 'force', 'touch_null', 'force_null'), 50, 100_000),
    Sweep('roll_damped', '`roll_damped`, Task 1 with the authors\' hinge springdamper '
          '(0.9 s, ratio 1)', ('none', 'touch', 'force'), 50, 100_000),
    Sweep('roll_damped_stiffness', 'continuum: `roll_damped` with the springdamper off and '
          'hinge stiffness 0, 1, 10, 100, 1000 N·m/rad', ('none', 'force'), 10, 100_000,
          n_conditions=5),
    Sweep('roll_spring', '`roll_spring`, Task 2 as the paper\'s text defines it '
          '(30000 N·m/rad)', ('none', 'touch', 'force'), 5, 1_000_000),
    Sweep('roll_damped_modern', '`roll_damped` under the `modern` learner preset',
          ('none', 'force'), 20, 100_000, 'modern'),
    Sweep('roll_authors', '`roll_authors`, the authors\' published configuration: each '
          'level its own model file, no level observing touch',
          ('none', 'touch', 'force'), 50, 100_000),
)


@dataclasses.dataclass(frozen=True)
class Claim:
  key: str
  text: str
  rule: str  # better | not_better | worse_than_both | nearly_better
  x: str
  y: Tuple[str, ...]
  variants: Tuple[Tuple[str, str], ...]  # (sweep directory, why this variant)


_TASK1 = (('roll', 'Task 1 as the text defines it'),
          ('roll_damped', 'Task 1 with the authors\' hinge'),
          ('roll_authors', 'Task 1 as the authors\' published code ran it: each level '
           'its own model file (a 10th action, a palm motor, in none and touch; another '
           'ball damping ratio in force) and no tactile input in any level'))
_TASK2 = (('roll_spring', 'Task 2 as the text defines it'),
          ('roll_damped', 'Task 2 as the authors\' files ran it: their springdamper '
           'overrides the 30000 N·m/rad stiffness in every file (here 1e5 samples, '
           'theirs 1e6)'))
CLAIMS = (
    Claim('C1', '3D force beats no sensing on Task 1', 'better', 'force', ('none',),
          _TASK1),
    Claim('C2', '1D touch does not beat no sensing on Task 1', 'not_better', 'touch',
          ('none',), _TASK1),
    Claim('C3', '1D touch is worse than both no sensing and 3D force on Task 2',
          'worse_than_both', 'touch', ('none', 'force'), _TASK2),
    Claim('C4', '3D force is close to significantly better than no sensing on Task 2',
          'nearly_better', 'force', ('none',), _TASK2),
)

RULES_TEXT = (
    'Verdicts use the primary measure (mean return of the last 10 training episodes '
    'of each run) and two tests of every comparison, each two-sided with Holm\'s '
    'adjustment across the three pairs of real levels of the sweep, α = 0.05: Student\'s '
    't on the means (the paper\'s test) and the Mann–Whitney U test on the ranks (its '
    'direction: P(better) above or below ½). Each claim\'s rule is applied with each '
    'test; the verdict is the rule\'s outcome when both tests give the same outcome, '
    'and "tests disagree" (never "confirmed") when they do not. "Beats" (C1) is '
    'confirmed when the difference is positive with Holm p < 0.05, contradicted when '
    'it is negative with Holm p < 0.05, and otherwise not confirmed. "Does not beat" '
    '(C2) is contradicted when touch beats none with Holm p < 0.05, confirmed when '
    'force beats none there (C1) and, for Student\'s t, the upper end of the 95% CI of '
    'touch − none lies below the force − none difference (a benefit as large as '
    'force\'s is excluded; the rank test has no such interval and needs only the first '
    'part), and otherwise not confirmed (inconclusive). "Worse than both" (C3) is '
    'confirmed when both differences are negative with Holm p < 0.05 and contradicted '
    f'when either is positive with Holm p < 0.05. "Close to significantly better" (C4) '
    f'is confirmed when the difference is positive with raw p < {NEAR} and contradicted '
    'when it is negative with Holm p < 0.05. Below '
    f'{tables.MIN_RUNS} runs per level no rule is applied ("too few runs"): there '
    'Student\'s t does not hold its nominal level on this study\'s bimodal outcome '
    '(docs/statistics.md). Intervals are Student\'s, the interval of the test printed '
    'beside them. The runs that learn (primary measure above '
    f'{measures_lib.LEARN_THRESHOLD_RAD_S:g} rad/s, a threshold fixed before these '
    'reports used it) are given beside each comparison with Fisher\'s exact p; they '
    'are a measure of their own and do not enter the verdicts, since one level can '
    'beat another when every run of both learns. Power is that of the Student test at '
    'the observed standardised difference and this N (post-hoc; it restates p); "runs '
    'for 80%" is the planning figure for that difference.')


def _call(p_holm: float, direction: float) -> str:
  """'+' / '−' for a Holm-significant difference of that sign, else '0'."""
  if math.isnan(p_holm) or p_holm >= ALPHA or direction == 0:
    return '0'
  return '+' if direction > 0 else '−'


@dataclasses.dataclass
class Comparison:
  """a − b on one condition and measure."""
  a: str
  b: str
  n_a: int
  n_b: int
  diff: float  # return units
  lo: float  # Student's 95% interval
  hi: float
  rad_s: float  # the same three in rad/s
  lo_rad_s: float
  hi_rad_s: float
  g: float
  p: float  # Student's t
  p_holm: float
  power: float
  runs_needed: float
  p_better: float = float('nan')  # P(a run of a beats a run of b), ties ½
  p_rank: float = float('nan')  # Mann–Whitney U
  p_rank_holm: float = float('nan')
  learned_a: Optional[int] = None  # runs above the learn threshold
  learned_b: Optional[int] = None
  p_fisher: float = float('nan')

  @property
  def too_small(self) -> bool:
    return tables.too_small(min(self.n_a, self.n_b))

  def call(self) -> str:
    """'+' / '−' when both tests find a − b positive / negative after Holm, '0' when
    neither finds a difference, '?' when they disagree."""
    mean = _call(self.p_holm, self.diff)
    rank = _call(self.p_rank_holm, self.p_better - 0.5)
    return mean if mean == rank else '?'

  def text(self) -> str:
    learn = ('' if self.learned_a is None else
             f', runs that learn {self.learned_a}/{self.n_a} against '
             f'{self.learned_b}/{self.n_b} (Fisher p = {tables.fmt_p(self.p_fisher)})')
    return (f'{self.a} − {self.b} = {_signed(self.rad_s)} rad/s '
            f'[{tables.fmt(self.lo_rad_s)}, {tables.fmt(self.hi_rad_s)}], g = '
            f'{tables.fmt(self.g, 2)}, Student p = {tables.fmt_p(self.p)} (Holm '
            f'{tables.fmt_p(self.p_holm)}), Mann–Whitney p = {tables.fmt_p(self.p_rank)} '
            f'(Holm {tables.fmt_p(self.p_rank_holm)}){learn}, power '
            f'{tables.fmt(self.power, 2)}, N = {self.n_a}/{self.n_b}')


def _count(v: float) -> str:
  return 'n/a' if math.isnan(v) else f'{int(v):,}'


def _samples(n: int) -> str:
  return f'1e{int(round(math.log10(n)))}' if n > 0 and math.log10(n).is_integer() else f'{n:,}'


def _signed(v: float) -> str:
  return ('+' if v > 0 else '') + tables.fmt(v)


def compare(cond: measures_lib.Condition, a: str, b: str,
            measure: str = MEASURE) -> Optional[Comparison]:
  """a − b from the condition's pair and power rows, or None if a level is missing."""
  if a not in cond.values.get(measure, {}) or b not in cond.values[measure]:
    return None
  rows = {(r['level_x'], r['level_y']): r for r in tables.pair_rows(cond, measure)}
  power = {(r['level_x'], r['level_y']): r for r in tables.power_rows(cond, measure)}
  key, sign = ((a, b), 1.0) if (a, b) in rows else ((b, a), -1.0)
  r, pw = rows[key], power[key]
  lo, hi = sorted((sign * r['student_ci_low'], sign * r['student_ci_high']))
  rad = cond.timing.rad_per_s
  learned = (r.get('learned_x'), r.get('learned_y'))
  learned_a, learned_b = learned if sign > 0 else learned[::-1]
  return Comparison(
      a=a, b=b, n_a=int(cond.values[measure][a].size), n_b=int(cond.values[measure][b].size),
      diff=sign * r['mean_diff'], lo=lo, hi=hi, rad_s=rad(sign * r['mean_diff']),
      lo_rad_s=rad(lo), hi_rad_s=rad(hi), g=sign * r['hedges_g'], p=r['p_student'],
      p_holm=r['p_student_holm'], power=pw.get('power', float('nan')),
      runs_needed=pw.get('runs_needed', float('nan')),
      p_better=(r['prob_improvement'] if sign > 0 else 1.0 - r['prob_improvement']),
      p_rank=r['p_mannwhitney'], p_rank_holm=r['p_mannwhitney_holm'],
      learned_a=learned_a, learned_b=learned_b, p_fisher=r['p_fisher'])


TESTS = ('mean', 'rank')  # Student's t, Mann–Whitney U


def _rule(claim: Claim, comps: List[Comparison], force_effect: Optional[Comparison],
          test: str) -> str:
  """The claim's rule applied with one test ('mean' or 'rank')."""
  def call(c: Comparison) -> str:
    if test == 'mean':
      return _call(c.p_holm, c.diff)
    return _call(c.p_rank_holm, c.p_better - 0.5)
  c = comps[0]
  if claim.rule == 'better':
    return {'+': 'confirmed', '−': 'contradicted'}.get(call(c), 'not confirmed')
  if claim.rule == 'not_better':
    if call(c) == '+':
      return 'contradicted'
    if (force_effect is not None and call(force_effect) == '+'
        and (test == 'rank' or c.hi < force_effect.diff)):
      return 'confirmed'
    return 'not confirmed (inconclusive)'
  if claim.rule == 'worse_than_both':
    if any(call(x) == '+' for x in comps):
      return 'contradicted'
    if all(call(x) == '−' for x in comps):
      return 'confirmed'
    return 'not confirmed'
  if claim.rule == 'nearly_better':
    if call(c) == '−':
      return 'contradicted'
    if _near(c, test):
      return 'confirmed'
    return 'not confirmed'
  raise ValueError(f'unknown rule {claim.rule!r}')


def _near(c: Comparison, test: str) -> bool:
  """Positive with raw p below `NEAR` (C4's "close to significant")."""
  p, direction = (c.p, c.diff) if test == 'mean' else (c.p_rank, c.p_better - 0.5)
  return not math.isnan(p) and p < NEAR and direction > 0


def verdict(claim: Claim, comps: List[Comparison],
            force_effect: Optional[Comparison]) -> str:
  """The claim's verdict on one variant, by the rules of RULES_TEXT.

  Args:
    claim: The claim.
    comps: Its comparisons (x − each of its y levels) on one variant.
    force_effect: force − none on the same variant (C2's rule reads it), or None.

  Returns:
    The rule's outcome when Student's t and Mann–Whitney give the same one;
    'tests disagree' when they do not; 'too few runs …' below `tables.MIN_RUNS`
    runs per level.
  """
  used = comps + ([force_effect] if claim.rule == 'not_better' and force_effect else [])
  small = [c for c in used if c.too_small]
  if small:
    return (f'too few runs (N = {small[0].n_a}/{small[0].n_b}, below '
            f'{tables.MIN_RUNS} per level): no verdict')
  if any(math.isnan(c.p) or math.isnan(c.p_rank) for c in comps):
    return 'cannot be tested (too few runs)'
  outcomes = {test: _rule(claim, comps, force_effect, test) for test in TESTS}
  if outcomes['mean'] != outcomes['rank']:
    return 'tests disagree'
  out = outcomes['mean']
  if (claim.rule == 'nearly_better' and out == 'confirmed'
      and all(_call(p, d) == '+' for p, d in ((comps[0].p_holm, comps[0].diff),
                                               (comps[0].p_rank_holm,
                                                comps[0].p_better - 0.5)))):
    out += ' (and significant)'
  return out


_OUTCOME_WORDS = {'confirmed': 'meets the claim', 'contradicted': 'goes against it',
                  'not confirmed': 'shows neither',
                  'not confirmed (inconclusive)': 'shows neither'}


def disagreement(claim: Claim, comps: List[Comparison],
                 force_effect: Optional[Comparison]) -> str:
  """What each test gives under the rule, for a verdict of 'tests disagree'."""
  outcomes = {test: _rule(claim, comps, force_effect, test) for test in TESTS}
  return (f'Student\'s t {_OUTCOME_WORDS[outcomes["mean"]]}, Mann–Whitney '
          f'{_OUTCOME_WORDS[outcomes["rank"]]}')


# ---------------------------------------------------------------------------- loading


@dataclasses.dataclass
class Loaded:
  sweep: Sweep
  conditions: Dict[str, measures_lib.Condition]
  manifest: Optional[dict]


def load(reference_dir: str, allow_extra: bool = False) -> Dict[str, Loaded]:
  """The design's sweeps that have finished runs, by directory.

  Each sweep's runs are those `analyze.accepted_runs` accepts (the one rule for a
  finished run, against the sweep's manifest).

  Args:
    reference_dir: The directory holding the sweeps.
    allow_extra: Accept run directories their manifests do not plan.

  Raises:
    ValueError: ``reference_dir`` is not a directory, or a sweep holds a refused
      run directory (`analyze.RefusedRuns`).
  """
  if not os.path.isdir(reference_dir):
    raise ValueError(f'{reference_dir} is not a directory; give the directory holding '
                     'the sweeps (--reference_dir)')
  out = {}
  for sweep in DESIGN:
    path = os.path.join(reference_dir, sweep.directory)
    if not os.path.isdir(path):
      continue
    try:
      found, manifest, _, _, _ = analyze.accepted_runs(path, allow_extra)
    except analyze.NoFinishedRuns:
      continue
    out[sweep.directory] = Loaded(sweep, {
        name: measures_lib.load_condition(name, dirs) for name, dirs in found.items()},
                                  manifest)
  return out


def _main_condition(loaded: Loaded) -> Optional[measures_lib.Condition]:
  """The sweep's only condition, or the one named after its directory; None for a
  grid of conditions (the continuum)."""
  conds = loaded.conditions
  if loaded.sweep.grid:
    return None
  if len(conds) == 1:
    return next(iter(conds.values()))
  return conds.get(loaded.sweep.directory)


# ---------------------------------------------------------------------------- sections


def _claims_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## The paper\'s claims', '', RULES_TEXT, '',
           '| claim | task variant | comparison | rad/s [95% CI (Student)] | Hedges\' g | '
           'Student p (Holm) | Mann–Whitney p (Holm) | runs that learn, Fisher p | '
           'power | runs for 80% | verdict |',
           '|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|']
  words = []
  for claim in CLAIMS:
    said = []
    for directory, why in claim.variants:
      if directory not in loaded:
        lines.append(f'| {claim.key} | `{directory}` | {claim.x} − '
                     f'{", ".join(claim.y)} | | | | | | | | not run yet |')
        said.append(f'not yet tested on `{directory}` ({why})')
        continue
      cond = _main_condition(loaded[directory])
      comps = [compare(cond, claim.x, y) for y in claim.y]
      if any(c is None for c in comps):
        lines.append(f'| {claim.key} | `{directory}` | | | | | | | | | a level is missing |')
        said.append(f'not testable on `{directory}` (a level is missing)')
        continue
      force = compare(cond, 'force', 'none')
      v = verdict(claim, comps, force)
      for i, c in enumerate(comps):
        learn = ('' if c.learned_a is None else f'{c.learned_a}/{c.n_a}, '
                 f'{c.learned_b}/{c.n_b}; {tables.fmt_p(c.p_fisher)}')
        lines.append(
            f'| {claim.key if i == 0 else ""} | `{directory}` | {c.a} − {c.b} (N '
            f'{c.n_a}/{c.n_b}) | {_signed(c.rad_s)} [{tables.fmt(c.lo_rad_s)}, '
            f'{tables.fmt(c.hi_rad_s)}] | {tables.fmt(c.g, 2)} | {tables.fmt_p(c.p)} '
            f'({tables.fmt_p(c.p_holm)}) | {tables.fmt_p(c.p_rank)} '
            f'({tables.fmt_p(c.p_rank_holm)}) | {learn} | {tables.fmt(c.power, 2)} | '
            f'{_count(c.runs_needed)} | {"**" + v + "**" if i == 0 else ""} |')
      why_not = (f' ({disagreement(claim, comps, force)})' if v == 'tests disagree'
                 else '')
      said.append(f'**{v}**{why_not} on `{directory}` ({why}): '
                  + '; '.join(c.text() for c in comps))
    words.append(f'- **{claim.key}** ({claim.text}): ' + '. '.join(said) + '.')
  variants = {d for claim in CLAIMS for d, _ in claim.variants}
  interim = [f'`{d}` has ' + ', '.join(
      f'{lv} {n}' for lv, n in _finished(l).items()) + f' of its planned '
      f'{l.sweep.n_planned} runs per level'
             for d, l in loaded.items()
             if d in variants and min(_finished(l).values()) < l.sweep.n_planned]
  if interim:
    words.append('These verdicts are interim: ' + '; '.join(interim) + '.')
  return lines + [''] + words + ['']


def _finished(loaded: 'Loaded') -> Dict[str, int]:
  """Finished runs per planned level (the fewest over the sweep's conditions)."""
  return {lv: min(len(c.runs.get(lv, [])) for c in loaded.conditions.values())
          for lv in loaded.sweep.levels}


def _reach_section(loaded: Dict[str, Loaded]) -> List[str]:
  """Whether the spring task is within reach: the largest rotation any episode made."""
  l = loaded.get('roll_spring')
  if l is None:
    return []
  cond = _main_condition(l)
  largest = max(float(np.abs(r.episodes['rotation_rad']).max())
                for rs in cond.runs.values() for r in rs)
  means = ', '.join(f'{lv} {tables.fmt(cond.timing.rad_per_s(float(v.mean())))}'
                    for lv, v in cond.values[MEASURE].items())
  n_eps = sum(r.episodes['rotation_rad'].size for rs in cond.runs.values() for r in rs)
  text = (f'On `roll_spring` the largest rotation of the ball in any of the {n_eps:,} '
          f'training episodes of its {sum(len(rs) for rs in cond.runs.values())} runs is '
          f'{tables.fmt(largest)} rad')
  if largest < 0.1:
    text += (', under 0.1 rad (a sixtieth of a turn) in every episode (mean rates over '
             f'the last 10 episodes, rad/s: {means}). The differences tested for C3 and C4 '
             'there are differences between levels that all leave the ball where the '
             'spring holds it; they say nothing about sensing helping to roll it.')
  else:
    text += f' (mean rates over the last 10 episodes, rad/s: {means}).'
  return ['## Is Task 2 within reach?', '', text, '']


NULL_KINDS_TEXT = {
    'null': 'the learner\'s own real readings of its previous episode, redrawn each '
            'step (marginal kept, time structure destroyed)',
    'shift': 'the previous episode\'s reading sequence in its own order from a random '
             'circular offset (marginal and autocorrelation kept)',
    'zeros': 'constant zeros (the input dimensions alone)',
}


def _nulls_section(loaded: Dict[str, Loaded]) -> List[str]:
  mains = {d: _main_condition(l) for d, l in loaded.items()}
  nulls_of = {d: [lv for lv in cond.values.get(MEASURE, {}) if measures_lib.is_null(lv)]
              for d, cond in mains.items() if cond is not None}
  kinds = sorted({lv.rpartition('_')[2] for lvs in nulls_of.values() for lv in lvs})
  lines = ['## Information or input dimension: the null controls', '',
           'A null level (`<level>_<kind>`) has exactly the spec of its real level and '
           'no information about the current state, so it carries the extra input '
           'dimensions but not what they tell. ' + ''.join(
               f'`_{k}` shows {NULL_KINDS_TEXT.get(k, "readings without information")}. '
               for k in kinds) +
           'Each null is compared with its real level and with none; Holm adjusts '
           'across these control pairs. A difference is called only when Student\'s t '
           'and Mann–Whitney agree on it.', '']
  with_nulls = [d for d, lvs in nulls_of.items() if lvs]
  if not with_nulls:
    return lines + ['Not run yet.', '']
  for directory in with_nulls:
    cond = mains[directory]
    lines += [f'`{directory}`:', '']
    for null in nulls_of[directory]:
      real = measures_lib.real_level_of(null)
      effect = compare(cond, real, 'none')
      vs_real, vs_none = compare(cond, real, null), compare(cond, null, 'none')
      if effect is None or vs_real is None or vs_none is None:
        continue
      lines.append(f'- {null}: {effect.text()}; {_control(vs_real)}; '
                   f'{_control(vs_none)}. ' + _null_reading(effect, vs_real, vs_none))
    lines.append('')
  return lines


def _control(c: Comparison) -> str:
  """A control pair in brief; its Holm p is the control family's."""
  learn = ('' if c.learned_a is None else
           f', learn {c.learned_a}/{c.n_a} against {c.learned_b}/{c.n_b}')
  return (f'{c.a} − {c.b} = {_signed(c.rad_s)} rad/s [{tables.fmt(c.lo_rad_s)}, '
          f'{tables.fmt(c.hi_rad_s)}] (Student p = {tables.fmt_p(c.p)}, control '
          f'Holm {tables.fmt_p(c.p_holm)}; Mann–Whitney control Holm '
          f'{tables.fmt_p(c.p_rank_holm)}{learn}; N = {c.n_a}/{c.n_b})')


def _null_reading(effect: Comparison, vs_real: Comparison, vs_none: Comparison) -> str:
  """What the control pairs say about the real level's effect, in one sentence."""
  real, null = vs_real.a, vs_real.b
  pairs = {f'{real} − none': effect, f'{real} − {null}': vs_real,
           f'{null} − none': vs_none}
  if any(c.too_small for c in pairs.values()):
    return f'Too few runs for a reading (below {tables.MIN_RUNS} per level).'
  split = [name for name, c in pairs.items() if c.call() == '?']
  if split:
    return (f'The mean and rank tests disagree on {", ".join(split)}, so no reading is '
            'given.')
  real_beats, real_loses = vs_real.call() == '+', vs_real.call() == '−'
  null_helps = vs_none.call() == '+'
  effect_beats = effect.call() == '+'
  found = ([f'the uninformative {null} beats none'] if null_helps else []) + (
      [f'{real} beats {null}'] if real_beats else []) + (
          [f'{null} beats {real} itself'] if real_loses else [])
  effect_text = (f'{real} beats none' if effect_beats else f'{real} does not beat none')
  if real_beats and not null_helps:
    reading = ('the information in the readings carries the benefit'
               if effect_beats else 'the readings\' information helps against '
               'the null, though not significantly against none')
  elif null_helps and not real_beats:
    bound = (f'{real} does worse than {null} by at least {tables.fmt(-vs_real.hi_rad_s)} '
             'rad/s' if vs_real.hi_rad_s < 0 else
             f'what the information adds, {real} − {null}, is below '
             f'{_signed(vs_real.hi_rad_s)} rad/s')
    reading = ('the extra inputs, not the information in them, carry the benefit '
               f'({bound} at 95% confidence, Student\'s interval)')
  elif null_helps and real_beats:
    reading = 'both the extra inputs and their information contribute'
  else:
    reading = 'neither the information nor the extra inputs can be singled out at this N'
  return (effect_text[0].upper() + effect_text[1:] + '; '
          + (', '.join(found) + '; ' if found else '') + f'so {reading}.')


def _by_stiffness(l: Loaded) -> List[Tuple[float, measures_lib.Condition]]:
  """(hinge stiffness, condition) of a grid sweep, by stiffness."""
  return sorted(((float(c.task_kwargs['hinge_stiffness']), c) for c in l.conditions.values()
                 if 'hinge_stiffness' in c.task_kwargs), key=lambda t: t[0])


def _continuum_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## Along the continuum: hinge stiffness', '']
  l = loaded.get('roll_damped_stiffness')
  if l is None:
    return lines + ['Not run yet.', '']
  points = []
  for k, cond in _by_stiffness(l):
    c = compare(cond, 'force', 'none')
    if c is not None:
      means = {lv: cond.timing.rad_per_s(float(cond.values[MEASURE][lv].mean()))
               for lv in ('none', 'force')}
      points.append((k, c, means))
  lines += ['The springdamper is off, so stiffness 0 is `roll`\'s free hinge. Mean '
            'rotation rate of each level and the force effect, per stiffness:', '',
            '| hinge stiffness (N·m/rad) | none, rad/s | force, rad/s | force − none, rad/s '
            '[95% CI (Student)] | Student p | Mann–Whitney p | runs that learn (force, '
            'none) | N |', '|---:|---:|---:|---:|---:|---:|---:|---:|']
  for k, c, means in points:
    learn = ('' if c.learned_a is None else
             f'{c.learned_a}/{c.n_a}, {c.learned_b}/{c.n_b}')
    lines.append(f'| {k:g} | {tables.fmt(means["none"])} | {tables.fmt(means["force"])} | '
                 f'{_signed(c.rad_s)} [{tables.fmt(c.lo_rad_s)}, '
                 f'{tables.fmt(c.hi_rad_s)}] | {tables.fmt_p(c.p)} | '
                 f'{tables.fmt_p(c.p_rank)} | {learn} | {c.n_a}/{c.n_b} |')
  points = [(k, c) for k, c, _ in points]
  small = [c for _, c in points if c.too_small]
  if small:
    lines += ['', f'One pair per stiffness, so Holm changes nothing. With '
              f'N = {small[0].n_a}/{small[0].n_b} per level, below {tables.MIN_RUNS}, '
              'there are too few runs for a verdict at any stiffness: the p-values are '
              'the arithmetic of these runs, not findings.']
  else:
    sig = [f'{k:g}' for k, c in points if c.call() == '+']
    split = [f'{k:g}' for k, c in points if c.call() == '?']
    lines += ['', 'One pair per stiffness, so Holm changes nothing. Force beats none '
              '(Student\'s t and Mann–Whitney, p < 0.05) at stiffness '
              + (', '.join(sig) if sig else 'none of them') + '.'
              + (f' The tests disagree at stiffness {", ".join(split)}.' if split else '')]
  if len(points) >= 3:
    from scipy import stats as scipy_stats  # pylint: disable=g-import-not-at-top
    rho = scipy_stats.spearmanr([k for k, _ in points], [c.rad_s for _, c in points])
    lines.append(f'Across the {len(points)} stiffnesses the force effect '
                 f'{"rises" if rho.statistic >= 0 else "falls"} with stiffness in rank '
                 f'order as Spearman ρ = {rho.statistic:+.2f} (over {len(points)} '
                 'points; descriptive, no test).')
  return lines + ['']


def _trimming_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## What the authors\' trimming does to the same data', '',
           'The authors\' figure scripts drop a fixed number of each level\'s lowest '
           'and highest last-episode returns before testing (each sweep\'s REPORT.md '
           'gives the rule with file and line, and how often it alone gives p < 0.05 '
           'when no level differs). On the last-episode measure, Student p of all runs '
           'against Student p of the runs the rule keeps:', '',
           '| sweep | pair | N per level | p, all runs | p, trimmed |',
           '|---|---|---|---:|---:|']
  any_rows = False
  for directory, l in loaded.items():
    cond = _main_condition(l)
    if cond is None:
      continue
    rule = trimming.rule_for(cond.domain, cond.task)
    if rule is None or trimming.MEASURE not in cond.values or l.sweep.preset != 'paper':
      continue
    applied = trimming.apply(rule, cond.values[trimming.MEASURE], cond.run_names)
    n = '/'.join(str(r['n']) for r in applied['levels'])
    for p in applied['pairs']:
      any_rows = True
      lines.append(f'| `{directory}` ({rule.name}) | {p["level_x"]} vs {p["level_y"]} | '
                   f'{n} | {tables.fmt_p(p["p_student"])} | '
                   f'{tables.fmt_p(p["p_student_trimmed"])} |')
  return lines + ([''] if any_rows else ['', 'No sweep to trim yet.', ''])


def effect_difference(c1: measures_lib.Condition, c2: measures_lib.Condition,
                      a: str = 'force', b: str = 'none',
                      measure: str = MEASURE) -> Dict[str, float]:
  """(a − b on c1) − (a − b on c2): does the effect differ between two sweeps?

  A contrast of four independent group means with Welch's standard error and
  Welch–Satterthwaite degrees of freedom; differences in return units.
  """
  v1, v2 = c1.values[measure], c2.values[measure]
  return stats.welch_contrast([v1[a], v1[b], v2[a], v2[b]], [1.0, -1.0, -1.0, 1.0])


def _preset_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## Does the learner preset change the answer?', '']
  if 'roll_damped_modern' not in loaded or 'roll_damped' not in loaded:
    return lines + ['Not run yet (`roll_damped` under `modern`, none and force).', '']
  out, comps, means = [], {}, {}
  for directory in ('roll_damped', 'roll_damped_modern'):
    cond = _main_condition(loaded[directory])
    preset = loaded[directory].sweep.preset
    comps[preset] = compare(cond, 'force', 'none')
    means[preset] = {lv: cond.timing.rad_per_s(float(v.mean()))
                     for lv, v in cond.values[MEASURE].items() if lv in ('none', 'force')}
    out.append(f'- `{preset}`: none {tables.fmt(means[preset]["none"])}, '
               f'force {tables.fmt(means[preset]["force"])} rad/s; {comps[preset].text()}.')
  paper, modern = (_main_condition(loaded[d]) for d in ('roll_damped', 'roll_damped_modern'))
  d = effect_difference(paper, modern)
  rad = paper.timing.rad_per_s
  same_sign = (comps['paper'].diff > 0) == (comps['modern'].diff > 0)
  contrast = ('The force effect under `paper` minus the force effect under `modern`: '
              f'{_signed(rad(d["diff"]))} rad/s [{tables.fmt(rad(d["lo"]))}, '
              f'{tables.fmt(rad(d["hi"]))}], p = {tables.fmt_p(d["p"])} (Welch contrast '
              f'of the four group means, its interval with its p, {d["df"]:.1f} df). ')
  sizes = ' (N ' + ' and '.join(f'{comps[k].n_a}/{comps[k].n_b} under `{k}`'
                                for k in ('paper', 'modern')) + ')'
  small = [k for k, c in comps.items() if c.too_small]
  if small:
    out += ['', contrast + f'Too few runs under `{small[0]}`{sizes}, below '
            f'{tables.MIN_RUNS} per level, for a verdict on its force effect or on the '
            'difference between the presets: these are the arithmetic of the runs, '
            'not findings.', '']
    return lines + out
  calls = {k: c.call() for k, c in comps.items()}
  called = {'+': 'force beats none', '−': 'none beats force', '0': 'no difference',
            '?': 'the tests disagree'}
  out += ['', contrast
          + ('The two presets point the same way (force above none)' if same_sign and
             comps['paper'].diff > 0 else 'The two presets point different ways'
             if not same_sign else 'Under both presets force lies below none')
          + '; by Student\'s t and Mann–Whitney together: '
          + ', '.join(f'`{k}` {called[calls[k]]}' for k in ('paper', 'modern'))
          + sizes + '; the effects '
          + ('differ between the presets (p < 0.05).' if d['p'] < ALPHA else
             'cannot be told apart (p ≥ 0.05).'), '']
  return lines + out


def _sweeps_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## The sweeps', '',
           '| sweep | preset | samples per run | finished runs per level (planned) | '
           'machine | wall time, training samples/s (per sweep command) |',
           '|---|---|---:|---|---|---|']
  for sweep in DESIGN:
    l = loaded.get(sweep.directory)
    if l is None:
      lines.append(f'| {sweep.what} | `{sweep.preset}` | {_samples(sweep.samples)} | not '
                   f'run yet ({sweep.n_planned} × {", ".join(sweep.levels)}) | | |')
      continue
    done = ', '.join(f'{lv} {n}' for lv, n in _finished(l).items())
    if sweep.grid:
      per = _by_stiffness(l)
      done = '; '.join(f'stiffness {k:g}: ' + ', '.join(
          f'{lv} {len(c.runs.get(lv, []))}' for lv in sweep.levels) for k, c in per)
      if len(per) < sweep.n_conditions:
        done += f'; {sweep.n_conditions - len(per)} of {sweep.n_conditions} not started'
    m = l.manifest or {}
    cpu = m.get('cpu') or {}
    machine = f'{cpu.get("model", "?")} ({cpu.get("isa_level", "?")})' if cpu else '?'
    timings, unrecorded = [], 0
    for h in m.get('history', []):
      if h.get('wall_time_s') and h.get('training_samples'):
        timings.append(f'{h["wall_time_s"] / 60:.0f} min, '
                       f'{h["training_samples"] / h["wall_time_s"]:,.0f}/s '
                       f'({h.get("runs_finished")} runs)')
      elif not h.get('ended'):
        unrecorded += 1
    if timings and unrecorded:
      timings.append(f'{unrecorded} earlier command{"s" * (unrecorded > 1)} not recorded')
    lines.append(f'| {sweep.what} | `{sweep.preset}` | {_samples(sweep.samples)} | {done} '
                 f'({sweep.n_planned}{" per stiffness" if sweep.grid else ""}) | '
                 f'{machine} | {"; ".join(timings) or "not recorded"} |')
  return lines + ['', 'A sweep command\'s wall time and rate are recorded in its '
                  'manifest.json history when it ends; sweeps run before that was '
                  'recorded say "not recorded" (the README gives their times).', '']


def write_report(reference_dir: str, allow_extra: bool = False) -> str:
  """Builds the study's REPORT.md text from the sweeps under ``reference_dir``.

  Args:
    reference_dir: The directory holding the sweeps.
    allow_extra: Accept run directories their manifests do not plan (as
      `analyze.analyze` does).

  Raises:
    ValueError: as `load`.
  """
  loaded = load(reference_dir, allow_extra)
  lines = ['# The reference study: when does tactile sensing help?', '',
           'Generated by `python -m results.study` from the committed run files; every '
           'sweep\'s own REPORT.md (`python -m results.analyze --results_dir=<sweep> '
           '--trim=authors`) has its full tables, power analysis and figures. Returns '
           'are radians rotated per trial / control timestep (100 × radians per 10 s '
           'trial; `roll_authors`: 20 × radians per 50 s trial); differences are given in '
           'rad/s (radians / trial length).', '']
  lines += _claims_section(loaded)
  lines += _reach_section(loaded)
  lines += _nulls_section(loaded)
  lines += _continuum_section(loaded)
  lines += _trimming_section(loaded)
  lines += _preset_section(loaded)
  lines += _sweeps_section(loaded)
  return '\n'.join(lines)


def main(argv: Sequence[str]) -> None:
  """CLI entry point: writes REPORT.md, or exits with a one-line error."""
  if len(argv) > 1:
    raise SystemExit(f'study: unexpected arguments {argv[1:]}')
  from absl import flags  # pylint: disable=g-import-not-at-top
  reference_dir = flags.FLAGS.reference_dir
  try:
    text = write_report(reference_dir, flags.FLAGS.allow_extra)
    path = os.path.join(reference_dir, 'REPORT.md')
    layout.atomic_write(path, text)
  except (ValueError, OSError) as e:  # LayoutError and AnalysisError are ValueErrors
    raise SystemExit(f'study: error: {" ".join(str(e).split())}') from None
  print(f'wrote {path}')


if __name__ == '__main__':
  from absl import app  # pylint: disable=g-import-not-at-top
  from absl import flags as absl_flags  # pylint: disable=g-import-not-at-top
  from experiment import cli  # pylint: disable=g-import-not-at-top
  absl_flags.DEFINE_string('reference_dir', os.path.join('results', 'reference'),
                           'The directory holding the study\'s sweeps.')
  absl_flags.DEFINE_boolean('allow_extra', False, 'Accept run directories their '
                            'manifests do not plan (as results.analyze --allow_extra).')
  app.run(main, flags_parser=cli.one_line_flags_parser('study: '))
