r"""Throughput of the roll task, our PPO and the sweep, against physics and SB3.

    python benchmarks/throughput.py [--quick] [--before=REV] [--profile]
        [--out=/tmp/throughput.json]

One run measures, on `roll` with sensing `force`, one torch thread:

  env rows, in two states (`random`: activations uniform in [0, 0.4], the state
  early training lives in; `closed`: the hand closed on the ball, where contacts
  make physics about twice as dear), as µs per control step over the same
  50-step chunks from the same start state, interleaved so that machine noise
  hits all alike: raw `mujoco.mj_step(model, data, 5)` on a copy of the data,
  Composer's own loop (`fast_step=False`), `env.step`; with `--before=REV`
  also `env.step` of the `HandEnvironment` of git revision REV (its module
  imported from `git show`, on the same task code), interleaved in the same
  chunks, so before and after come from one run;
  learner rows: `ppo.train` (one seed) and `ppo.train_batched` (N seeds), the
  training loop alone;
  the physics share: one group of runs of the default length end to end in this
  process (the worker's own code) with MuJoCo's step calls timed, so the ratio to
  the physics ceiling is taken on the states the runs visit;
  end-to-end rows: `run_experiment.py` in a fresh process (start-up, compile,
  training, evaluation, writing files) on 1 worker and on 2 workers, and
  stable-baselines3 PPO on the same runs in a fresh process (build, train,
  the same evaluation episodes, save); CPU steal (and the CPU time other
  processes took) is read from /proc/stat during each multi-process row;
  raw physics in 2 processes at once against 1 alone, the machine's own
  ceiling for the 2-worker scaling (`--physics_scaling_only` runs only this);
  the paper's full study (3.3e8 samples) projected from the end-to-end rate,
  beside the physics-only bound on this machine's cores.

Clocks: every figure is given in CPU time and in wall time. CPU time is this
thread's (`time.thread_time`, env rows), this process's (`time.process_time`,
learner rows) or the child processes' (user + system from `getrusage`,
end-to-end rows); it leaves out what other processes and the hypervisor take
from ours on a shared machine, so on a loaded machine it is the figure to
compare. The ratio and target columns use CPU time; the note gives the wall-time
figures beside them. The physics ceiling is raw physics in CPU time.

Ratios are taken within the run (the machine may be shared; absolute times
drift). Each figure says what it measures. `--quick` is a smoke test (< 2 min)
whose figures are too short to quote.
"""

import argparse
import cProfile
import importlib.util
import json
import os
import platform
import pstats
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

STUDY_SAMPLES = 3 * 100 * 100_000 + 3 * 100 * 1_000_000   # Task 1 + Task 2 of the paper
GRASP = np.array([0.3, 0, 0, 0.3, 0, 0, 0.3, 0, 0], dtype=np.float64)
CHUNK = 50           # control steps per timed chunk
STATES = ('random', 'closed')
TARGETS = {'env_overhead_us': 25.0, 'sweep_ratio': 0.5, 'sb3_factor': 5.0,
           'scaling': 1.8}


def cpu_description():
  """Model and x86-64 level of this CPU, from /proc/cpuinfo."""
  model, flags = platform.processor() or platform.machine(), set()
  try:
    with open('/proc/cpuinfo', encoding='utf-8') as f:
      for line in f:
        key, _, value = line.partition(':')
        if key.strip() == 'model name' and not flags:
          model = value.strip()
        elif key.strip() == 'flags':
          flags = set(value.split())
          break
  except OSError:
    pass
  isa = ('avx512f' if 'avx512f' in flags else 'avx2' if 'avx2' in flags
         else 'no avx2')
  return {'model': model, 'isa': isa, 'cores': os.cpu_count()}


# ---------------------------------------------------------------------------
# env.step against raw physics and Composer's loop.


# Sensor-model conditions whose env.step cost is reported (random state).
VARIANTS = (('force_null', {'sensing': 'force_null'}),
            ('force, sensor_noise 0.05 N', {'sensor_noise': 0.05}),
            ('force, sensor_dropout 0.1', {'sensor_dropout': 0.1}),
            ('force, sensor_delay 1 step', {'sensor_delay': 1}))


def _load(fast_step, seed=0, **task_kwargs):
  import hand_suite  # pylint: disable=g-import-not-at-top
  task_kwargs = {'sensing': 'force', 'random': seed, **task_kwargs}
  return hand_suite.load('hand', 'roll', task_kwargs=task_kwargs,
                         environment_kwargs={'fast_step': fast_step})


def variant_rows(repeats, chunks):
  """env.step µs over raw physics for each of `VARIANTS` (random state)."""
  import mujoco  # pylint: disable=g-import-not-at-top
  clock, out = time.thread_time, {}
  rng = np.random.RandomState(2)
  for name, kwargs in VARIANTS:
    try:
      env = _load(True, **kwargs)
    except ValueError as e:   # an option this version does not have
      print(f'{name}: not measured ({e})')
      continue
    model = env.physics.model.ptr
    scratch = mujoco.MjData(model)
    diffs = []
    for _ in range(repeats):
      env.reset()
      env.step(np.zeros(9))
      data = env.physics.data.ptr
      for _ in range(chunks):
        actions = rng.uniform(0, 0.4, size=(CHUNK, 9))
        mujoco.mj_copyData(scratch, model, data)
        t = clock()
        for a in actions:
          scratch.ctrl[:] = a
          mujoco.mj_step(model, scratch, 5)
        raw = clock() - t
        t = clock()
        for a in actions:
          env.step(a)
        diffs.append((clock() - t - raw) / CHUNK * 1e6)
    out[name] = {'overhead_us': float(np.median(diffs)),
                 'fast_step_active': env.fast_step_active,
                 'observations': env.fast_step_observations,
                 'fallback': env.fast_step_fallback_reason}
  return out


def before_environment(rev):
  """The `HandEnvironment` class of git revision `rev`, imported from its source.

  hand_suite/environment.py imports nothing else of ours, so the old class can
  run the current task code beside the new class, for an interleaved A/B.
  """
  sha = subprocess.run(['git', '-C', ROOT, 'rev-parse', '--short', rev], check=True,
                       capture_output=True, text=True).stdout.strip()
  source = subprocess.run(['git', '-C', ROOT, 'show', f'{sha}:hand_suite/environment.py'],
                          check=True, capture_output=True, text=True).stdout
  path = os.path.join(tempfile.mkdtemp(prefix='hand_suite_before_'), 'environment.py')
  with open(path, 'w', encoding='utf-8') as f:
    f.write(source)
  spec = importlib.util.spec_from_file_location(f'hand_suite_environment_{sha}', path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.HandEnvironment, sha


def _env(cls, **kwargs):
  from hand_suite import tasks  # pylint: disable=g-import-not-at-top
  return cls(tasks.Roll(sensing='force'), random_state=0,
             recompile_mjcf_every_episode=False, strip_singleton_obs_buffer_dim=True,
             **kwargs)


def _adopt_copied_state(env):
  """Lets a fast env take a state copied into its MjData as its last step's end.

  With `legacy_step` the fast path runs Composer's loop for a step whose start
  state was written from outside (the copy), which would charge the copied-into
  envs, not the one copied from, one slow step per chunk. The copy is a whole
  MjData (derived quantities included), so the one-call step is valid from it.
  """
  plan = getattr(env, '_plan', None)
  if plan is not None and getattr(plan, 'legacy', False):
    import mujoco  # pylint: disable=g-import-not-at-top
    mujoco.mj_getState(plan.model, plan.data, plan.end, mujoco.mjtState.mjSTATE_INTEGRATION)


def env_rows(repeats, chunks, before=None):
  """µs per control step of raw physics and each environment, per state.

  Every 50-step chunk starts all of them from the state the new `env.step`
  reached (copied into their MjData) and feeds them the same actions. Times
  are this thread's CPU time (`time.thread_time`; `*_us`): all are
  single-threaded, and CPU time leaves out the time other processes or the
  hypervisor take from this one on a shared machine; wall time beside it
  (`*_wall_us`).

  Args:
    repeats: episodes per state.
    chunks: chunks per episode.
    before: None, or an older `HandEnvironment` class to time as well.
  """
  import mujoco  # pylint: disable=g-import-not-at-top
  from hand_suite import environment  # pylint: disable=g-import-not-at-top
  clock, wall = time.thread_time, time.perf_counter
  fast = _env(environment.HandEnvironment)
  others = {'composer': _env(environment.HandEnvironment, fast_step=False)}
  if before is not None:
    others['before'] = _env(before)
  model = fast.physics.model.ptr
  scratch = mujoco.MjData(model)
  rng = np.random.RandomState(0)
  out = {}
  for state in STATES:
    times = {name: [] for name in ('raw', 'env', *others)}
    walls = {name: [] for name in times}
    reset_t, contacts = [], []
    for _ in range(repeats):
      t = clock()
      fast.reset()
      reset_t.append(clock() - t)
      for env in others.values():
        env.reset()
      for _ in range(200 if state == 'closed' else 1):
        fast.step(GRASP if state == 'closed' else np.zeros(9))
      data = fast.physics.data.ptr
      for _ in range(chunks):
        actions = (np.tile(GRASP, (CHUNK, 1)) if state == 'closed'
                   else rng.uniform(0, 0.4, size=(CHUNK, 9)))
        mujoco.mj_copyData(scratch, model, data)
        t, w = clock(), wall()
        for a in actions:
          scratch.ctrl[:] = a
          mujoco.mj_step(model, scratch, 5)
        times['raw'].append(clock() - t)
        walls['raw'].append(wall() - w)
        for name, env in others.items():
          mujoco.mj_copyData(env.physics.data.ptr, model, data)
          _adopt_copied_state(env)
          t, w = clock(), wall()
          for a in actions:
            env.step(a)
          times[name].append(clock() - t)
          walls[name].append(wall() - w)
        t, w = clock(), wall()
        for a in actions:
          fast.step(a)
        times['env'].append(clock() - t)
        walls['env'].append(wall() - w)
        contacts.append(data.ncon)
    us = {name: np.array(x) / CHUNK * 1e6 for name, x in times.items()}
    wall_us = {name: np.array(x) / CHUNK * 1e6 for name, x in walls.items()}
    row = {'reset_ms': float(np.median(reset_t)) * 1e3,
           'contacts': float(np.median(contacts)),
           'fast_step_active': fast.fast_step_active}
    for name, x in us.items():
      row[f'{name}_us'] = float(np.median(x))
      row[f'{name}_wall_us'] = float(np.median(wall_us[name]))
      if name != 'raw':
        row[f'{name}_overhead_us'] = float(np.median(x - us['raw']))
        row[f'{name}_wall_overhead_us'] = float(np.median(wall_us[name] - wall_us['raw']))
    out[state] = row
  return out


def profile_env_step(steps=2000):
  """Prints where env.step spends its time (cProfile, both states)."""
  env = _load(True)
  rng = np.random.RandomState(1)
  for state in STATES:
    env.reset()
    for _ in range(200 if state == 'closed' else 1):
      env.step(GRASP if state == 'closed' else np.zeros(9))
    actions = (np.tile(GRASP, (700, 1)) if state == 'closed'
               else rng.uniform(0, 0.4, size=(steps // 2, 9)))
    profiler = cProfile.Profile()
    profiler.enable()
    for a in actions:
      env.step(a)
    profiler.disable()
    print(f'\nenv.step profile, {state} state, {len(actions)} steps '
          '(cProfile inflates small calls):')
    pstats.Stats(profiler).sort_stats('tottime').print_stats(14)


# ---------------------------------------------------------------------------
# Learner and end-to-end rows.


def learner_rows(steps, members):
  """Samples/s of the PPO training loop alone: one seed and N seeds batched.

  `*_sps` in wall time, `*_cpu_sps` in this process's CPU time
  (`time.process_time`; one torch thread, so one core).
  """
  from agents import ppo  # pylint: disable=g-import-not-at-top
  cfg = ppo.PPOConfig.paper()
  rounded = -(-steps // cfg.steps_per_batch) * cfg.steps_per_batch
  env = _load(True)
  t, c = time.perf_counter(), time.process_time()
  ppo.train(env, cfg, steps, 0)
  solo, solo_cpu = (rounded / (time.perf_counter() - t),
                    rounded / (time.process_time() - c))
  envs = [_load(True, seed) for seed in range(members)]
  t, c = time.perf_counter(), time.process_time()
  ppo.train_batched(envs, cfg, steps, list(range(members)))
  batched, batched_cpu = (rounded * members / (time.perf_counter() - t),
                          rounded * members / (time.process_time() - c))
  return {'ppo_solo_sps': solo, 'ppo_batched_sps': batched, 'ppo_solo_cpu_sps': solo_cpu,
          'ppo_batched_cpu_sps': batched_cpu, 'members': members}


def _proc_stat():
  """(busy, steal, total) jiffies of all CPUs since boot."""
  with open('/proc/stat', encoding='utf-8') as f:
    user, nice, system, idle, iowait, irq, softirq, steal = (
        int(x) for x in f.readline().split()[1:9])
  busy = user + nice + system + irq + softirq
  return busy, steal, busy + steal + idle + iowait


def timed_process(cmd):
  """Runs cmd; returns wall s, its CPU s (user + system of the child processes),
  steal share and other processes' CPU share."""
  tick = os.sysconf('SC_CLK_TCK')
  before, own_before = _proc_stat(), resource.getrusage(resource.RUSAGE_CHILDREN)
  t = time.perf_counter()
  result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
  wall = time.perf_counter() - t
  after, own_after = _proc_stat(), resource.getrusage(resource.RUSAGE_CHILDREN)
  if result.returncode:
    raise RuntimeError(f'{" ".join(cmd)} failed:\n{result.stderr[-3000:]}')
  busy, steal, total = (a - b for a, b in zip(after, before))
  own = ((own_after.ru_utime + own_after.ru_stime)
         - (own_before.ru_utime + own_before.ru_stime)) * tick
  return {'wall_s': wall, 'cpu_s': own / tick,
          'steal': steal / total if total else float('nan'),
          'others': max(0.0, busy - own) / total if total else float('nan')}


def sweep_row(workers, runs, steps, eval_episodes):
  """run_experiment.py end to end in a fresh process, samples/s."""
  out_dir = tempfile.mkdtemp(prefix='hand_suite_bench_')
  try:
    cmd = [sys.executable, 'run_experiment.py', '--task=roll', '--sensing=force',
           f'--num_runs={runs}', f'--total_steps={steps}', f'--workers={workers}',
           f'--group_size={max(1, runs // workers)}', f'--eval_episodes={eval_episodes}',
           f'--results_dir={os.path.join(out_dir, "sweep")}', '--noanalyze']
    row = timed_process(cmd)
  finally:
    shutil.rmtree(out_dir, ignore_errors=True)
  row.update(sps=runs * steps / row['wall_s'], cpu_sps=runs * steps / row['cpu_s'],
             runs=runs, steps=steps, group_size=max(1, runs // workers))
  return row


def physics_share_row(runs, steps, eval_episodes):
  """One group of runs end to end in this process, with MuJoCo's steps timed.

  `worker.run_group` builds, compiles, trains, evaluates and serialises the runs
  (the sweep's own code, without the interpreter start-up and imports of a worker
  process); every `mujoco.mj_step` / `mj_step1` / `mj_step2` call is timed in
  thread CPU time. The physics share of the CPU time is the fraction of the
  physics ceiling reached on the states these runs actually visit (a policy that
  learns to close the hand makes physics dearer than the random state's ceiling).
  The timers add about 1 µs per call, counted in neither share.
  """
  import mujoco  # pylint: disable=g-import-not-at-top
  from experiment import config as config_lib  # pylint: disable=g-import-not-at-top
  from experiment import worker  # pylint: disable=g-import-not-at-top
  out_dir = tempfile.mkdtemp(prefix='hand_suite_share_')
  cfg = config_lib.make_config(tasks='roll', sensing='force', num_runs=runs,
                               total_steps=steps, group_size=runs,
                               eval_episodes=eval_episodes, results_dir=out_dir)
  specs = config_lib.plan_runs(cfg)
  spent = [0.0, 0]
  names = ('mj_step', 'mj_step1', 'mj_step2')
  originals = {n: getattr(mujoco, n) for n in names}

  def timed(fn):
    def call(*a):
      t = time.thread_time()
      fn(*a)
      spent[0] += time.thread_time() - t
      spent[1] += 1
    return call

  events = []
  try:
    for n in names:
      setattr(mujoco, n, timed(originals[n]))
    cpu = time.process_time()
    worker.run_group(specs, [s.run_id for s in specs], None, events.append)
    cpu = time.process_time() - cpu
  finally:
    for n in names:
      setattr(mujoco, n, originals[n])
    shutil.rmtree(out_dir, ignore_errors=True)
  failures = [e for e in events if e[0] == 'failure']
  if failures:
    raise RuntimeError(f'physics share: a run failed: {failures[0][2]}')
  samples = sum(int(e[1]['summary']['train_samples']) for e in events if e[0] == 'result')
  return {'cpu_s': cpu, 'physics_s': spent[0], 'calls': spent[1], 'samples': samples,
          'share': spent[0] / cpu, 'cpu_sps': samples / cpu, 'runs': runs, 'steps': steps}


def physics_child(steps):
  """Raw physics alone (random activations), started on a line from stdin so that
  concurrent children overlap; prints its samples per wall second."""
  import mujoco  # pylint: disable=g-import-not-at-top
  env = _load(True)
  env.reset()
  model, data = env.physics.model.ptr, env.physics.data.ptr
  actions = np.random.RandomState(0).uniform(0, 0.4, size=(CHUNK, 9))
  print('ready', flush=True)
  sys.stdin.readline()
  t = time.perf_counter()
  for i in range(steps):
    data.ctrl[:] = actions[i % CHUNK]
    mujoco.mj_step(model, data, 5)
  print(json.dumps({'sps': steps / (time.perf_counter() - t)}), flush=True)


def physics_scaling_row(steps):
  """Raw physics in 2 processes at once against 1 alone: this machine's own ceiling
  for the 2-worker scaling (shared caches, SMT siblings or a hypervisor that
  cannot run both vCPUs at full speed all show here, with no Python of ours in
  the timed loop)."""
  cmd = [sys.executable, os.path.abspath(__file__), '--_physics_child', f'--ppo_steps={steps}']

  def run(n):
    procs = [subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True) for _ in range(n)]
    for p in procs:
      line = p.stdout.readline()
      while line and line.strip() != 'ready':
        line = p.stdout.readline()
      if not line:
        raise RuntimeError('physics scaling: a child process exited before it started')
    before = _proc_stat()
    for p in procs:
      p.stdin.write('go\n')
      p.stdin.flush()
    rates = [json.loads(p.communicate()[0].strip().splitlines()[-1])['sps'] for p in procs]
    busy, steal, total = (a - b for a, b in zip(_proc_stat(), before))
    return sum(rates), steal / total if total else float('nan'), busy / total
  one, _, _ = run(1)
  two, steal, busy = run(2)
  return {'one_sps': one, 'two_sps': two, 'scaling': two / one, 'steal': steal,
          'busy': busy, 'steps': steps}


def sb3_child(steps, eval_episodes, seed):
  """One SB3 run end to end: build, train, evaluate, save."""
  from benchmarks import gym_adapter  # pylint: disable=g-import-not-at-top
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  env = _load(True, seed)
  model = gym_adapter.sb3_ppo(env, seed=seed, preset='paper')
  model.learn(total_timesteps=steps)
  gym_env = gym_adapter.wrap(_load(True, seed + 1000))
  for _ in range(eval_episodes):
    obs, _ = gym_env.reset()
    done = False
    while not done:
      action, _ = model.predict(obs, deterministic=True)
      obs, _, terminated, truncated, _ = gym_env.step(action)
      done = terminated or truncated
  out_dir = tempfile.mkdtemp(prefix='hand_suite_sb3_')
  model.save(os.path.join(out_dir, 'policy.zip'))
  shutil.rmtree(out_dir, ignore_errors=True)


def sb3_row(runs, steps, eval_episodes):
  """SB3 PPO on the same runs, one process per run, samples/s."""
  try:
    import stable_baselines3  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError as e:
    print(f'stable-baselines3 not measured ({e}); pip install -e ".[bench]"')
    return None
  walls, cpus = [], []
  for seed in range(runs):
    row = timed_process(
        [sys.executable, os.path.abspath(__file__), '--_sb3_child', f'--sb3_steps={steps}',
         f'--eval_episodes={eval_episodes}', f'--seed={seed}'])
    walls.append(row['wall_s'])
    cpus.append(row['cpu_s'])
  return {'wall_s': sum(walls), 'sps': runs * steps / sum(walls), 'cpu_s': sum(cpus),
          'cpu_sps': runs * steps / sum(cpus)}


# ---------------------------------------------------------------------------
# The table.


def _row(rows, measure, value, ratio='', target='', note=''):
  rows.append((measure, value, ratio, target, note))


def table(r):
  """The figures as (measure, value, ratio, target, note) rows."""
  rows = []
  for state in STATES:
    e = r['env'][state]
    raw = e['raw_us']
    wall_raw = e.get('raw_wall_us', float('nan'))
    _row(rows, f'[{state}] raw mj_step x5', f"{raw:.0f} µs", '1.00', '',
         f"{1e6 / raw:,.0f} samples/s, {e['contacts']:.0f} contacts; "
         f"wall {wall_raw:.0f} µs")
    labels = [('env', 'env.step' + (', after' if 'before_us' in e else ''))]
    if 'before_us' in e:
      labels.insert(0, ('before', f"env.step, before ({r['before_rev']})"))
    for name, label in labels:
      over = e[f'{name}_overhead_us']
      _row(rows, f'[{state}] {label}', f"{e[f'{name}_us']:.0f} µs",
           f"{raw / e[f'{name}_us']:.2f}", f"<= {TARGETS['env_overhead_us']:.0f} µs over raw",
           f'{over:+.1f} µs over raw'
           + ('' if over <= TARGETS['env_overhead_us'] else ' (short)')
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
  ceiling = 1e6 / r['env']['random']['raw_us']
  if 'ppo_solo_sps' in r:
    for key, label in (('solo', 'ppo.train, 1 seed (loop alone)'),
                       ('batched', f"ppo.train_batched, {r['members']} seeds (loop alone)")):
      cpu, wall = r.get(f'ppo_{key}_cpu_sps', float('nan')), r[f'ppo_{key}_sps']
      _row(rows, label, f'{cpu:,.0f}/s', f'{cpu / ceiling:.2f}', '',
           f'CPU time; wall {wall:,.0f}/s (ratio {wall / ceiling:.2f})')
  for workers in (1, 2):
    s = r.get(f'sweep_{workers}w')
    if not s:
      continue
    cpu_sps = s.get('cpu_sps', float('nan'))  # samples per CPU second: per core
    note = (f"CPU time; wall {s['sps']:,.0f}/s (ratio {s['sps'] / workers / ceiling:.2f} "
            f"per core); steal {s['steal']:.0%}, other processes {s['others']:.0%} of the CPUs")
    target = f">= {TARGETS['sweep_ratio']} per core"
    if workers == 2:
      scaling = s['sps'] / r['sweep_1w']['sps']
      note = f"{scaling:.2f}x 1 worker in wall time (target >= {TARGETS['scaling']}x); " + note
      if s['steal'] > 0.05 or s['others'] > 0.10:
        note += '; this machine cannot show the 2-worker figure (not idle)'
      scale = r.get('physics_scaling')
      if scale and scale['scaling'] < TARGETS['scaling']:
        note += (f"; raw physics alone scales {scale['scaling']:.2f}x here, so "
                 f"{TARGETS['scaling']}x cannot be shown on this machine")
    _row(rows, f"sweep end to end, {workers} worker{'s' * (workers > 1)}, "
         f"{s['runs']} runs x {s['steps']:,}",
         f"{cpu_sps:,.0f}/s", f'{cpu_sps / ceiling:.2f}', target, note)
  scale = r.get('physics_scaling')
  if scale:
    _row(rows, 'raw physics, 2 processes vs 1', f"{scale['scaling']:.2f}x", '', '',
         f"this machine's own ceiling for the 2-worker scaling (no Python of ours timed); "
         f"wall {scale['one_sps']:,.0f} samples/s alone, {scale['two_sps']:,.0f}/s in 2 "
         f"processes; CPUs busy {scale['busy']:.0%}, steal {scale['steal']:.0%}")
  share = r.get('physics_share')
  if share:
    _row(rows, f"one group end to end in-process, {share['runs']} runs x {share['steps']:,}: "
         'physics share of CPU time', f"{share['share']:.2f}", f"{share['share']:.2f}",
         f">= {TARGETS['sweep_ratio']}",
         f"the ceiling of the states visited; {share['cpu_sps']:,.0f} samples/CPU s; "
         'no process start-up')
  if r.get('sb3'):
    sb3 = r['sb3']
    factor = r['sweep_1w']['sps'] / sb3['sps']
    cpu_factor = r['sweep_1w'].get('cpu_sps', float('nan')) / sb3.get('cpu_sps', float('nan'))
    _row(rows, 'stable-baselines3 PPO end to end', f"{sb3.get('cpu_sps', float('nan')):,.0f}/s",
         f"{sb3.get('cpu_sps', float('nan')) / ceiling:.2f}",
         f">= {TARGETS['sb3_factor']:.0f}x slower",
         f"CPU time: ours (1 worker) {cpu_factor:.1f}x SB3; wall {sb3['sps']:,.0f}/s, "
         f"ours {factor:.1f}x SB3")
  if 'sweep_1w' in r:
    cores = r['cpu']['cores']
    best = r.get('sweep_2w', r['sweep_1w'])
    rate = best['sps'] if 'sweep_2w' in r else best['sps'] * cores
    how = 'measured on 2 workers' if 'sweep_2w' in r else f'1 worker x {cores}'
    _row(rows, 'paper study (3.3e8 samples), projected', f'{STUDY_SAMPLES / rate / 3600:.1f} h',
         '', '', f'end-to-end rate, {how}')
    _row(rows, 'paper study, physics-only bound', f'{STUDY_SAMPLES / (ceiling * cores) / 3600:.1f} h',
         '', '', f'raw physics (random state) on {cores} cores')
  return rows


def _wall_note(e, name):
  if f'{name}_wall_us' not in e:
    return ''
  return (f"; wall {e[f'{name}_wall_us']:.0f} µs "
          f"({e[f'{name}_wall_overhead_us']:+.1f} over raw)")


def print_table(r):
  cpu = r['cpu']
  print(f"\nroll/force, {r['date']}, {cpu['model']} ({cpu['isa']}), {cpu['cores']} cores, "
        f"torch threads 1{', QUICK (smoke test, not for quoting)' if r['quick'] else ''}")
  widths = (44, 12, 6, 22)
  head = ('measure', 'value', 'ratio', 'target')
  print('| ' + ' | '.join(h.ljust(w) for h, w in zip(head, widths)) + ' | note |')
  print('|' + '|'.join('-' * (w + 2) for w in widths) + '|------|')
  for measure, value, ratio, target, note in table(r):
    cells = (measure, value, ratio, target)
    print('| ' + ' | '.join(c.ljust(w) for c, w in zip(cells, widths)) + f' | {note} |')
  print('value, ratio and target in CPU time (thread, process or child processes); '
        'the note gives wall time. ratio: to raw physics (CPU time) of the same state '
        '(env rows) or of the random state (training rows, per core); env rows are '
        'medians over 50-step chunks.')


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--quick', action='store_true', help='smoke test, < 2 min')
  parser.add_argument('--before', default=None, help='git revision for the before rows')
  parser.add_argument('--profile', action='store_true', help='cProfile env.step')
  parser.add_argument('--repeats', type=int, default=None)
  parser.add_argument('--chunks', type=int, default=None)
  parser.add_argument('--ppo_steps', type=int, default=None)
  parser.add_argument('--members', type=int, default=None)
  parser.add_argument('--sweep_steps', type=int, default=None)
  parser.add_argument('--sweep_runs', type=int, default=None)
  parser.add_argument('--sb3_steps', type=int, default=None)
  parser.add_argument('--sb3_runs', type=int, default=1,
                      help='SB3 runs (the first of the sweep runs), one process each')
  parser.add_argument('--eval_episodes', type=int, default=None)
  parser.add_argument('--seed', type=int, default=0)
  parser.add_argument('--skip_end_to_end', action='store_true')
  parser.add_argument('--out', default=os.path.join(tempfile.gettempdir(), 'throughput.json'))
  parser.add_argument('--_sb3_child', action='store_true', help=argparse.SUPPRESS)
  parser.add_argument('--_physics_child', action='store_true', help=argparse.SUPPRESS)
  parser.add_argument('--physics_scaling_only', action='store_true',
                      help='only the raw-physics 2-process row (about 1 min)')
  args = parser.parse_args()
  quick = dict(repeats=1, chunks=4, ppo_steps=1024, members=2, sweep_steps=2048,
               sweep_runs=1, sb3_steps=1024, eval_episodes=1)
  # The default study's runs: 1e5 samples, groups of 5, 10 evaluation episodes.
  full = dict(repeats=3, chunks=14, ppo_steps=5120, members=8, sweep_steps=100_000,
              sweep_runs=5, sb3_steps=100_000, eval_episodes=10)
  for key, value in (quick if args.quick else full).items():
    if getattr(args, key) is None:
      setattr(args, key, value)

  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  if args._sb3_child:  # pylint: disable=protected-access
    sb3_child(args.sb3_steps, args.eval_episodes, args.seed)
    return
  if args._physics_child:  # pylint: disable=protected-access
    physics_child(args.ppo_steps)
    return
  scaling_steps = 50_000 if not args.quick else 1_000
  if args.physics_scaling_only:
    print(json.dumps(physics_scaling_row(scaling_steps)))
    return

  r = {'date': time.strftime('%Y-%m-%d %H:%M'), 'cpu': cpu_description(),
       'python': platform.python_version(), 'quick': args.quick, 'args': vars(args)}
  before = None
  if args.before:
    before, r['before_rev'] = before_environment(args.before)
  r['env'] = env_rows(args.repeats, args.chunks, before)
  r['variants'] = variant_rows(args.repeats, max(2, args.chunks // 2))
  if args.profile:
    profile_env_step()
  r.update(learner_rows(args.ppo_steps, args.members))
  if not args.skip_end_to_end:
    r['physics_share'] = physics_share_row(args.sweep_runs, args.sweep_steps,
                                           args.eval_episodes)
    r['sweep_1w'] = sweep_row(1, args.sweep_runs, args.sweep_steps, args.eval_episodes)
    r['sweep_2w'] = sweep_row(2, 2 * args.sweep_runs, args.sweep_steps, args.eval_episodes)
    r['physics_scaling'] = physics_scaling_row(scaling_steps)
    r['sb3'] = sb3_row(args.sb3_runs, args.sb3_steps, args.eval_episodes)
  print_table(r)
  from agents import atomic  # pylint: disable=g-import-not-at-top
  atomic.atomic_write(args.out, json.dumps(r, indent=1))
  print(f'wrote {args.out}')


if __name__ == '__main__':
  main()
