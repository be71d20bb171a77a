"""Training rows of the throughput benchmark: the learner, the sweep, physics, SB3.

- `learner_rows`: `ppo.train` (one seed) and `ppo.train_batched` (N seeds), the
  training loop alone, in this process;
- `group_row`: one group of runs end to end in this process by the worker's own code
  (`worker.run_group`), with MuJoCo's step calls timed (the physics share) and every
  `RECORD_EVERY`-th control step's start state and control recorded;
- `visited_ceiling`: raw physics from those recorded states (each restored, then
  stepped once with its control): the physics ceiling of the states the runs visit;
- `sweep_row`: `run_experiment.py` in a fresh process (start-up, compile, training,
  evaluation, files), with CPU steal and other processes' share from /proc/stat;
- `physics_scaling_row`: raw physics in 2 processes at once against 1 alone;
- `sb3_row`: stable-baselines3 PPO on the same runs, one fresh process each.
"""

import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks import throughput_env

ROOT = throughput_env.ROOT
RECORD_EVERY = 25  # every 25th control step's start state is recorded


def learner_rows(steps, members):
  """Samples/s of the PPO training loop alone: one seed and N seeds batched.

  `*_sps` in wall time, `*_cpu_sps` in this process's CPU time
  (`time.process_time`; one torch thread, so one core).
  """
  from agents import ppo  # pylint: disable=g-import-not-at-top
  cfg = ppo.PPOConfig.paper()
  rounded = -(-steps // cfg.steps_per_batch) * cfg.steps_per_batch
  env = throughput_env.load(True)
  t, c = time.perf_counter(), time.process_time()
  ppo.train(env, cfg, steps, 0)
  solo, solo_cpu = (rounded / (time.perf_counter() - t),
                    rounded / (time.process_time() - c))
  envs = [throughput_env.load(True, seed) for seed in range(members)]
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
  result = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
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


class _Recorder:
  """Wraps `HandEnvironment.step` and `step_many`: every `every`-th step of each env,
  the state (`mjSTATE_INTEGRATION`) before the step and the control the step applied."""

  def __init__(self, step, step_many, every):
    self.step, self.many, self.every = step, step_many, every
    self.counts, self.states, self.ctrls, self.model, self.n_sub = {}, [], [], None, None
    self.inside_many = False  # `step_many` stepping envs one by one: counted already

  def __call__(self, env, action):
    if self.inside_many:
      return self.step(env, action)
    state = self._before(env)
    timestep = self.step(env, action)
    self._after(env, state)
    return timestep

  def step_many(self, envs, actions):
    states = [self._before(env) for env in envs]
    self.inside_many = True
    try:
      timesteps = self.many(envs, actions)
    finally:
      self.inside_many = False
    for env, state in zip(envs, states):
      self._after(env, state)
    return timesteps

  def _before(self, env):
    """The state before this step of `env` if it is one to record, else None."""
    import mujoco  # pylint: disable=g-import-not-at-top
    k = self.counts.get(id(env), 0)
    self.counts[id(env)] = k + 1
    if k % self.every:
      return None
    physics = env.physics
    model, data = physics.model.ptr, physics.data.ptr
    state = np.empty(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(model, data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return state

  def _after(self, env, state):
    if state is None:
      return
    physics = env.physics
    self.states.append(state)
    self.ctrls.append(physics.data.ptr.ctrl.copy())
    if self.model is None:  # one model for all: every env compiles the same MJCF
      self.model = physics.model.ptr
      self.n_sub = int(round(env.control_timestep() / self.model.opt.timestep))


def group_row(runs, steps, eval_episodes):
  """One group of runs end to end in this process, MuJoCo's steps timed, states kept.

  `worker.run_group` builds, compiles, trains, evaluates and serialises the runs
  (the sweep's own code, without the interpreter start-up and imports of a worker
  process); every `mujoco.mj_step` / `mj_step1` / `mj_step2` call is timed in thread
  CPU time, and every `RECORD_EVERY`-th control step of each env (training and
  evaluation) has its start state and control recorded for `visited_ceiling`. The
  timers and the recorder add about 1 µs per step, counted in neither share.

  Returns:
    (row, recorder): the row's physics share of the CPU time, and the recorded states.
  """
  import mujoco  # pylint: disable=g-import-not-at-top
  from experiment import config as config_lib  # pylint: disable=g-import-not-at-top
  from experiment import worker  # pylint: disable=g-import-not-at-top
  from experiment import events as experiment_events  # pylint: disable=g-import-not-at-top
  from hand_suite import environment  # pylint: disable=g-import-not-at-top
  out_dir = tempfile.mkdtemp(prefix='hand_suite_share_')
  cfg = config_lib.make_config(tasks='roll', sensing='force', num_runs=runs,
                               total_steps=steps, group_size=runs,
                               eval_episodes=eval_episodes, results_dir=out_dir)
  specs = config_lib.plan_runs(cfg)
  spent = [0.0, 0]
  names = ('mj_step', 'mj_step1', 'mj_step2')
  originals = {n: getattr(mujoco, n) for n in names}
  step, step_many = environment.HandEnvironment.step, environment.HandEnvironment.step_many
  recorder = _Recorder(step, step_many, RECORD_EVERY)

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
    environment.HandEnvironment.step = lambda env, action: recorder(env, action)
    environment.HandEnvironment.step_many = staticmethod(recorder.step_many)
    cpu = time.process_time()
    worker.run_group(specs, [s.run_id for s in specs], events.append)
    cpu = time.process_time() - cpu
  finally:
    environment.HandEnvironment.step = step
    environment.HandEnvironment.step_many = staticmethod(step_many)
    for n in names:
      setattr(mujoco, n, originals[n])
    shutil.rmtree(out_dir, ignore_errors=True)
  failures = [e for e in events if isinstance(e, experiment_events.Failure)]
  if failures:
    raise RuntimeError(f'in-process group: a run failed: {failures[0].line}')
  samples = sum(int(e.summary['train_samples']) for e in events
                if isinstance(e, experiment_events.Result))
  control_steps = sum(recorder.counts.values())
  return ({'cpu_s': cpu, 'physics_s': spent[0], 'calls': spent[1], 'samples': samples,
           'control_steps': control_steps, 'share': spent[0] / cpu,
           'physics_us': spent[0] / control_steps * 1e6, 'cpu_sps': samples / cpu,
           'runs': runs, 'steps': steps, 'recorded': len(recorder.states)}, recorder)


def visited_ceiling(recorder, repeats):
  """Raw `mj_step` x n_substeps from each recorded state with its control.

  Each state is restored (`mj_setState`, untimed) into one `MjData` and stepped once;
  the step alone is timed, in thread CPU time and in wall time. The median over
  `repeats` passes of the mean µs per control step.
  """
  import mujoco  # pylint: disable=g-import-not-at-top
  model, kind = recorder.model, mujoco.mjtState.mjSTATE_INTEGRATION
  data = mujoco.MjData(model)
  cpu, wall = [], []
  for _ in range(repeats):
    c = w = 0.0
    for state, ctrl in zip(recorder.states, recorder.ctrls):
      mujoco.mj_setState(model, data, state, kind)
      data.ctrl[:] = ctrl
      t0, w0 = time.thread_time(), time.perf_counter()
      mujoco.mj_step(model, data, recorder.n_sub)
      c += time.thread_time() - t0
      w += time.perf_counter() - w0
    cpu.append(c / len(recorder.states) * 1e6)
    wall.append(w / len(recorder.states) * 1e6)
  return {'us': statistics.median(cpu), 'wall_us': statistics.median(wall),
          'sps': 1e6 / statistics.median(cpu), 'wall_sps': 1e6 / statistics.median(wall),
          'states': len(recorder.states), 'every': recorder.every, 'repeats': repeats}


def physics_child(steps):
  """Raw physics alone (random activations), started on a line from stdin so that
  concurrent children overlap; prints its samples per wall second."""
  import mujoco  # pylint: disable=g-import-not-at-top
  env = throughput_env.load(True)
  env.reset()
  model, data = env.physics.model.ptr, env.physics.data.ptr
  actions = np.random.RandomState(0).uniform(0, 0.4, size=(throughput_env.CHUNK, 9))
  print('ready', flush=True)
  sys.stdin.readline()
  t = time.perf_counter()
  for i in range(steps):
    data.ctrl[:] = actions[i % throughput_env.CHUNK]
    mujoco.mj_step(model, data, 5)
  print(json.dumps({'sps': steps / (time.perf_counter() - t)}), flush=True)


def physics_scaling_row(script, steps):
  """Raw physics in 2 processes at once against 1 alone: this machine's own ceiling
  for the 2-worker scaling (shared caches, SMT siblings or a hypervisor that
  cannot run both vCPUs at full speed all show here, with no Python of ours in
  the timed loop). `script` is run with `--_physics_child`."""
  cmd = [sys.executable, script, '--_physics_child', f'--ppo_steps={steps}']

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


SB3_INSTALL = 'pip install -c requirements/lock.txt -e ".[bench]"'


def sb3_child(steps, eval_episodes, seed):
  """One SB3 run end to end: build, train, evaluate, save."""
  from benchmarks import gym_adapter  # pylint: disable=g-import-not-at-top
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  env = throughput_env.load(True, seed)
  model = gym_adapter.sb3_ppo(env, seed=seed, preset='paper')
  model.learn(total_timesteps=steps)
  gym_env = gym_adapter.wrap(throughput_env.load(True, seed + 1000))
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


def sb3_row(script, runs, steps, eval_episodes):
  """SB3 PPO on the same runs, one process per run (`script --_sb3_child`), samples/s;
  None, saying how to install it, without stable-baselines3."""
  try:
    import stable_baselines3  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError as e:
    print(f'stable-baselines3 not measured ({e}); install it with: {SB3_INSTALL}')
    return None
  walls, cpus = [], []
  for seed in range(runs):
    row = timed_process(
        [sys.executable, script, '--_sb3_child', f'--sb3_steps={steps}',
         f'--eval_episodes={eval_episodes}', f'--seed={seed}'])
    walls.append(row['wall_s'])
    cpus.append(row['cpu_s'])
  return {'wall_s': sum(walls), 'sps': runs * steps / sum(walls), 'cpu_s': sum(cpus),
          'cpu_sps': runs * steps / sum(cpus), 'runs': runs}
