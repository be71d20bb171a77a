"""`HandEnvironment`: a `composer.Environment` whose control step is one MuJoCo call.

Composer's own loop (dm_control 1.0.52 `composer/environment.py:412-465`,
`Environment.step` and `_substep`) calls Python hooks, `Physics.step`
(`mujoco/engine.py:164-175`) and the observation updater
(`composer/observation/updater.py:255-295`) once per physics substep. For
a task without substep hooks whose observables are plain `MJCFFeature`s read
once per control step, all of that reduces to: the step hooks, MuJoCo's step
functions in one call each, and a gather of the observed entries of MuJoCo's
arrays. This module does exactly that, and falls back to Composer's own loop
(for the episode, or for the one step) wherever it could not give the same
result bit for bit; `hand_suite.fast_step` builds each fast episode's MuJoCo
handles, one-call step and observation readers.

How each `composer.Environment` argument is honoured on the fast path:

- `time_limit`: the episode ends when `physics.time() >= time_limit` after a
  step, or when the task's `should_terminate_episode` says so, whichever comes
  first, as in Composer. Simulated time accumulates in floating point, so a
  limit that is not a whole number of control steps in binary (2.5 s at 0.01 s
  steps) can end the episode one step later than the quotient suggests; that
  is Composer's behaviour and kept.
- `raise_exception_on_physics_error`: MuJoCo's warning counters are compared
  before and after the step. If any changed, the pre-step state is restored
  and the step is replayed substep by substep through Composer's own
  `_substep`, so the error is raised, or logged with reward 0, discount 0 and
  a LAST step, at the same substep and with the same state as in Composer.
  Composer's updater reads the observables only after the last substep, so a
  logged error in an earlier substep returns the previous step's observation;
  so does the fast path.
- `strip_singleton_obs_buffer_dim`: observations keep or drop the leading
  buffer dimension as Composer's observation buffer would.
- `random_state`, `max_reset_attempts`, `fixed_initial_state`: handled by
  Composer's `reset`, which this class calls; observation corruptors draw from
  the same `random_state` in the same order as Composer's updater.
- `recompile_mjcf_every_episode`: honoured by Composer's `reset`; the
  observation readers are rebuilt after every reset.
- `legacy_step`: the same MuJoCo calls as `mujoco.engine.Physics.step`
  (`mj_step2`, `mj_step`, `mj_step1` with it; `mj_step` without).
- `delayed_observation_padding`, and observables with delays, update
  intervals other than 1, buffers longer than 1, aggregators, variations or
  other types than `MJCFFeature`: the observations come from Composer's own
  updater, called as Composer calls it; the substeps still run in one MuJoCo
  call whenever the updater reads nothing between them (a delay or update
  interval in whole control steps), else one by one.
- `n_sub_steps` (deprecated), substep hooks, a MuJoCo control callback, the
  RK4 integrator with `legacy_step`: Composer's own loop.

Composer compiles the model in `__init__` and again at the first `reset`. The
second compile is skipped only when it cannot change the results: no
`initialize_episode_mjcf` hooks, the MJCF is unchanged since `__init__`, and
the first compile drew no random numbers. The one difference then:
`env.physics` stays the same object, so handles taken before the first reset
stay valid (and edits made through them before the first reset are kept, where
Composer would compile them away).

Within a process, a model compiles once: every compile of the same MJCF (the
same XML and assets) after the first gets a copy of the first one's compiled
`MjModel` (MuJoCo's compile is a deterministic function of them; tested bit for
bit against a fresh compile), so the N envs of a batched training pay for one
compile. Not with `fast_step=False`, nor in pymjcf's debug or XML-logging modes
(those need Composer's own compile). Measured (wall time of
`hand_suite.load('hand', 'roll')`, 2-core AMD EPYC): a process's first build of
the hand model takes about 0.24 s, of which its compile about 0.17 s; a later
build of the same model about 0.06 s, the compile reused.

The fast path reads private state of `composer.Environment` and its hooks, so
it is enabled only on the (dm-control, MuJoCo) pairs in `TESTED_PAIRS`; on
another pair building the environment raises `RuntimeError` (one line: the
installed versions, the tested pairs, the command that installs one) unless
`fast_step=False`, which is Composer's own loop and needs nothing private.
"""

import collections
import importlib.metadata
import inspect

from absl import logging
from dm_control import composer
from dm_control import mjcf
from dm_control.composer.observation import observable as observable_lib
from dm_control.mjcf import debugging
from dm_control.mjcf import physics as mjcf_physics
from dm_control.mujoco import wrapper
from dm_control.rl import control
import dm_env
import numpy as np

from hand_suite import fast_step as fast_step_lib

# (dm-control release, MuJoCo major.minor) pairs the whole test suite passes
# on: 1.0.52 with MuJoCo 4.0.x (the lock, 4.0.1) and 1.0.53 with 4.1.x (4.1.0).
# setup.cfg's ranges (dm-control >=1.0.52,<1.0.54; mujoco >=4.0.1,<4.2) admit
# these and one pair more, 1.0.52 with 4.1, which is refused here: dm-control
# 1.0.52 declares mujoco>=4.0.1 with no upper bound but fails on MuJoCo 4.1 (its
# bindings lack MjModel.flex_solmix); pip never picks it for a fresh install,
# since 1.0.53 requires mujoco>=4.1.0 and pip takes the newest of both. Between
# 1.0.52 and 1.0.53 only dm_control's MuJoCo bindings and MJCF schema changed:
# the Composer, observation and physics sources this module reproduces are the
# same.
TESTED_PAIRS = (('1.0.52', '4.0'), ('1.0.53', '4.1'))
# Installs the locked (tested) set; the README's set-up commands use it.
INSTALL_TESTED = 'pip install -c requirements/lock.txt -e .'
_DM_CONTROL = importlib.metadata.version('dm-control')
_MUJOCO = importlib.metadata.version('mujoco')


def untested_pair(dm_control_version=None, mujoco_version=None) -> str:
  """'' if the installed (dm-control, MuJoCo) pair is tested, else one line saying so.

  Args:
    dm_control_version: default the installed dm-control's version.
    mujoco_version: default the installed MuJoCo's version.
  """
  dm_control_version = dm_control_version or _DM_CONTROL
  mujoco_version = mujoco_version or _MUJOCO
  minor = '.'.join(mujoco_version.split('+')[0].split('.')[:2])
  if (dm_control_version, minor) in TESTED_PAIRS:
    return ''
  pairs = ', '.join(f'dm-control {d} with mujoco {m}.x' for d, m in TESTED_PAIRS)
  return (f'hand_suite is untested on dm-control {dm_control_version} with mujoco '
          f'{mujoco_version}; tested pairs: {pairs}; install the tested set from the '
          f'repository root with: {INSTALL_TESTED}')

# Private attributes of `composer.Environment` the fast path reads or sets.
_PRIVATE_ENV_ATTRIBUTES = (
    '_hooks', '_physics', '_physics_proxy', '_n_sub_steps', '_task',
    '_random_state', '_time_limit', '_raise_exception_on_physics_error',
    '_strip_singleton_obs_buffer_dim', '_overridden_n_sub_steps',
    '_reset_next_step', '_mjcf_never_compiled', '_recompile_mjcf_every_episode')
_PRIVATE_HOOK_ATTRIBUTES = ('_before_substep', '_after_substep',
                            '_initialize_episode_mjcf')
_TimeStep, _MID, _LAST = dm_env.TimeStep, dm_env.StepType.MID, dm_env.StepType.LAST


class HandEnvironment(composer.Environment):
  """A `composer.Environment` that runs each control step in one MuJoCo call.

  Takes the arguments of `composer.Environment`, plus `fast_step` (default
  True; False runs Composer's own loop). Results are bit-identical to
  Composer's own loop on the same machine (tested).
  """

  def __init__(self, task, *args, fast_step=True, **kwargs):
    untested = untested_pair() if fast_step else ''
    if untested:
      raise RuntimeError(
          f'{untested} (or pass environment_kwargs={{"fast_step": False}} for '
          'Composer\'s own loop, at your own risk)')
    arguments = inspect.signature(composer.Environment.__init__).bind(
        self, task, *args, **kwargs).arguments
    del arguments['self']
    # Composer seeds a RandomState from the argument in the same way; owning it
    # here lets us see whether the first compile drew from it.
    random_state = arguments.get('random_state')
    if not isinstance(random_state, np.random.RandomState):
      arguments['random_state'] = np.random.RandomState(random_state)
    rng_before = _rng_fingerprint(arguments['random_state'])
    self._fast_step = fast_step  # read by _recompile_physics during __init__
    self._compiled_xml = None
    super().__init__(**arguments)
    self._recompiled = False
    self._plan = None
    self._fallback_reason = 'not reset yet'
    if fast_step:
      _check_private_state(self)
      self._xml_at_init = (self._compiled_xml
                           or task.root_entity.mjcf_model.to_xml_string())
      self._compile_drew_random = (
          _rng_fingerprint(self._random_state) != rng_before)

  @property
  def fast_step_active(self):
    """Whether the current episode runs on the fast path."""
    return self._plan is not None

  @property
  def fast_step_observations(self):
    """'by index', or why Composer's updater makes this episode's observations."""
    if self._plan is None:
      return ''
    return self._plan.updater or 'by index'

  @property
  def fast_step_fallback_reason(self):
    """Why the current episode runs Composer's own loop ('' if it does not)."""
    return '' if self._plan is not None else self._fallback_reason

  def reseed(self, seed):
    """Makes the coming episodes those of a freshly built env with `seed`.

    A freshly built env (the same task arguments, `random_state=seed`) and this
    one after `reseed(seed)` give bit-identical episodes from their next reset
    (tested for every sensing level and sensor model), without the build's
    compile. This needs: the task has `forget_episodes` (it knows what carries
    over between episodes) and no `initialize_episode_mjcf` hooks, the env
    compiles only at construction (not `recompile_mjcf_every_episode`; its
    first reset, if any, reused the construction's compile), and that compile
    drew no random numbers. Extra hooks added to this env are kept.

    Args:
      seed: an int, as `random_state` of a fresh build.

    Raises:
      ValueError: the conditions above do not hold (the message says which);
        nothing is changed then.
    """
    why = self._why_not_reseedable(seed)
    if why:
      raise ValueError(f'cannot reseed this environment: {why}; build a new one')
    self._random_state.seed(seed)  # the state of np.random.RandomState(seed)
    self._task.forget_episodes()
    self._reset_next_step = True
    self._plan = None
    self._fallback_reason = 'not reset yet'

  def _why_not_reseedable(self, seed):
    """'' if `reseed(seed)` can reproduce a fresh build, else why not."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
      return f'the seed must be an int, got {type(seed).__name__}'
    if not self._fast_step:
      return 'fast_step=False'
    if not callable(getattr(self._task, 'forget_episodes', None)):
      return f'the task {type(self._task).__name__} has no forget_episodes()'
    if self._recompile_mjcf_every_episode:
      return 'recompile_mjcf_every_episode=True'
    if self._compile_drew_random:
      return 'its compile drew random numbers'
    hooks = self._hooks._initialize_episode_mjcf  # pylint: disable=protected-access
    if (hooks.entity_hooks or hooks.extra_hooks
        or (type(self._task).initialize_episode_mjcf
            is not composer.Task.initialize_episode_mjcf)):
      return 'initialize_episode_mjcf hooks'
    if self._recompiled:
      return 'it recompiled after construction'
    return ''

  def add_extra_hook(self, hook_name, hook_callable):
    super().add_extra_hook(hook_name, hook_callable)
    if hook_name in ('before_substep', 'after_substep'):
      self._plan = None
      self._fallback_reason = f'an extra {hook_name} hook'

  def _recompile_physics(self):
    """Composer's `_recompile_physics`, the compile reused within the process."""
    mjcf_model = self._task.root_entity.mjcf_model
    if (not self._fast_step or debugging.debug_mode()
        or getattr(mjcf_physics, '_pymjcf_log_xml', lambda: True)()):
      self._compiled_xml = None
      return super()._recompile_physics()
    physics = getattr(self, '_physics', None)
    if physics:
      physics.free()
    xml = mjcf_model.to_xml_string()
    self._physics = mjcf.Physics.from_model(
        _compiled_model(xml, mjcf_model.get_assets()).copy())
    self._physics.legacy_step = self._legacy_step
    self._compiled_xml = xml
    return None

  def reset(self):
    if self._fast_step and self._second_compile_is_redundant():
      self._mjcf_never_compiled = False
    elif self._mjcf_never_compiled or self._recompile_mjcf_every_episode:
      self._recompiled = True  # Composer's reset compiles again
    self._plan = None
    timestep = super().reset()
    if self._fast_step:
      self._plan, self._fallback_reason = fast_step_lib.make_plan(self)
      if self._plan is not None and not self._raise_exception_on_physics_error:
        self._plan.remember(timestep.observation)
    else:
      self._fallback_reason = 'fast_step=False'
    return timestep

  def step(self, action):
    plan = self._plan
    if plan is None or self._reset_next_step:
      return self._composer_step(action)
    if plan.updater:
      return self._step_with_updater(plan, action)
    self._hooks.before_step(self._physics_proxy, action, self._random_state)
    return self._end_step(plan.advance(self, action))

  @staticmethod
  def step_many(envs, actions):
    """`[env.step(a) for env, a in zip(envs, actions)]`, their physics back to back.

    A fast step has three phases: the `before_step` hooks, the physics (one MuJoCo
    call) and the rest (hooks, observation, reward). Here every env runs each phase
    before any env starts the next, so MuJoCo's code and tables stay in the CPU's
    caches from one env's physics to the next: 8-10% less CPU time than stepping 5
    hand envs one by one (`benchmarks/throughput.py`'s `step_many` row). The envs
    share no state, so each step returns and leaves what its own `step` would, bit
    for bit. Unless every env is distinct and on the fast path for this step (no
    reset pending, no Composer updater), they are stepped one by one.

    If one env's step raises (an invalid action, a physics error), the others are left
    part-way through theirs: reset them before stepping again.
    """
    # pylint: disable=protected-access
    together = len(set(map(id, envs))) == len(envs)
    for env in envs if together else ():  # a plain loop: this runs at every group step
      plan = env._plan
      if plan is None or plan.updater or env._reset_next_step:
        together = False
        break
    if not together:
      return [env.step(a) for env, a in zip(envs, actions)]
    for env, action in zip(envs, actions):
      env._hooks.before_step(env._physics_proxy, action, env._random_state)
    diverged = [env._plan.advance(env, action) for env, action in zip(envs, actions)]
    return [env._end_step(d) for env, d in zip(envs, diverged)]

  def _end_step(self, diverged_at):
    """A fast step after its physics: `after_step`, observation, reward, the TimeStep."""
    plan, physics, proxy = self._plan, self._physics, self._physics_proxy
    random_state, task = self._random_state, self._task
    self._hooks.after_step(proxy, random_state)
    if diverged_at is not None and diverged_at < self._n_sub_steps - 1:
      # Composer's updater reads the observables only after the last
      # substep, so a step cut short returns the previous observation.
      obs = plan.previous()
    elif plan.corrupted or physics.is_dirty:
      obs = plan.read(physics, random_state)
    else:
      obs = {key: flat[index] for key, flat, index in plan.readers}
    if not self._raise_exception_on_physics_error:
      plan.remember(obs)
    if diverged_at is not None:
      reward, discount, last = 0.0, 0.0, True
    else:
      reward = task.get_reward(proxy)
      discount = task.get_discount(proxy)
      last = (task.should_terminate_episode(proxy)
              or plan.data.time >= self._time_limit)
    if last:
      self._reset_next_step = True
      return _TimeStep(_LAST, reward, discount, obs)
    return _TimeStep(_MID, reward, discount, obs)

  def _step_with_updater(self, plan, action):
    """Composer's `Environment.step` with Composer's observation updater,
    the substeps in one MuJoCo call unless an observable is read between them.
    """
    proxy, random_state, task = self._physics_proxy, self._random_state, self._task
    updater = self._observation_updater
    self._hooks.before_step(proxy, action, random_state)
    updater.prepare_for_next_control_step()
    # pylint: disable=protected-access
    last_substep = updater._step_counter + self._n_sub_steps
    if any(e.update_schedule and e.update_schedule[0][0] < last_substep
           for e in updater._enabled_list):
      diverged_at = plan.substeps(self, action, updater)
    else:
      diverged_at = plan.advance(self, action, updater)
    # pylint: enable=protected-access
    self._hooks.after_step(proxy, random_state)
    updater.update()
    if diverged_at is None:
      reward = task.get_reward(proxy)
      discount = task.get_discount(proxy)
      last = (task.should_terminate_episode(proxy)
              or plan.data.time >= self._time_limit)
    else:
      reward, discount, last = 0.0, 0.0, True
    obs = updater.get_observation()
    if last:
      self._reset_next_step = True
      return _TimeStep(_LAST, reward, discount, obs)
    return _TimeStep(_MID, reward, discount, obs)

  def _composer_step(self, action):
    """Composer's own step; a PhysicsError gets the time the step started."""
    start = self._physics.time()
    try:
      return super().step(action)
    except control.PhysicsError as e:
      raise _clearer(e, start) from e

  def _substeps(self, action, updater=None):
    """Composer's substep loop (`Environment.step`), with its observation
    updates between substeps if `updater` is given.

    Returns:
      None, or the index of the substep whose PhysicsError was logged.
    """
    i, n = 0, self._n_sub_steps
    try:
      for i in range(n):
        self._substep(action)
        if updater is not None and i < n - 1:
          updater.update()
    except control.PhysicsError as e:
      if self._raise_exception_on_physics_error:
        raise _clearer(e, self._plan.start_time) from e
      logging.warning(e)
      return i
    return None

  def _second_compile_is_redundant(self):
    """Whether Composer's compile at the first reset would change nothing."""
    hooks = self._hooks._initialize_episode_mjcf  # pylint: disable=protected-access
    return (self._mjcf_never_compiled
            and not self._recompile_mjcf_every_episode
            and not self._compile_drew_random
            and not hooks.entity_hooks and not hooks.extra_hooks
            and (type(self._task).initialize_episode_mjcf
                 is composer.Task.initialize_episode_mjcf)
            and (self._task.root_entity.mjcf_model.to_xml_string()
                 == self._xml_at_init))


# (XML, assets) -> the `wrapper.MjModel` compiled from them, most recent last.
_COMPILED = collections.OrderedDict()
_COMPILED_KEPT = 4


def _compiled_model(xml, assets):
  """The model compiled from `xml` and `assets`, compiled once per process.

  Callers get the cached model itself and must copy it; the cache keeps the
  `_COMPILED_KEPT` most recently used models.
  """
  key = (xml, tuple(sorted(assets.items())))
  model = _COMPILED.pop(key, None)
  if model is None:
    model = wrapper.MjModel.from_xml_string(xml, assets=assets)
  _COMPILED[key] = model
  while len(_COMPILED) > _COMPILED_KEPT:
    _COMPILED.popitem(last=False)
  return model


def _rng_fingerprint(random_state):
  kind, keys, pos, has_gauss, gauss = random_state.get_state()
  return kind, keys.tobytes(), pos, has_gauss, gauss


def _check_private_state(env):
  """Raises RuntimeError if Composer lacks what the fast path reads."""
  missing = [a for a in _PRIVATE_ENV_ATTRIBUTES if not hasattr(env, a)]
  hooks = getattr(env, '_hooks', None)
  missing += [f'_hooks.{a}' for a in _PRIVATE_HOOK_ATTRIBUTES
              if not hasattr(hooks, a)]
  if not callable(getattr(env, '_substep', None)):
    missing.append('_substep')
  updater = getattr(env, '_observation_updater', None)
  missing += [f'_observation_updater.{a}' for a in ('_step_counter', '_enabled_list')
              if not hasattr(updater, a)]
  if not hasattr(observable_lib.MJCFFeature, '_callable'):
    missing.append('MJCFFeature._callable')
  if missing:
    raise RuntimeError(
        f'dm-control {_DM_CONTROL} lacks {", ".join(missing)}, '
        'which hand_suite\'s fast step path needs; tested pairs: '
        f'{TESTED_PAIRS}. Pass environment_kwargs='
        '{"fast_step": False} for Composer\'s own loop')


def _clearer(error, start_time):
  return control.PhysicsError(
      f'the simulation diverged during the control step that started at '
      f't={start_time:.3f} s ({error}); MuJoCo has reset the state, so the '
      'episode cannot go on: call reset()')
