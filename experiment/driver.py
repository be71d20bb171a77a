"""The driver: check, plan, launch, write each run as it arrives, show one progress bar.

`run_sweep(config)` is the public entry (run_experiment.py and the benchmarks call it).
Before any work it checks the results directory and its manifest, the status of every
planned run (`layout.run_status`; an ambiguous run directory stops the sweep with a
message naming it) and builds each condition's env once. Finished runs are kept
untouched; a planned group with an unfinished member is trained again with all its
members, so its results equal an uninterrupted sweep's on the same machine, and only
the unfinished members are written.
"""

import dataclasses
import os
import sys
import time
from typing import Any, Callable, Dict, List, Mapping, Optional

from experiment import faults as faults_lib
from experiment import launchers
from experiment import layout
from experiment import manifest
from experiment import worker
from experiment.config import RunSpec
from experiment.config import SweepConfig
from experiment.config import SweepError
from experiment.config import plan_groups
from experiment.config import plan_runs


@dataclasses.dataclass
class SweepResult:
  """What a sweep did.

  Attributes:
    results_dir: the output directory.
    skipped: run ids finished before this sweep (left untouched).
    finished: run ids finished and written by this sweep.
    failed: run id -> error text (runs neither finished earlier nor written now).
    wall_time_s: the sweep's wall time.
    samples: training samples of the runs written by this sweep.
    write_error: the first error writing a run (disk full, permission), or None; the
      sweep starts no new work after it.
  """
  results_dir: str
  skipped: List[str]
  finished: List[str]
  failed: Dict[str, str]
  wall_time_s: float
  samples: int
  write_error: Optional[str] = None

  @property
  def samples_per_s(self) -> float:
    """Training samples written per second of sweep wall time."""
    return self.samples / self.wall_time_s if self.wall_time_s > 0 else float('nan')


def check_finished_run(spec: RunSpec, path: str) -> None:
  """Refuses a finished run directory whose config.json is not the planned run's.

  Raises:
    SweepError: naming the path and the differing fields.
  """
  cfg = layout.read_config(path)
  seeds = cfg.get('seeds') or dict(agent=cfg.get('seed'), env=cfg.get('env_seed'),
                                   eval=cfg.get('eval_env_seed'))
  recorded = dict(sensing=cfg.get('sensing'), total_steps=cfg.get('total_steps'),
                  seed=seeds.get('agent'), env_seed=seeds.get('env'))
  planned = dict(sensing=spec.sensing, total_steps=spec.total_steps, seed=spec.seed,
                 env_seed=spec.env_seed)
  diffs = [f'{k}: recorded {recorded[k]!r}, planned {planned[k]!r}'
           for k in planned if recorded[k] != planned[k]]
  if diffs:
    raise SweepError(f'run directory {path} holds another run ({"; ".join(diffs)}); move '
                     'it away or use another --results_dir.')


def preflight(config: SweepConfig):
  """Checks everything a sweep needs before it writes or trains anything.

  Returns:
    (existing manifest or None, all planned specs, finished run ids, tasks to launch,
    {(condition, sensing): control steps per episode}).

  Raises:
    SweepError, LayoutError: with a one-line message naming the path or setting.
  """
  old = manifest.check(config)
  specs = plan_runs(config)
  finished = set()
  for spec in specs:
    path = spec.run_dir(config.results_dir)
    if layout.run_status(path) == 'finished':
      check_finished_run(spec, path)
      finished.add(spec.run_id)
  tasks = []
  for group in plan_groups(specs):
    needed = [s.run_id for s in group if s.run_id not in finished]
    if needed:
      tasks.append(launchers.Task(specs=group, needed=needed))
  episode_steps = {}
  for task in tasks:
    spec = task.specs[0]
    key = (spec.condition, spec.sensing)
    if key not in episode_steps:
      episode_steps[key] = worker.check_condition(
          spec.domain, spec.task, dict(spec.task_kwargs), spec.sensing, spec.condition)
      if spec.total_steps < episode_steps[key]:
        raise SweepError(
            f'--total_steps={spec.total_steps} is shorter than one episode of '
            f'{spec.condition} ({episode_steps[key]} steps): no training episode would '
            'finish; use at least one episode.')
  return old, specs, finished, tasks, episode_steps


def run_sweep(config: SweepConfig, flags: Optional[Mapping[str, Any]] = None,
              faults: Optional[Mapping[str, str]] = None,
              log: Optional[Callable[[str], None]] = None,
              on_progress: Optional[Callable[[Dict[str, Any]], None]] = None
              ) -> SweepResult:
  """Runs the unfinished runs of a sweep and writes each one as soon as it finishes.

  Args:
    config: the sweep (from `config.make_config`).
    flags: flag values recorded in manifest.json.
    faults: test-only faults (experiment.faults); None reads `HAND_SUITE_TEST_FAULT`.
    log: line logger; default prints above the progress bar.
    on_progress: called with the bar's `format_dict` (n, total, elapsed, rate, ...)
      after every update.

  Returns:
    A `SweepResult`.

  Raises:
    SweepError, LayoutError: before any work, for an unusable results directory, a
      clashing experiment, an ambiguous run directory or an unusable condition.
    KeyboardInterrupt: after stopping the workers; written runs are kept.
  """
  import tqdm  # pylint: disable=g-import-not-at-top
  start = time.time()
  if faults is None:
    faults = faults_lib.parse_faults(os.environ.get(faults_lib.FAULT_ENV_VAR))
  old, specs, done_before, tasks, episode_steps = preflight(config)
  if log is None:
    log = lambda line: tqdm.tqdm.write(line, file=sys.stdout)  # pylint: disable=unnecessary-lambda-assignment
  if old is not None:
    for line in manifest.differences_from_recorded(old):
      log(f'warning: this machine differs from the one recorded in the manifest ({line}); '
          'results depend on CPU and library versions.')
  try:
    manifest.write(config, old, flags)
  except OSError as e:
    raise SweepError(f'cannot write {os.path.join(config.results_dir, layout.MANIFEST)}: '
                     f'{e.strerror or e}.') from e
  skipped = [s.run_id for s in specs if s.run_id in done_before]
  needed = {r: t for t in tasks for r in t.needed}
  by_id = {s.run_id: s for t in tasks for s in t.specs}
  planned = {}
  for task in tasks:
    spec = task.specs[0]
    evaluation = spec.eval_episodes * episode_steps[(spec.condition, spec.sensing)]
    for s in task.specs:
      planned[s.run_id] = s.total_steps + (evaluation if s.run_id in needed else 0)
  log(f'results_dir: {config.results_dir}')
  extra = sum(len(t.specs) - len(t.needed) for t in tasks)
  log(f'{len(specs)} runs: {len(skipped)} finished earlier (kept), {len(needed)} to run'
      + (f' ({extra} finished members retrained only to keep their groups)' if extra
         else '') + f'; launcher {config.launcher}, '
      f'{config.workers or "one per cluster CPU"} workers, group '
      f'size {config.group_size}')
  for run_id in skipped:
    log(f'skip {run_id}: finished earlier')
  bar = tqdm.tqdm(total=sum(planned.values()), unit='sample', unit_scale=True,
                  dynamic_ncols=True, smoothing=0, mininterval=1.0,
                  desc=f'runs 0/{len(needed)}', file=sys.stderr)
  counted = dict.fromkeys(planned, 0)
  resolved = {}  # run_id -> 'finished' | 'composition' | 'failed'
  finished, failed, samples = [], {}, [0]
  state = dict(write_error=None, timed=False)

  def advance(n):
    bar.update(n)
    if on_progress is not None:
      on_progress(dict(bar.format_dict))

  def fail(run_id, error):
    resolved[run_id] = 'failed'
    failed[run_id] = error
    lines = error.strip().splitlines()
    log(f'FAILED {run_id}: {lines[-1] if lines else error}')

  def handle(event):
    kind = event[0]
    if kind == 'progress':
      _, counts, seconds = event
      if seconds is not None and not state['timed']:
        # Time the rate from the start of training, not of the sweep: worker start-up
        # and compilation would otherwise inflate the first estimates of the ETA.
        bar.start_t = max(bar.start_t, time.time() - float(seconds))
        state['timed'] = True
      total = 0
      for run_id, n in counts.items():
        n = max(0, min(int(n), planned[run_id] - counted[run_id]))
        counted[run_id] += n
        total += n
      advance(total)
      return
    if kind == 'result':
      result = event[1]
      run_id = result['run_id']
      path = by_id[run_id].run_dir(config.results_dir)
      try:
        layout.write_run(path, result['files'])
      except OSError as e:
        message = f'cannot write {path}: {e.strerror or e}'
        state['write_error'] = state['write_error'] or message
        fail(run_id, message)
      except layout.LayoutError as e:
        fail(run_id, str(e))
      else:
        resolved[run_id] = 'finished'
        finished.append(run_id)
        s = result['summary']
        samples[0] += int(s['train_samples'])
        log(f'done {run_id}: final return {s["final_return"]:.4g}, mean eval return '
            f'{s["mean_eval_return"]:.4g}, train {s["train_wall_time_s"]:.1f} s')
        advance(planned[run_id] - counted[run_id])
        counted[run_id] = planned[run_id]
    elif kind == 'failure':
      fail(event[1], event[2])
    elif kind == 'composition':
      resolved[event[1]] = 'composition'
    elif kind == 'group_end':
      _, task, error = event
      for spec in task.specs:
        run_id = spec.run_id
        if run_id in needed and run_id not in resolved:
          fail(run_id, error or 'the worker returned no result for this run')
        remaining = planned[run_id] - counted[run_id]
        counted[run_id] = planned[run_id]
        if resolved.get(run_id) in ('finished', 'composition'):
          advance(remaining)
        else:
          bar.total -= remaining
    bar.set_description(f'runs {len(finished) + len(failed)}/{len(needed)}'
                        + (f' ({len(failed)} failed)' if failed else ''))
    bar.refresh()

  stopped = lambda: state['write_error'] is not None  # pylint: disable=unnecessary-lambda-assignment
  interrupted = True
  try:
    if tasks and config.launcher == 'ray':
      launchers.launch_ray(tasks, config.workers, config.ray_address, config.results_dir,
                           faults, handle, stopped)
    elif tasks:
      launchers.launch_local(tasks, config.workers, faults, handle, stopped)
    interrupted = False
  finally:
    bar.close()
    try:
      manifest.record_end(config.results_dir, time.time() - start, len(finished),
                          len(failed), samples[0], interrupted)
    except (OSError, ValueError, KeyError, IndexError) as e:
      log(f'warning: could not record the end of this sweep in its manifest: {e}')
  for run_id in needed:
    if run_id not in resolved:
      failed[run_id] = 'not started: the sweep stopped after a write error'
  result = SweepResult(results_dir=config.results_dir, skipped=skipped, finished=finished,
                       failed=failed, wall_time_s=time.time() - start,
                       samples=samples[0], write_error=state['write_error'])
  log(f'sweep: {len(finished)} runs finished, {len(failed)} failed, {len(skipped)} kept, '
      f'in {result.wall_time_s:.1f} s ({result.samples_per_s:.0f} training samples/s '
      'overall)')
  for run_id, error in failed.items():
    log(f'failed run {run_id}:\n{error.rstrip()}')
  return result

