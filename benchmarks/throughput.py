r"""Throughput of the roll task, our PPO and the sweep, against physics and SB3.

    python benchmarks/throughput.py [--quick] [--before=REV] [--profile]
        [--out=/tmp/throughput.json]

One run measures, on `roll` with sensing `force`, one torch thread:

  env rows (`benchmarks/throughput_env.py`): raw `mujoco.mj_step(model, data, 5)`,
  Composer's own loop and `env.step` in µs per control step, in two states
  (`random`: from a fresh reset, activations uniform in [0, 0.4]; `closed`: the
  hand closed on the ball), over the same 50-step chunks, interleaved; with
  `--before=REV` also `env.step` of the `HandEnvironment` of git revision REV in
  the same chunks; then `env.step` over raw physics for the null level and the
  sensor models;
  the two physics ceilings: raw physics from a fresh reset with random
  activations (the `random` env row), and raw physics from the states one group
  of `paper` runs of the default length (5 x 1e5 samples) visits: the group runs
  end to end in this process by the worker's own code, every 25th control step's
  start state and control are recorded, then each is restored and stepped
  (`benchmarks/throughput_runs.py`); the same group gives the physics share of
  its CPU time (MuJoCo's step calls timed inside the run);
  learner rows: `ppo.train` (one seed) and `ppo.train_batched` (N seeds), the
  training loop alone;
  end-to-end rows: `run_experiment.py` in a fresh process on 1 worker and on 2,
  against the visited-state ceiling; stable-baselines3 PPO on the same runs (if
  installed); raw physics in 2 processes against 1 alone, right before and right
  after the 2-worker sweep; the paper's full study (3.3e8 samples) projected from
  the 2-worker sweep's CPU time per sample on every core, beside its physics-only
  bound.

The visited-state ceiling is measured again right after each sweep row, and each sweep
is held to the mean of the two ceilings around it: the host's speed can move between
rows minutes apart (on these VMs, by up to half), and a row whose two ceilings differ
so far that the target holds against one and not the other is printed but not judged.
Two workers are held to the ceiling physics
alone reaches in 2 processes on this machine: the visited-state ceiling times the
measured 2-process scaling (the mean of the two measurements), halved per worker; the
study's bound is the same ceiling on the whole machine. The figures against perfect
scaling (the ceiling on every core) are printed beside them.

Clocks: CPU time of this thread (env rows, ceilings), of this process (learner
rows) or of the child processes (end-to-end rows); it leaves out what other
processes and the hypervisor take, so on a loaded machine it is the figure to
compare. The ratio and target columns use CPU time; the note gives wall time.
Ratios are taken within the run, since absolute times drift. `--quick` is a smoke
test (a few minutes on an idle machine) whose figures are too short to quote.
"""

import argparse
import json
import os
import platform
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks import throughput_env  # pylint: disable=g-import-not-at-top,wrong-import-position
from benchmarks import throughput_runs  # pylint: disable=g-import-not-at-top,wrong-import-position

STUDY_SAMPLES = 3 * 100 * 100_000 + 3 * 100 * 1_000_000   # Task 1 + Task 2 of the paper
TARGETS = {'env_overhead_us': 25.0, 'sweep_ratio': 0.6, 'sb3_factor': 5.0,
           'study_over_bound': 1.6}


def _row(rows, measure, value, ratio='', target='', note=''):
  rows.append((measure, value, ratio, target, note))


def _met(ok):
  return 'met' if ok else 'NOT met'


def _wall_note(e, name):
  if f'{name}_wall_us' not in e:
    return ''
  return (f"; wall {e[f'{name}_wall_us']:.0f} µs "
          f"({e[f'{name}_wall_overhead_us']:+.1f} over raw)")


def env_table(rows, r):
  """The env rows: raw physics, env.step, Composer's loop, reset, per state."""
  for state in throughput_env.STATES:
    e = r['env'][state]
    raw = e['raw_us']
    label = ('fresh reset, random activations' if state == 'random'
             else 'hand closed on the ball')
    _row(rows, f'[{state}] raw mj_step x5 ({label})', f'{raw:.0f} µs', '1.00', '',
         f"{1e6 / raw:,.0f} control steps/s, {e['contacts']:.0f} contacts; "
         f"wall {e['raw_wall_us']:.0f} µs")
    labels = [('env', 'env.step' + (', after' if 'before_us' in e else ''))]
    if 'before_us' in e:
      labels.insert(0, ('before', f"env.step, before ({r['before_rev']})"))
    for name, text in labels:
      over = e[f'{name}_overhead_us']
      _row(rows, f'[{state}] {text}', f"{e[f'{name}_us']:.0f} µs",
           f"{raw / e[f'{name}_us']:.2f}", f"<= {TARGETS['env_overhead_us']:.0f} µs over raw",
           f'{over:+.1f} µs over raw: {_met(over <= TARGETS["env_overhead_us"])}'
           + _wall_note(e, name))
    _row(rows, f"[{state}] Composer's own loop", f"{e['composer_us']:.0f} µs",
         f"{raw / e['composer_us']:.2f}", '',
         f"{e['composer_overhead_us']:+.1f} µs over raw" + _wall_note(e, 'composer'))
    _row(rows, f'[{state}] env.reset', f"{e['reset_ms']:.1f} ms", '', '', 'per episode')
  for name, v in r.get('variants', {}).items():
    if not v['fast_step_active']:
      how = f"Composer's loop ({v['fallback']})"
    elif v['observations'] == 'by index':
      how = 'fast path, observations by index'
    else:
      how = f"fast path, observations by Composer's updater ({v['observations']})"
    _row(rows, f'[random] env.step, {name}', f"{v['overhead_us']:+.0f} µs", '',
         '', f'over raw physics; {how}')
  if 'group_step' in r:
    g = r['group_step']
    _row(rows, f"[random] {g['members']} envs by HandEnvironment.step_many, per env",
         f"{g['step_many_us']:.0f} µs", f"{g['ratio']:.2f}", '',
         f"against {g['one_by_one_us']:.0f} µs stepped one by one (median chunk ratio)")


def table(r):
  """The figures as (measure, value, ratio, target, note) rows."""
  rows = []
  env_table(rows, r)
  fresh = 1e6 / r['env']['random']['raw_us']
  visited = r.get('visited')
  ceiling = visited['sps'] if visited else fresh
  against = 'visited' if visited else 'fresh-reset'
  if visited:
    g = r['group']
    _row(rows, f"raw mj_step x5 from the states a {g['steps']:,}-sample paper group visits",
         f"{visited['us']:.0f} µs", f"{visited['sps'] / fresh:.2f}", '',
         f"the visited-state ceiling: {visited['sps']:,.0f} control steps/s; every "
         f"{visited['every']}th control step of {g['runs']} runs (training and evaluation), "
         f"{visited['states']:,} states restored and stepped; ratio to the fresh-reset "
         f"ceiling; wall {visited['wall_us']:.0f} µs")
    _row(rows, f"one group in-process, {g['runs']} runs x {g['steps']:,}: physics share",
         f"{g['share']:.2f}", f"{g['cpu_sps'] / ceiling:.2f}", '',
         f"{g['cpu_sps']:,.0f} training samples per CPU s (ratio to the visited ceiling); "
         f"physics inside the run {g['physics_us']:.0f} µs per control step against "
         f"{visited['us']:.0f} µs restored; no process start-up")
  for key, label in (('solo', 'ppo.train, 1 seed (loop alone)'),
                     ('batched', f"ppo.train_batched, {r.get('members')} seeds (loop alone)")):
    if f'ppo_{key}_sps' in r:
      cpu, wall = r[f'ppo_{key}_cpu_sps'], r[f'ppo_{key}_sps']
      _row(rows, label, f'{cpu:,.0f}/s', f'{cpu / ceiling:.2f}', '',
           f'CPU time, ratio to the {against} ceiling; wall {wall:,.0f}/s')
  scaling = two_process_scaling(r)
  for workers in (1, 2):
    s = r.get(f'sweep_{workers}w')
    if not s:
      continue
    around = sweep_ceilings(r, workers) or [ceiling]
    c = sum(around) / len(around)
    per_core = s['cpu_sps'] / c  # samples per CPU second: per core
    ratio = per_worker_ratio(s['cpu_sps'], c, workers, scaling)
    against_w = (f'the {against} ceiling x {scaling / 2:.2f}' if workers == 2 and scaling
                 else f'the {against} ceiling')
    verdict = _judged([per_worker_ratio(s['cpu_sps'], x, workers, scaling)
                       >= TARGETS['sweep_ratio'] for x in around])
    measured = (f'; ceiling {c:,.0f} control steps/s, the mean of {around[0]:,.0f} and '
                f'{around[1]:,.0f} measured around this row' if len(around) == 2 else '')
    note = (f"ratio per worker to {against_w}: {verdict}{measured}"
            f"; wall {s['sps']:,.0f}/s; steal {s['steal']:.0%}, other processes "
            f"{s['others']:.0%} of the CPUs")
    if workers == 2:
      note = (f"{s['sps'] / r['sweep_1w']['sps']:.2f}x 1 worker in wall time; "
              f"{per_core:.2f} per core against perfect scaling; " + note)
    _row(rows, f"sweep end to end, {workers} worker{'s' * (workers > 1)}, "
         f"{s['runs']} runs x {s['steps']:,}", f"{s['cpu_sps']:,.0f}/s", f'{ratio:.2f}',
         f">= {TARGETS['sweep_ratio']} per worker", note)
  for key, when in (('visited_after_1w', 'the 1-worker'), ('visited_after_2w', 'the 2-worker')):
    v = r.get(key)
    if v:
      _row(rows, f'visited-state ceiling again, right after {when} sweep',
           f"{v['us']:.0f} µs", f"{v['sps'] / ceiling:.2f}", '',
           f"{v['sps']:,.0f} control steps/s; ratio to the first measurement; wall "
           f"{v['wall_us']:.0f} µs")
  for key, when in (('physics_scaling_before', 'before'), ('physics_scaling', 'after')):
    scale = r.get(key)
    if scale:
      _row(rows, f'raw physics, 2 processes vs 1, {when} the 2-worker sweep',
           f"{scale['scaling']:.2f}x", '', '',
           f"this machine's own ceiling for 2 workers (no Python of ours timed); wall "
           f"{scale['one_sps']:,.0f} steps/s alone, {scale['two_sps']:,.0f}/s in 2 "
           f"processes; CPUs busy {scale['busy']:.0%}, steal {scale['steal']:.0%}")
  if r.get('sb3') and 'sweep_1w' in r:
    sb3, ours = r['sb3'], r['sweep_1w']
    factor, wall_factor = ours['cpu_sps'] / sb3['cpu_sps'], ours['sps'] / sb3['sps']
    _row(rows, f"stable-baselines3 PPO end to end, {sb3['runs']} run(s)",
         f"{sb3['cpu_sps']:,.0f}/s", f'ours {factor:.1f}x',
         f">= {TARGETS['sb3_factor']:.0f}x",
         f"CPU time, ours on 1 worker: {_met(factor >= TARGETS['sb3_factor'])}; wall "
         f"{sb3['sps']:,.0f}/s, ours {wall_factor:.1f}x")
  elif 'sweep_1w' in r:
    _row(rows, 'stable-baselines3 PPO end to end', 'not measured', '', '',
         f'not installed: {throughput_runs.SB3_INSTALL}')
  if 'sweep_1w' in r:
    cores = os.cpu_count()
    sweep = r.get('sweep_2w') or r['sweep_1w']
    workers = 2 if 'sweep_2w' in r else 1
    machine = scaling if workers == 2 and scaling and cores == 2 else None
    around = sweep_ceilings(r, workers) or [ceiling]
    projected, bound, perfect = study_hours(sweep['cpu_sps'], sum(around) / len(around),
                                            cores, machine)
    over = [study_hours(sweep['cpu_sps'], x, cores, machine) for x in around]
    verdict = _judged([h[0] / h[1] <= TARGETS['study_over_bound'] for h in over])
    _row(rows, 'paper study (3.3e8 samples), projected', f'{projected:.1f} h',
         f'{projected / bound:.2f}', f"<= {TARGETS['study_over_bound']}x the bound",
         f'the {workers}-worker sweep\'s CPU time per sample on {cores} cores; ratio to the '
         f"bound: {verdict}; "
         f"{projected / perfect:.2f}x the bound of perfect scaling; from its wall "
         f"rate {STUDY_SAMPLES / sweep['sps'] / 3600 * (workers / cores):.1f} h")
    how = (f'x {machine:.2f} (the measured 2-process scaling)' if machine
           else f'on {cores} cores (perfect scaling)')
    _row(rows, 'paper study, physics-only bound', f'{bound:.1f} h', '', '',
         f"the {against} ceiling {how}; {perfect:.1f} h with perfect scaling; roll's "
         "states stand for Task 2's")
  return rows


def per_worker_ratio(cpu_sps, ceiling, workers, scaling):
  """A sweep's training samples per CPU second against one worker's physics ceiling:
  `ceiling` alone, `ceiling * scaling / 2` for each of 2 workers (`scaling`: what raw
  physics in 2 processes reaches against 1; None: perfect scaling)."""
  if workers == 2 and scaling:
    return cpu_sps / (ceiling * scaling / 2)
  return cpu_sps / ceiling


def study_hours(cpu_sps, ceiling, cores, scaling):
  """(projected, bound, perfect-scaling bound) hours of the paper's study: the
  sweep's CPU time per sample on every core; the ceiling times `scaling` (None: on
  every core, which is also the third figure)."""
  projected = STUDY_SAMPLES / (cpu_sps * cores) / 3600
  perfect = STUDY_SAMPLES / (ceiling * cores) / 3600
  bound = perfect if scaling is None else STUDY_SAMPLES / (ceiling * scaling) / 3600
  return projected, bound, perfect


def sweep_ceilings(r, workers):
  """The visited-state ceilings (control steps per CPU second) measured right before
  and right after the `workers`-worker sweep row, or [] without both."""
  keys = {1: ('visited', 'visited_after_1w'), 2: ('visited_after_1w', 'visited_after_2w')}
  found = [r[k]['sps'] for k in keys[workers] if r.get(k)]
  return found if len(found) == 2 else []


def _judged(oks):
  """'met' / 'NOT met' when the target holds / fails against every ceiling measured
  around the row; otherwise the host's speed moved too much to tell."""
  if all(oks):
    return 'met'
  if not any(oks):
    return 'NOT met'
  return 'not judged: met against one ceiling measured around it, not the other'


def two_process_scaling(r):
  """The mean of the 2-process physics scalings measured around the 2-worker sweep."""
  found = [r[k]['scaling'] for k in ('physics_scaling_before', 'physics_scaling') if r.get(k)]
  return sum(found) / len(found) if found else None


def print_table(r):
  cpu = r['cpu']
  print(f"\nroll/force, {r['date']}, {cpu['model']} ({cpu['isa_level']}, torch "
        f"{cpu['torch_capability']}), {os.cpu_count()} CPUs, torch threads 1"
        f"{', QUICK (smoke test, not for quoting)' if r['quick'] else ''}")
  widths = (52, 12, 9, 22)
  head = ('measure', 'value', 'ratio', 'target')
  print('| ' + ' | '.join(h.ljust(w) for h, w in zip(head, widths)) + ' | note |')
  print('|' + '|'.join('-' * (w + 2) for w in widths) + '|------|')
  for measure, value, ratio, target, note in table(r):
    cells = (measure, value, ratio, target)
    print('| ' + ' | '.join(c.ljust(w) for c, w in zip(cells, widths)) + f' | {note} |')
  print('value, ratio and target in CPU time (thread, process or child processes); '
        'the note gives wall time. ratio: env rows to raw physics of the same state '
        '(medians over 50-step chunks); training rows to the visited-state ceiling, '
        'per worker (2 workers: times the measured 2-process physics scaling, halved).')


SIZES = {  # --quick, and the default study's runs: 1e5 samples, groups of 5, 10 eval episodes
    'quick': dict(repeats=1, chunks=4, ppo_steps=1024, members=2, sweep_steps=2048,
                  sweep_runs=2, sb3_steps=1024, eval_episodes=1),
    'full': dict(repeats=3, chunks=14, ppo_steps=5120, members=8, sweep_steps=100_000,
                 sweep_runs=5, sb3_steps=100_000, eval_episodes=10)}


def parse_args():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--quick', action='store_true', help='smoke test (a few minutes)')
  parser.add_argument('--before', default=None, help='git revision for the before rows')
  parser.add_argument('--profile', action='store_true', help='cProfile env.step')
  for name in SIZES['full']:
    parser.add_argument(f'--{name}', type=int, default=None)
  parser.add_argument('--sb3_runs', type=int, default=1,
                      help='SB3 runs (the first of the sweep runs), one process each')
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--skip_end_to_end', action='store_true')
  parser.add_argument('--out', default=os.path.join(tempfile.gettempdir(), 'throughput.json'))
  parser.add_argument('--_sb3_child', action='store_true', help=argparse.SUPPRESS)
  parser.add_argument('--_physics_child', action='store_true', help=argparse.SUPPRESS)
  parser.add_argument('--physics_scaling_only', action='store_true',
                      help='only the raw-physics 2-process row (about 1 min)')
  args = parser.parse_args()
  for key, value in SIZES['quick' if args.quick else 'full'].items():
    if getattr(args, key) is None:
      setattr(args, key, value)
  return args


def main():
  args = parse_args()
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  script = os.path.abspath(__file__)
  if args._sb3_child:  # pylint: disable=protected-access
    throughput_runs.sb3_child(args.sb3_steps, args.eval_episodes, args.seed)
    return
  if args._physics_child:  # pylint: disable=protected-access
    throughput_runs.physics_child(args.ppo_steps)
    return
  scaling_steps = 1_000 if args.quick else 50_000
  if args.physics_scaling_only:
    print(json.dumps(throughput_runs.physics_scaling_row(script, scaling_steps)))
    return
  from experiment import provenance  # pylint: disable=g-import-not-at-top
  from agents import atomic  # pylint: disable=g-import-not-at-top
  r = {'date': time.strftime('%Y-%m-%d %H:%M'), 'cpu': provenance.cpu_info(),
       'python': platform.python_version(), 'quick': args.quick, 'args': vars(args)}
  before = None
  if args.before:
    before, r['before_rev'] = throughput_env.before_environment(args.before)
  r['env'] = throughput_env.env_rows(args.repeats, args.chunks, before)
  r['variants'] = throughput_env.variant_rows(args.repeats, max(2, args.chunks // 2))
  r['group_step'] = throughput_env.group_step_rows(args.repeats, args.chunks, args.sweep_runs)
  if args.profile:
    throughput_env.profile_env_step()
  r.update(throughput_runs.learner_rows(args.ppo_steps, args.members))
  if not args.skip_end_to_end:
    r['group'], recorder = throughput_runs.group_row(args.sweep_runs, args.sweep_steps,
                                                     args.eval_episodes)
    # The ceiling again right after each sweep row: the host's speed can move between
    # rows minutes apart, and each sweep is held to the ceilings measured around it.
    r['visited'] = throughput_runs.visited_ceiling(recorder, args.repeats)
    r['sweep_1w'] = throughput_runs.sweep_row(1, args.sweep_runs, args.sweep_steps,
                                              args.eval_episodes)
    r['visited_after_1w'] = throughput_runs.visited_ceiling(recorder, args.repeats)
    r['physics_scaling_before'] = throughput_runs.physics_scaling_row(script, scaling_steps)
    r['sweep_2w'] = throughput_runs.sweep_row(2, 2 * args.sweep_runs, args.sweep_steps,
                                              args.eval_episodes)
    r['physics_scaling'] = throughput_runs.physics_scaling_row(script, scaling_steps)
    r['visited_after_2w'] = throughput_runs.visited_ceiling(recorder, args.repeats)
    del recorder
    r['sb3'] = throughput_runs.sb3_row(script, args.sb3_runs, args.sb3_steps,
                                       args.eval_episodes)
  print_table(r)
  atomic.atomic_write(args.out, json.dumps(r, indent=1))
  print(f'wrote {args.out}')


if __name__ == '__main__':
  main()
