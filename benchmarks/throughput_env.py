"""Env rows of the throughput benchmark: `env.step` against raw physics and Composer.

On `roll` with sensing `force`, in two states (`random`: from a fresh reset,
activations uniform in [0, 0.4]; `closed`: the hand closed on the ball), as µs per
control step over the same 50-step chunks from the same start state, interleaved
so that machine noise hits all alike. `benchmarks/throughput.py` prints them.
"""

import cProfile
import importlib.util
import os
import pstats
import subprocess
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRASP = np.array([0.3, 0, 0, 0.3, 0, 0, 0.3, 0, 0], dtype=np.float64)
CHUNK = 50           # control steps per timed chunk
STATES = ('random', 'closed')


# Sensor-model conditions whose env.step cost is reported (random state).
VARIANTS = (('force_null', {'sensing': 'force_null'}),
            ('force, sensor_noise 0.05 N', {'sensor_noise': 0.05}),
            ('force, sensor_dropout 0.1', {'sensor_dropout': 0.1}),
            ('force, sensor_delay 1 step', {'sensor_delay': 1}))


def load(fast_step, seed=0, **task_kwargs):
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
      env = load(True, **kwargs)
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

  Its hand_suite/environment.py imports no other module of ours except, from the
  revision that split it, hand_suite/fast_step.py: that one is imported from the
  same revision and stands in for ours while the old environment module loads.
  So the old class runs the current task code beside the new class, for an
  interleaved A/B.
  """
  import sys  # pylint: disable=g-import-not-at-top
  import hand_suite  # pylint: disable=g-import-not-at-top
  sha = subprocess.run(['git', '-C', ROOT, 'rev-parse', '--short', rev], check=True,
                       capture_output=True, text=True).stdout.strip()
  folder = tempfile.mkdtemp(prefix='hand_suite_before_')

  def old_module(name):
    shown = subprocess.run(['git', '-C', ROOT, 'show', f'{sha}:hand_suite/{name}.py'],
                           capture_output=True, text=True)
    if shown.returncode:
      return None
    path = os.path.join(folder, f'{name}.py')
    with open(path, 'w', encoding='utf-8') as f:
      f.write(shown.stdout)
    spec = importlib.util.spec_from_file_location(f'hand_suite_{name}_{sha}', path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module

  fast_step = old_module('fast_step')
  ours = sys.modules.get('hand_suite.fast_step'), getattr(hand_suite, 'fast_step', None)
  if fast_step is not None:
    sys.modules['hand_suite.fast_step'] = hand_suite.fast_step = fast_step
  try:
    module = old_module('environment')
  finally:
    sys.modules['hand_suite.fast_step'], hand_suite.fast_step = ours
  if module is None:
    raise ValueError(f'revision {rev} has no hand_suite/environment.py')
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


def group_step_rows(repeats, chunks, members):
  """µs per control step per env of `members` envs stepped one by one and by
  `HandEnvironment.step_many`, in alternating 50-step chunks of the same envs
  (random activations, the envs reset at their episode ends), this thread's CPU time.
  """
  from hand_suite import environment  # pylint: disable=g-import-not-at-top
  envs = [load(True, seed=seed) for seed in range(members)]
  rng = np.random.RandomState(3)
  times = {'one_by_one': [], 'step_many': []}
  for env in envs:
    env.reset()
  for k in range(repeats * chunks):
    for name in (('one_by_one', 'step_many') if k % 2 else ('step_many', 'one_by_one')):
      actions = rng.uniform(0, 0.4, size=(CHUNK, members, 9))
      t = time.thread_time()
      for a in actions:
        if name == 'step_many':
          steps = environment.HandEnvironment.step_many(envs, a)
        else:
          steps = [env.step(a_i) for env, a_i in zip(envs, a)]
        for env, ts in zip(envs, steps):
          if ts.last():
            env.reset()
      times[name].append((time.thread_time() - t) / CHUNK / members * 1e6)
  out = {f'{name}_us': float(np.median(x)) for name, x in times.items()}
  out['ratio'] = float(np.median(np.array(times['step_many']) / np.array(times['one_by_one'])))
  out['members'] = members
  return out


def profile_env_step(steps=2000):
  """Prints where env.step spends its time (cProfile, both states)."""
  env = load(True)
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
