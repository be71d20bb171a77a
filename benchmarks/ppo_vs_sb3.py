"""Benchmark: our PPO (``paper``, ``modern``) against stable-baselines3 PPO set up alike.

Per task and preset, every seed trains each learner for the same number of env
samples; the score of a run is the mean return of its last 10 training episodes.
The report gives, per task and preset, each learner's mean with a 95% t interval,
Welch's t-test p-value, the 95% Welch interval of (ours - SB3) and the
non-inferiority verdict: ours is non-inferior if the lower bound of that interval
is above -10% of SB3's mean. Beside them: how many seeds of each learner failed
(scored below half the best score of the cell), with Fisher's exact p, and how many
seeds per learner 80% power to show non-inferiority would take at a true
difference of 0.

Tasks by default: cartpole/balance and cartpole/balance_sparse, the two on which
both learners mostly converge within 2e5 samples (docs/ppo.md says why);
cartpole/swingup (``--tasks cartpole/swingup``) is reported too where its run files
are present.

SB3 gets the preset's hyperparameters through ``benchmarks/gym_adapter.py``
(which lists what SB3 cannot be made to do like PPO1). Our seeds of one task and
preset train together in one ``ppo.train_batched`` call per seed group.

Resumable: each finished run (or seed group of ours) is one JSON file in
``--out_dir``, recording the preset's full `PPOConfig` (SB3's settings are
derived from it); a rerun skips them and only reports when nothing is left. A
run file of another config than the preset's current one is refused, naming the
file, rather than mixed in. Work is
ordered in rounds of ``--group`` seeds, each round covering every task, learner
and preset, so a partial run still compares matched seeds.

    nice -n 10 python benchmarks/ppo_vs_sb3.py
    python benchmarks/ppo_vs_sb3.py --report_only
"""

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

TASKS = ('cartpole/balance', 'cartpole/balance_sparse')
PRESETS = ('paper', 'modern')
LEARNERS = ('ours', 'sb3')
LAST = 10  # a run's score: mean return of its last LAST training episodes


def make_env(task, seed):
  from dm_control import suite  # pylint: disable=g-import-not-at-top
  domain, name = task.split('/')
  return suite.load(domain, name, task_kwargs={'random': seed})


def cpu_model():
  """The CPU's model name and x86-64 ISA level (from /proc/cpuinfo)."""
  name, flags = platform.processor() or 'unknown', set()
  try:
    with open('/proc/cpuinfo') as f:
      for line in f:
        if line.startswith('model name'):
          name = line.split(':', 1)[1].strip()
        elif line.startswith('flags'):
          flags = set(line.split(':', 1)[1].split())
          break
  except OSError:
    pass
  level = ('x86-64-v4 (AVX-512)' if 'avx512f' in flags else
           'x86-64-v3 (AVX2)' if 'avx2' in flags else
           'x86-64-v2' if 'sse4_2' in flags else 'unknown ISA level')
  return f'{name}, {level}'


def versions():
  import importlib.metadata as md  # pylint: disable=g-import-not-at-top
  out = {'python': platform.python_version()}
  for p in ('torch', 'numpy', 'dm_control', 'mujoco', 'stable_baselines3', 'gymnasium'):
    try:
      out[p] = md.version(p.replace('_', '-'))
    except md.PackageNotFoundError:
      out[p] = 'absent'
  return out


DEFAULT_OUT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'results',
                               'ppo_vs_sb3')


def _run_path(out_dir, learner, task, preset, seeds):
  seeds_s = '-'.join(str(s) for s in seeds)
  return os.path.join(out_dir, f'{learner}__{task.replace("/", "_")}__{preset}__s{seeds_s}.json')


def run_ours(task, preset, seeds, steps):
  """One seed group of ours: {seed: episode returns}."""
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  from agents import ppo  # pylint: disable=g-import-not-at-top
  returns = {s: [] for s in seeds}
  ppo.train_batched([make_env(task, s) for s in seeds], ppo.PPOConfig.preset(preset), steps,
                    seeds, on_episode=lambda i, r: returns[seeds[i]].append(r['return']))
  return returns


def run_sb3(task, preset, seed, steps):
  """One SB3 run: {seed: episode returns}."""
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  from stable_baselines3.common.callbacks import BaseCallback  # pylint: disable=g-import-not-at-top
  from benchmarks import gym_adapter  # pylint: disable=g-import-not-at-top
  rets = []

  class Episodes(BaseCallback):
    def _on_step(self):
      for info in self.locals['infos']:
        if 'episode' in info:
          rets.append(float(info['episode']['r']))
      return True

  model = gym_adapter.sb3_ppo(make_env(task, seed), seed=seed, preset=preset)
  model.learn(total_timesteps=steps, callback=Episodes())
  return {seed: rets}


def work_units(tasks, presets, learners, seeds, group):
  """(learner, task, preset, seeds) in rounds of ``group`` seeds."""
  units = []
  for r in range(0, len(seeds), group):
    chunk = seeds[r:r + group]
    for task in tasks:
      for preset in presets:
        if 'ours' in learners:
          units.append(('ours', task, preset, tuple(chunk)))
      for s in chunk:
        for preset in presets:
          if 'sb3' in learners:
            units.append(('sb3', task, preset, (s,)))
  return units


def preset_config(preset):
  from agents import ppo  # pylint: disable=g-import-not-at-top
  return ppo.PPOConfig.preset(preset).to_dict()


def _read_run(path):
  """A run file's dict; SystemExit naming the file if unreadable or of another config."""
  try:
    with open(path) as f:
      d = json.load(f)
    for field in ('task', 'preset', 'learner', 'returns'):
      d[field]  # pylint: disable=pointless-statement
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise SystemExit(f'{path}: unreadable run file ({e}); move it away and rerun') from None
  if d.get('config') != preset_config(d['preset']):
    raise SystemExit(f'{path}: a run of another {d["preset"]!r} config than the current '
                     'preset; move it away and rerun')
  return d


def _write_json(path, obj):
  from agents import atomic  # pylint: disable=g-import-not-at-top
  atomic.atomic_write(path, json.dumps(obj))


def run_all(a):
  os.makedirs(a.out_dir, exist_ok=True)
  units = work_units(a.tasks, a.presets, a.learners, list(range(a.first_seed, a.seeds)), a.group)
  todo = []
  for u in units:
    path = _run_path(a.out_dir, *u)
    if os.path.exists(path):
      _read_run(path)
    else:
      todo.append(u)
  print(f'{len(units) - len(todo)} of {len(units)} work units already done in {a.out_dir}',
        flush=True)
  for k, (learner, task, preset, seeds) in enumerate(todo, 1):
    t0 = time.perf_counter()
    if learner == 'ours':
      returns = run_ours(task, preset, list(seeds), a.steps)
    else:
      returns = run_sb3(task, preset, seeds[0], a.steps)
    wall = time.perf_counter() - t0
    samples = len(seeds) * (-(-a.steps // 256) * 256)
    _write_json(_run_path(a.out_dir, learner, task, preset, seeds), dict(
        learner=learner, task=task, preset=preset, config=preset_config(preset),
        seeds=list(seeds), steps=a.steps,
        wall_s=wall, samples_per_s=samples / wall, cpu=cpu_model(), versions=versions(),
        returns={str(s): r for s, r in returns.items()}))
    scores = [float(np.mean(r[-LAST:])) for r in returns.values()]
    print(f'[{k}/{len(todo)}] {learner} {task} {preset} seeds {list(seeds)}: '
          f'last-{LAST} {np.round(scores, 1).tolist()} ({wall:.0f} s, '
          f'{samples / wall:.0f} samples/s)', flush=True)


def load_scores(out_dir):
  """{(task, preset, learner): {seed: score}} from the run files."""
  scores = {}
  for name in sorted(os.listdir(out_dir)):
    if not name.endswith('.json'):
      continue
    d = _read_run(os.path.join(out_dir, name))
    key = (d['task'], d['preset'], d['learner'])
    for s, rets in d['returns'].items():
      scores.setdefault(key, {})[int(s)] = float(np.mean(rets[-LAST:]))
  return scores


def _mean_ci(x):
  from scipy import stats  # pylint: disable=g-import-not-at-top
  x = np.asarray(x, float)
  if len(x) < 2:
    return float(np.mean(x)), float('nan')
  return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))


def compare(ours, sb3):
  """Welch comparison: dict(p, diff, lo, hi, verdict)."""
  from results import stats  # pylint: disable=g-import-not-at-top
  a, b = np.asarray(ours, float), np.asarray(sb3, float)
  if len(a) < 2 or len(b) < 2:
    return dict(p=float('nan'), diff=float('nan'), lo=float('nan'), hi=float('nan'),
                verdict='too few seeds')
  c = stats.welch_contrast([a, b], [1.0, -1.0])
  verdict = 'non-inferior' if c['lo'] > -0.1 * b.mean() else 'not shown non-inferior'
  return dict(p=c['p'], diff=c['diff'], lo=c['lo'], hi=c['hi'], verdict=verdict)


def seeds_for_power(ours, sb3, power=0.8):
  """Seeds per learner for ``power`` to show non-inferiority at a true difference of 0.

  The lower end of the two-sided 95% interval clears -10% of SB3's mean with the
  probability of a two-sided Student t-test at alpha 0.05 detecting the margin,
  at the two learners' pooled SD (`results.power.runs_for_power`). 2 when both
  learners have no spread (a solved task).
  """
  from results import power as power_lib  # pylint: disable=g-import-not-at-top
  a, b = np.asarray(ours, float), np.asarray(sb3, float)
  if len(a) < 2 or len(b) < 2:
    return float('nan')
  sd = float(np.sqrt((a.var(ddof=1) + b.var(ddof=1)) / 2))
  margin = 0.1 * abs(b.mean())
  if sd == 0:
    return 2.0
  return power_lib.runs_for_power(margin / sd, power)[1]


def failed_seeds(ours, sb3):
  """(ours failed, SB3 failed, Fisher's exact p): seeds below half the cell's best score."""
  from scipy import stats as scipy_stats  # pylint: disable=g-import-not-at-top
  best = max(list(ours) + list(sb3))
  fo = sum(x < 0.5 * best for x in ours)
  fs = sum(x < 0.5 * best for x in sb3)
  p = scipy_stats.fisher_exact([[fo, len(ours) - fo], [fs, len(sb3) - fs]])[1]
  return fo, fs, float(p)


def report(out_dir):
  scores = load_scores(out_dir)
  files = sorted(f for f in os.listdir(out_dir) if f.endswith('.json'))
  info, cpus = {}, set()
  for name in files:
    with open(os.path.join(out_dir, name)) as f:
      d = json.load(f)
    cpus.add(d['cpu'])
    info = dict(versions=d['versions'], steps=d['steps'])
  print(f'CPU of the runs: {"; ".join(sorted(cpus)) or "?"}; of this report: {cpu_model()}')
  print('versions: ' + ', '.join(f'{k} {v}' for k, v in info.get('versions', versions()).items()))
  print(f'samples per run: {info.get("steps")} (rounded up to whole 256-step batches); '
        f'score: mean return of the last {LAST} training episodes; 95% t intervals')
  print('failed: seeds scoring below half the best score of their task and preset, with '
        "Fisher's exact p; seeds: per learner for 80% power to show non-inferiority at a "
        'true difference of 0, at the pooled SD')
  print(f'{"task":24s} {"preset":7s} {"ours (n)":>20s} {"SB3 (n)":>20s} {"Welch p":>8s} '
        f'{"ours-SB3 95% CI":>20s}  {"verdict (margin -10% of SB3)":28s} '
        f'{"failed (p)":>14s} {"seeds":>6s}')
  for task in sorted({k[0] for k in scores}):
    for preset in PRESETS:
      o = list(scores.get((task, preset, 'ours'), {}).values())
      s = list(scores.get((task, preset, 'sb3'), {}).values())
      if not o and not s:
        continue
      om, oh = _mean_ci(o) if o else (float('nan'),) * 2
      sm, sh = _mean_ci(s) if s else (float('nan'),) * 2
      c = compare(o, s)
      fo, fs, fp = failed_seeds(o, s)
      print(f'{task:24s} {preset:7s} {om:8.1f} +- {oh:5.1f} ({len(o):2d}) '
            f'{sm:8.1f} +- {sh:5.1f} ({len(s):2d}) {c["p"]:8.3f} '
            f'[{c["lo"]:7.1f}, {c["hi"]:7.1f}]  {c["verdict"]:28s} '
            f'{fo:>3d} / {fs:<3d}({fp:.2f}) '
            f'{seeds_for_power(o, s):6.0f}')


def main():
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--out_dir', default=DEFAULT_OUT_DIR,
                 help='one JSON per finished run (committed: docs/ppo.md quotes them)')
  p.add_argument('--steps', type=int, default=200_000)
  p.add_argument('--seeds', type=int, default=10, help='seeds first_seed .. seeds-1')
  p.add_argument('--first_seed', type=int, default=0,
                 help='to add seeds to a finished benchmark, or split one across machines')
  p.add_argument('--group', type=int, default=2, help='seeds per round (ours: one batch)')
  p.add_argument('--tasks', nargs='+', default=list(TASKS))
  p.add_argument('--presets', nargs='+', default=list(PRESETS), choices=PRESETS)
  p.add_argument('--learners', nargs='+', default=list(LEARNERS), choices=LEARNERS)
  p.add_argument('--report_only', action='store_true')
  a = p.parse_args()
  for t in a.tasks:
    if t.count('/') != 1:
      p.error(f'--tasks entries are domain/task, got {t!r}')
  if not 0 <= a.first_seed < a.seeds:
    p.error(f'need 0 <= --first_seed < --seeds, got {a.first_seed} and {a.seeds}')
  if not a.report_only:
    run_all(a)
  report(a.out_dir)


if __name__ == '__main__':
  main()
