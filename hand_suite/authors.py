"""`roll_authors`: the authors' published configuration, one sensing level per model file.

The authors' code (github rominamir/sensorylevel, commit 52b379e; paths below are
under `SensoryLevel/`) trains its three sensing levels on three model files, through
the env classes `HandEnvRot{0,1,2}ver2` (`Models/HandManipulate.py:367-632`),
registered as `HandManipulate-v10..v12` (`Models/__init__.py:336-368`) and made by
`Experiments/handtest_rot_pool_train_withMC-ver2.py:26`:

    level  file                                   palm motor       ball z ratio  sensors
    none   Models/hand0_3tendon_ball_rot-v0.xml   yes (line 319)   1 (line 187)  none
    touch  Models/hand0_3tendon_ball_rot-v1.xml   yes (line 319)   1 (line 187)  3 touch (339-341)
    force  Models/hand0_3tendon_ball_rot-v2.xml   no (319, a comment)  2.5 (line 187)  3 force (345-347)

Every env class's `_get_obs` returns `qpos` and `qvel` only; the `sensordata` lines
are comments (`HandManipulate.py:425, 431`, `514, 520`, `603, 609`). **No level
observes a tactile reading.** So in this family a level builds the physics of its
file and observes what the authors' env observed: every joint position and velocity,
flat, in MuJoCo's order (`qpos`, `qvel`: the palm slide, the six finger hinges, the
ball's three slides and its hinge), with a tactile observable only if
`observe_tactile=True` (ours: the project's pad sensors of the level's kind). v0 and
v1 are the same physics (v1 only adds sensors that nothing reads); v2 drops the palm
motor and has a ball z damping ratio of 2.5 instead of 1. Each difference is a task
keyword, so a sweep can take the files apart (`palm_slide`, `palm_motor`,
`ball_z_damping_ratio`, `observe_tactile`). `ball_observables` (as in the clean
family) drops the ball's joints from `qpos` and `qvel`; with `observe_tactile=True`
the sensor options and `tactile_scale`, `tactile_transform` act on the readings.

The palm motor. v0 and v1 declare `<motor name="slider" gear="4000" joint="palm"/>`
(line 319) without ctrlrange or ctrllimited. The files' `<default>` holds
`<muscle ctrllimited="true" ctrlrange="0 1" .../>` (line 26), and MuJoCo keeps one
actuator default per class that every actuator element in `<default>` writes, so the
motor inherits ctrllimited and the range 0..1 (MuJoCo's documentation,
github google-deepmind/mujoco at 1f7eaae, `doc/modeling.rst:550-559`; its parser at
1913a02, `src/xml/xml_native_reader.cc:1763-1770, 2415-2430, 1351-1361, 1422-1431`;
MuJoCo 4.0.1 compiles the file so). gym's `MujocoEnv` of the authors' time takes the
action space from `model.actuator_ctrlrange` (github openai/gym 0.12.1,
`gym/envs/mujoco/mujoco_env.py:47-50`; 0.14.0, `:72-76`), and stable-baselines' PPO1
samples a Gaussian in that space and clips the sample to it before `env.step`
(hill-a/stable-baselines v2.7.0, `stable_baselines/trpo_mpi/utils.py:60, 90, 93-96,
102`). So in the none and touch levels the first of 10 actions drives the hand's
slide up with 0..4000 N against the hand's weight (186 kg, 1826 N): `palm_motor='live'`,
the default. `palm_motor='dead'` is the other reading, an actuator without limits,
whose gym bounds would be MuJoCo's (0, 0): the dimension is sampled and clipped to 0.
The force level has 9 actions.

This env does what gym's and PPO1's did between them: its action spec is
`actuator_ctrlrange` (gym's rule; the muscles' [0, 1] and the motor's [0, 1] or
[0, 0]) and it clips every action to it (PPO1's clip; MuJoCo clamps the limited
actuators too). Reset as `HandManipulate.py:434-446`: every qpos = the model's
reference + uniform(±0.1), not clipped to the joint ranges, every qvel = 0.1 × a
standard normal (the uniform draws first, from the env's `random_state`). Reward:
the hinge angle's change over the control step / the control timestep
(`HandManipulate.py:394-399`, with `qpos[10]`, the ball hinge). Timing: physics
0.01 s × gym's `frame_skip` 5 = 0.05 s control steps, 1000 steps (gym's
`max_episode_steps`), so 50 s episodes; `control_timestep`, `physics_timestep` and
`time_limit` change it. The episode ends at the limit only (discount 1).

What stays the project's (docs/model.md has the list): the finger and tendon
geometry and the muscles' length ranges (the files' `range="0 3.14"` and
`lengthrange="0 5"`, lines 26, 320-334, are not reproduced), the muscle order within
a finger, the friction of the proximal phalanges, the sensor sites, and the floor
(line 42, out of reach). Masses follow the files: the ball (1.85 kg) and, through
`pad_mass`, each distal link, so the hand on its slide weighs what the files' does.
"""

import collections
import dataclasses
import math

from dm_control.composer.observation import observable
from dm_env import specs
import numpy as np

from hand_suite import ball as ball_lib
from hand_suite import hand as hand_lib
from hand_suite import sensing as sensing_lib
from hand_suite import task_kwargs as task_kwargs_lib
from hand_suite import tasks

# The three files' shared numbers (`Models/hand0_3tendon_ball_rot-v{0,1,2}.xml`, the
# same line in all three unless said).
PHYSICS_TIMESTEP = 0.01        # s, <option timestep> (line 14)
SOLVER_ITERATIONS = 50         # <option iterations> (line 14); solver Newton, gravity -9.8 z
SOLVER_TOLERANCE = 1e-10       # <option tolerance> (line 14)
FRAME_SKIP = 5                 # gym's frame_skip (HandManipulate.py:388, 477, 566)
CONTROL_TIMESTEP = PHYSICS_TIMESTEP * FRAME_SKIP   # s, 0.05
EPISODE_STEPS = 1000           # max_episode_steps (Models/__init__.py:343, 354, 365)
TIME_LIMIT = EPISODE_STEPS * CONTROL_TIMESTEP      # s, 50
PALM_SLIDE_RANGE = (0.0, 5.0)  # m, joint "palm": slide along z, range 0..5 (line 47)
PALM_SPRINGDAMPER = (0.05, 5.0)  # s, damping ratio (line 47)
PALM_FRICTIONLOSS = 10.0       # N, the default class's joint frictionloss (line 25)
PALM_MOTOR_GEAR = 4000.0       # N per unit control, motor "slider" (v0, v1 line 319)
PALM_MOTOR_RANGE = (0.0, 1.0)  # inherited from <muscle ctrlrange="0 1"> (line 26); see above
BALL_MASS = 1.85               # kg (line 183)
BALL_FRICTION = (2.0, 0.001, 0.001)  # sliding, torsional, rolling (line 183)
BALL_SLIDE_TIME_CONSTANT = 0.09  # s, rootx, rooty, rootz springdamper (lines 185-187)
BALL_XY_DAMPING_RATIO = 2.0    # rootx, rooty springdamper "0.09 2" (lines 185, 186)
BALL_SLIDE_FRICTIONLOSS = 1.0  # N, rootx, rooty, rootz (lines 185-187)
HINGE_SPRINGDAMPER = (0.9, 1.0)  # s, ratio: roty (v0, v1 line 190; v2 line 188)
RESET_NOISE_SCALE = 0.1        # HandManipulate.py:374, 463, 552
DENSITY = 1000.0               # kg/m^3, MuJoCo's default (inertiafromgeom, line 10)
# Each file's distal phalanx is one capsule 0.55 long (L1 line 98, L22 126, L32 165);
# ours is a 0.30 capsule (with both end caps) and the pad: the pad carries the rest.
PAD_MASS = DENSITY * math.pi * 0.045 ** 2 * 0.25   # kg, ~1.59

MOTOR_CHOICES = (None, 'live', 'dead')


@dataclasses.dataclass(frozen=True)
class File:
  """What one sensing level's model file sets, where the files differ."""
  name: str                    # under SensoryLevel/Models/
  palm_motor: str              # 'live' or None (absent)
  ball_z_damping_ratio: float  # rootz springdamper ratio (line 187)
  sensors: str                 # the file's sensors (read by nothing), or ''


FILES = {
    'none': File('hand0_3tendon_ball_rot-v0.xml', 'live', 1.0, ''),
    'touch': File('hand0_3tendon_ball_rot-v1.xml', 'live', 1.0, 'touch'),
    'force': File('hand0_3tendon_ball_rot-v2.xml', None, 2.5, 'force'),
}
LEVELS = tuple(FILES)
TASKS = ('roll_authors',)

# The family's task_kwargs and what is valid for each (besides sensing, random;
# the sensor options of `sensing.SENSOR_OPTIONS` with observe_tactile=True).
_KWARGS = {
    'palm_slide': 'True or False',
    'palm_motor': "None ('none'), 'live' or 'dead'",
    'ball_z_damping_ratio': 'a number > 0',
    'observe_tactile': 'True or False',
    'control_timestep': 'a number > 0 (s), a multiple of physics_timestep',
    'physics_timestep': 'a number > 0 (s)',
    'time_limit': 'a number > 0 (s), a multiple of control_timestep',
    'reset_noise_scale': 'a number >= 0 (rad or m; rad/s or m/s)',
    'ball_observables': tasks.BALL_OBSERVABLES_VALID,
}
# Options that act on the tactile observation (valid only with observe_tactile=True).
TACTILE_OPTIONS = tuple(sensing_lib.SENSOR_OPTIONS) + tuple(sensing_lib.INPUT_OPTIONS)
TASK_KWARGS = tuple(_KWARGS) + TACTILE_OPTIONS


@tasks.SUITE.add('authors')
def roll_authors(sensing='none', random=None, environment_kwargs=None, **task_kwargs):
  """Task 1 as the authors' published code ran it: each level its own model file.

  Args:
    sensing: 'none', 'touch' or 'force': the file (v0, v1, v2) whose physics to build.
    random: seed or RandomState of the environment.
    environment_kwargs: extra `composer.Environment` arguments.
    **task_kwargs: any of `TASK_KWARGS` (see `check_task_kwargs`); each overrides
      what the level's file sets.

  Returns:
    A `HandEnvironment`.

  Raises:
    ValueError: an unknown level, name or bad value (one line naming what is valid).
  """
  check_level(sensing)
  check_task_kwargs(task_kwargs)
  kw = resolve(sensing, task_kwargs)
  sensor_model = sensing_lib.SensorModel(
      **{k: v for k, v in task_kwargs.items() if k in sensing_lib.SENSOR_OPTIONS})
  tactile_input = sensing_lib.TactileInput(
      **{k: v for k, v in task_kwargs.items() if k in sensing_lib.INPUT_OPTIONS})
  task = AuthorsRoll(
      sensing=sensing,
      hand=file_hand(kw['palm_slide'], kw['palm_motor']),
      ball=file_ball(kw['ball_z_damping_ratio']),
      control_timestep=kw['control_timestep'], physics_timestep=kw['physics_timestep'],
      time_limit=kw['time_limit'], reset_noise_scale=kw['reset_noise_scale'],
      observe_tactile=kw['observe_tactile'], sensor_model=sensor_model,
      tactile_input=tactile_input, ball_observables=kw['ball_observables'])
  return tasks.make_environment(task, random, environment_kwargs)


def check_level(level):
  """Raises ValueError (one line) unless `level` is one of `LEVELS`."""
  if level not in LEVELS:
    raise ValueError(f'unknown sensing level {level!r} for roll_authors (one per model '
                     f'file); valid levels: {", ".join(LEVELS)}')


def check_task_kwargs(task_kwargs):
  """Validates this family's task keyword arguments (the names in `TASK_KWARGS`).

  Args:
    task_kwargs: dict of name -> value (without sensing and random).

  Raises:
    ValueError: in one line, for an unknown name (naming the valid ones), a bad
      value (naming what is valid), or a combination that cannot be built.
  """
  task_kwargs_lib.check_each(task_kwargs, TASK_KWARGS, _KWARGS, _valid, ' for roll_authors')
  sensor = sorted(set(task_kwargs) & set(TACTILE_OPTIONS))
  if sensor and not task_kwargs.get('observe_tactile', False):
    raise ValueError(f'{", ".join(sensor)} acts on tactile observations: pass '
                     'observe_tactile=True as well (roll_authors observes none by default)')
  if task_kwargs.get('palm_slide') is False and _motor(task_kwargs.get('palm_motor')):
    raise ValueError(f'palm_motor={task_kwargs["palm_motor"]!r} drives the palm slide: '
                     'it needs palm_slide=True')


def resolve(level, task_kwargs):
  """The level's file settings with `task_kwargs` over them (validated first).

  Args:
    level: one of `LEVELS`.
    task_kwargs: dict of this family's task keyword arguments.

  Returns:
    A dict with every name of `_KWARGS`; `palm_motor` is None, 'live' or 'dead'.
  """
  f = FILES[level]
  kw = dict(palm_slide=True, palm_motor=f.palm_motor,
            ball_z_damping_ratio=f.ball_z_damping_ratio, observe_tactile=False,
            control_timestep=CONTROL_TIMESTEP, physics_timestep=PHYSICS_TIMESTEP,
            time_limit=TIME_LIMIT, reset_noise_scale=RESET_NOISE_SCALE,
            ball_observables='all')
  if task_kwargs.get('palm_slide') is False and 'palm_motor' not in task_kwargs:
    kw['palm_motor'] = None   # no slide, no motor on it
  kw.update({k: v for k, v in task_kwargs.items() if k in _KWARGS})
  kw['palm_motor'] = _motor(kw['palm_motor'])
  return kw


def file_hand(palm_slide=True, palm_motor='live'):
  """The hand of the files: palm on its slide, the motor, the distal masses.

  Args:
    palm_slide: put the palm (and the fingers) on the files' z slide.
    palm_motor: None, 'live' (control 0..1, as MuJoCo compiles the files) or 'dead'
      (an actuator without limits: gym's bounds (0, 0)).

  Returns:
    A `hand.Hand`.
  """
  palm_motor = _motor(palm_motor)
  slide = {}
  if palm_slide:
    slide = dict(palm_slide_range=PALM_SLIDE_RANGE, palm_springdamper=PALM_SPRINGDAMPER,
                 palm_frictionloss=PALM_FRICTIONLOSS)
  if palm_motor:
    slide.update(palm_motor_gear=PALM_MOTOR_GEAR,
                 palm_motor_ctrlrange=PALM_MOTOR_RANGE if palm_motor == 'live' else None)
  return hand_lib.Hand(pad_mass=PAD_MASS, **slide)


def file_ball(ball_z_damping_ratio=1.0):
  """The ball of the files (1.85 kg, slide ratios 2, 2, z; frictionloss 1; hinge springdamper)."""
  return ball_lib.Ball(
      mass=BALL_MASS, friction=BALL_FRICTION,
      slide_time_constant=BALL_SLIDE_TIME_CONSTANT,
      slide_damping_ratio=(BALL_XY_DAMPING_RATIO, BALL_XY_DAMPING_RATIO,
                           ball_z_damping_ratio),
      slide_frictionloss=BALL_SLIDE_FRICTIONLOSS, hinge_springdamper=HINGE_SPRINGDAMPER)


class AuthorsRoll(tasks.Roll):
  """`tasks.Roll` with the authors' observation, action space, solver and reset."""

  def __init__(self, sensing='none', hand=None, ball=None,
               control_timestep=CONTROL_TIMESTEP, physics_timestep=PHYSICS_TIMESTEP,
               time_limit=TIME_LIMIT, reset_noise_scale=RESET_NOISE_SCALE,
               observe_tactile=False, sensor_model=None, tactile_input=None,
               ball_observables='all'):
    """Builds the task.

    Args:
      sensing: 'none', 'touch' or 'force' (the level's label; its tactile channel
        is observed only with `observe_tactile`).
      hand: a `hand.Hand`; None for the level's file hand (`file_hand`).
      ball: a `ball.Ball`; None for the level's file ball (`file_ball`).
      control_timestep: agent step (s).
      physics_timestep: MuJoCo step (s); must divide `control_timestep`.
      time_limit: episode length (s), a multiple of `control_timestep`.
      reset_noise_scale: half-width of the uniform qpos draw and standard deviation
        of the normal qvel draw at reset.
      observe_tactile: add the level's tactile observable (our pad sensors).
      sensor_model: a `sensing.SensorModel` for that observable; None for ideal.
      tactile_input: a `sensing.TactileInput` (that observable's scaling for the
        learner); None for none.
      ball_observables: which of the ball's joints `qpos` and `qvel` include, a key
        of `tasks.BALL_OBSERVABLES`: 'all' (the files), 'none' (the hand's joints
        only), 'no_velocity' (the ball's positions, not its velocities) or 'angle'
        (the hinge's position alone). The hand's joints are always observed.

    Raises:
      ValueError: for an unknown level, inconsistent timesteps or a negative noise.
    """
    check_level(sensing)
    if not reset_noise_scale >= 0:
      raise ValueError(f'reset_noise_scale must be >= 0, got {reset_noise_scale}')
    f = FILES[sensing]
    super().__init__(
        sensing=sensing,
        hand=hand if hand is not None else file_hand(palm_motor=f.palm_motor),
        ball=ball if ball is not None else file_ball(f.ball_z_damping_ratio),
        control_timestep=control_timestep, physics_timestep=physics_timestep,
        time_limit=time_limit, init_noise=reset_noise_scale,
        init_velocity_noise=reset_noise_scale, sensor_model=sensor_model,
        tactile_input=tactile_input, ball_observables=ball_observables)
    self.root_entity.mjcf_model.option.set_attributes(
        iterations=SOLVER_ITERATIONS, tolerance=SOLVER_TOLERANCE)
    self._reset_noise_scale = float(reset_noise_scale)
    self._observe_tactile = bool(observe_tactile)
    for entity in self.root_entity.iter_entities():
      for obs in entity.observables.as_dict().values():
        obs.enabled = False
    kind = sensing_lib.channel(sensing)
    if observe_tactile and kind:
      for finger in self.hand.fingers:
        getattr(finger.observables, kind).enabled = True
    # Every joint of the model, in model order (checked after compile); the
    # observed ones are these less the ball's joints `ball_observables` hides.
    self._joints = tuple(self.root_entity.mjcf_model.find_all('joint'))
    shown = tasks.ball_observable_names(ball_observables)
    ball = self.ball
    hidden_pos = (() if 'position' in shown else ball.slides) + (
        () if 'angle' in shown else (ball.hinge,))
    hidden_vel = (() if 'velocity' in shown else ball.slides) + (
        () if 'angular_velocity' in shown else (ball.hinge,))
    self._task_observables = collections.OrderedDict(
        qpos=observable.MJCFFeature(
            'qpos', [j for j in self._joints if j not in hidden_pos]),
        qvel=observable.MJCFFeature(
            'qvel', [j for j in self._joints if j not in hidden_vel]))
    for obs in self._task_observables.values():
      obs.enabled = True
    self._low = self._high = None

  @property
  def task_observables(self):
    """`qpos` and `qvel`: the observed joints' positions and velocities, model order."""
    return self._task_observables

  @property
  def observe_tactile(self):
    return self._observe_tactile

  @property
  def reset_noise_scale(self):
    return self._reset_noise_scale

  def _check_actuators(self, physics):
    """The palm motor, if any, first (as in the files), then the hand's 9 muscles."""
    motor = [self.hand.palm_motor] if self.hand.palm_motor is not None else []
    ids = list(physics.bind(motor + list(self.hand.actuators)).element_id)
    if ids != list(range(physics.model.nu)):
      raise RuntimeError('the palm motor (if any) and the hand\'s muscles must be the '
                         f'only actuators of the model, in that order; got ids {ids}')

  def after_compile(self, physics, random_state):
    super().after_compile(physics, random_state)
    adr = np.asarray(physics.bind(self._joints).qposadr).ravel()
    if (list(adr) != list(range(physics.model.nq))
        or physics.model.nq != physics.model.nv):
      raise RuntimeError('qpos/qvel must be the model\'s own vectors, one entry per '
                         f'joint; got qpos addresses {list(adr)}')
    # gym's action space: the model's ctrlrange, (0, 0) where it has none.
    self._low = np.array(physics.model.actuator_ctrlrange[:, 0], dtype=np.float64)
    self._high = np.array(physics.model.actuator_ctrlrange[:, 1], dtype=np.float64)

  def action_spec(self, physics):
    """The authors' action space: one entry per actuator, bounds `actuator_ctrlrange`."""
    model = physics.model
    names = [model.id2name(i, 'actuator') or str(i) for i in range(model.nu)]
    return specs.BoundedArray(
        shape=(model.nu,), dtype=np.float64,
        minimum=np.array(model.actuator_ctrlrange[:, 0], dtype=np.float64),
        maximum=np.array(model.actuator_ctrlrange[:, 1], dtype=np.float64),
        name='\t'.join(names))

  def before_step(self, physics, action, random_state):
    """Clips the action to the action space (PPO1's clip) into the controls."""
    del physics, random_state
    n = len(self._ctrl)
    action = np.asarray(action, dtype=np.float64)
    if action.shape != (n,):
      raise ValueError(f'action must have shape ({n},) (the palm motor if any, then one '
                       f'activation per muscle), got shape {action.shape}')
    if not np.isfinite(action).all():
      raise ValueError(f'action contains NaN or inf: {action}')
    np.clip(action, self._low, self._high, out=self._ctrl)
    self._prev_angle = float(self._qpos[self._hinge_qpos])

  def _draw_initial_state(self, physics, rng):
    """gym's reset (HandManipulate.py:434-446): qpos0 + U(±s), qvel s·N(0, 1), no clip."""
    s = self._reset_noise_scale
    model = physics.model
    physics.data.qpos[:] = model.qpos0 + rng.uniform(low=-s, high=s, size=model.nq)
    physics.data.qvel[:] = s * rng.randn(model.nv)


def _motor(value):
  """None, 'live' or 'dead' from a palm_motor value ('none' means None)."""
  return None if value in (None, 'none') else value


def _valid(name, value):
  """Whether `value` is valid for this family's task_kwarg `name`."""
  if name in ('palm_slide', 'observe_tactile'):
    return isinstance(value, (bool, np.bool_))
  if name == 'palm_motor':
    return value is None or value in ('none', 'live', 'dead')
  if not (isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
          and bool(np.isfinite(value))):
    return False
  return value >= 0 if name == 'reset_noise_scale' else value > 0
