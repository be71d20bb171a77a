r"""Throughput of the roll task, our PPO and the sweep runner against their peers.

    python benchmarks/throughput.py [--repeats=5] [--out=benchmarks/out/throughput.json]

Measures, in one run, on `roll` with sensing `force` (each figure a median over
repeats; one torch thread; ratios are taken within this run because the machine
is shared and absolute times drift):

  1. physics ceiling: `mujoco.mj_step(model, data, 5)` per control step on the
     task's compiled model, from a state where the hand is closed on the ball;
  2. `env.step` of `hand_suite.load(...)` from the same state with the same grasp
     action (and Composer's own per-substep loop, `fast_step=False`, for reference);
  3. full PPO training (`paper` preset, rollout and updates): `ppo.train` (one
     seed) and `ppo.train_batched` (8 seeds in one process), samples/s;
  4. stable-baselines3 PPO with the same hyperparameters on the same env through
     the gymnasium adapter in `benchmarks/gym_adapter.py` (needs the `bench` extra);
  5. the sweep runner with 2 worker processes against 1 (the scaling factor), and
     the paper's full study (3.3e8 samples) extrapolated from the 2-worker rate.

Prints a table with the ratios and the targets of issue 6, and writes JSON. The
sweep rows also give the CPU steal time (the share of CPU the hypervisor took
from this VM while the sweep ran, as vmstat's `st`): on a shared VM two busy
workers may not get two cores.
"""

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

STUDY_SAMPLES = 3 * 100 * 100_000 + 3 * 100 * 1_000_000   # Task 1 + Task 2 of the paper
GRASP = np.array([0.3, 0, 0, 0.3, 0, 0, 0.3, 0, 0], dtype=np.float64)


def _median_time(fn, repeats):
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t)
  return statistics.median(times)


def _closed_env(fast_step=True):
  import hand_suite  # pylint: disable=g-import-not-at-top
  env = hand_suite.load('hand', 'roll', task_kwargs={'sensing': 'force', 'random': 0},
                        environment_kwargs={'fast_step': fast_step})
  env.reset()
  for _ in range(200):   # close the hand on the ball
    env.step(GRASP)
  return env


def bench_physics_and_env(repeats, steps=1000):
  """Returns µs per control step for raw MuJoCo, env.step and Composer's loop."""
  import mujoco  # pylint: disable=g-import-not-at-top
  out = {}
  env = _closed_env()
  physics = env.physics
  model, data = physics.model.ptr, physics.data.ptr
  spec = mujoco.mjtState.mjSTATE_INTEGRATION
  state = np.empty(mujoco.mj_stateSize(model, spec))
  mujoco.mj_getState(model, data, state, spec)
  ncon = []

  def raw():
    mujoco.mj_setState(model, data, state, spec)
    data.ctrl[:] = GRASP
    for _ in range(steps):
      mujoco.mj_step(model, data, 5)
    ncon.append(data.ncon)

  def env_steps(e):
    def run():
      mujoco.mj_setState(e.physics.model.ptr, e.physics.data.ptr, state, spec)
      for _ in range(steps):
        e.step(GRASP)
    return run

  # Interleave the three so that machine noise hits them alike.
  slow = _closed_env(fast_step=False)
  raw_t, env_t, slow_t = [], [], []
  for _ in range(repeats):
    raw_t.append(_median_time(raw, 1))
    env_t.append(_median_time(env_steps(env), 1))
    slow_t.append(_median_time(env_steps(slow), 1))
  out['physics_us'] = statistics.median(raw_t) / steps * 1e6
  out['env_step_us'] = statistics.median(env_t) / steps * 1e6
  out['composer_step_us'] = statistics.median(slow_t) / steps * 1e6
  out['contacts'] = int(np.median(ncon))
  return out


def bench_ppo(repeats, steps, members):
  """Samples/s of ppo.train (1 seed) and ppo.train_batched (`members` seeds)."""
  import hand_suite  # pylint: disable=g-import-not-at-top
  from agents import ppo  # pylint: disable=g-import-not-at-top
  cfg = ppo.PPOConfig.paper()

  def make(seed):
    return hand_suite.load('hand', 'roll', task_kwargs={'sensing': 'force', 'random': seed})

  solo_env = make(0)
  batch_envs = [make(i) for i in range(members)]
  solo = _median_time(lambda: ppo.train(solo_env, cfg, steps, 0), repeats)
  batched = _median_time(
      lambda: ppo.train_batched(batch_envs, cfg, steps, list(range(members))), repeats)
  rounded = -(-steps // cfg.steps_per_batch) * cfg.steps_per_batch
  return {'ppo_solo_sps': rounded / solo,
          'ppo_batched_sps': rounded * members / batched,
          'ppo_batched_members': members}


def bench_sb3(repeats, steps):
  """Samples/s of stable-baselines3 PPO with PPO1's hyperparameters, or None."""
  try:
    from benchmarks import gym_adapter  # pylint: disable=g-import-not-at-top
    import stable_baselines3  # pylint: disable=g-import-not-at-top,unused-import
  except ImportError as e:
    print(f'stable-baselines3 not measured ({e}); pip install -e ".[bench]"')
    return None
  import hand_suite  # pylint: disable=g-import-not-at-top
  env = hand_suite.load('hand', 'roll', task_kwargs={'sensing': 'force', 'random': 0})

  def run():
    model = gym_adapter.sb3_ppo(gym_adapter.wrap(env), seed=0)
    model.learn(total_timesteps=steps)

  return {'sb3_sps': steps / _median_time(run, repeats)}


def _cpu_times():
  """(busy, steal) jiffies of all CPUs from /proc/stat, or None off Linux."""
  try:
    with open('/proc/stat') as f:
      fields = [int(x) for x in f.readline().split()[1:]]
  except OSError:
    return None
  idle = fields[3] + fields[4]
  steal = fields[7] if len(fields) > 7 else 0
  return sum(fields[:8]) - idle, steal


def _steal_fraction(before, after):
  """Share of the CPU time the hypervisor took from this VM (vmstat's `st`)."""
  if before is None or after is None:
    return float('nan')
  busy = after[0] - before[0]
  return (after[1] - before[1]) / busy if busy else float('nan')


def bench_sweep(runs, steps, group_size):
  """Wall time of one sweep on 1 and on 2 worker processes."""
  from agents import sweep  # pylint: disable=g-import-not-at-top
  out = {}
  for workers in (1, 2):
    cpu = _cpu_times()
    tmp = tempfile.mkdtemp(prefix='hand_suite_bench_')
    try:
      config = sweep.make_config(tasks='roll', sensing='force', num_runs=runs,
                                 total_steps=steps, eval_episodes=0, results_dir=tmp,
                                 workers=workers, group_size=group_size)
      t = time.perf_counter()
      result = sweep.run_sweep(config, log=lambda line: None)
      wall = time.perf_counter() - t
      if result.failed:
        raise RuntimeError(f'sweep runs failed: {result.failed}')
      out[f'sweep_{workers}w_sps'] = runs * steps / wall
      out[f'sweep_{workers}w_steal'] = _steal_fraction(cpu, _cpu_times())
    finally:
      shutil.rmtree(tmp, ignore_errors=True)
  out['sweep_scaling'] = out['sweep_2w_sps'] / out['sweep_1w_sps']
  out['study_hours'] = STUDY_SAMPLES / out['sweep_2w_sps'] / 3600
  return out


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--repeats', type=int, default=5)
  parser.add_argument('--ppo_steps', type=int, default=5120)
  parser.add_argument('--members', type=int, default=8)
  parser.add_argument('--sb3_steps', type=int, default=2048)
  parser.add_argument('--sweep_runs', type=int, default=8)
  parser.add_argument('--sweep_steps', type=int, default=20480)
  parser.add_argument('--group_size', type=int, default=4)
  parser.add_argument('--skip_sweep', action='store_true')
  parser.add_argument('--out', default='benchmarks/out/throughput.json')
  args = parser.parse_args()

  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  r = {'date': time.strftime('%Y-%m-%d'), 'host': platform.node(),
       'cpu_count': os.cpu_count(), 'python': platform.python_version()}
  r.update(bench_physics_and_env(args.repeats))
  r['physics_sps'] = 1e6 / r['physics_us']
  r['env_sps'] = 1e6 / r['env_step_us']
  r.update(bench_ppo(max(1, args.repeats // 2), args.ppo_steps, args.members))
  sb3 = bench_sb3(max(1, args.repeats // 2), args.sb3_steps)
  if sb3:
    r.update(sb3)
  if not args.skip_sweep:
    r.update(bench_sweep(args.sweep_runs, args.sweep_steps, args.group_size))

  ceiling = r['physics_sps']
  rows = [
      ('1. physics ceiling, mj_step x5', f"{r['physics_us']:.0f} µs", f'{ceiling:,.0f}', '1.00', ''),
      ('2. env.step (hand_suite.load)', f"{r['env_step_us']:.0f} µs", f"{r['env_sps']:,.0f}",
       f"{r['env_sps'] / ceiling:.2f}", '>= 0.6'),
      ('   env.step, Composer loop', f"{r['composer_step_us']:.0f} µs",
       f"{1e6 / r['composer_step_us']:,.0f}", f"{1e6 / r['composer_step_us'] / ceiling:.2f}", ''),
      ('3. PPO train, 1 seed', '', f"{r['ppo_solo_sps']:,.0f}",
       f"{r['ppo_solo_sps'] / ceiling:.2f}", ''),
      (f"3. PPO train_batched, {r['ppo_batched_members']} seeds", '',
       f"{r['ppo_batched_sps']:,.0f}", f"{r['ppo_batched_sps'] / ceiling:.2f}", '>= 0.5'),
  ]
  if 'sb3_sps' in r:
    rows.append(('4. stable-baselines3 PPO', '', f"{r['sb3_sps']:,.0f}",
                 f"{r['sb3_sps'] / ceiling:.2f}", ''))
    rows.append(('   ours batched / SB3', '', '', f"{r['ppo_batched_sps'] / r['sb3_sps']:.1f}x",
                 '>= 5x'))
    rows.append(('   ours solo / SB3', '', '', f"{r['ppo_solo_sps'] / r['sb3_sps']:.1f}x", ''))
  if 'sweep_scaling' in r:
    rows.append((f"5. sweep, 1 worker (steal {r['sweep_1w_steal']:.0%})", '',
                 f"{r['sweep_1w_sps']:,.0f}", '', ''))
    rows.append((f"5. sweep, 2 workers (steal {r['sweep_2w_steal']:.0%})", '',
                 f"{r['sweep_2w_sps']:,.0f}", f"{r['sweep_scaling']:.2f}x", '>= 1.8x'))
    rows.append(('   full study (3.3e8 samples)', '', f"{r['study_hours']:.1f} h", '', '<= 8 h'))
  print(f"\nroll/force, {r['date']}, {r['host']}, {r['cpu_count']} cores, "
        f"{r['contacts']} contacts in the closed grasp")
  print(f"| {'measure':38s} | {'per step':>9s} | {'samples/s':>10s} | {'ratio':>7s} | target |")
  print(f"|{'-' * 40}|{'-' * 11}:|{'-' * 12}:|{'-' * 9}:|--------|")
  for name, per, sps, ratio, target in rows:
    print(f'| {name:38s} | {per:>9s} | {sps:>10s} | {ratio:>7s} | {target:6s} |')
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, 'w') as f:
    json.dump(r, f, indent=1)
  print(f'wrote {args.out}')


if __name__ == '__main__':
  main()
