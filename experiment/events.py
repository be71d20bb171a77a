"""What a worker reports to the driver, and the launchers' word that a group ended.

Workers compute everything and hand back events holding bytes; only the driver writes
files, so a Ray cluster needs no shared filesystem. A group's events, in the order
they occur: `Progress` after every update of its training and every evaluation
episode; then, per member, a `Result`, a `Failure` or a `Composition`. The launcher
then sends `GroupEnd`. Every event pickles (local pipes and Ray carry them).
"""

import dataclasses
from typing import Any, Dict, Mapping, Optional, Tuple, Union


@dataclasses.dataclass(frozen=True)
class Progress:
  """Samples done since the group's previous `Progress`, per run.

  Attributes:
    samples: {run_id: training or evaluation samples}.
    seconds: seconds since the group's training started (training updates), or None
      (evaluation episodes).
  """
  samples: Mapping[str, int]
  seconds: Optional[float] = None


@dataclasses.dataclass(frozen=True)
class Result:
  """A finished run: its files, to be written by the driver.

  Attributes:
    run_id: `<condition>/<sensing>/<k>`.
    files: file name -> contents (bytes or str), as `layout.write_run` takes them.
    summary: final_return, mean_eval_return, train_samples, train_wall_time_s, ...
      (also in its config.json).
  """
  run_id: str
  files: Mapping[str, Union[bytes, str]]
  summary: Dict[str, Any]


@dataclasses.dataclass(frozen=True)
class Failure:
  """A run that failed.

  Attributes:
    run_id: the run.
    error: the traceback (for failures.log).
    line: one line for the log (`worker.describe_failure`).
    repeats: whether a rerun with the same settings would fail again.
  """
  run_id: str
  error: str
  line: Optional[str] = None
  repeats: bool = False


@dataclasses.dataclass(frozen=True)
class Composition:
  """A member trained only so that its group keeps its planned composition (it
  finished earlier and is not written again)."""
  run_id: str


@dataclasses.dataclass(frozen=True)
class GroupEnd:
  """A launched group ended (sent by the launcher, after the group's own events).

  Attributes:
    run_ids: the group's members.
    error: None, or one line for why it ended early (a dead worker process, a
      failed Ray task); its members without a result fail with it.
  """
  run_ids: Tuple[str, ...]
  error: Optional[str] = None


@dataclasses.dataclass(frozen=True)
class Crash:
  """The group runner itself raised (between a worker and its launcher only).

  Attributes:
    traceback: its traceback.
  """
  traceback: str


Event = Union[Progress, Result, Failure, Composition, GroupEnd]
