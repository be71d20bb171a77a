"""Resumable Monte Carlo sweeps: tasks x sensing levels x runs, on processes or Ray.

`run_experiment.py` holds only the flags; everything else lives here. A sweep is a
`SweepConfig`; `plan_runs` expands it into one `RunSpec` per Monte Carlo run, and
`run_sweep` trains the runs that are not finished yet, in groups of up to `group_size`
runs of one (task, sensing) trained together by `ppo.train_batched` in one worker.

Seed rule (also stored in every config.json and in manifest.json as `seed_rule`)
-------------------------------------------------------------------------------
For base seed `s`, task directory name `t` (`roll`, `roll_spring`, or `<domain>_<task>`
for a dm_control suite domain), sensing level `l` and 0-based run index `k`:

    agent seed       = u31(sha256(f"{s}/{t}/{l}/{k}"))       # ppo.train(seed=...)
    env random seed  = u31(sha256(f"{s}/{t}/{l}/{k}/env"))   # task_kwargs['random']
    eval env seed    = u31(sha256(f"{s}/{t}/{l}/{k}/eval"))  # the evaluation env

where `u31(d)` is the first 4 bytes of the digest read as a big-endian unsigned integer,
modulo 2**31. Every run therefore has independent agent and env random streams, and the
same command always gives the same runs whatever `--workers`, `--group_size` or
`--launcher` are (batched members equal solo runs, see `agents/ppo.py`).

Layout of a results directory
-----------------------------
    DIR/manifest.json                      flags, identity, package versions, git, host
    DIR/<task>/<sensing>/run_<k>/
        episodes.csv   episode,steps,return,rotation_rad,wall_time_s (training episodes)
        eval.csv       episode,return,rotation_rad (deterministic episodes of the final policy)
        policy.pt      the trained agent (`ppo.load(path)`)
        config.json    the run's seeds, hyperparameters and summary; written last

A run is finished when all four files exist. Every file is written to a temporary name
in its directory and moved into place with `os.replace`, and a rerun first removes the
stale config.json of a run it redoes, so no interruption leaves a directory that looks
finished but is not. `rotation_rad` is `return * control_timestep` for the hand tasks
(the reward is rad/s about +Y) and `nan` for dm_control suite domains.

Workers compute everything and send back bytes (CSV text, JSON, policy); only the driver
writes files, so the Ray launcher needs no shared filesystem.

Test-only fault hook
--------------------
The environment variable `HAND_SUITE_TEST_FAULT` (read by the driver, passed to the
workers) injects faults for the tests: a comma list of `<task>/<sensing>/<k>:<kind>`, e.g.
`roll/none/1:raise,roll/force/0:exit`. `raise` makes that run's training env raise
`RuntimeError` on its first step; `exit` makes the worker process that holds the run
call `os._exit(3)` before training. Not for normal use.
"""

import collections
import csv
import dataclasses
import datetime
import hashlib
import importlib
import importlib.metadata
import io
import json
import math
import multiprocessing
import multiprocessing.connection
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

HAND_DOMAIN = 'hand'
LAUNCHERS = ('local', 'ray')
DEFAULT_TOTAL_STEPS = {'roll': 100_000, 'roll_spring': 1_000_000}  # DESIGN.md
SUITE_DEFAULT_TOTAL_STEPS = 100_000
RUN_FILES = ('episodes.csv', 'eval.csv', 'policy.pt', 'config.json')  # config.json last
EPISODE_COLUMNS = ('episode', 'steps', 'return', 'rotation_rad', 'wall_time_s')
EVAL_COLUMNS = ('episode', 'return', 'rotation_rad')
MANIFEST = 'manifest.json'
MANIFEST_FORMAT = 1
# Fields of the manifest that define the experiment; a results_dir holding other values
# is refused. tasks, sensing and num_runs may grow (they only add runs).
IDENTITY_FIELDS = ('domain', 'preset', 'seed', 'eval_episodes', 'seed_rule')
SEED_RULE = ('agent=u31(sha256("{seed}/{task}/{sensing}/{k}")), '
             'env=u31(sha256("{seed}/{task}/{sensing}/{k}/env")), '
             'eval=u31(sha256("{seed}/{task}/{sensing}/{k}/eval")); '
             'u31 = first 4 digest bytes, big-endian, mod 2**31')
FAULT_ENV_VAR = 'HAND_SUITE_TEST_FAULT'
FAULT_KINDS = ('raise', 'exit')
FAULT_EXIT_CODE = 3
_TMP_MARK = '.tmp-'


class SweepError(Exception):
  """A sweep cannot start (bad configuration or an incompatible results_dir)."""


# --------------------------------------------------------------------------------------
# Configuration.


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """Everything a worker needs to train and evaluate one Monte Carlo run.

  Attributes:
    domain: 'hand' or a dm_control suite domain.
    task: task name within the domain.
    sensing: sensing level ('none' for suite domains).
    index: 0-based run index within (task, sensing).
    total_steps: training samples.
    preset: `ppo.PPOConfig.preset` name.
    eval_episodes: deterministic evaluation episodes of the final policy.
    seed: agent seed (see the seed rule in the module docstring).
    env_seed: random seed of the training env.
    eval_seed: random seed of the evaluation env.
  """
  domain: str
  task: str
  sensing: str
  index: int
  total_steps: int
  preset: str
  eval_episodes: int
  seed: int
  env_seed: int
  eval_seed: int

  @property
  def task_dir(self) -> str:
    """The task directory name: the task, or `<domain>_<task>` for suite domains."""
    return task_dir_name(self.domain, self.task)

  @property
  def run_id(self) -> str:
    """`<task_dir>/<sensing>/<k>`, the id used in logs and by the fault hook."""
    return f'{self.task_dir}/{self.sensing}/{self.index}'

  @property
  def rel_dir(self) -> str:
    """The run's directory relative to the results directory."""
    return os.path.join(self.task_dir, self.sensing, f'run_{self.index}')


@dataclasses.dataclass
class SweepConfig:
  """A validated sweep. Build it with `make_config`.

  Attributes:
    domain: 'hand' or a dm_control suite domain.
    tasks: task names.
    sensing: sensing levels.
    num_runs: Monte Carlo runs per (task, sensing).
    total_steps: training samples per task.
    seed: base seed.
    preset: PPO preset name.
    eval_episodes: evaluation episodes per run.
    results_dir: output directory.
    workers: parallel worker processes (or Ray CPUs for a local Ray).
    launcher: 'local' or 'ray'.
    ray_address: address of an existing Ray cluster, or None.
    group_size: runs trained together by `ppo.train_batched` in one worker.
  """
  domain: str
  tasks: Tuple[str, ...]
  sensing: Tuple[str, ...]
  num_runs: int
  total_steps: Dict[str, int]
  seed: int
  preset: str
  eval_episodes: int
  results_dir: str
  workers: int
  launcher: str
  ray_address: Optional[str]
  group_size: int


def task_dir_name(domain: str, task: str) -> str:
  """Returns the directory (and seed) name of a task.

  Args:
    domain: 'hand' or a dm_control suite domain.
    task: the task name.

  Returns:
    `task` for the hand domain, `<domain>_<task>` otherwise.
  """
  return task if domain == HAND_DOMAIN else f'{domain}_{task}'


def derive_seed(base_seed: int, task_dir: str, sensing: str, index: int,
                tag: Optional[str] = None) -> int:
  """Derives a run's seed from the sweep's base seed (rule in the module docstring).

  Args:
    base_seed: the sweep's --seed.
    task_dir: the task directory name (see `task_dir_name`).
    sensing: the sensing level.
    index: the 0-based run index.
    tag: None for the agent seed, 'env' or 'eval' for the env random seeds.

  Returns:
    An int in [0, 2**31).
  """
  text = f'{base_seed}/{task_dir}/{sensing}/{index}'
  if tag is not None:
    text += f'/{tag}'
  digest = hashlib.sha256(text.encode('utf-8')).digest()
  return int.from_bytes(digest[:4], 'big') % (2**31)


def _split(value) -> List[str]:
  if value is None:
    return []
  if isinstance(value, str):
    value = value.split(',')
  out = []
  for item in value:
    item = str(item).strip()
    if item and item not in out:
      out.append(item)
  return out


def valid_domains() -> Tuple[str, ...]:
  """Returns 'hand' followed by the dm_control suite domains."""
  from dm_control import suite  # pylint: disable=g-import-not-at-top
  return (HAND_DOMAIN,) + tuple(sorted(suite.TASKS_BY_DOMAIN))


def domain_tasks(domain: str) -> Tuple[str, ...]:
  """Returns the task names of a domain.

  Args:
    domain: 'hand' or a dm_control suite domain.

  Returns:
    The domain's task names.

  Raises:
    SweepError: unknown domain (the message lists the valid domains).
  """
  if domain == HAND_DOMAIN:
    import hand_suite  # pylint: disable=g-import-not-at-top
    return tuple(t for d, t in hand_suite.ALL_TASKS if d == HAND_DOMAIN)
  from dm_control import suite  # pylint: disable=g-import-not-at-top
  if domain not in suite.TASKS_BY_DOMAIN:
    raise SweepError(f'Unknown --domain {domain!r}; valid domains: '
                     f'{", ".join(valid_domains())}.')
  return tuple(suite.TASKS_BY_DOMAIN[domain])


def sensing_levels(domain: str) -> Tuple[str, ...]:
  """Returns the valid sensing levels of a domain (only 'none' for suite domains)."""
  if domain == HAND_DOMAIN:
    import hand_suite  # pylint: disable=g-import-not-at-top
    return tuple(hand_suite.SENSING_LEVELS)
  return ('none',)


def default_results_dir(domain: str, tasks: Sequence[str], seed: int) -> str:
  """Returns the stable default results directory `results/<domain>-<tasks>-seed<seed>`."""
  return os.path.join('results', f'{domain}-{"+".join(tasks)}-seed{seed}')


def make_config(domain: str = HAND_DOMAIN,
                tasks='roll',
                sensing=None,
                num_runs: int = 10,
                total_steps: Optional[float] = None,
                seed: int = 0,
                preset: str = 'paper',
                eval_episodes: int = 10,
                results_dir: Optional[str] = None,
                workers: Optional[int] = None,
                launcher: str = 'local',
                ray_address: Optional[str] = None,
                group_size: int = 5) -> SweepConfig:
  """Validates sweep settings and returns a `SweepConfig`; does no work.

  Args:
    domain: 'hand' or a dm_control suite domain.
    tasks: a task name, comma list or sequence of them, or 'all'.
    sensing: sensing levels (comma list or sequence); None means all levels of the hand
      domain, or 'none' for a suite domain.
    num_runs: Monte Carlo runs per (task, sensing), >= 1.
    total_steps: training samples per run for every task; None uses the per-task
      defaults (roll 1e5, roll_spring 1e6, suite tasks 1e5). Must be a positive integer.
    seed: base seed, >= 0.
    preset: a name in `ppo.PRESETS`.
    eval_episodes: deterministic evaluation episodes per run, >= 0.
    results_dir: output directory; None gives `default_results_dir(...)`.
    workers: worker processes, >= 1; None means `os.cpu_count()`.
    launcher: one of `LAUNCHERS`.
    ray_address: an existing Ray cluster's address (launcher 'ray' only).
    group_size: runs trained together in one worker, >= 1.

  Returns:
    The validated configuration.

  Raises:
    SweepError: any invalid value; the message names the valid choices.
  """
  errors = []
  domains = valid_domains()
  if domain not in domains:
    raise SweepError(f'Unknown --domain {domain!r}; valid domains: {", ".join(domains)}.')
  all_tasks = domain_tasks(domain)
  task_list = _split(tasks)
  if task_list == ['all']:
    task_list = list(all_tasks)
  bad = [t for t in task_list if t not in all_tasks]
  if not task_list or bad:
    errors.append(f'Unknown --task {",".join(bad) or repr(tasks)} for domain {domain!r}; '
                  f'valid tasks: {", ".join(all_tasks)} (or all).')
  levels = sensing_levels(domain)
  sensing_list = _split(sensing) if sensing is not None else list(levels)
  bad = [s for s in sensing_list if s not in levels]
  if not sensing_list or bad:
    note = '' if domain == HAND_DOMAIN else ' (a dm_control suite domain has no touch sensing)'
    errors.append(f'Unknown --sensing {",".join(bad) or repr(sensing)} for domain '
                  f'{domain!r}{note}; valid levels: {", ".join(levels)}.')
  if not isinstance(num_runs, int) or num_runs < 1:
    errors.append(f'--num_runs must be an integer >= 1, got {num_runs!r}.')
  if total_steps is not None:
    if (not isinstance(total_steps, (int, float)) or total_steps < 1 or
        float(total_steps) != math.floor(total_steps)):
      errors.append(f'--total_steps must be a positive integer (e.g. 1e5), got '
                    f'{total_steps!r}.')
  if not isinstance(seed, int) or seed < 0:
    errors.append(f'--seed must be an integer >= 0, got {seed!r}.')
  from agents import ppo  # pylint: disable=g-import-not-at-top
  if preset not in ppo.PRESETS:
    errors.append(f'Unknown --preset {preset!r}; valid presets: {", ".join(ppo.PRESETS)}.')
  if not isinstance(eval_episodes, int) or eval_episodes < 0:
    errors.append(f'--eval_episodes must be an integer >= 0, got {eval_episodes!r}.')
  if workers is None:
    workers = os.cpu_count() or 1
  if not isinstance(workers, int) or workers < 1:
    errors.append(f'--workers must be an integer >= 1, got {workers!r}.')
  if launcher not in LAUNCHERS:
    errors.append(f'Unknown --launcher {launcher!r}; valid launchers: {", ".join(LAUNCHERS)}.')
  if ray_address and launcher != 'ray':
    errors.append('--ray_address needs --launcher=ray.')
  if launcher == 'ray':
    try:
      importlib.import_module('ray')
    except ImportError:
      errors.append('--launcher=ray needs Ray: pip install "hand_suite[ray]" '
                    '(or pip install "ray[default]").')
  if not isinstance(group_size, int) or group_size < 1:
    errors.append(f'--group_size must be an integer >= 1, got {group_size!r}.')
  if errors:
    raise SweepError('\n'.join(errors))
  steps = {}
  for task in task_list:
    if total_steps is not None:
      steps[task] = int(total_steps)
    elif domain == HAND_DOMAIN:
      steps[task] = DEFAULT_TOTAL_STEPS.get(task, SUITE_DEFAULT_TOTAL_STEPS)
    else:
      steps[task] = SUITE_DEFAULT_TOTAL_STEPS
  if results_dir is None:
    results_dir = default_results_dir(domain, task_list, seed)
  return SweepConfig(domain=domain, tasks=tuple(task_list), sensing=tuple(sensing_list),
                     num_runs=num_runs, total_steps=steps, seed=seed, preset=preset,
                     eval_episodes=eval_episodes, results_dir=results_dir, workers=workers,
                     launcher=launcher, ray_address=ray_address or None,
                     group_size=group_size)


def plan_runs(config: SweepConfig) -> List[RunSpec]:
  """Expands a sweep into its runs, in (task, sensing, index) order.

  Args:
    config: the sweep.

  Returns:
    One `RunSpec` per Monte Carlo run.
  """
  specs = []
  for task in config.tasks:
    tdir = task_dir_name(config.domain, task)
    for level in config.sensing:
      for k in range(config.num_runs):
        specs.append(RunSpec(
            domain=config.domain, task=task, sensing=level, index=k,
            total_steps=config.total_steps[task], preset=config.preset,
            eval_episodes=config.eval_episodes,
            seed=derive_seed(config.seed, tdir, level, k),
            env_seed=derive_seed(config.seed, tdir, level, k, 'env'),
            eval_seed=derive_seed(config.seed, tdir, level, k, 'eval')))
  return specs


def group_runs(specs: Sequence[RunSpec], group_size: int) -> List[List[RunSpec]]:
  """Splits runs into groups of one (task, sensing), longest tasks first.

  Args:
    specs: the runs to do.
    group_size: maximum runs per group.

  Returns:
    Groups in scheduling order (largest total_steps first, to shorten the makespan).
  """
  by_condition = collections.OrderedDict()
  for spec in specs:
    by_condition.setdefault((spec.domain, spec.task, spec.sensing), []).append(spec)
  groups = []
  for members in by_condition.values():
    for i in range(0, len(members), group_size):
      groups.append(members[i:i + group_size])
  groups.sort(key=lambda g: -g[0].total_steps)  # stable: keeps the order otherwise
  return groups


def parse_faults(text: Optional[str]) -> Dict[str, str]:
  """Parses the test-only fault hook (see the module docstring).

  Args:
    text: e.g. 'roll/none/1:raise,roll/force/0:exit', or None/empty.

  Returns:
    A dict run_id -> fault kind.

  Raises:
    SweepError: malformed entry or unknown kind.
  """
  faults = {}
  for item in _split(text):
    run_id, sep, kind = item.rpartition(':')
    if not sep or kind not in FAULT_KINDS or run_id.count('/') != 2:
      raise SweepError(f'Bad {FAULT_ENV_VAR} entry {item!r}: expected '
                       f'<task>/<sensing>/<k>:<{"|".join(FAULT_KINDS)}>.')
    faults[run_id] = kind
  return faults


# --------------------------------------------------------------------------------------
# Files.


def atomic_write(path: str, data: bytes) -> None:
  """Writes `data` to `path` through a temporary file in the same directory.

  Args:
    path: destination.
    data: the bytes to write.
  """
  directory = os.path.dirname(path) or '.'
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(prefix='.' + os.path.basename(path) + _TMP_MARK,
                             dir=directory)
  try:
    with os.fdopen(fd, 'wb') as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; honour the umask instead
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def _json_bytes(obj) -> bytes:
  return (json.dumps(obj, indent=2, sort_keys=True, default=str) + '\n').encode('utf-8')


def is_complete(run_dir: str) -> bool:
  """Returns True if a run directory holds all of `RUN_FILES`."""
  return all(os.path.isfile(os.path.join(run_dir, name)) for name in RUN_FILES)


def write_run(results_dir: str, spec: RunSpec, files: Mapping[str, bytes]) -> str:
  """Writes one finished run's files atomically, config.json last.

  Args:
    results_dir: the sweep's directory.
    spec: the run.
    files: file name -> bytes, with every name of `RUN_FILES`.

  Returns:
    The run directory.
  """
  run_dir = os.path.join(results_dir, spec.rel_dir)
  prepare_run_dir(run_dir)
  for name in RUN_FILES:
    atomic_write(os.path.join(run_dir, name), files[name])
  return run_dir


def prepare_run_dir(run_dir: str) -> None:
  """Makes an unfinished run's directory safe to rewrite: drops the marker and temps."""
  os.makedirs(run_dir, exist_ok=True)
  marker = os.path.join(run_dir, RUN_FILES[-1])
  if os.path.exists(marker):
    os.unlink(marker)
  for name in os.listdir(run_dir):
    if name.startswith('.') and _TMP_MARK in name:
      os.unlink(os.path.join(run_dir, name))


def _csv_bytes(columns, rows) -> bytes:
  buf = io.StringIO()
  writer = csv.writer(buf, lineterminator='\n')
  writer.writerow(columns)
  for row in rows:
    writer.writerow([_fmt(row[c]) for c in columns])
  return buf.getvalue().encode('utf-8')


def _fmt(value) -> str:
  if isinstance(value, float):
    return repr(value)  # shortest exact round-trip representation
  return str(value)


# --------------------------------------------------------------------------------------
# Provenance.


def repo_root() -> str:
  """Returns the directory holding `agents/` (the repository root)."""
  return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def package_versions(extra: Sequence[str] = ()) -> Dict[str, str]:
  """Returns installed versions of the packages results depend on ('unknown' if absent)."""
  out = {}
  for name, dist in (('hand_suite', 'hand_suite'), ('torch', 'torch'),
                     ('mujoco', 'mujoco'), ('dm_control', 'dm-control'),
                     ('numpy', 'numpy'), ('absl', 'absl-py')) + tuple(
                         (e, e) for e in extra):
    try:
      out[name] = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
      out[name] = 'unknown'
  return out


def git_commit() -> str:
  """Returns the repository's HEAD commit (with '+dirty' if modified) or 'unknown'."""
  try:
    root = repo_root()
    commit = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=root, capture_output=True,
                            text=True, timeout=10, check=True).stdout.strip()
    dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'],
                           cwd=root, capture_output=True, text=True, timeout=10,
                           check=True).stdout.strip()
    return commit + ('+dirty' if dirty else '')
  except Exception:  # pylint: disable=broad-except
    return 'unknown'


def _identity(config: SweepConfig) -> Dict[str, Any]:
  return dict(domain=config.domain, preset=config.preset, seed=config.seed,
              eval_episodes=config.eval_episodes, seed_rule=SEED_RULE,
              total_steps=dict(config.total_steps), tasks=list(config.tasks),
              sensing=list(config.sensing), num_runs=config.num_runs)


def manifest_clashes(existing: Mapping[str, Any], config: SweepConfig) -> List[str]:
  """Lists the fields in which an existing manifest differs from a sweep's identity.

  Args:
    existing: the 'config' section of a manifest.json.
    config: the requested sweep.

  Returns:
    Human-readable 'field: existing X, requested Y' strings; empty if compatible.
  """
  new = _identity(config)
  clashes = []
  for field in IDENTITY_FIELDS:
    if existing.get(field) != new[field]:
      clashes.append(f'{field}: existing {existing.get(field)!r}, requested {new[field]!r}')
  old_steps = existing.get('total_steps') or {}
  for task, steps in new['total_steps'].items():
    if task in old_steps and old_steps[task] != steps:
      clashes.append(f'total_steps[{task}]: existing {old_steps[task]!r}, '
                     f'requested {steps!r}')
  return clashes


def prepare_manifest(config: SweepConfig, flags: Optional[Mapping[str, Any]] = None,
                     extra_versions: Sequence[str] = ()) -> Dict[str, Any]:
  """Checks the results directory against the sweep and writes manifest.json.

  A new directory gets a new manifest. An existing one must have the same identity
  (`IDENTITY_FIELDS` and the total_steps of shared tasks); its tasks, sensing levels and
  num_runs are widened to include the new request.

  Args:
    config: the sweep.
    flags: the command-line flag values to record.
    extra_versions: more package names whose versions to record (e.g. 'ray').

  Returns:
    The manifest written.

  Raises:
    SweepError: the directory holds another experiment (the message names the fields),
      or is a non-empty directory without a manifest.
  """
  path = os.path.join(config.results_dir, MANIFEST)
  now = datetime.datetime.now().astimezone().isoformat(timespec='seconds')
  identity = _identity(config)
  created = now
  if os.path.exists(path):
    with open(path, 'r', encoding='utf-8') as f:
      old = json.load(f)
    clashes = manifest_clashes(old.get('config', {}), config)
    if clashes:
      raise SweepError(
          f'results_dir {config.results_dir} holds a different configuration:\n  ' +
          '\n  '.join(clashes) +
          '\nUse another --results_dir, or rerun with the original values to resume.')
    cfg = old['config']
    identity['tasks'] = cfg['tasks'] + [t for t in identity['tasks'] if t not in cfg['tasks']]
    identity['sensing'] = cfg['sensing'] + [
        s for s in identity['sensing'] if s not in cfg['sensing']]
    identity['num_runs'] = max(cfg['num_runs'], identity['num_runs'])
    identity['total_steps'] = {**cfg['total_steps'], **identity['total_steps']}
    created = old.get('created', now)
  elif os.path.isdir(config.results_dir) and os.listdir(config.results_dir):
    raise SweepError(f'results_dir {config.results_dir} is not empty and has no '
                     f'{MANIFEST}; refusing to mix experiments. Use another --results_dir.')
  manifest = dict(
      format=MANIFEST_FORMAT, created=created, updated=now, config=identity,
      flags=dict(flags or {}), command=list(sys.argv),
      versions=package_versions(extra_versions), git_commit=git_commit(),
      host=socket.gethostname(), platform=platform.platform(),
      python=sys.version.split()[0], cpu_count=os.cpu_count())
  atomic_write(path, _json_bytes(manifest))
  return manifest


# --------------------------------------------------------------------------------------
# The worker side: train, evaluate and serialise one group of runs.


def _faulty_env(env, run_id):
  """Test-only: wraps env so that step() raises (fault hook kind 'raise')."""
  import dm_env  # pylint: disable=g-import-not-at-top

  class FaultyEnv(dm_env.Environment):
    """Delegates to the wrapped env, except that step() raises."""

    def reset(self):
      return env.reset()

    def step(self, action):
      raise RuntimeError(f'test fault injected into run {run_id} ({FAULT_ENV_VAR})')

    def observation_spec(self):
      return env.observation_spec()

    def action_spec(self):
      return env.action_spec()

    def reward_spec(self):
      return env.reward_spec()

    def discount_spec(self):
      return env.discount_spec()

    def control_timestep(self):
      return env.control_timestep()

    def close(self):
      env.close()

  return FaultyEnv()


def make_env(domain: str, task: str, sensing: str, random: int):
  """Builds a run's environment.

  Args:
    domain: 'hand' or a dm_control suite domain.
    task: the task name.
    sensing: the sensing level ('none' for suite domains).
    random: the env's random seed.

  Returns:
    A dm_env.Environment.
  """
  if domain == HAND_DOMAIN:
    import hand_suite  # pylint: disable=g-import-not-at-top
    return hand_suite.load(domain, task, task_kwargs={'sensing': sensing, 'random': random})
  from dm_control import suite  # pylint: disable=g-import-not-at-top
  return suite.load(domain, task, task_kwargs={'random': random})


def evaluate(agent, env, episodes: int, rotation_scale: Optional[float]) -> List[Dict]:
  """Runs deterministic episodes of a policy.

  Args:
    agent: has `act(observation, deterministic=True)`.
    env: a dm_env.Environment.
    episodes: how many episodes.
    rotation_scale: control timestep for the hand tasks (rotation = return * it), or None.

  Returns:
    Rows with keys episode (1-based), return, rotation_rad.
  """
  rows = []
  for episode in range(1, episodes + 1):
    timestep = env.reset()
    total = 0.0
    while not timestep.last():
      timestep = env.step(agent.act(timestep.observation, deterministic=True))
      total += float(timestep.reward or 0.0)
    rows.append(dict(episode=episode, **{'return': total},
                     rotation_rad=_rotation(total, rotation_scale)))
  return rows


def _rotation(ret, scale):
  return float(ret) * scale if scale is not None else float('nan')


def _failure(spec: RunSpec, error: str) -> Dict[str, Any]:
  return dict(run_id=spec.run_id, spec=spec, ok=False, error=error)


def run_group(specs: Sequence[RunSpec],
              faults: Optional[Mapping[str, str]] = None,
              on_progress: Optional[Callable[[str, int], None]] = None,
              on_result: Optional[Callable[[Dict[str, Any]], None]] = None
              ) -> List[Dict[str, Any]]:
  """Trains, evaluates and serialises a group of runs of one (task, sensing).

  The group is trained by one `ppo.train_batched` call (or `ppo.train` for one run).
  If the batched call raises, every member is retried alone with fresh envs, so that
  one failing run does not fail the others (batched members equal solo runs).

  Args:
    specs: runs of the same domain, task, sensing, total_steps and preset.
    faults: test-only faults, run_id -> 'raise' | 'exit' (see module docstring).
    on_progress: called with (run_id, new samples) after each training episode.
    on_result: called with each run's result as soon as it is ready.

  Returns:
    One dict per run: run_id, spec, ok, and either error (a traceback) or files
    (name -> bytes for `RUN_FILES`) and summary (final_return, mean_eval_return, ...).

  Raises:
    ValueError: the specs do not share one condition.
  """
  import torch  # pylint: disable=g-import-not-at-top
  torch.set_num_threads(1)
  from agents import ppo  # pylint: disable=g-import-not-at-top
  specs = list(specs)
  if len({(s.domain, s.task, s.sensing, s.total_steps, s.preset) for s in specs}) > 1:
    raise ValueError('run_group needs runs of one (domain, task, sensing, total_steps, '
                     'preset).')
  faults = dict(faults or {})
  results = []

  def emit(result):
    results.append(result)
    if on_result is not None:
      on_result(result)

  for spec in specs:
    if faults.get(spec.run_id) == 'exit':
      os._exit(FAULT_EXIT_CODE)  # test-only: the worker process dies  # pylint: disable=protected-access
  cfg = ppo.PPOConfig.preset(specs[0].preset)

  def build(members):
    built = []
    for spec in members:
      try:
        env = make_env(spec.domain, spec.task, spec.sensing, spec.env_seed)
        if faults.get(spec.run_id) == 'raise':
          env = _faulty_env(env, spec.run_id)
        built.append((spec, env))
      except Exception:  # pylint: disable=broad-except
        emit(_failure(spec, traceback.format_exc()))
    return built

  def train(members):
    histories = [[] for _ in members]
    last = [0] * len(members)

    def on_episode(i, record):
      histories[i].append(dict(record))
      if on_progress is not None:
        step = int(record['steps'])
        on_progress(members[i][0].run_id, step - last[i])
        last[i] = step

    start = time.time()
    agents = ppo.train_batched([env for _, env in members], cfg, members[0][0].total_steps,
                               [spec.seed for spec, _ in members], on_episode=on_episode)
    return agents, histories, time.time() - start

  members = build(specs)
  if not members:
    return results
  try:
    trained = [train(members)]
    groups = [members]
  except Exception:  # pylint: disable=broad-except
    if len(members) == 1:
      emit(_failure(members[0][0], traceback.format_exc()))
      return results
    trained, groups = [], []
    for spec, _ in members:  # isolate the failure: fresh envs, one run at a time
      solo = build([spec])
      if not solo:
        continue
      try:
        trained.append(train(solo))
        groups.append(solo)
      except Exception:  # pylint: disable=broad-except
        emit(_failure(spec, traceback.format_exc()))
  for members, (agents, histories, train_time) in zip(groups, trained):
    for (spec, env), agent, history in zip(members, agents, histories):
      try:
        emit(_finish_run(spec, env, agent, history, train_time, len(members), cfg))
      except Exception:  # pylint: disable=broad-except
        emit(_failure(spec, traceback.format_exc()))
  return results


def _finish_run(spec, env, agent, history, train_time, group_len, cfg):
  """Evaluates a trained run and serialises its files."""
  scale = float(env.control_timestep()) if spec.domain == HAND_DOMAIN else None
  episodes = [dict(episode=int(r['episode']), steps=int(r['steps']),
                   **{'return': float(r['return'])},
                   rotation_rad=_rotation(r['return'], scale),
                   wall_time_s=float(r['wall_time_s'])) for r in history]
  policy = agent.to_bytes()  # the policy as training left it
  start = time.time()
  eval_rows = []
  if spec.eval_episodes:
    eval_env = make_env(spec.domain, spec.task, spec.sensing, spec.eval_seed)
    eval_rows = evaluate(agent, eval_env, spec.eval_episodes, scale)
  eval_time = time.time() - start
  eval_returns = [r['return'] for r in eval_rows]
  summary = dict(
      final_return=episodes[-1]['return'] if episodes else float('nan'),
      final_rotation_rad=episodes[-1]['rotation_rad'] if episodes else float('nan'),
      mean_eval_return=(sum(eval_returns) / len(eval_returns)) if eval_returns else
      float('nan'),
      train_episodes=len(episodes), train_samples=episodes[-1]['steps'] if episodes else 0,
      train_wall_time_s=train_time, eval_wall_time_s=eval_time)
  config = dict(
      run_id=spec.run_id, domain=spec.domain, task=spec.task, sensing=spec.sensing,
      run_index=spec.index, total_steps=spec.total_steps, preset=spec.preset,
      eval_episodes=spec.eval_episodes, seed=spec.seed, env_seed=spec.env_seed,
      eval_env_seed=spec.eval_seed, seed_rule=SEED_RULE, ppo_config=cfg.to_dict(),
      control_timestep=float(env.control_timestep()), trained_in_group_of=group_len,
      worker_host=socket.gethostname(), worker_versions=package_versions(),
      summary=summary)
  files = {
      'episodes.csv': _csv_bytes(EPISODE_COLUMNS, episodes),
      'eval.csv': _csv_bytes(EVAL_COLUMNS, eval_rows),
      'policy.pt': policy,
      'config.json': _json_bytes(config),
  }
  return dict(run_id=spec.run_id, spec=spec, ok=True, files=files, summary=summary)


def _local_worker(conn, specs, faults):
  """Entry point of a local worker process: streams progress and results to the driver."""
  signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C
  try:
    run_group(specs, faults,
              on_progress=lambda run_id, n: conn.send(('progress', run_id, n)),
              on_result=lambda result: conn.send(('result', result)))
  except BaseException:  # pylint: disable=broad-except
    conn.send(('error', traceback.format_exc()))
  finally:
    conn.close()


def _ray_group(specs, faults):
  """The Ray task: the same group function, returning the data to the driver."""
  return run_group(specs, faults)


# --------------------------------------------------------------------------------------
# Launchers. Each calls handle(event, *args) with events ('progress', run_id, n),
# ('result', result) and ('failed', spec, error).


def _launch_local(groups, workers, faults, handle):
  ctx = multiprocessing.get_context('spawn')
  pending = collections.deque(groups)
  active = {}  # connection -> [process, group, run_ids received]
  try:
    while pending or active:
      while pending and len(active) < workers:
        group = pending.popleft()
        receiver, sender = ctx.Pipe(duplex=False)
        process = ctx.Process(target=_local_worker, args=(sender, group, faults),
                              daemon=True)
        process.start()
        sender.close()
        active[receiver] = [process, group, set()]
      for conn in multiprocessing.connection.wait(list(active), timeout=1.0):
        process, group, received = active[conn]
        try:
          message = conn.recv()
        except (EOFError, OSError):
          process.join(10)
          code = process.exitcode
          for spec in group:
            if spec.run_id not in received:
              handle('failed', spec, f'worker process died (exit code {code}) '
                     'before returning this run')
          conn.close()
          del active[conn]
          continue
        if message[0] == 'progress':
          handle('progress', message[1], message[2])
        elif message[0] == 'result':
          received.add(message[1]['run_id'])
          handle('result', message[1])
        elif message[0] == 'error':
          for spec in group:
            if spec.run_id not in received:
              received.add(spec.run_id)
              handle('failed', spec, message[1])
  except BaseException:
    for process, _, _ in active.values():
      process.terminate()
    for process, _, _ in active.values():
      process.join(5)
      if process.is_alive():
        process.kill()
        process.join(5)
    raise


def _ray_excludes(results_dir):
  excludes = ['.git', '**/__pycache__', '*.pt', 'results/*/', '.pytest_cache']
  root = repo_root()
  path = os.path.abspath(results_dir)
  if os.path.commonpath([root, path]) == root and path != root:
    excludes.append(os.path.relpath(path, root))
  return excludes


def _launch_ray(groups, workers, address, results_dir, faults, handle):
  import ray  # pylint: disable=g-import-not-at-top
  runtime_env = {'working_dir': repo_root(), 'excludes': _ray_excludes(results_dir)}
  owns = not ray.is_initialized()
  if owns:
    if address:
      ray.init(address=address, runtime_env=runtime_env, log_to_driver=True)
    else:
      ray.init(num_cpus=workers, runtime_env=runtime_env, include_dashboard=False)
  remote = ray.remote(num_cpus=1, max_retries=0)(_ray_group)
  refs = {remote.remote(group, faults): group for group in groups}
  try:
    while refs:
      done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
      for ref in done:
        group = refs.pop(ref)
        try:
          results = ray.get(ref)
        except Exception as e:  # pylint: disable=broad-except
          for spec in group:
            handle('failed', spec, f'Ray task failed: {type(e).__name__}: {e}')
          continue
        received = set()
        for result in results:
          received.add(result['run_id'])
          handle('result', result)
        for spec in group:
          if spec.run_id not in received:
            handle('failed', spec, 'Ray task returned no result for this run')
  except BaseException:
    for ref in refs:
      ray.cancel(ref, force=True)
    raise
  finally:
    if owns:
      ray.shutdown()


# --------------------------------------------------------------------------------------
# The driver.


@dataclasses.dataclass
class SweepResult:
  """What a sweep did.

  Attributes:
    results_dir: the output directory.
    skipped: run ids already finished before this sweep (left untouched).
    finished: run ids finished by this sweep.
    failed: run id -> error text.
    wall_time_s: the sweep's wall time.
    samples: training samples of the runs finished by this sweep.
  """
  results_dir: str
  skipped: List[str]
  finished: List[str]
  failed: Dict[str, str]
  wall_time_s: float
  samples: int

  @property
  def samples_per_s(self) -> float:
    """Training samples of finished runs per second of sweep wall time."""
    return self.samples / self.wall_time_s if self.wall_time_s > 0 else float('nan')


def run_sweep(config: SweepConfig, flags: Optional[Mapping[str, Any]] = None,
              faults: Optional[Mapping[str, str]] = None,
              log: Callable[[str], None] = None) -> SweepResult:
  """Runs the unfinished runs of a sweep and writes their files.

  Args:
    config: the sweep (from `make_config`).
    flags: flag values recorded in manifest.json.
    faults: test-only faults (see module docstring); None reads `HAND_SUITE_TEST_FAULT`.
    log: line logger; default prints above the progress bar.

  Returns:
    A `SweepResult`.

  Raises:
    SweepError: the results directory holds another experiment, or a bad fault hook.
    KeyboardInterrupt: after stopping the workers; finished runs are kept.
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  if faults is None:
    faults = parse_faults(os.environ.get(FAULT_ENV_VAR))
  start = time.time()
  prepare_manifest(config, flags, extra_versions=('ray',) if config.launcher == 'ray'
                   else ())
  specs = plan_runs(config)
  todo, skipped = [], []
  for spec in specs:
    if is_complete(os.path.join(config.results_dir, spec.rel_dir)):
      skipped.append(spec.run_id)
    else:
      todo.append(spec)
  bar = tqdm.tqdm(total=sum(s.total_steps for s in todo), unit='sample', unit_scale=True,
                  dynamic_ncols=True, smoothing=0.05, mininterval=1.0,
                  desc=f'runs 0/{len(todo)}')
  if log is None:
    log = lambda line: tqdm.tqdm.write(line, file=sys.stdout)  # pylint: disable=unnecessary-lambda-assignment
  log(f'results_dir: {config.results_dir}')
  log(f'{len(specs)} runs: {len(skipped)} finished earlier (kept), {len(todo)} to run, '
      f'launcher {config.launcher}, {config.workers} workers, group size '
      f'{config.group_size}')
  for run_id in skipped:
    log(f'skip {run_id}: finished earlier')
  counted = {spec.run_id: 0 for spec in todo}
  finished, failed = [], {}
  samples = [0]

  def handle(event, *args):
    if event == 'progress':
      run_id, n = args
      n = max(0, min(n, specs_by_id[run_id].total_steps - counted[run_id]))
      counted[run_id] += n
      bar.update(n)
      return
    if event == 'result':
      result = args[0]
      spec = specs_by_id[result['run_id']]
      if not result['ok']:
        handle('failed', spec, result['error'])
        return
      write_run(config.results_dir, spec, result['files'])
      s = result['summary']
      finished.append(spec.run_id)
      samples[0] += int(s['train_samples'])
      bar.update(spec.total_steps - counted[spec.run_id])
      counted[spec.run_id] = spec.total_steps
      log(f'done {spec.run_id}: final return {s["final_return"]:.4g}, '
          f'mean eval return {s["mean_eval_return"]:.4g} '
          f'({spec.eval_episodes} episodes), train {s["train_wall_time_s"]:.1f} s')
    elif event == 'failed':
      spec, error = args
      failed[spec.run_id] = error
      bar.total -= spec.total_steps - counted[spec.run_id]
      log(f'FAILED {spec.run_id}: {error.strip().splitlines()[-1] if error.strip() else error}')
    bar.set_description(f'runs {len(finished) + len(failed)}/{len(todo)}'
                        + (f' ({len(failed)} failed)' if failed else ''))
    bar.refresh()

  specs_by_id = {spec.run_id: spec for spec in todo}
  groups = group_runs(todo, config.group_size)
  for run_id in specs_by_id:
    prepare_run_dir(os.path.join(config.results_dir, specs_by_id[run_id].rel_dir))
  try:
    if groups and config.launcher == 'ray':
      _launch_ray(groups, config.workers, config.ray_address, config.results_dir,
                  dict(faults), handle)
    elif groups:
      _launch_local(groups, config.workers, dict(faults), handle)
  finally:
    bar.close()
  result = SweepResult(results_dir=config.results_dir, skipped=skipped, finished=finished,
                       failed=failed, wall_time_s=time.time() - start,
                       samples=samples[0])
  log(f'sweep: {len(finished)} runs finished, {len(failed)} failed, {len(skipped)} kept, '
      f'in {result.wall_time_s:.1f} s ({result.samples_per_s:.0f} training samples/s '
      'overall)')
  for run_id, error in failed.items():
    log(f'failed run {run_id}:\n{error.rstrip()}')
  return result


def run_analysis(results_dir: str, log: Callable[[str], None] = print) -> bool:
  """Runs `results.analyze.analyze(results_dir)` if that module exists.

  Args:
    results_dir: the sweep's directory.
    log: line logger.

  Returns:
    True if the analysis ran, False if the module is missing.
  """
  try:
    analyze = importlib.import_module('results.analyze')
  except ModuleNotFoundError as e:
    if e.name not in ('results', 'results.analyze'):
      raise
    log('analysis skipped: results/analyze.py is not available.')
    return False
  log(f'analysis: results.analyze.analyze({results_dir!r})')
  summary = analyze.analyze(results_dir)
  if isinstance(summary, dict) and summary.get('report'):
    log(f'analysis report: {summary["report"]}')
  return True
