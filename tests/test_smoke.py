"""The smoke tier: does this install work at all? CI runs it on the newest allowed set.

`python -m pytest -q tests/test_smoke.py` (about a minute): every task and sensing level
loads through `hand_suite.load` and steps, dm_control's own suite loads, a 2e3-sample
`ppo.train` runs, and a 2-run sweep of `run_experiment.py` finishes with its analysis. The
full suite runs on the locked set; this tier catches a (dm-control, MuJoCo, torch, numpy)
release that breaks the stack before a user meets it.
"""

import os
import subprocess
import sys

from dm_control import suite
import numpy as np
import pytest

import hand_suite
from hand_suite import environment
from agents import ppo
from experiment import layout

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_installed_pair_is_tested():
  assert environment.untested_pair() == ''


@pytest.mark.parametrize('task', [  # the fast tier on `roll`
    t if t == 'roll' else pytest.param(t, marks=pytest.mark.slow)
    for _, t in hand_suite.CLEAN_TASKS])
def test_every_task_and_level_loads_and_steps(task):
  for level in hand_suite.ALL_SENSING_LEVELS:
    env = hand_suite.load('hand', task, task_kwargs={'sensing': level, 'random': 0})
    assert env.fast_step_active is False  # not reset yet
    timestep = env.reset()
    assert env.fast_step_active
    spec = env.action_spec()
    rng = np.random.default_rng(0)
    total = 0.0
    for _ in range(50):
      timestep = env.step(rng.uniform(spec.minimum, spec.maximum))
      total += timestep.reward
    assert np.isfinite(total)
    for key, value in timestep.observation.items():
      assert np.all(np.isfinite(value)), key


def test_dm_control_suite_loads_and_steps():
  env = suite.load('cartpole', 'balance', task_kwargs={'random': 0})
  env.reset()
  assert np.isfinite(env.step(np.zeros(1)).reward)


def test_ppo_train_2e3_samples():
  env = hand_suite.load('hand', 'roll', task_kwargs={'sensing': 'force', 'random': 0})
  returns = []
  agent = ppo.train(env, ppo.PPOConfig.paper(), total_steps=2000, seed=0,
                    on_episode=lambda rec: returns.append(rec['return']))
  assert len(returns) == 2 and np.all(np.isfinite(returns))
  action = agent.act(env.reset().observation, deterministic=True)
  assert action.shape == (9,)


@pytest.mark.slow  # a real sweep
def test_two_run_sweep_with_analysis(tmp_path):
  results_dir = tmp_path / 'sweep'
  done = subprocess.run(
      [sys.executable, os.path.join(REPO, 'run_experiment.py'), '--sensing=force',
       '--num_runs=2', '--total_steps=2000', '--eval_episodes=1', '--group_size=2',
       '--workers=1', f'--results_dir={results_dir}'],
      cwd=tmp_path, capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr
  for k in range(2):
    assert layout.run_status(layout.run_dir(str(results_dir), 'roll', 'force', k)) == 'finished'
  assert (results_dir / 'REPORT.md').exists()
