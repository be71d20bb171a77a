"""Test-only fault injection, so the tests can make real runs fail in real workers.

The worker's group runner calls `inject` once, on the events it hands back; nothing
else in the package knows of faults. The environment variable `HAND_SUITE_TEST_FAULT`
(which local worker processes and a local Ray's workers inherit from the driver) is a
comma list of `<condition>/<sensing>/<k>:<kind>`, e.g. `roll/none/1:raise,roll/none/2:exit`:

- `raise`: the group's training raises `InjectedFault` at its first progress report
  (after its first update) while that run is a member, so the worker retries the other
  members alone, as after any failure, and that run fails;
- `exit`: the worker process that holds the run ends at once, with exit code 3, before
  training;
- `stall`: the worker waits (up to `STALL_SECONDS`) before it hands back that run's
  result, so a test can interrupt a sweep between two runs of one group (their
  evaluation is batched, so they finish together).

Not for normal use.
"""

import os
import time
from typing import Any, Callable, Collection, Dict, Optional

from experiment import events
from experiment.config import SweepError
from experiment.config import split_list

FAULT_ENV_VAR = 'HAND_SUITE_TEST_FAULT'
FAULT_KINDS = ('raise', 'exit', 'stall')
FAULT_EXIT_CODE = 3
STALL_SECONDS = 600


class InjectedFault(OSError):
  """The error of fault kind 'raise': one from outside the run, as a lost disk would
  raise, so the run's failure may pass on a rerun (without the fault, it does)."""


def parse(text: Optional[str]) -> Dict[str, str]:
  """Parses the fault list.

  Args:
    text: e.g. 'roll/none/1:raise,roll/force/0:exit', or None/empty.

  Returns:
    A dict run_id -> fault kind.

  Raises:
    SweepError: a malformed entry or an unknown kind.
  """
  faults = {}
  for item in split_list(text):
    run_id, sep, kind = item.rpartition(':')
    if not sep or kind not in FAULT_KINDS or run_id.count('/') != 2:
      raise SweepError(f'Bad {FAULT_ENV_VAR} entry {item!r}: expected '
                       f'<condition>/<sensing>/<k>:<{"|".join(FAULT_KINDS)}>.')
    faults[run_id] = kind
  return faults


def inject(needed: Collection[str], emit: Callable[[Any], None]) -> Callable[[Any], None]:
  """Applies the faults `HAND_SUITE_TEST_FAULT` sets on a group's needed runs.

  Args:
    needed: the run ids the group trains to hand back.
    emit: the group's event sink.

  Returns:
    `emit` itself when no needed run has a fault; else `emit` wrapped so that it
    raises or stalls as the faults say. An 'exit' fault ends the process here.
  """
  faults = {r: k for r, k in parse(os.environ.get(FAULT_ENV_VAR)).items() if r in needed}
  if not faults:
    return emit
  if 'exit' in faults.values():
    os._exit(FAULT_EXIT_CODE)  # pylint: disable=protected-access

  def faulty(event):
    if isinstance(event, events.Progress):
      for run_id in event.samples:
        if faults.get(run_id) == 'raise':
          raise InjectedFault(f'test fault injected into run {run_id} ({FAULT_ENV_VAR})')
    if isinstance(event, events.Result) and faults.get(event.run_id) == 'stall':
      time.sleep(STALL_SECONDS)
    emit(event)
  return faulty
