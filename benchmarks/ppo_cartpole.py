"""Benchmark: our PPO (``paper`` preset) vs stable-baselines3 PPO on cartpole/balance.

Both learners get the same hyperparameters (PPO1's): 256 steps per batch, minibatch
64, 4 epochs, Adam lr 1e-3 (eps 1e-5) and clip 0.2 both annealed linearly to 0,
entropy 0.01, value coefficient 1 on the MSE, no gradient clipping (SB3:
max_grad_norm 1e10), GAE 0.95, gamma 0.99, separate 2x64 tanh MLPs, observations
normalised by a running mean/std clipped to 5 (SB3: VecNormalize, no reward
normalisation), time-limit ends bootstrapped (the gymnasium adapter below reports
them as ``truncated``). Known differences that remain: SB3 standardises advantages
per minibatch (ours per batch, as PPO1), updates its observation statistics every
step (ours once per batch, as PPO1), uses torch's Adam and its own initialisation.

Run (two processes: ours, all seeds batched in one process; SB3 seeds in the other;
the SB3 side uses benchmarks/gym_adapter.py):

    /work/venv/bin/python benchmarks/ppo_cartpole.py --steps 100000 --seeds 0 1 2 3 4

Prints, per learner and seed, the mean of the last 10 episode returns and the
samples/s of the process, and writes them as JSON to --out.
"""

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def make_env(seed):
  from dm_control import suite
  return suite.load('cartpole', 'balance', task_kwargs={'random': seed})


def run_ours(seeds, steps, batched):
  import torch
  torch.set_num_threads(1)
  from agents import ppo
  returns = {s: [] for s in seeds}
  t0 = time.perf_counter()
  if batched:
    envs = [make_env(s) for s in seeds]
    ppo.train_batched(envs, ppo.PPOConfig.paper(), steps, seeds,
                      on_episode=lambda i, r: returns[seeds[i]].append(r['return']))
  else:
    for s in seeds:
      ppo.train(make_env(s), ppo.PPOConfig.paper(), steps, s,
                on_episode=lambda r, s=s: returns[s].append(r['return']))
  wall = time.perf_counter() - t0
  samples = len(seeds) * (-(-steps // 256) * 256)
  return dict(learner='ours' + ('_batched' if batched else '_solo'), wall_s=wall,
              samples_per_s=samples / wall, returns={str(s): r for s, r in returns.items()})


def run_sb3(seeds, steps):
  import torch
  torch.set_num_threads(1)
  from stable_baselines3.common.callbacks import BaseCallback
  from benchmarks import gym_adapter
  returns = {}
  t0 = time.perf_counter()
  for s in seeds:
    rets = []

    class Episodes(BaseCallback):
      def _on_step(self):
        for info in self.locals['infos']:
          if 'episode' in info:
            rets.append(float(info['episode']['r']))
        return True

    model = gym_adapter.sb3_ppo(gym_adapter.wrap(make_env(s)), seed=s)
    model.learn(total_timesteps=steps, callback=Episodes())
    returns[str(s)] = rets
  wall = time.perf_counter() - t0
  samples = len(seeds) * (-(-steps // 256) * 256)
  return dict(learner='sb3', wall_s=wall, samples_per_s=samples / wall, returns=returns)


def _worker(args):
  kind, seeds, steps = args
  if kind == 'sb3':
    return run_sb3(seeds, steps)
  return run_ours(seeds, steps, batched=(kind == 'ours_batched'))


def main():
  p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  p.add_argument('--steps', type=int, default=100_000)
  p.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2, 3, 4])
  p.add_argument('--learners', nargs='+', default=['ours_batched', 'sb3'],
                 choices=['ours_batched', 'ours_solo', 'sb3'])
  p.add_argument('--processes', type=int, default=2)
  p.add_argument('--out', default='benchmarks/out/ppo_cartpole.json')
  a = p.parse_args()
  jobs = [(k, a.seeds, a.steps) for k in a.learners]
  with mp.get_context('spawn').Pool(min(a.processes, len(jobs))) as pool:
    results = pool.map(_worker, jobs)
  print(f'cartpole/balance, {a.steps} samples per seed, seeds {a.seeds}')
  print(f'{"learner":14s} {"seed":>4s} {"last10":>8s} {"episodes":>8s}')
  for r in results:
    finals = []
    for s, rets in r['returns'].items():
      last10 = float(np.mean(rets[-10:])) if rets else float('nan')
      finals.append(last10)
      print(f'{r["learner"]:14s} {s:>4s} {last10:8.1f} {len(rets):8d}')
    r['last10_mean_per_seed'] = finals
    print(f'{r["learner"]:14s} mean {np.mean(finals):8.1f} +- {np.std(finals):.1f}   '
          f'{r["samples_per_s"]:.0f} samples/s per process ({r["wall_s"]:.0f} s)')
  os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
  with open(a.out, 'w') as f:
    json.dump(results, f)
  print('wrote', a.out)


if __name__ == '__main__':
  main()
