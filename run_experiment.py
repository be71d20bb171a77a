r"""Runs the Monte Carlo study: tasks x sensing levels x runs, then the analysis.

    python run_experiment.py                 # Task 1: 3 sensing levels x 10 runs x 1e5
    python run_experiment.py --task=all --num_runs=100      # the paper's full study
    python run_experiment.py --domain=cartpole --task=balance --num_runs=3
    python run_experiment.py --launcher=ray --ray_address=auto   # on a Ray cluster

Rerunning the same command resumes: finished runs are kept byte-identical, unfinished and
failed runs run again. The machinery (seed rule, layout, launchers) is documented in
agents/sweep.py.
"""

import os
import signal
import sys

from absl import app
from absl import flags

# Headless machines render (videos) through EGL; also keeps GLFW from warning
# in every worker process. Set before any worker imports dm_control.
if 'DISPLAY' not in os.environ:
  os.environ.setdefault('MUJOCO_GL', 'egl')

_DOMAIN = flags.DEFINE_string(
    'domain', 'hand', "'hand', or any dm_control.suite domain (then --sensing=none).")
_TASK = flags.DEFINE_list(
    'task', ['roll'], "Task(s) of the domain: one, a comma list, or 'all'.")
_SENSING = flags.DEFINE_list(
    'sensing', ['none', 'touch', 'force'],
    "Sensing levels (hand: none,touch,force). A suite domain allows only 'none', "
    'which is also its default.')
_NUM_RUNS = flags.DEFINE_integer('num_runs', 10, 'Monte Carlo runs per (task, sensing).')
_TOTAL_STEPS = flags.DEFINE_float(
    'total_steps', None,
    'Training samples per run (e.g. 1e5). Default per task: roll 1e5, roll_spring 1e6, '
    'suite tasks 1e5.')
_SEED = flags.DEFINE_integer('seed', 0, 'Base seed; run seeds derive from it.')
_PRESET = flags.DEFINE_string('preset', 'paper', 'PPO hyperparameter preset (ppo.PRESETS).')
_RESULTS_DIR = flags.DEFINE_string(
    'results_dir', None,
    'Output directory. Default results/<domain>-<tasks>-seed<seed>, so that the same '
    'command resumes.')
_WORKERS = flags.DEFINE_integer(
    'workers', os.cpu_count() or 1,
    'Parallel worker processes (local) or CPUs of a local Ray.')
_LAUNCHER = flags.DEFINE_enum(
    'launcher', 'local', ['local', 'ray'], 'Where runs execute.')
_RAY_ADDRESS = flags.DEFINE_string(
    'ray_address', None, "Address of an existing Ray cluster (e.g. 'auto'); --launcher=ray.")
_EVAL_EPISODES = flags.DEFINE_integer(
    'eval_episodes', 10, 'Deterministic evaluation episodes of each final policy.')
_GROUP_SIZE = flags.DEFINE_integer(
    'group_size', 5,
    'Runs of one (task, sensing) trained together in one worker by ppo.train_batched; '
    'results do not depend on it.')
_ANALYZE = flags.DEFINE_bool(
    'analyze', True, 'Run results.analyze.analyze(results_dir) at the end.')

flags.register_validator('num_runs', lambda v: v >= 1, '--num_runs must be >= 1.')
flags.register_validator('seed', lambda v: v >= 0, '--seed must be >= 0.')
flags.register_validator('workers', lambda v: v >= 1, '--workers must be >= 1.')
flags.register_validator('eval_episodes', lambda v: v >= 0, '--eval_episodes must be >= 0.')
flags.register_validator('group_size', lambda v: v >= 1, '--group_size must be >= 1.')
flags.register_validator(
    'total_steps', lambda v: v is None or (v >= 1 and v == int(v)),
    '--total_steps must be a positive integer (e.g. 1e5).')

_FLAG_NAMES = ('domain', 'task', 'sensing', 'num_runs', 'total_steps', 'seed', 'preset',
               'results_dir', 'workers', 'launcher', 'ray_address', 'eval_episodes',
               'group_size', 'analyze')


def _interrupt(signum, frame):
  del signum, frame
  raise KeyboardInterrupt


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'Unexpected arguments: {" ".join(argv[1:])}')
  from agents import sweep  # pylint: disable=g-import-not-at-top
  sensing = _SENSING.value
  if _DOMAIN.value != sweep.HAND_DOMAIN and not flags.FLAGS['sensing'].present:
    sensing = ['none']
  try:
    config = sweep.make_config(
        domain=_DOMAIN.value, tasks=_TASK.value, sensing=sensing,
        num_runs=_NUM_RUNS.value, total_steps=_TOTAL_STEPS.value, seed=_SEED.value,
        preset=_PRESET.value, eval_episodes=_EVAL_EPISODES.value,
        results_dir=_RESULTS_DIR.value, workers=_WORKERS.value,
        launcher=_LAUNCHER.value, ray_address=_RAY_ADDRESS.value,
        group_size=_GROUP_SIZE.value)
    faults = sweep.parse_faults(os.environ.get(sweep.FAULT_ENV_VAR))
  except sweep.SweepError as e:
    raise app.UsageError(str(e)) from e
  recorded = {name: flags.FLAGS[name].value for name in _FLAG_NAMES}
  signal.signal(signal.SIGTERM, _interrupt)  # a scheduler's SIGTERM stops like Ctrl-C
  try:
    result = sweep.run_sweep(config, flags=recorded, faults=faults)
  except sweep.SweepError as e:
    print(f'error: {e}', file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print('interrupted: workers stopped; finished runs are kept. Rerun the same command '
          'to resume.', file=sys.stderr)
    return 130
  if result.failed:
    print(f'{len(result.failed)} run(s) failed: {", ".join(sorted(result.failed))}. '
          'Rerun the same command to retry them.', file=sys.stderr)
    return 1
  if _ANALYZE.value:
    sweep.run_analysis(config.results_dir)
  return 0


if __name__ == '__main__':
  app.run(main)
