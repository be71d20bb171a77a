"""Tests of the sweep runner (run_experiment.py + agents/sweep.py).

Most tests drive `run_experiment.py` in a subprocess, on the real hand task with tiny
sweeps (3000 samples per run, one evaluation episode). Sweeps are shared between tests
through module-level fixtures; the same seeds are trained through different paths
(batched groups, solo runs, resumed runs, a solo fallback after a fault, Ray) and their
CSVs are compared.
"""

import csv
import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:
  sys.path.insert(0, REPO)

from agents import sweep  # pylint: disable=g-import-not-at-top,wrong-import-position

SCRIPT = os.path.join(REPO, 'run_experiment.py')
STEPS = 3000
# 2 sensing levels x 2 runs x 3000 samples, one evaluation episode each.
COMMON = (f'--total_steps={STEPS}', '--eval_episodes=1', '--analyze=false',
          '--sensing=none,force', '--num_runs=2')
RUN_IDS = ('roll/none/0', 'roll/none/1', 'roll/force/0', 'roll/force/1')


def _env(faults=None):
  env = dict(os.environ)
  env.pop(sweep.FAULT_ENV_VAR, None)
  if faults:
    env[sweep.FAULT_ENV_VAR] = faults
  env['PYTHONPATH'] = REPO + os.pathsep + env.get('PYTHONPATH', '')
  env['PYTHONUNBUFFERED'] = '1'
  return env


def run_cli(args, cwd, faults=None, timeout=240):
  """Runs run_experiment.py with args; returns the CompletedProcess."""
  return subprocess.run([sys.executable, SCRIPT, *args], cwd=cwd, env=_env(faults),
                        capture_output=True, text=True, timeout=timeout)


def run_dir(results_dir, run_id):
  task, level, k = run_id.split('/')
  return os.path.join(results_dir, task, level, f'run_{k}')


def read_csv(path, drop=('wall_time_s',)):
  with open(path, newline='') as f:
    rows = list(csv.DictReader(f))
  return [{k: v for k, v in row.items() if k not in drop} for row in rows]


def file_hashes(results_dir, run_id):
  out = {}
  for name in sweep.RUN_FILES:
    with open(os.path.join(run_dir(results_dir, run_id), name), 'rb') as f:
      out[name] = hashlib.sha256(f.read()).hexdigest()
  return out


def assert_same_results(dir_a, dir_b, run_ids):
  for run_id in run_ids:
    for name in ('episodes.csv', 'eval.csv'):
      a = read_csv(os.path.join(run_dir(dir_a, run_id), name))
      b = read_csv(os.path.join(run_dir(dir_b, run_id), name))
      assert a == b, f'{run_id}/{name} differs between {dir_a} and {dir_b}'


def no_temp_files(results_dir):
  for _, _, names in os.walk(results_dir):
    for name in names:
      assert sweep._TMP_MARK not in name, name  # pylint: disable=protected-access


@pytest.fixture(scope='module')
def smoke(tmp_path_factory):
  """The smoke sweep: 2 levels x 2 runs, 2 workers, default group size (batched)."""
  base = tmp_path_factory.mktemp('smoke')
  out = str(base / 'out')
  proc = run_cli([*COMMON, '--workers=2', f'--results_dir={out}'], cwd=str(base))
  assert proc.returncode == 0, proc.stdout + proc.stderr
  return out, proc


# ---------------------------------------------------------------------------------------
# In-process unit tests (fast).


def test_seed_rule_matches_documentation():
  text = '7/roll/force/3'
  expected = int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], 'big') % 2**31
  assert sweep.derive_seed(7, 'roll', 'force', 3) == expected
  env = int.from_bytes(hashlib.sha256((text + '/env').encode()).digest()[:4],
                       'big') % 2**31
  assert sweep.derive_seed(7, 'roll', 'force', 3, 'env') == env


def test_seeds_are_distinct_and_in_range():
  config = sweep.make_config(tasks='all', num_runs=20, results_dir='unused')
  specs = sweep.plan_runs(config)
  assert len(specs) == 2 * 3 * 20
  seeds = [s.seed for s in specs] + [s.env_seed for s in specs] + [s.eval_seed for s in specs]
  assert len(set(seeds)) == len(seeds)
  assert all(0 <= s < 2**31 for s in seeds)
  again = sweep.plan_runs(sweep.make_config(tasks='all', num_runs=20, results_dir='x'))
  assert [s.seed for s in again] == [s.seed for s in specs]


def test_default_total_steps_and_results_dir():
  config = sweep.make_config(tasks='all')
  assert config.total_steps == {'roll': 100_000, 'roll_spring': 1_000_000}
  assert config.sensing == ('none', 'touch', 'force')
  assert config.results_dir == os.path.join('results', 'hand-roll+roll_spring-seed0')
  suite_cfg = sweep.make_config(domain='cartpole', tasks='balance', sensing=None)
  assert suite_cfg.sensing == ('none',)
  assert suite_cfg.total_steps == {'balance': 100_000}


def test_group_runs_keeps_conditions_apart_longest_first():
  config = sweep.make_config(tasks='all', sensing='none,force', num_runs=3,
                             results_dir='unused')
  groups = sweep.group_runs(sweep.plan_runs(config), group_size=2)
  for group in groups:
    assert len({(s.task, s.sensing) for s in group}) == 1
    assert 1 <= len(group) <= 2
  assert groups[0][0].task == 'roll_spring'
  assert sorted(s.run_id for g in groups for s in g) == sorted(
      s.run_id for s in sweep.plan_runs(config))


def test_parse_faults():
  assert sweep.parse_faults('roll/none/1:raise, roll/force/0:exit') == {
      'roll/none/1': 'raise', 'roll/force/0': 'exit'}
  assert sweep.parse_faults(None) == {}
  for bad in ('roll/none/1', 'roll/none/1:boom', 'roll:raise'):
    with pytest.raises(sweep.SweepError, match='raise|exit'):
      sweep.parse_faults(bad)


def test_manifest_widens_and_refuses_other_experiments(tmp_path):
  out = str(tmp_path / 'm')
  first = sweep.make_config(sensing='none', num_runs=2, total_steps=3000, results_dir=out)
  sweep.prepare_manifest(first)
  wider = sweep.make_config(sensing='none,touch', num_runs=3, total_steps=3000,
                            results_dir=out)
  manifest = sweep.prepare_manifest(wider)
  assert manifest['config']['sensing'] == ['none', 'touch']
  assert manifest['config']['num_runs'] == 3
  narrower = sweep.make_config(sensing='force', num_runs=1, total_steps=3000,
                               results_dir=out)
  manifest = sweep.prepare_manifest(narrower)
  assert manifest['config']['sensing'] == ['none', 'touch', 'force']
  assert manifest['config']['num_runs'] == 3
  with open(os.path.join(out, sweep.MANIFEST), 'rb') as f:
    before = f.read()
  clash = sweep.make_config(sensing='none', num_runs=2, total_steps=3000, seed=1,
                            eval_episodes=3, results_dir=out)
  with pytest.raises(sweep.SweepError, match='seed') as info:
    sweep.prepare_manifest(clash)
  assert 'eval_episodes' in str(info.value)
  with open(os.path.join(out, sweep.MANIFEST), 'rb') as f:
    assert f.read() == before


def test_refuses_nonempty_dir_without_manifest(tmp_path):
  (tmp_path / 'stray.txt').write_text('x')
  config = sweep.make_config(sensing='none', num_runs=1, results_dir=str(tmp_path))
  with pytest.raises(sweep.SweepError, match='no manifest'):
    sweep.prepare_manifest(config)


def test_atomic_write_and_completeness(tmp_path):
  path = str(tmp_path / 'a' / 'f.txt')
  sweep.atomic_write(path, b'hello')
  with open(path, 'rb') as f:
    assert f.read() == b'hello'
  assert os.listdir(tmp_path / 'a') == ['f.txt']
  assert not sweep.is_complete(str(tmp_path / 'a'))


# ---------------------------------------------------------------------------------------
# Subprocess sweeps.


def test_smoke_layout_columns_and_manifest(smoke):
  out, proc = smoke
  assert f'results_dir: {out}' in proc.stdout
  with open(os.path.join(out, sweep.MANIFEST)) as f:
    manifest = json.load(f)
  for field in ('flags', 'versions', 'git_commit', 'host', 'python', 'config'):
    assert field in manifest, field
  for package in ('hand_suite', 'torch', 'mujoco', 'dm_control', 'numpy'):
    assert package in manifest['versions'], package
  assert manifest['flags']['num_runs'] == 2
  assert manifest['flags']['sensing'] == ['none', 'force']
  assert manifest['config']['total_steps'] == {'roll': STEPS}
  assert manifest['config']['seed_rule'] == sweep.SEED_RULE
  assert sorted(os.listdir(out)) == ['manifest.json', 'roll']
  assert sorted(os.listdir(os.path.join(out, 'roll'))) == ['force', 'none']
  finals = []
  for run_id in RUN_IDS:
    directory = run_dir(out, run_id)
    assert sorted(os.listdir(directory)) == sorted(sweep.RUN_FILES), run_id
    assert f'done {run_id}:' in proc.stdout
    with open(os.path.join(directory, 'episodes.csv'), newline='') as f:
      reader = csv.DictReader(f)
      assert tuple(reader.fieldnames) == sweep.EPISODE_COLUMNS
      rows = list(reader)
    assert [int(r['episode']) for r in rows] == [1, 2, 3]
    assert [int(r['steps']) for r in rows] == [1000, 2000, 3000]
    for r in rows:
      assert math.isclose(float(r['rotation_rad']), float(r['return']) * 0.01,
                          rel_tol=1e-12, abs_tol=1e-15)
      assert float(r['wall_time_s']) >= 0
    finals.append(float(rows[-1]['return']))
    with open(os.path.join(directory, 'eval.csv'), newline='') as f:
      reader = csv.DictReader(f)
      assert tuple(reader.fieldnames) == sweep.EVAL_COLUMNS
      assert len(list(reader)) == 1
    with open(os.path.join(directory, 'config.json')) as f:
      config = json.load(f)
    task, level, k = run_id.split('/')
    assert config['seed'] == sweep.derive_seed(0, task, level, int(k))
    assert config['env_seed'] == sweep.derive_seed(0, task, level, int(k), 'env')
    assert config['total_steps'] == STEPS and config['sensing'] == level
    assert config['seed_rule'] == sweep.SEED_RULE
  # Independent runs: no two runs trained to the same returns.
  assert len(set(finals)) == len(finals)
  no_temp_files(out)


def test_smoke_policy_loads_and_acts(smoke):
  out, _ = smoke
  from agents import ppo  # pylint: disable=g-import-not-at-top
  import hand_suite  # pylint: disable=g-import-not-at-top
  env = hand_suite.load('hand', 'roll', task_kwargs={'sensing': 'force', 'random': 0})
  agent = ppo.load(os.path.join(run_dir(out, 'roll/force/0'), 'policy.pt'), env=env)
  action = agent.act(env.reset().observation, deterministic=True)
  assert action.shape == (9,)
  assert (action >= 0).all() and (action <= 1).all()


def test_config_clash_is_refused(smoke):
  out, _ = smoke
  with open(os.path.join(out, sweep.MANIFEST), 'rb') as f:
    before = f.read()
  args = [a for a in COMMON if not a.startswith('--total_steps=')]
  proc = run_cli([*args, '--seed=1', '--total_steps=2000', f'--results_dir={out}'],
                 cwd=os.path.dirname(out))
  assert proc.returncode != 0
  assert 'different configuration' in proc.stderr, proc.stderr
  assert 'seed: existing 0, requested 1' in proc.stderr
  assert 'total_steps[roll]: existing 3000, requested 2000' in proc.stderr
  with open(os.path.join(out, sweep.MANIFEST), 'rb') as f:
    assert f.read() == before
  assert sorted(os.listdir(os.path.join(out, 'roll'))) == ['force', 'none']


def test_resume_after_interrupt(smoke, tmp_path):
  smoke_out, _ = smoke
  out = str(tmp_path / 'resume')
  run_ids = RUN_IDS[:2]  # roll/none/0 and roll/none/1, trained one after the other
  args = [a for a in COMMON if not a.startswith('--sensing=')]
  args += ['--sensing=none', '--workers=1', '--group_size=1', f'--results_dir={out}']
  proc = subprocess.Popen([sys.executable, SCRIPT, *args], cwd=str(tmp_path), env=_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  deadline = time.time() + 180
  try:
    while not any(sweep.is_complete(run_dir(out, r)) for r in run_ids):
      assert proc.poll() is None, proc.communicate()
      assert time.time() < deadline, 'no run finished in time'
      time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()
  assert proc.returncode != 0
  assert 'interrupted' in stderr
  done = [r for r in run_ids if sweep.is_complete(run_dir(out, r))]
  assert 1 <= len(done) < len(run_ids)
  hashes = {r: file_hashes(out, r) for r in done}
  mtimes = {r: os.stat(os.path.join(run_dir(out, r), 'config.json')).st_mtime_ns
            for r in done}
  again = run_cli(args, cwd=str(tmp_path))
  assert again.returncode == 0, again.stdout + again.stderr
  for r in run_ids:
    if r in done:
      assert f'skip {r}: finished earlier' in again.stdout
      assert f'done {r}:' not in again.stdout
      assert file_hashes(out, r) == hashes[r]
      assert os.stat(os.path.join(run_dir(out, r), 'config.json')).st_mtime_ns == mtimes[r]
    else:
      assert f'done {r}:' in again.stdout
  no_temp_files(out)
  # Solo runs (group size 1), resumed, equal the batched runs of the smoke sweep.
  assert_same_results(out, smoke_out, run_ids)


def test_faults_fail_only_their_runs_and_rerun_retries_them(smoke, tmp_path):
  smoke_out, _ = smoke
  out = str(tmp_path / 'faults')
  args = [f'--total_steps={STEPS}', '--eval_episodes=1', '--analyze=false',
          '--sensing=none', '--num_runs=3', '--group_size=2', '--workers=2',
          f'--results_dir={out}']
  # Groups: [0, 1] batched (1 raises inside training) and [2] (its worker exits).
  proc = run_cli(args, cwd=str(tmp_path), faults='roll/none/1:raise,roll/none/2:exit')
  assert proc.returncode != 0
  assert 'FAILED roll/none/1' in proc.stdout and 'test fault injected' in proc.stdout
  assert 'FAILED roll/none/2' in proc.stdout and 'worker process died' in proc.stdout
  assert 'roll/none/1' in proc.stderr and 'roll/none/2' in proc.stderr
  assert sweep.is_complete(run_dir(out, 'roll/none/0'))
  assert not sweep.is_complete(run_dir(out, 'roll/none/1'))
  assert not sweep.is_complete(run_dir(out, 'roll/none/2'))
  kept = file_hashes(out, 'roll/none/0')
  again = run_cli(args, cwd=str(tmp_path))
  assert again.returncode == 0, again.stdout + again.stderr
  assert 'skip roll/none/0: finished earlier' in again.stdout
  assert 'done roll/none/0:' not in again.stdout
  assert 'done roll/none/1:' in again.stdout and 'done roll/none/2:' in again.stdout
  assert file_hashes(out, 'roll/none/0') == kept
  # The solo fallback after the batched group failed gives the smoke sweep's results.
  assert_same_results(out, smoke_out, ['roll/none/0', 'roll/none/1'])


def test_ray_launcher_matches_local(smoke, tmp_path):
  if os.environ.get('CI'):
    import ray  # pylint: disable=g-import-not-at-top,unused-import  # CI installs the extra: never skip there
  else:
    pytest.importorskip('ray')
  smoke_out, _ = smoke
  out = str(tmp_path / 'ray')
  proc = run_cli([*COMMON, '--workers=2', '--launcher=ray', f'--results_dir={out}'],
                 cwd=str(tmp_path))
  assert proc.returncode == 0, proc.stdout + proc.stderr
  for run_id in RUN_IDS:
    assert sweep.is_complete(run_dir(out, run_id))
  assert_same_results(out, smoke_out, RUN_IDS)
  with open(os.path.join(out, sweep.MANIFEST)) as f:
    assert json.load(f)['versions']['ray'] != 'unknown'


def test_suite_domain(tmp_path):
  out = str(tmp_path / 'cartpole')
  proc = run_cli(['--domain=cartpole', '--task=balance', '--num_runs=1',
                  '--total_steps=2000', '--eval_episodes=1', '--analyze=false',
                  '--workers=1', f'--results_dir={out}'], cwd=str(tmp_path))
  assert proc.returncode == 0, proc.stdout + proc.stderr
  rows = read_csv(os.path.join(out, 'cartpole_balance', 'none', 'run_0', 'episodes.csv'),
                  drop=())
  assert [int(r['steps']) for r in rows] == [1000, 2000]
  assert all(math.isnan(float(r['rotation_rad'])) for r in rows)
  assert all(float(r['return']) > 0 for r in rows)


@pytest.mark.parametrize('args, expected', [
    (['--task=bogus'], ['roll', 'roll_spring']),
    (['--sensing=none,tactile'], ['none', 'touch', 'force']),
    (['--launcher=slurm'], ['local', 'ray']),
    (['--num_runs=-1'], ['num_runs']),
    (['--total_steps=12.5'], ['total_steps']),
    (['--workers=0'], ['workers']),
    (['--domain=nosuch'], ['hand', 'cartpole']),
    (['--domain=cartpole', '--task=balance', '--sensing=force'], ['none']),
    (['--preset=nope'], ['paper']),
    (['--ray_address=auto'], ['--launcher=ray']),
])
def test_bad_flags_are_refused_before_work(tmp_path, args, expected):
  out = str(tmp_path / 'never')
  proc = run_cli([*args, f'--results_dir={out}'], cwd=str(tmp_path), timeout=120)
  assert proc.returncode != 0
  for word in expected:
    assert word in proc.stderr, (word, proc.stderr)
  assert not os.path.exists(out)
