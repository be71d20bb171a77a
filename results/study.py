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
import hand_suite
from results import analyze
from results import comparisons
from results.comparisons import (ALPHA, MEASURE, Comparison, Loaded, Sweep, call_of,
                                 compare, count_text, effect_difference, finished,
                                 main_condition, samples_text, signed)
from results import measures as measures_lib
from results import questions
from results import stats
from results import tables
from results import trimming

NEAR = 0.10  # "close to significant": raw p below this
_LEVELS = hand_suite.SENSING_LEVELS  # none, touch, force
_NULLS = hand_suite.sensing.NULL_LEVELS_OF  # {'null': ('touch_null', 'force_null'), ...}


# The study's design (docs/results.md): sweeps 1-6 and the authors'
# configuration; the second round's sweeps are `questions.SWEEPS`.
DESIGN = (
    Sweep('roll', '`roll`, Task 1 as the paper\'s text defines it (free hinge)',
          _LEVELS + _NULLS['null'], 50, 100_000),
    Sweep('roll_damped', '`roll_damped`, Task 1 with the authors\' hinge springdamper '
          '(0.9 s, ratio 1)', _LEVELS, 50, 100_000),
    Sweep('roll_damped_stiffness', 'continuum: `roll_damped` with the springdamper off and '
          'hinge stiffness 0, 1, 10, 100, 1000 N·m/rad', ('none', 'force'), 10, 100_000,
          n_conditions=5),
    Sweep('roll_spring', '`roll_spring`, Task 2 as the paper\'s text defines it '
          '(30000 N·m/rad)', _LEVELS, 5, 1_000_000),
    Sweep('roll_damped_modern', '`roll_damped` under the `modern` learner preset',
          ('none', 'force'), 20, 100_000, 'modern'),
    Sweep('roll_authors', '`roll_authors`, the authors\' published configuration: each '
          'level its own model file, no level observing touch', _LEVELS, 50, 100_000),
)
FIRST_ROUND = tuple(sweep.directory for sweep in DESIGN)
DESIGN += questions.SWEEPS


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


TESTS = ('mean', 'rank')  # Student's t, Mann–Whitney U; 'learn': Fisher's exact test
TEST_NAMES = {'mean': 'Student\'s t', 'rank': 'Mann–Whitney', 'learn': 'Fisher (learn fraction)'}


def _test(c: Comparison, test: str, adjusted: bool = True) -> Tuple[float, float]:
  """(p, direction of a − b) of one test: Holm-adjusted or raw."""
  if test == 'mean':
    return (c.p_holm if adjusted else c.p), c.diff
  if test == 'rank':
    return (c.p_rank_holm if adjusted else c.p_rank), c.p_better - 0.5
  if test == 'learn':
    if c.learned_a is None:
      return float('nan'), 0.0
    return ((c.p_fisher_holm if adjusted else c.p_fisher),
            c.learned_a / c.n_a - c.learned_b / c.n_b)
  raise ValueError(f'unknown test {test!r}')


def _rule(claim: Claim, comps: List[Comparison], force_effect: Optional[Comparison],
          test: str) -> str:
  """The claim's rule applied with one test ('mean', 'rank' or 'learn')."""
  def call(c: Comparison) -> str:
    return call_of(*_test(c, test))
  c = comps[0]
  if claim.rule == 'better':
    return {'+': 'confirmed', '−': 'contradicted'}.get(call(c), 'not confirmed')
  if claim.rule == 'not_better':
    if call(c) == '+':
      return 'contradicted'
    if (force_effect is not None and call(force_effect) == '+'
        and (test != 'mean' or c.hi < force_effect.diff)):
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
  p, direction = _test(c, test, adjusted=False)
  return not math.isnan(p) and p < NEAR and direction > 0


def verdict(claim: Claim, comps: List[Comparison],
            force_effect: Optional[Comparison], tests: Sequence[str] = TESTS) -> str:
  """The claim's verdict on one variant, by the rules of RULES_TEXT.

  Args:
    claim: The claim.
    comps: Its comparisons (x − each of its y levels) on one variant.
    force_effect: force − none on the same variant (C2's rule reads it), or None.
    tests: the tests whose outcomes must agree (`TESTS`, or with 'learn').

  Returns:
    The rule's outcome when every test gives the same one; 'tests disagree' when
    they do not; 'too few runs …' below `tables.MIN_RUNS` runs per level.
  """
  used = comps + ([force_effect] if claim.rule == 'not_better' and force_effect else [])
  small = [c for c in used if c.too_small]
  if small:
    return (f'too few runs (N = {small[0].n_a}/{small[0].n_b}, below '
            f'{tables.MIN_RUNS} per level): no verdict')
  if any(math.isnan(c.p) or math.isnan(c.p_rank) for c in comps):
    return 'cannot be tested (too few runs)'
  outcomes = {test: _rule(claim, comps, force_effect, test) for test in tests}
  if len(set(outcomes.values())) > 1:
    return 'tests disagree'
  out = outcomes[tests[0]]
  if (claim.rule == 'nearly_better' and out == 'confirmed'
      and all(call_of(*_test(comps[0], test)) == '+' for test in tests)):
    out += ' (and significant)'
  return out


_OUTCOME_WORDS = {'confirmed': 'meets the claim', 'contradicted': 'goes against it',
                  'not confirmed': 'shows neither',
                  'not confirmed (inconclusive)': 'shows neither'}


def disagreement(claim: Claim, comps: List[Comparison],
                 force_effect: Optional[Comparison], tests: Sequence[str] = TESTS) -> str:
  """What each test gives under the rule, for a verdict of 'tests disagree'."""
  return ', '.join(f'{TEST_NAMES[test]} '
                   f'{_OUTCOME_WORDS[_rule(claim, comps, force_effect, test)]}'
                   for test in tests)


def claim_verdicts(cond: measures_lib.Condition,
                   tests: Sequence[str]) -> List[Tuple[str, str]]:
  """[(claim key, verdict)] of C1, C2 and C4 on one Task 1 / files' hinge condition."""
  force = compare(cond, 'force', 'none')
  out = []
  for claim in CLAIMS:
    if claim.key not in ('C1', 'C2', 'C4'):
      continue
    comps = [compare(cond, claim.x, y) for y in claim.y]
    if any(c is None for c in comps):
      out.append((claim.key, 'a level is missing'))
      continue
    v = verdict(claim, comps, force, tests)
    if v == 'tests disagree':
      v += f' ({disagreement(claim, comps, force, tests)})'
    out.append((claim.key, v))
  return out


# ---------------------------------------------------------------------------- loading


def load(reference_dir: str, allow_extra: bool = False) -> Dict[str, Loaded]:
  """The study's sweeps (`DESIGN`) that have finished runs (`comparisons.load`)."""
  return comparisons.load(reference_dir, DESIGN, allow_extra)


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
      cond = main_condition(loaded[directory])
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
            f'{c.n_a}/{c.n_b}) | {signed(c.rad_s)} [{tables.fmt(c.lo_rad_s)}, '
            f'{tables.fmt(c.hi_rad_s)}] | {tables.fmt(c.g, 2)} | {tables.fmt_p(c.p)} '
            f'({tables.fmt_p(c.p_holm)}) | {tables.fmt_p(c.p_rank)} '
            f'({tables.fmt_p(c.p_rank_holm)}) | {learn} | {tables.fmt(c.power, 2)} | '
            f'{count_text(c.runs_needed)} | {"**" + v + "**" if i == 0 else ""} |')
      why_not = (f' ({disagreement(claim, comps, force)})' if v == 'tests disagree'
                 else '')
      said.append(f'**{v}**{why_not} on `{directory}` ({why}): '
                  + '; '.join(c.text() for c in comps))
    words.append(f'- **{claim.key}** ({claim.text}): ' + '. '.join(said) + '.')
  variants = {d for claim in CLAIMS for d, _ in claim.variants}
  interim = [f'`{d}` has ' + ', '.join(
      f'{lv} {n}' for lv, n in finished(l).items()) + f' of its planned '
      f'{l.sweep.n_planned} runs per level'
             for d, l in loaded.items()
             if d in variants and min(finished(l).values()) < l.sweep.n_planned]
  if interim:
    words.append('These verdicts are interim: ' + '; '.join(interim) + '.')
  return lines + [''] + words + ['']


def _reach_section(loaded: Dict[str, Loaded]) -> List[str]:
  """Whether the spring task is within reach: the largest rotation any episode made."""
  l = loaded.get('roll_spring')
  if l is None:
    return []
  cond = main_condition(l)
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
  mains = {d: main_condition(l) for d, l in loaded.items() if d in FIRST_ROUND}
  nulls_of = {d: [lv for lv in cond.values.get(MEASURE, {}) if measures_lib.is_null(lv)]
              for d, cond in mains.items() if cond is not None}
  kinds = sorted({measures_lib.null_kind(lv) for lvs in nulls_of.values() for lv in lvs})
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
  return (f'{c.a} − {c.b} = {signed(c.rad_s)} rad/s [{tables.fmt(c.lo_rad_s)}, '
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
             f'{signed(vs_real.hi_rad_s)} rad/s')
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
                 f'{signed(c.rad_s)} [{tables.fmt(c.lo_rad_s)}, '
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
    cond = main_condition(l)
    if cond is None or directory not in FIRST_ROUND:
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


def _preset_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['## Does the learner preset change the answer?', '']
  if 'roll_damped_modern' not in loaded or 'roll_damped' not in loaded:
    return lines + ['Not run yet (`roll_damped` under `modern`, none and force).', '']
  out, comps, means = [], {}, {}
  for directory in ('roll_damped', 'roll_damped_modern'):
    cond = main_condition(loaded[directory])
    preset = loaded[directory].sweep.preset
    comps[preset] = compare(cond, 'force', 'none')
    means[preset] = {lv: cond.timing.rad_per_s(float(v.mean()))
                     for lv, v in cond.values[MEASURE].items() if lv in ('none', 'force')}
    out.append(f'- `{preset}`: none {tables.fmt(means[preset]["none"])}, '
               f'force {tables.fmt(means[preset]["force"])} rad/s; {comps[preset].text()}.')
  paper, modern = (main_condition(loaded[d]) for d in ('roll_damped', 'roll_damped_modern'))
  d = effect_difference(paper, modern)
  rad = paper.timing.rad_per_s
  same_sign = (comps['paper'].diff > 0) == (comps['modern'].diff > 0)
  contrast = ('The force effect under `paper` minus the force effect under `modern`: '
              f'{signed(rad(d["diff"]))} rad/s [{tables.fmt(rad(d["lo"]))}, '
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
      lines.append(f'| {sweep.what} | `{sweep.preset}` | {samples_text(sweep.samples)} | not '
                   f'run yet ({sweep.n_planned} × {", ".join(sweep.levels)}) | | |')
      continue
    done = ', '.join(f'{lv} {n}' for lv, n in finished(l).items())
    if sweep.grid:
      per = _by_stiffness(l) or [(questions.cell_of(c), c) for c in l.conditions.values()]
      label = (lambda k: f'stiffness {k:g}') if _by_stiffness(l) else (
          lambda k: f'motor {k[0]}, z {k[1]}')
      done = '; '.join(f'{label(k)}: ' + ', '.join(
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
    lines.append(f'| {sweep.what} | `{sweep.preset}` | {samples_text(sweep.samples)} | {done} '
                 f'({sweep.n_planned}{" per stiffness" if sweep.grid else ""}) | '
                 f'{machine} | {"; ".join(timings) or "not recorded"} |')
  return lines + ['', 'A sweep command\'s wall time and rate are recorded in its '
                  'manifest.json history when it ends; sweeps run before that was '
                  'recorded say "not recorded" (docs/results.md gives their times).', '']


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
  lines += questions.sections(loaded, claim_verdicts)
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
