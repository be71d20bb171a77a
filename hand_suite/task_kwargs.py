"""The task keyword arguments of the rolling tasks: their names, what is valid, the check.

`hand_suite.load(..., task_kwargs=...)` passes them to the factories of `tasks`
(`roll`, `roll_spring`, `roll_damped`), which check them here before building the
model: the task's own (`TASK_KWARGS`: hinge, ball, timing, initial noise, what the
policy sees of the ball) and the tactile sensor and input options of `sensing`
(`sensing.SENSOR_OPTIONS`, `sensing.INPUT_OPTIONS`). A bad name or value is one
`ValueError` line naming what is valid.
"""

import numpy as np

from hand_suite import sensing as sensing_lib

# What the policy sees of the ball: choice -> `ball.BallObservables` enabled (ours).
BALL_OBSERVABLES = {
    'all': ('position', 'velocity', 'angle', 'angular_velocity'),
    'none': (),
    'no_velocity': ('position', 'angle'),
    'angle': ('angle',),
}
BALL_OBSERVABLES_VALID = ('one of ' + ', '.join(repr(c) for c in BALL_OBSERVABLES)
                          + " (None = 'none')")

# The task_kwargs and what is valid for each (sensor and input options: sensing.py).
_KWARGS = {
    'hinge_stiffness': 'a number >= 0 (N*m/rad)',
    'hinge_damping': 'a number >= 0 (N*m*s/rad)',
    'hinge_springdamper': 'None or (time constant s, damping ratio), both > 0',
    'ball_mass': 'a number > 0 (kg)',
    'ball_radius': 'a number > 0 (m)',
    'ball_friction': 'a number >= 0 (sliding friction)',
    'control_timestep': 'a number > 0 (s), a multiple of physics_timestep',
    'physics_timestep': 'a number > 0 (s)',
    'time_limit': 'a number > 0 (s), a multiple of control_timestep',
    'init_noise': 'a number >= 0 (rad or m)',
    'hinge_init_noise': 'None (= init_noise) or a number >= 0 (rad)',
    'init_velocity_noise': 'a number >= 0 (rad/s or m/s)',
    'ball_observables': BALL_OBSERVABLES_VALID,
}
TASK_KWARGS = (tuple(_KWARGS) + tuple(sensing_lib.SENSOR_OPTIONS)
               + tuple(sensing_lib.INPUT_OPTIONS))


def check_task_kwargs(task_kwargs):
  """Validates task keyword arguments (the names in `TASK_KWARGS`).

  Args:
    task_kwargs: dict of name -> value.

  Raises:
    ValueError: in one line, for an unknown name (naming the valid ones) or
      a bad value (naming what is valid).
  """
  check_each(task_kwargs, TASK_KWARGS, _KWARGS, _valid)


def check_each(task_kwargs, names, described, valid, family=''):
  """Checks each task keyword argument of a task family on its own.

  The tactile sensor and input options are checked by their own classes and
  `ball_observables` by `ball_observable_names`; every other name by `valid`.

  Args:
    task_kwargs: dict of name -> value.
    names: the family's valid names.
    described: name -> what is valid, for the message.
    valid: valid(name, value) -> bool.
    family: e.g. ' for roll_authors', said after the unknown names.

  Raises:
    ValueError: in one line, for an unknown name (naming the valid ones) or a bad
      value (naming what is valid).
  """
  unknown = sorted(set(task_kwargs) - set(names))
  if unknown:
    raise ValueError(f'unknown task_kwargs {unknown}{family}; valid: sensing, random, '
                     f'{", ".join(names)}')
  for name, value in task_kwargs.items():
    if name in sensing_lib.SENSOR_OPTIONS:
      sensing_lib.SensorModel(**{name: value})
    elif name in sensing_lib.INPUT_OPTIONS:
      sensing_lib.TactileInput(**{name: value})
    elif name == 'ball_observables':
      ball_observable_names(value)
    elif not valid(name, value):
      raise ValueError(f'{name} must be {described[name]}, got {value!r}')


def ball_observable_names(choice):
  """The `ball.BallObservables` names a `ball_observables` choice enables.

  Args:
    choice: a key of `BALL_OBSERVABLES`, or None (= 'none').

  Returns:
    A tuple of observable names, in the ball's order.

  Raises:
    ValueError: an unknown choice (one line naming the valid ones).
  """
  if choice is None:
    choice = 'none'
  if not isinstance(choice, str) or choice not in BALL_OBSERVABLES:
    raise ValueError(f'ball_observables must be {_KWARGS["ball_observables"]}, '
                     f'got {choice!r}')
  return BALL_OBSERVABLES[choice]


def _valid(name, value):
  """Whether `value` is valid for the task_kwarg `name` of `_KWARGS` (not a tactile
  option nor `ball_observables`: `check_each` checks those)."""
  if name in ('hinge_springdamper', 'hinge_init_noise') and value is None:
    return True
  if name == 'hinge_springdamper':
    try:
      pair = tuple(value)
    except TypeError:
      return False
    return len(pair) == 2 and (pair == (0, 0) or all(
        _number(v) and v > 0 for v in pair))
  if not _number(value):
    return False
  if name in ('ball_mass', 'ball_radius', 'control_timestep',
              'physics_timestep', 'time_limit'):
    return value > 0
  return value >= 0


def _number(value):
  return (isinstance(value, (int, float, np.number))
          and not isinstance(value, bool) and bool(np.isfinite(value)))
