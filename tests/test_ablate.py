"""Test-time ablation (`results.ablate`, `results.ablation_eval`) and retraining a sweep,
on real tiny sweeps.

One sweep (force and touch_null, two runs each in groups of two, 1000 samples of 50-step
episodes, the paper's PPO with `--normalize_observations`) is trained by
run_experiment.py in real worker processes. The ablation runs as a real process on
it; its tables are checked against scipy on the ablation files; the conditions it
shows are checked on a real environment. Retraining one group from the same command
into another directory gives the same files bit for bit (the same machine).
"""

import csv
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats

import hand_suite
from experiment import layout
from results import ablate
from results import ablation_eval

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(REPO, 'run_experiment.py')
CONDITION = 'roll__time_limit=0.5'
COMMAND = ('--task=roll', '--task_kwargs=time_limit=0.5', '--total_steps=1000',
           '--eval_episodes=3', '--analyze=false', '--group_size=2', '--num_runs=2',
           '--normalize_observations')
EPISODES = 4


def _env():
  env = dict(os.environ)
  env['PYTHONPATH'] = REPO + os.pathsep + env.get('PYTHONPATH', '')
  return env


def _run(args, cwd, module=None, timeout=600):
  head = ['-m', module] if module else [SCRIPT]
  return subprocess.run([sys.executable, *head, *args], cwd=cwd, env=_env(),
                        capture_output=True, text=True, timeout=timeout)


def _rows(path):
  with open(path, newline='', encoding='utf-8') as f:
    return list(csv.DictReader(f))


@pytest.fixture(scope='module')
def sweep(tmp_path_factory):
  """(root, sweep dir) after the sweep and one ablation of it."""
  root = tmp_path_factory.mktemp('ablate')
  out = root / 'sweep'
  proc = _run([*COMMAND, '--sensing=force,touch_null', '--workers=2',
               f'--results_dir={out}'], root)
  assert proc.returncode == 0, proc.stderr[-2000:]
  proc = _run([f'--results_dir={out}', f'--episodes={EPISODES}'], REPO, 'results.ablate')
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert 'ablated 4 run(s)' in proc.stdout
  return root, out


@pytest.mark.slow  # a real sweep and ablation (the module fixture)
def test_ablation_files_hold_every_condition_and_real_is_the_sweeps_evaluation(sweep):
  _, out = sweep
  for level in ('force', 'touch_null'):
    for k in (0, 1):
      run = layout.run_dir(str(out), CONDITION, level, k)
      rows = _rows(os.path.join(run, ablate.ABLATION))
      assert [(r['condition'], int(r['episode'])) for r in rows] == [
          (c, e) for c in ablate.CONDITIONS for e in range(1, EPISODES + 1)]
      returns = {c: [r['return'] for r in rows if r['condition'] == c]
                 for c in ablate.CONDITIONS}
      if level == 'force':
        # The sweep's own evaluation, episode for episode, bit for bit.
        assert returns['real'][:3] == [r['return'] for r in _rows(
            os.path.join(run, layout.EVAL))]
        # A policy that reads its force input acts otherwise without it.
        assert returns['zeros'] != returns['real']
      for c in ablate.CONDITIONS:
        assert len(set(returns[c])) > 1, (run, c)   # episodes start apart


@pytest.mark.slow  # the real sweep
def test_ablation_table_is_the_paired_t_of_the_files(sweep):
  _, out = sweep
  table = _rows(os.path.join(out, f'{CONDITION}_ablation.csv'))
  for level in ('force', 'touch_null'):
    means = {}
    for k in (0, 1):
      rows = _rows(os.path.join(layout.run_dir(str(out), CONDITION, level, k),
                                ablate.ABLATION))
      for c in ablate.CONDITIONS:
        means.setdefault(c, []).append(np.mean(
            [float(r['return']) for r in rows if r['condition'] == c]))
    for other, _ in ablate.CONTRASTS:
      row = next(r for r in table if r['level'] == level
                 and r['contrast'] == f'real - {other}')
      real, alt = np.array(means['real']), np.array(means[other])
      test = stats.ttest_rel(real, alt)
      ci = test.confidence_interval(0.95)
      assert float(row['diff']) == pytest.approx(np.mean(real - alt), rel=1e-12)
      assert float(row['ci_low']) == pytest.approx(ci.low, rel=1e-9)
      assert float(row['ci_high']) == pytest.approx(ci.high, rel=1e-9)
      assert float(row['p']) == pytest.approx(test.pvalue, rel=1e-9)
      assert float(row['diff_rad_per_s']) == pytest.approx(
          float(row['diff']) * 0.01 / 0.5, rel=1e-12)
    assert {r['reproduces_eval'] for r in table if r['level'] == level} == (
        {'2/2'} if level == 'force' else {''})
  # What a level showed its runs: real for a real level, zeros for *_zeros.
  assert [ablate.own_condition(lv) for lv in ('force', 'touch_null', 'force_shift',
                                              'touch_zeros')] == ['real', None, None, 'zeros']
  md = open(os.path.join(out, f'{CONDITION}_ablation.md'), encoding='utf-8').read()
  assert 'relies on the channel' in md and 'uses its information' in md
  assert '| force | 2 | 4 |' in md


@pytest.mark.slow  # the real sweep and analysis
def test_the_sweeps_report_embeds_the_ablation_tables(sweep, tmp_path):
  _, out = sweep
  copy = tmp_path / 'copy'
  shutil.copytree(out, copy, ignore=shutil.ignore_patterns('*.pt'))
  proc = _run([f'--results_dir={copy}'], REPO, 'results.analyze')
  assert proc.returncode == 0, proc.stderr[-2000:]
  report = open(copy / 'REPORT.md', encoding='utf-8').read()
  own = open(copy / f'{CONDITION}_ablation.md', encoding='utf-8').read()
  body = own.split('\n', 1)[1]   # the same tables under the report's own heading
  assert f'### Test-time ablation of `{CONDITION}`\n' + body in report
  # Without the ablation files the report has no such section.
  for level in ('force', 'touch_null'):
    for k in (0, 1):
      os.remove(os.path.join(layout.run_dir(str(copy), CONDITION, level, k),
                             ablate.ABLATION))
  proc = _run([f'--results_dir={copy}'], REPO, 'results.analyze')
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert 'Test-time ablation' not in open(copy / 'REPORT.md', encoding='utf-8').read()


@pytest.mark.slow  # the real sweep, a real process
def test_ablation_rerun_keeps_complete_files(sweep):
  _, out = sweep
  path = os.path.join(layout.run_dir(str(out), CONDITION, 'force', 0), ablate.ABLATION)
  before = open(path, 'rb').read(), os.stat(path).st_mtime_ns
  proc = _run([f'--results_dir={out}', f'--episodes={EPISODES}'], REPO, 'results.ablate')
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert 'ablated 0 run(s), kept 4 complete' in proc.stdout
  assert (open(path, 'rb').read(), os.stat(path).st_mtime_ns) == before


@pytest.mark.slow  # a real sweep
def test_retraining_a_group_from_its_command_is_bit_for_bit(sweep):
  """What a committed reference sweep (no policies) relies on to be ablated."""
  root, out = sweep
  again = root / 'again'
  proc = _run([*COMMAND, '--sensing=force', '--workers=1', f'--results_dir={again}'],
              root)
  assert proc.returncode == 0, proc.stderr[-2000:]
  for k in (0, 1):
    a = layout.run_dir(str(out), CONDITION, 'force', k)
    b = layout.run_dir(str(again), CONDITION, 'force', k)
    for name in (layout.EVAL, layout.POLICY):
      assert open(os.path.join(a, name), 'rb').read() == open(
          os.path.join(b, name), 'rb').read(), name
    drop = lambda rows: [{c: v for c, v in r.items() if c != 'wall_time_s'}
                         for r in rows]
    assert drop(_rows(os.path.join(a, layout.EPISODES))) == drop(
        _rows(os.path.join(b, layout.EPISODES)))
    ca, cb = layout.read_config(a), layout.read_config(b)
    for key in ('seeds', 'group', 'ppo_config', 'task_kwargs', 'sensing'):
      assert ca[key] == cb[key], key
    assert ca['ppo_config']['normalize_observations'] is True


@pytest.mark.slow  # the real sweep
def test_normalize_observations_is_part_of_the_experiment(sweep):
  root, out = sweep
  m = layout.read_manifest(str(out))
  assert m['config']['ppo_config']['normalize_observations'] is True
  assert m['flags']['normalize_observations'] is True
  from agents import ppo  # pylint: disable=g-import-not-at-top
  agent = ppo.load(os.path.join(layout.run_dir(str(out), CONDITION, 'force', 0),
                                layout.POLICY))
  assert agent.config.normalize_observations
  # The same directory refuses the preset's own config, in one line, before work.
  proc = _run([*COMMAND[:-1], '--sensing=force', f'--results_dir={out}'], root)
  assert proc.returncode == 2
  assert 'ppo_config.normalize_observations' in proc.stderr
  assert len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow  # the real sweep, a real process
def test_ablate_without_policies_says_how_to_retrain(sweep, tmp_path):
  _, out = sweep
  committed = tmp_path / 'committed'
  shutil.copytree(out, committed, ignore=shutil.ignore_patterns('*.pt', '*ablation*'))
  proc = _run([f'--results_dir={committed}'], REPO, 'results.ablate')
  assert proc.returncode != 0
  message = proc.stderr.strip()
  assert len(message.splitlines()) == 1, message
  assert 'policy.pt' in message and 'manifest.json' in message
  assert 'another --results_dir' in message


@pytest.mark.slow  # a real process
@pytest.mark.parametrize('args,words', [
    (['--episodes=0'], ['--episodes', '>= 1']),
    (['--results_dir=/nonexistent/sweep'], ['/nonexistent/sweep']),
])
def test_ablate_bad_input_is_one_line(args, words, tmp_path):
  if not any(a.startswith('--results_dir') for a in args):
    args = [*args, f'--results_dir={tmp_path}']
  proc = _run(args, REPO, 'results.ablate')
  assert proc.returncode != 0
  message = proc.stderr.strip()
  assert len(message.splitlines()) == 1, message
  assert message.startswith('ablate: error:')
  for word in words:
    assert word in message


def test_shown_conditions_replace_only_the_tactile_entries():
  """On a real env, open loop: real is recorded; the others show what they say."""
  def env():
    return hand_suite.load('hand', 'roll', task_kwargs={
        'sensing': 'force', 'random': 3, 'time_limit': 0.3})
  actions = np.random.RandomState(0).uniform(0, 0.5, size=(60, 9))
  keys = ablation_eval.tactile_keys(env().observation_spec(), 'force')
  assert keys == [f'hand/finger_{i}/force' for i in range(3)]

  def episodes(shown):   # two episodes of 30 steps
    out = []
    for chunk in (actions[:30], actions[30:]):
      out.append([shown.reset()] + [shown.step(a) for a in chunk])
      assert out[-1][-1].last()
    shown.finish()
    return out

  real = ablation_eval.Shown(env(), 'real', keys)
  real_steps = episodes(real)
  assert len(real.recorded) == 2 and real.recorded[0].shape == (31, 3, 3)
  frames = lambda steps: np.stack([np.stack([ts.observation[k] for k in keys])
                                   for ts in steps])
  for e in range(2):
    np.testing.assert_array_equal(frames(real_steps[e]), real.recorded[e])
  sources = ablation_eval.previous_episodes(real.recorded)
  assert [id(x) for x in sources] == [id(real.recorded[1]), id(real.recorded[0])]
  assert ablation_eval.previous_episodes([1, 2, 3]) == [3, 1, 2]
  for condition in ('null', 'shift', 'mean', 'zeros'):
    shown_steps = episodes(ablation_eval.Shown(env(), condition, keys, sources, seed=1))
    for e, (x_steps, y_steps) in enumerate(zip(shown_steps, real_steps)):
      got, source = frames(x_steps), sources[e]
      for x, y in zip(x_steps, y_steps):   # open loop: the same trajectory
        assert x.reward == y.reward
        for key in y.observation:
          if key not in keys:
            np.testing.assert_array_equal(x.observation[key], y.observation[key])
      if condition == 'zeros':
        np.testing.assert_array_equal(got, 0.0)
      elif condition == 'mean':
        np.testing.assert_array_equal(got, np.broadcast_to(source.mean(axis=0),
                                                           got.shape))
      elif condition == 'shift':
        n = len(source)
        offsets = [o for o in range(n)
                   if np.array_equal(got, source[(o + np.arange(n)) % n])]
        assert len(offsets) == 1
      else:
        shown_frames = {f.tobytes() for f in source}
        assert all(f.tobytes() in shown_frames for f in got)
        assert not np.array_equal(got, source)
