"""The study's second round: four questions, each answered by rules stated before its runs.

Q1  Does the paper's pattern come from its files? (`roll_authors`, its 5e5 sweep, and a
    factorial of the two physical differences between the files.)
Q2  Does touch help when it carries information the policy lacks? (The ball hidden.)
Q3  What carries the null effect on the fully observed `roll`: the input dimensions,
    their scale, their time structure or their information?
Q4  The files' hinge at the budget of the authors' scripts, with the fraction of runs
    that learn as the primary comparison.

Beside them, the check that a new numerics version of the code (`NUMERICS`) learns as
the reference runs did: `roll` none and force retrained by the new code.

The sweeps planned at 20 runs per level run 21: no comparison is called below 21 runs
per level (`tables.MIN_RUNS`, where Student's t holds its nominal level on this study's
bimodal outcome).

`results.study` writes each question's section into the study's REPORT.md from the
committed sweeps of `SWEEPS` (a sweep not run yet is reported as such, with its rule).
"""

import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

import hand_suite
from results import ablate
from results import claims
from results import measures as measures_lib
from results import tables
from results.comparisons import (ALPHA, MEASURE, Comparison, Loaded, Sweep, call_of,
                                 compare, compare_samples, effect_difference, holm,
                                 main_condition, signed)

SCALE = 100.0  # N: tactile_scale of Q3's scaling arms (trained pads: median 206-237 N, p99 613-634 N; docs/model.md)
_REAL = hand_suite.sensing.CHANNELS  # the real tactile levels: touch, force
_LEVELS = hand_suite.SENSING_LEVELS  # none, touch, force
_NULLS = hand_suite.sensing.NULL_LEVELS_OF  # {'null': ('touch_null', 'force_null'), ...}

SWEEPS = (
    Sweep('roll_authors_factorial', 'Q1: `roll_authors`, the none level (v0 physics) with '
          'palm_motor live / none / dead × ball_z_damping_ratio 1 / 2.5', ('none',), 21,
          100_000, n_conditions=6, task='roll_authors',
          task_kwargs='ball_z_damping_ratio=1,2.5;palm_motor=live,none,dead'),
    Sweep('roll_authors_5e5', 'Q1: `roll_authors` at the authors\' script budget',
          _LEVELS, 21, 500_000, task='roll_authors'),
    Sweep('roll_hidden_ball', 'Q2: `roll` with the ball hidden (`ball_observables=none`)',
          _LEVELS + _NULLS['null'], 50, 100_000, task_kwargs='ball_observables=none'),
    Sweep('roll_damped_hidden_ball_5e5', 'Q2: `roll_damped` with the ball hidden, at 5e5',
          _LEVELS, 21, 500_000, task='roll_damped', task_kwargs='ball_observables=none'),
    Sweep('roll_nulls', 'Q3: `roll` with the shift and zeros nulls',
          _NULLS['shift'] + _NULLS['zeros'], 50, 100_000),
    Sweep('roll_scaled', f'Q3: `roll` with `tactile_scale={SCALE:g}`', _REAL, 50, 100_000,
          task_kwargs=f'tactile_scale={SCALE:g}'),
    Sweep('roll_retrained', 'Q3: `roll` touch and force retrained with their policies, '
          'for test-time ablation', _REAL, 50, 100_000),
    Sweep('roll_damped_5e5', 'Q4: `roll_damped` at the authors\' script budget',
          _LEVELS, 30, 500_000, task='roll_damped'),
    Sweep('roll_numerics2', 'numerics 2 (the acting forward in numpy): `roll` none and '
          'force, the seeds of the reference runs 0–20', ('none', 'force'), 21, 100_000),
)
NUMERICS_CHECKS = (('roll_numerics2', 'roll'),)  # (sweep of a new version, reference sweep)

FACTORS = (('palm_motor', ('live', 'none', 'dead')), ('ball_z_damping_ratio', ('1', '2.5')))
# Factorial contrasts: (a cell, b cell, what a - b isolates); a cell is (motor, ratio).
FACTORIAL_CONTRASTS = (
    (('none', '1'), ('live', '1'), 'removing the live palm motor (z ratio 1)'),
    (('none', '2.5'), ('live', '2.5'), 'removing the live palm motor (z ratio 2.5)'),
    (('live', '2.5'), ('live', '1'), 'the z ratio 2.5 (motor live)'),
    (('none', '2.5'), ('none', '1'), 'the z ratio 2.5 (no motor)'),
    (('dead', '2.5'), ('none', '2.5'), 'a dead 10th action on v2 physics'),
    (('dead', '1'), ('none', '1'), 'a dead 10th action (z ratio 1)'),
)

RULES = {
    'Q1': (
        'On `roll_authors` no level observes a tactile reading, and none and touch are '
        'the same physics. The paper\'s C1 is reproduced without tactile information if '
        'force beats none, and C2 as a comparison of two identical models if touch does '
        'not beat none, both by the claims\' rules above (Student\'s t and Mann–Whitney '
        'must agree, Holm across the three pairs). The factorial isolates the files\' two '
        'differences on the none level\'s physics: each contrast below is a − b on the '
        'primary measure with Holm across the six contrasts; a difference "carries the '
        'effect" when its contrast has the sign of force − none with Student\'s t and '
        'Mann–Whitney both at Holm p < 0.05. Fisher\'s exact test on the runs that learn '
        'is given beside it; where it alone is below 0.05 the report says so and names '
        'nothing.'),
    'Q2': (
        'With the ball hidden, a tactile reading is the policy\'s only source of where '
        'the ball is. For touch and force: (a) does the level beat none, (b) does it beat '
        'its null, each by Student\'s t and Mann–Whitney agreeing at Holm p < 0.05 within '
        'the sweep (real pairs and control pairs are separate Holm families); (c) do the '
        'trained policies use the information: test-time real − null and real − shift, '
        'paired over runs, positive with paired-t p < 0.05. Touch helps "for the right '
        'reason" when (a), (b) and (c) all hold. The same contrasts on the fully observed '
        '`roll` are given beside them, with the difference between the two effects '
        '(Welch contrast of four group means, its interval with its p).'),
    'Q3': (
        'On the fully observed `roll`, each step below adds one property of the real '
        f'channel: the dimensions (k_zeros − none), the marginal and scale without time '
        f'structure (k_null − k_zeros), the time structure (k_shift − k_null), the '
        f'information (k − k_shift); and the readings at scale O(1) (k with tactile_scale='
        f'{SCALE:g} N − k). A step carries part of the benefit when Student\'s t and '
        'Mann–Whitney agree on a positive difference at Holm p < 0.05, Holm across the '
        'ten steps. Runs of other sweeps are compared as independent samples (the same '
        'command and code numerics, other commits and machines: the sweeps table says '
        'which). Test-time ablation of retrained policies gives real − zeros, − null, '
        '− shift paired over runs.'),
    'Q4': (
        'At 5e5 samples, `roll_damped`. The primary comparison is the fraction of runs '
        f'that learn (primary measure above {measures_lib.LEARN_THRESHOLD_RAD_S:g} rad/s), '
        'by Fisher\'s exact test with Holm across the three pairs; the mean (Student) and '
        'rank (Mann–Whitney) tests are beside it. Each of C1 (force beats none), C2 (touch '
        'does not beat none) and C4 (force is close to significantly better than none) is '
        'decided by its rule above applied with each of the three tests, and is given '
        'only when all three agree ("tests disagree" otherwise), beside the same verdicts '
        'on the committed 1e5 sweep.'),
}


# ------------------------------------------------------------------------------- Q1


def cell_of(cond: measures_lib.Condition) -> Tuple[str, str]:
  """(palm_motor, ball_z_damping_ratio) of a factorial condition, canonical text."""
  kw = cond.task_kwargs
  motor = kw.get('palm_motor', 'live')
  return ('none' if motor in (None, 'none') else str(motor),
          f'{float(kw.get("ball_z_damping_ratio", 1.0)):g}')


def factorial(l: Loaded) -> List[Tuple[Comparison, str]]:
  """The factorial's contrasts present in the sweep, Holm-adjusted together."""
  cells = {cell_of(c): c for c in l.conditions.values()}
  out = []
  for a, b, what in FACTORIAL_CONTRASTS:
    if a not in cells or b not in cells:
      continue
    ca, cb = cells[a], cells[b]
    out.append((compare_samples(ca.values[MEASURE]['none'], cb.values[MEASURE]['none'],
                                ca.timing, _cell_name(a), _cell_name(b)), what))
  holm([c for c, _ in out])
  return out


def _cell_name(cell: Tuple[str, str]) -> str:
  return f'motor {cell[0]}, z {cell[1]}'


def carries(c: Comparison, effect: Optional[Comparison]) -> str:
  """Q1's rule for one factorial contrast against the effect force − none."""
  if c.too_small:
    return f'too few runs (N = {c.n_a}/{c.n_b})'
  call = c.call()
  if call == '?':
    return 'tests disagree'
  direction = None if effect is None or effect.diff == 0 else (
      '+' if effect.diff > 0 else '−')
  if call != '0' and call == direction:
    return 'carries the effect'
  if call != '0':
    return 'differs, against the effect\'s sign'
  fisher = '' if math.isnan(c.p_fisher) or c.p_fisher >= ALPHA else (
      ' (Fisher alone below 0.05: nothing named)')
  return 'no difference called' + fisher


def q1_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['### Q1. Does the paper\'s pattern come from its files?', '', RULES['Q1'], '']
  for directory in ('roll_authors', 'roll_authors_5e5'):
    l = loaded.get(directory)
    if l is None:
      lines += [f'- `{directory}`: not run yet.']
      continue
    cond = main_condition(l)
    for a in ('force', 'touch'):
      c = compare(cond, a, 'none')
      if c is not None:
        lines.append(f'- `{directory}`: {c.text()}; {_call_text(c)}.')
  lines.append('')
  l = loaded.get('roll_authors_factorial')
  if l is None:
    return lines + ['The factorial: not run yet.', '']
  base = loaded.get('roll_authors')
  effect = compare(main_condition(base), 'force', 'none') if base else None
  lines += ['| a − b | isolates | rad/s [95% CI (Student)] | Student p (Holm) | '
            'Mann–Whitney p (Holm) | runs that learn, Fisher p | N | reading |',
            '|---|---|---:|---:|---:|---:|---:|---|']
  named = []
  for c, what in factorial(l):
    reading = carries(c, effect)
    named += [what] if reading == 'carries the effect' else []
    lines.append(f'| {c.a} − {c.b} | {what} | {signed(c.rad_s)} '
                 f'[{tables.fmt(c.lo_rad_s)}, {tables.fmt(c.hi_rad_s)}] | '
                 f'{tables.fmt_p(c.p)} ({tables.fmt_p(c.p_holm)}) | '
                 f'{tables.fmt_p(c.p_rank)} ({tables.fmt_p(c.p_rank_holm)}) | '
                 f'{c.learned_a}/{c.n_a}, {c.learned_b}/{c.n_b}; '
                 f'{tables.fmt_p(c.p_fisher)} | {c.n_a}/{c.n_b} | {reading} |')
  lines += ['', 'The difference that carries the effect: '
            + (', '.join(named) if named else 'none is singled out at this N') + '.', '']
  return lines


def _test_cells(c: Comparison) -> str:
  """A table row's 'rad/s [CI] | Student p (Holm) | Mann–Whitney p (Holm) | N' cells."""
  return (f'{signed(c.rad_s)} [{tables.fmt(c.lo_rad_s)}, {tables.fmt(c.hi_rad_s)}] | '
          f'{tables.fmt_p(c.p)} ({tables.fmt_p(c.p_holm)}) | {tables.fmt_p(c.p_rank)} '
          f'({tables.fmt_p(c.p_rank_holm)}) | {c.n_a}/{c.n_b}')


def _row_call(c: Comparison, higher: str, lower: str) -> str:
  """A table row's call: `higher` / `lower` when both tests agree on a sign."""
  if c.too_small:
    return 'too few runs'
  return {'+': higher, '−': lower, '0': 'no difference called',
          '?': 'tests disagree'}[c.call()]


def _call_text(c: Comparison) -> str:
  if c.too_small:
    return f'too few runs for a call, below {tables.MIN_RUNS} per level'
  return {'+': f'{c.a} beats {c.b} (both tests)', '−': f'{c.b} beats {c.a} (both tests)',
          '0': 'no difference called: neither test at Holm p < 0.05',
          '?': 'the mean and rank tests disagree'}[c.call()]


# ------------------------------------------------------------------------------- Q2


def ablation_contrasts(cond: measures_lib.Condition, level: str) -> Dict[str, dict]:
  """{'real - null': paired row, ...} of a level's test-time ablation; {} if none."""
  runs = [r.path for r in cond.runs.get(level, [])]
  found = [ablate.read_ablation(d) for d in runs]
  found = [a for a in found if a and all(c in a for c in ablate.CONDITIONS)]
  if not found:
    return {}
  episodes = min(a[c].size for a in found for c in ablate.CONDITIONS)
  means = {c: np.array([a[c][:episodes].mean() for a in found]) for c in ablate.CONDITIONS}
  rad = cond.timing.rad_per_s
  out = {}
  for other, _ in ablate.CONTRASTS:
    p = ablate.paired(means['real'], means[other])
    out[f'real - {other}'] = dict(p, n=len(found), diff_rad_s=rad(p['diff']),
                                  lo_rad_s=rad(p['ci_low']), hi_rad_s=rad(p['ci_high']))
  return out


def uses_information(ablation: Dict[str, dict]) -> Optional[bool]:
  """Q2 (c): real − null and real − shift both positive with paired-t p < 0.05."""
  if not ablation:
    return None
  return all(ablation[k]['diff'] > 0 and ablation[k]['p'] < ALPHA
             for k in ('real - null', 'real - shift'))


def _ablation_text(ablation: Dict[str, dict]) -> str:
  if not ablation:
    return 'no test-time ablation'
  return 'test-time ' + ', '.join(
      f'{k} = {signed(v["diff_rad_s"])} rad/s [{tables.fmt(v["lo_rad_s"])}, '
      f'{tables.fmt(v["hi_rad_s"])}] (paired t p = {tables.fmt_p(v["p"])}, N = {v["n"]})'
      for k, v in ablation.items() if k in ('real - zeros', 'real - null', 'real - shift'))


def _observed_line(hidden, observed, k: str, label: str) -> List[str]:
  """The same level's effect with the ball observed, and hidden minus observed."""
  seen = compare(observed, k, 'none') if observed is not None else None
  if seen is None:
    return []
  d = effect_difference(hidden, observed, k, 'none')
  rad = hidden.timing.rad_per_s
  return [f'  {label}: {seen.text()}. Hidden minus observed effect: '
          f'{signed(rad(d["diff"]))} rad/s [{tables.fmt(rad(d["lo"]))}, '
          f'{tables.fmt(rad(d["hi"]))}], p = {tables.fmt_p(d["p"])} (Welch contrast).']


def q2_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['### Q2. Does touch help when it carries information the policy lacks?', '',
           RULES['Q2'], '']
  l = loaded.get('roll_hidden_ball')
  if l is None:
    return lines + ['Not run yet.', '']
  hidden = main_condition(l)
  full = main_condition(loaded['roll']) if 'roll' in loaded else None
  for k in _REAL:
    vs_none, vs_null = compare(hidden, k, 'none'), compare(hidden, k, f'{k}_null')
    if vs_none is None or vs_null is None:
      continue
    abl = ablation_contrasts(hidden, k)
    small = vs_none.too_small or vs_null.too_small
    a, b, c = vs_none.call() == '+', vs_null.call() == '+', uses_information(abl)
    if small:
      answer = f'too few runs for an answer (below {tables.MIN_RUNS} per level)'
    else:
      answer = (f'{k} helps for the right reason' if a and b and c else
                f'{k} does not help for the right reason: ' + ', '.join(
                    w for w, ok in (('it does not beat none', a),
                                    ('it does not beat its null', b),
                                    ('its policies do not use the information at test '
                                     'time' if c is not None else
                                     'no test-time ablation', bool(c))) if not ok))
    lines.append(f'- **{k}**, ball hidden: {vs_none.text()} ({_call_text(vs_none)}); '
                 f'{vs_null.text()} ({_call_text(vs_null)}); {_ablation_text(abl)}. '
                 f'**{answer}.**')
    lines += _observed_line(hidden, full, k, 'Fully observed `roll`')
  lines.append('')
  l5 = loaded.get('roll_damped_hidden_ball_5e5')
  if l5 is None:
    lines.append('The files\' hinge with the ball hidden at 5e5: not run yet.')
  else:
    cond = main_condition(l5)
    observed = (main_condition(loaded['roll_damped_5e5']) if 'roll_damped_5e5' in loaded
                else None)
    for k in _REAL:
      c = compare(cond, k, 'none')
      if c is None:
        continue
      lines.append(f'- `roll_damped`, ball hidden, 5e5: {c.text()}; {_call_text(c)}.')
      lines += _observed_line(cond, observed, k, 'Fully observed (Q4)')
    if not any(f'{k}_null' in cond.runs for k in _REAL):
      lines.append('- This sweep has no null levels: it shows whether the readings help '
                   'where the rolling must be sustained, not whether their information '
                   'or their extra inputs do.')
  return lines + ['']


# ------------------------------------------------------------------------------- Q3


def q3_steps(loaded: Dict[str, Loaded]) -> List[Tuple[str, Comparison]]:
  """Q3's ten steps present in the committed sweeps, Holm-adjusted together."""
  pools = {}
  for directory in ('roll', 'roll_nulls', 'roll_scaled'):
    if directory in loaded:
      cond = main_condition(loaded[directory])
      for lv, v in cond.values[MEASURE].items():
        key = f'{lv} (scaled)' if directory == 'roll_scaled' else lv
        pools.setdefault(key, (v, cond.timing))
  steps = []
  for k in _REAL:
    chain = ((f'{k}_zeros', 'none', 'dimensions'),
             (f'{k}_null', f'{k}_zeros', 'marginal and scale, no time structure'),
             (f'{k}_shift', f'{k}_null', 'time structure'),
             (k, f'{k}_shift', 'information'),
             (f'{k} (scaled)', k, f'readings at O(1) (/{SCALE:g} N)'))
    for a, b, what in chain:
      if a in pools and b in pools:
        steps.append((what, compare_samples(pools[a][0], pools[b][0], pools[a][1], a, b)))
  holm([c for _, c in steps])
  return steps


def q3_section(loaded: Dict[str, Loaded]) -> List[str]:
  lines = ['### Q3. What carries the null effect on the fully observed `roll`?', '',
           RULES['Q3'], '']
  steps = q3_steps(loaded)
  if not steps:
    return lines + ['Not run yet.', '']
  lines += ['| step | a − b | rad/s [95% CI (Student)] | Student p (Holm) | '
            'Mann–Whitney p (Holm) | N | call |', '|---|---|---:|---:|---:|---:|---|']
  carried = []
  for what, c in steps:
    call = _row_call(c, 'carries part', 'lowers it')
    carried += [f'{what} ({c.a})'] if call == 'carries part' else []
    lines.append(f'| {what} | {c.a} − {c.b} | {_test_cells(c)} | {call} |')
  lines += ['', 'Carrying part of the benefit: ' + (', '.join(carried) if carried else
                                                     'no step singled out at this N') + '.']
  l = loaded.get('roll_retrained')
  if l is not None:
    cond = main_condition(l)
    for k in _REAL:
      lines.append(f'- `roll` {k}, retrained: {_ablation_text(ablation_contrasts(cond, k))}.')
  else:
    lines.append('Test-time ablation of retrained policies: not run yet.')
  return lines + ['']


# ------------------------------------------------------------------------------- Q4


def learn_call(c: Comparison) -> str:
  """'+' / '−' when Fisher's test (Holm) finds a's learn fraction higher / lower."""
  if c.learned_a is None or math.isnan(c.p_fisher_holm):
    return '0'
  return call_of(c.p_fisher_holm, c.learned_a / c.n_a - c.learned_b / c.n_b)


def q4_section(loaded: Dict[str, Loaded]) -> List[str]:
  """Q4, with the verdicts of C1, C2 and C4 (`claims.claim_verdicts`) at 5e5 and 1e5."""
  lines = ['### Q4. The files\' hinge at the authors\' budget', '', RULES['Q4'], '']
  l = loaded.get('roll_damped_5e5')
  if l is None:
    return lines + ['Not run yet.', '']
  cond = main_condition(l)
  for a in ('force', 'touch'):
    c = compare(cond, a, 'none')
    if c is not None:
      lines.append(f'- {c.text()}; learn fractions by Fisher (Holm '
                   f'{tables.fmt_p(c.p_fisher_holm)}): '
                   + {'+': f'{a} learns more often', '−': f'{a} learns less often',
                      '0': 'no difference called'}[learn_call(c)] + '.')
  lines.append('')
  base = loaded.get('roll_damped')
  lines += ['| claim | 5e5 (learn fraction, Student, Mann–Whitney) | 1e5 (Student, '
            'Mann–Whitney) |', '|---|---|---|']
  at_1e5 = dict(claims.claim_verdicts(main_condition(base), ('mean', 'rank'))) if base else {}
  for key, v in claims.claim_verdicts(cond, ('learn', 'mean', 'rank')):
    lines.append(f'| {key} | **{v}** | {at_1e5.get(key, "not run")} |')
  return lines + ['']


# ------------------------------------------------------------------------- numerics


def numerics_section(loaded: Dict[str, Loaded]) -> List[str]:
  """Each numerics version's retrained runs against the reference runs of its seeds."""
  lines = ['### Numerics versions', '',
           'A change to the code that alters results by rounding gets a new numerics '
           'version; its runs are then compared with the reference runs of the same seeds '
           '(independent samples: the trajectories part within an episode; where the sweeps '
           'table names two machines, the CPUs\' rounding differs too). It learns as '
           'the reference did if no difference is called, by Student\'s t and '
           'Mann–Whitney at p < 0.05 (Holm across the levels); the interval says how large '
           'a difference the sample could miss.', '',
           '| version | level | new − reference, rad/s [95% CI (Student)] | Student p '
           '(Holm) | Mann–Whitney p (Holm) | N | call |', '|---|---|---:|---:|---:|---:|---|']
  sizes = []
  for directory, against in NUMERICS_CHECKS:
    new, ref = loaded.get(directory), loaded.get(against)
    if new is None or ref is None:
      lines.append(f'| `{directory}` | not run yet | | | | | |')
      continue
    version = ((new.manifest or {}).get('config') or {}).get('numerics')
    cond_new, cond_ref = main_condition(new), main_condition(ref)
    comps = []
    for k in new.sweep.levels:
      names = set(cond_new.run_names[k])
      x = cond_new.values[MEASURE][k]
      y = np.array([v for v, n in zip(cond_ref.values[MEASURE][k], cond_ref.run_names[k])
                    if n in names])
      comps.append(compare_samples(x, y, cond_new.timing, k, k))
      sizes += [len(x), len(y)]
    holm(comps)
    for c in comps:
      lines.append(f'| {version} | {c.a} | {_test_cells(c)} | '
                   f'{_row_call(c, "new higher", "new lower")} |')
  small = (f'{min(sizes)} runs per level is a small sample: it rules out only '
           'differences as large as its interval.' if sizes else '')
  return lines + ['', small, ''] if small else lines + ['']


def sections(loaded: Dict[str, Loaded]) -> List[str]:
  """The second round's sections of the study's REPORT.md."""
  return (['## The second round', ''] + q1_section(loaded) + q2_section(loaded)
          + q3_section(loaded) + q4_section(loaded) + numerics_section(loaded))
