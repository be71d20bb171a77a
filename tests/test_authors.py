"""`roll_authors`: each level is its published file's physics, read from the compiled model.

The expected numbers are the authors' files' own (github rominamir/sensorylevel,
commit 52b379e, `SensoryLevel/Models/hand0_3tendon_ball_rot-v{0,1,2}.xml`, line
numbers beside them), with MuJoCo's springdamper rule (k = m / (tau zeta)^2,
b = 2 m / tau from the joint's inertia) applied to the files' masses (density
1000, `inertiafromgeom`, line 10). Also: the levels differ exactly where the
files do; no level observes a tactile reading unless asked; the dead action
([0, 0]) and the live one ([0, 1]) reach the physics as the authors' gym and
PPO1 sent them; the learner trains, saves and loads with a zero-width bound.
"""

import difflib
import functools
import math

import numpy as np
import pytest
import torch

import hand_suite
from agents import envspec
from agents import ppo
from experiment import config as config_lib
from experiment import driver
from hand_suite import ball as ball_lib
from hand_suite import hand as hand_lib

torch.set_num_threads(1)   # as the sweep's workers train

LEVELS = ('none', 'touch', 'force')
RHO = 1000.0                             # kg/m^3, MuJoCo's default density
G = 9.8                                  # m/s^2 (line 14)
# The files' hand on its slide: palm ellipsoid (line 46) + per finger two 0.1 kg
# cylinders (lines 81, 94) and capsules of radius 0.045, 0.5 and 0.55 long (83, 98).
R = 0.045
FILE_HAND_MASS = (RHO * 4 / 3 * math.pi * 0.65 * 0.6 * 0.1
                  + 3 * (0.2 + RHO * (math.pi * R ** 2 * (0.5 + 0.55) + 2 * 4 / 3 * math.pi * R ** 3)))
BALL_MASS = 1.85                         # line 183
BALL_I = 0.4 * BALL_MASS * 0.45 ** 2     # kg m^2, sphere of radius 0.45 (line 183)
Z_RATIO = {'none': 1.0, 'touch': 1.0, 'force': 2.5}   # rootz (line 187)
JOINTS = ('hand/slide',) + tuple(f'hand/finger_{i}/{j}' for i in range(3)
                                 for j in ('mcp', 'pip')) + tuple(
    f'ball/{j}' for j in ('slide_x', 'slide_y', 'slide_z', 'hinge'))
# The files' order: palm (47), MCP1, PIP1, MCP2, PIP2, MCP3, PIP3 (80, 93, 108, 120,
# 139, 158), rootx, rooty, rootz (185-187), roty (190; v2 188).


def _k_b(mass, tau, zeta):
  return mass / (tau * zeta) ** 2, 2 * mass / tau


@functools.lru_cache(maxsize=None)
def _env(level, **kwargs):
  return hand_suite.load('hand', 'roll_authors', task_kwargs=dict(sensing=level, random=0,
                                                                  **kwargs))


def _xml(env):
  return env.task.root_entity.mjcf_model.to_xml_string()


@pytest.mark.parametrize('level', LEVELS)
def test_each_level_is_its_files_physics(level):
  env = _env(level)
  m = env.physics.model
  names = [m.id2name(i, 'joint') for i in range(m.njnt)]
  assert names == list(JOINTS) and m.nq == m.nv == 11
  # Actuators: the gear-4000 palm motor first in v0, v1 (line 319), none in v2.
  motor = level != 'force'
  assert m.nu == (10 if motor else 9)
  np.testing.assert_array_equal(m.actuator_gear[:, 0], [4000.0] * motor + [1.0] * 9)
  if motor:
    assert m.id2name(0, 'actuator') == 'hand/palm'
    assert m.actuator_trnid[0, 0] == 0 and m.jnt_type[0] == 2   # on the slide
  # Springdampers: palm (0.05, 5) on the whole hand (line 47), ball slides
  # (0.09, 2), (0.09, 2), (0.09, 1 or 2.5) (185-187), hinge (0.9, 1) (190).
  k_palm, b_palm = _k_b(FILE_HAND_MASS, 0.05, 5.0)
  k_xy, b_xy = _k_b(BALL_MASS, 0.09, 2.0)
  k_z, b_z = _k_b(BALL_MASS, 0.09, Z_RATIO[level])
  k_h, b_h = _k_b(BALL_I, 0.9, 1.0)
  np.testing.assert_allclose(m.jnt_stiffness, [k_palm] + [0] * 6 + [k_xy, k_xy, k_z, k_h],
                             rtol=1e-6)
  np.testing.assert_allclose(m.dof_damping, [b_palm] + [0] * 6 + [b_xy, b_xy, b_z, b_h],
                             rtol=1e-6)
  np.testing.assert_array_equal(m.dof_frictionloss, [10.0] * 7 + [1.0] * 3 + [0.0])
  np.testing.assert_array_equal(m.jnt_range[0], [0.0, 5.0])       # line 47
  assert m.jnt_limited[0] and not any(m.jnt_limited[7:])
  assert env.physics.named.model.body_subtreemass['hand/palm'] == pytest.approx(
      FILE_HAND_MASS, rel=1e-6)
  assert env.physics.named.model.body_mass['ball/ball'] == BALL_MASS
  # Solver and timing (line 14; gym's frame_skip 5 and 1000 steps).
  assert (m.opt.timestep, m.opt.iterations, m.opt.tolerance) == (0.01, 50, 1e-10)
  assert m.opt.solver == 2 and m.opt.cone == 0                      # Newton, pyramidal
  assert env.control_timestep() == pytest.approx(0.05, abs=1e-12)
  assert env.task.step_limit == 1000


def test_levels_differ_exactly_as_the_files():
  """v1 = v0 as physics; v2 = v0 without the motor and with the z ratio 2.5."""
  none, touch, force = (_xml(_env(lv)) for lv in LEVELS)
  assert touch == none
  changed = [line[0] + line[1:].strip() for line in difflib.unified_diff(
      none.splitlines(), force.splitlines(), lineterm='', n=0)
             if line[:1] in '+-' and line[:3] not in ('+++', '---')]
  assert len(changed) == 3, changed
  assert 'name="ball/slide_z"' in changed[0] and 'springdamper="0.089999999999999997 1"' in changed[0]
  assert changed[1] == '+' + changed[0][1:].replace('0.089999999999999997 1"',
                                                   '0.089999999999999997 2.5"')
  assert changed[2].startswith('-<motor name="hand/palm"')
  # Each difference is a keyword: the none level with v2's two settings is v2.
  assert _xml(_env('none', palm_motor=None, ball_z_damping_ratio=2.5)) == force


@pytest.mark.parametrize('level', LEVELS)
def test_observation_is_qpos_qvel_without_tactile_unless_asked(level):
  env = _env(level)
  ts = env.reset()
  assert list(env.observation_spec()) == ['qpos', 'qvel']
  for _ in range(3):
    np.testing.assert_array_equal(ts.observation['qpos'], env.physics.data.qpos)
    np.testing.assert_array_equal(ts.observation['qvel'], env.physics.data.qvel)
    ts = env.step(np.full(env.action_spec().shape, 0.3))
  assert env.fast_step_active, env.fast_step_fallback_reason
  spec = _env(level, observe_tactile=True).observation_spec()
  kind = {'none': None, 'touch': 'touch', 'force': 'force'}[level]
  tactile = [k for k in spec if k.endswith(('/touch', '/force'))]
  assert tactile == ([f'hand/finger_{i}/{kind}' for i in range(3)] if kind else [])
  assert [k for k in spec if k not in tactile] == ['qpos', 'qvel']


# ball_observables -> the ball's qpos and qvel entries still observed (of 7-10:
# slide_x, slide_y, slide_z, hinge); the hand's 7 joints are always observed.
BALL_SHOWN = {'all': ([7, 8, 9, 10], [7, 8, 9, 10]), 'none': ([], []),
              'no_velocity': ([7, 8, 9, 10], []), 'angle': ([10], [])}


@pytest.mark.parametrize('choice', list(BALL_SHOWN))
def test_ball_observables_hide_the_balls_joints_of_qpos_and_qvel(choice):
  env = _env('touch', ball_observables=choice)
  pos, vel = BALL_SHOWN[choice]
  ts = env.reset()
  for _ in range(3):
    ts = env.step(np.full(env.action_spec().shape, 0.3))
    np.testing.assert_array_equal(ts.observation['qpos'],
                                  env.physics.data.qpos[list(range(7)) + pos])
    np.testing.assert_array_equal(ts.observation['qvel'],
                                  env.physics.data.qvel[list(range(7)) + vel])
  assert env.fast_step_active, env.fast_step_fallback_reason
  # The physics and the reward are the file's whatever the policy sees.
  assert _xml(env) == _xml(_env('touch'))


def test_tactile_input_scales_the_observed_readings():
  plain, scaled = (_env('force', observe_tactile=True, **kw)
                   for kw in ({}, dict(tactile_scale=50.0, tactile_transform='log1p')))
  for env in (plain, scaled):
    env.random_state.seed(1)
    env.reset()
  touched = 0
  for _ in range(30):
    a, b = (env.step(np.full(env.action_spec().shape, 0.8)) for env in (plain, scaled))
    for key in (f'hand/finger_{i}/force' for i in range(3)):
      x = a.observation[key] / 50.0
      touched += bool(np.any(x))
      np.testing.assert_allclose(b.observation[key], np.sign(x) * np.log1p(np.abs(x)),
                                 rtol=1e-12)
  assert touched > 10 and scaled.task.tactile_input.scale == 50.0


def test_action_specs_and_the_palm_motor_as_gym_and_ppo1_saw_it():
  specs = {lv: _env(lv).action_spec() for lv in LEVELS}
  assert [s.shape for s in specs.values()] == [(10,), (10,), (9,)]
  for lv, s in specs.items():
    np.testing.assert_array_equal(s.minimum, 0.0)
    np.testing.assert_array_equal(s.maximum, 1.0)   # 'live': inherited ctrlrange 0..1
  dead = _env('none', palm_motor='dead')
  s = dead.action_spec()
  assert s.shape == (10,) and s.minimum[0] == s.maximum[0] == 0.0
  np.testing.assert_array_equal(s.maximum[1:], 1.0)
  assert not dead.physics.model.actuator_ctrllimited[0]
  # Whatever the learner sends, the dead dimension reaches MuJoCo as 0 and the
  # episode is the one with 0 sent; the live one is clipped to [0, 1].
  rng = np.random.RandomState(3)
  actions = rng.uniform(size=(60, 10))
  runs = []
  for first in (0.0, 1.0, -7.0):
    dead.random_state.seed(5)
    dead.reset()
    qpos = []
    for a in actions:
      dead.step(np.concatenate([[first], a[1:]]))
      assert dead.physics.data.ctrl[0] == 0.0
      assert dead.physics.data.actuator_force[0] == 0.0
      qpos.append(dead.physics.data.qpos.copy())
    runs.append(np.array(qpos))
  np.testing.assert_array_equal(runs[0], runs[1])
  np.testing.assert_array_equal(runs[0], runs[2])
  live = _env('none')
  live.reset()
  live.step(np.concatenate([[7.0], actions[0, 1:]]))
  assert live.physics.data.ctrl[0] == 1.0
  with pytest.raises(ValueError, match=r'shape \(10,\)'):
    live.step(np.zeros(9))


@pytest.mark.parametrize('u,height', [(0.4, 0.0), (1.0, (4000.0 - FILE_HAND_MASS * G) / (
    FILE_HAND_MASS / (0.05 * 5.0) ** 2))])
def test_live_motor_lifts_the_hand_above_its_weight(u, height):
  """Static balance on the slide: 4000 u against the weight (1826 N) and the spring."""
  env = _env('none')
  env.reset()
  action = np.zeros(10)
  action[0] = u
  for _ in range(800):   # 40 s; the slow pole of (0.05 s, ratio 5) is 2.5 s
    env.step(action)
  # Dry friction of 10 N (line 25) leaves a band of 10 / k = 3.4 mm.
  assert env.physics.data.qpos[0] == pytest.approx(height, abs=0.005)
  assert height == 0.0 or height > 0.7


def test_reset_and_reward_are_gyms():
  env = _env('force')
  env.random_state.seed(11)
  ts = env.reset()
  rng = np.random.RandomState(11)
  m = env.physics.model
  qpos = m.qpos0 + rng.uniform(low=-0.1, high=0.1, size=m.nq)   # HandManipulate.py:438
  qvel = 0.1 * rng.randn(m.nv)                                  # :440
  np.testing.assert_array_equal(ts.observation['qpos'], qpos)
  np.testing.assert_array_equal(ts.observation['qvel'], qvel)
  beyond = False
  for seed in range(20):   # not clipped to the ranges: a PIP of -100..0 deg starts above 0
    env.random_state.seed(seed)
    beyond |= bool(env.reset().observation['qpos'][2] > 0)
  assert beyond
  angle = env.physics.data.qpos[10]
  ts = env.step(np.random.RandomState(0).uniform(size=9))
  assert ts.reward == pytest.approx((env.physics.data.qpos[10] - angle) / 0.05, rel=1e-12)


def test_fast_step_equals_composer_and_stays_stable():
  """A whole episode of random actions per level: fast path = Composer's loop."""
  for level in ('none', 'force'):
    fast = _env(level)
    slow = hand_suite.load('hand', 'roll_authors', task_kwargs=dict(sensing=level, random=0),
                           environment_kwargs={'fast_step': False})
    actions = np.random.RandomState(2).uniform(size=(1000, fast.action_spec().shape[0]))
    for env in (fast, slow):
      env.random_state.seed(9)
    a, b = fast.reset(), slow.reset()
    for act in actions:
      np.testing.assert_array_equal(a.observation['qpos'], b.observation['qpos'])
      assert a.reward == b.reward
      a, b = fast.step(act), slow.step(act)
    assert a.last() and b.last()
    assert fast.fast_step_active
    np.testing.assert_array_equal(fast.physics.data.warning.number, 0)
    assert np.all(np.isfinite(fast.physics.data.qpos))


def test_ppo_trains_saves_and_loads_with_a_dead_dimension(tmp_path):
  env = hand_suite.load('hand', 'roll_authors', task_kwargs=dict(
      sensing='none', random=0, palm_motor='dead', time_limit=2.5))   # 50-step episodes
  _, sig = envspec.check_env(env)
  assert sig['minimum'][0] == sig['maximum'][0] == 0.0
  entropy = []
  agent = ppo.train(env, ppo.PPOConfig.paper(), total_steps=512, seed=0,
                    on_update=lambda _, d: entropy.append(d['entropy']))
  # The first update's entropy is that of 10 unit Gaussians: the dead dimension
  # is sampled and counted in the log-probabilities like the others.
  # (9 would give 12.8; the update itself moves each log-std by at most ~0.02.)
  assert entropy[0] == pytest.approx(10 * 0.5 * (1 + math.log(2 * math.pi)), abs=0.3)
  obs = env.reset().observation
  for _ in range(20):
    a = agent.act(obs)
    assert a[0] == 0.0 and np.all((a[1:] >= 0) & (a[1:] <= 1))
  path = str(tmp_path / 'policy.pt')
  agent.save(path)
  loaded = ppo.load(path, env=env)
  np.testing.assert_array_equal(loaded.act(obs, deterministic=True),
                                agent.act(obs, deterministic=True))
  modern = ppo.train(env, ppo.PPOConfig.modern(), total_steps=256, seed=0)
  a = modern.act(obs)
  assert a[0] == 0.0 and np.all(np.isfinite(a))
  with pytest.raises(ValueError, match='spec differs'):
    ppo.load(path, env=_env('none'))   # live [0, 1] is another action space


def test_bad_input_is_one_line_naming_the_choices():
  cases = [
      (dict(sensing='touch_null'), 'valid levels: none, touch, force'),
      (dict(palm_motor='on'), "palm_motor must be None ('none'), 'live' or 'dead'"),
      (dict(palm_slide=1), 'palm_slide must be True or False'),
      (dict(ball_z_damping_ratio=0), 'ball_z_damping_ratio must be a number > 0'),
      (dict(hinge_stiffness=1.0), 'valid: sensing, random, palm_slide'),
      (dict(palm_slide=False, palm_motor='dead'), 'needs palm_slide=True'),
      (dict(sensor_noise=1.0), 'observe_tactile=True'),
      (dict(tactile_scale=10.0), 'observe_tactile=True'),
      (dict(ball_observables='ball'), "ball_observables must be one of 'all', 'none'"),
  ]
  for kwargs, words in cases:
    with pytest.raises(ValueError) as e:
      hand_suite.load('hand', 'roll_authors', task_kwargs=kwargs)
    assert words in str(e.value) and '\n' not in str(e.value), str(e.value)
  with pytest.raises(ValueError, match='need a sliding palm'):
    hand_lib.Hand(palm_motor_gear=4000.0)
  with pytest.raises(ValueError, match='min < max'):
    hand_lib.Hand(palm_slide_range=(0.0, 5.0), palm_motor_gear=4000.0,
                  palm_motor_ctrlrange=(0.0, 0.0))   # MuJoCo refuses it: use None
  with pytest.raises(ValueError, match='one number or three'):
    ball_lib.Ball(slide_damping_ratio=(1.0, 2.0))


def test_sweeps_take_the_files_apart(tmp_path):
  """A --task_kwargs grid of the differences plans and passes the sweep's preflight."""
  grid = config_lib.make_config(
      tasks='roll_authors', sensing='force', num_runs=1, workers=1,
      task_kwargs='palm_motor=none,dead;ball_z_damping_ratio=1,2.5',
      results_dir=str(tmp_path / 'grid'))
  assert grid.total_steps == {'roll_authors': 100_000}
  assert [kw for _, kw, _ in grid.conditions()][1] == dict(ball_z_damping_ratio=1,
                                                          palm_motor='dead')
  assert [c for _, _, c in grid.conditions()][3] == (
      'roll_authors__ball_z_damping_ratio=2.5__palm_motor=dead')
  cfg = config_lib.make_config(
      tasks='roll_authors', sensing='force', num_runs=1, workers=1,
      task_kwargs='palm_motor=none,dead', results_dir=str(tmp_path / 'out'))
  plan = driver.preflight(cfg)   # builds and checks each condition
  assert len(plan.specs) == 2 and set(plan.episode_steps.values()) == {1000}
  bad = config_lib.make_config(tasks='roll_authors', sensing='touch_null', num_runs=1,
                               workers=1, results_dir=str(tmp_path / 'bad'))
  with pytest.raises(config_lib.SweepError, match='valid levels: none, touch, force'):
    driver.preflight(bad)
