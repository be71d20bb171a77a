"""Tests of the null sensing levels, the tactile sensor models and input scaling.

Every null control (`touch_null`, `force_null`, `touch_shift`, ...) must have
exactly the spec of `touch` or `force` and leave the physics alone (same seed
and actions give the same trajectory as the real level, over several
episodes). `*_null` follows the real channel's marginal distribution and
carries no information about the current episode; `*_shift` shows the previous
episode's readings in their order from a random offset; `*_zeros` shows 0. Each sensor-model option is checked against the real readings of the
same step, which the physics gives directly (`Hand.fingertip_touch` /
`fingertip_forces`), and all of them are off by default.

The real readings come from a fixed open-loop grasp (the three flexors at
0.5), under which the pads press on the ball for most of an episode.
"""

import numpy as np
import pytest

import hand_suite
from hand_suite import sensing

FINGERS = ('finger_0', 'finger_1', 'finger_2')
GRASP = np.array([0.5, 0, 0, 0.5, 0, 0, 0.5, 0, 0])
STEPS = 300   # control steps per episode in these tests (3 s)
SLOW = pytest.mark.slow   # the cases the fast tier leaves to the full suite


def _load(sensing_level, seed=0, fast_step=True, **task_kwargs):
  task_kwargs.setdefault('time_limit', STEPS * 0.01)
  return hand_suite.load(
      'hand', 'roll',
      task_kwargs=dict(sensing=sensing_level, random=seed, **task_kwargs),
      environment_kwargs={'fast_step': fast_step})


def _kind(level):
  return level.split('_')[0]


def _run(env, episodes, actions=None):
  """Per episode: observed tactile (T+1, 3, d), real readings, qpos, rewards.

  Index 0 is the reset's observation; the real readings are the sensors of
  the same physics state as each observation.
  """
  kind = _kind(env.task.sensing)
  hand = env.task.hand
  read = hand.fingertip_touch if kind == 'touch' else hand.fingertip_forces
  out = []
  for _ in range(episodes):
    ts = env.reset()
    obs, real, qpos, rewards = [], [], [], []
    t = 0
    while True:
      obs.append(np.stack([ts.observation[f'hand/{f}/{kind}'] for f in FINGERS]))
      real.append(np.array(read(env.physics)).reshape(3, -1))
      qpos.append(np.array(env.physics.data.qpos))
      if ts.last():
        break
      ts = env.step(GRASP if actions is None else actions[t])
      rewards.append(ts.reward)
      t += 1
    out.append(dict(obs=np.array(obs), real=np.array(real),
                    qpos=np.array(qpos), rewards=np.array(rewards)))
  return out


# ---------------------------------------------------------------------------
# Null levels.


# The fast tier on `roll`, the full suite on every task.
@pytest.mark.parametrize('task,level', [
    pytest.param(task, level, id=f'{level}-{task}', marks=() if task == 'roll' else SLOW)
    for _, task in hand_suite.CLEAN_TASKS for level in sensing.NULL_LEVELS])
def test_null_spec_equals_real_spec(task, level):
  null = hand_suite.load('hand', task, task_kwargs={'sensing': level})
  real = hand_suite.load('hand', task, task_kwargs={'sensing': _kind(level)})
  null_spec, real_spec = null.observation_spec(), real.observation_spec()
  assert list(null_spec) == list(real_spec)
  for key in real_spec:
    assert null_spec[key] == real_spec[key], key
    assert null_spec[key].dtype == real_spec[key].dtype == np.float64
  assert null.action_spec() == real.action_spec()


@pytest.mark.parametrize('level', [
    level if level in ('touch_null', 'force_shift') else pytest.param(level, marks=SLOW)
    for level in sensing.NULL_LEVELS])
def test_null_leaves_the_physics_alone(level):
  """Same seed and actions: the same trajectory as the real level, 3 episodes."""
  actions = np.concatenate([np.tile(GRASP, (150, 1)),
                            np.random.RandomState(4).uniform(size=(150, 9))])
  real = _run(_load(_kind(level), seed=5), 3, actions)
  null = _run(_load(level, seed=5), 3, actions)
  for e, (r, n) in enumerate(zip(real, null)):
    np.testing.assert_array_equal(r['qpos'], n['qpos'], err_msg=f'episode {e}')
    np.testing.assert_array_equal(r['rewards'], n['rewards'])
    np.testing.assert_array_equal(r['real'], n['real'])
    assert not np.array_equal(r['obs'], n['obs'])


@pytest.fixture(scope='module')
def touch_null_grasp():
  """Five 3 s episodes of the fixed grasp under touch_null, seed 1."""
  return _run(_load('touch_null', seed=1), 5)


def test_null_replays_frames_of_the_previous_episode(touch_null_grasp):
  episodes = touch_null_grasp
  for e in range(1, len(episodes)):
    previous = episodes[e - 1]['real'][1:]        # its recorded steps
    frames = {f.tobytes() for f in previous}
    null = episodes[e]['obs']
    # Every shown frame (all three pads together) is one real frame of the
    # previous episode, and not the current episode's own frame.
    assert all(f.tobytes() in frames for f in null)
    same = np.all(null == episodes[e]['real'], axis=(1, 2))
    assert same.mean() < 0.05
  # The first episode draws from a reference episode (random activations,
  # mostly without contact), not from its own readings.
  first = episodes[0]
  own = {f.tobytes() for f in first['real']}
  touching = [f for f in first['obs'] if f.any()]
  assert 0 < len(touching) < 0.5 * len(first['obs'])
  assert not any(f.tobytes() in own for f in touching)


def test_null_is_uncorrelated_with_the_real_channel(touch_null_grasp):
  """Per pad, pooled over episodes 2-5 (1204 pairs; sd of r about 0.03)."""
  null = np.concatenate([e['obs'][:, :, 0] for e in touch_null_grasp[1:]])
  real = np.concatenate([e['real'][:, :, 0] for e in touch_null_grasp[1:]])
  assert np.all(real.std(axis=0) > 10.0)   # N: the grasp varies the readings
  for k in range(3):
    r = np.corrcoef(null[:, k], real[:, k])[0, 1]
    assert abs(r) < 0.12, (k, r)


def test_null_marginal_matches_the_real_one(touch_null_grasp):
  """Pooled over episodes 2-5: the null mean within 10% of the real one, the
  std within 15% (over seeds 1, 11, 12: within 3% and 8%)."""
  null = np.concatenate([e['obs'][:, :, 0] for e in touch_null_grasp[1:]])
  real = np.concatenate([e['real'][:, :, 0] for e in touch_null_grasp[1:]])
  np.testing.assert_allclose(null.mean(axis=0), real.mean(axis=0), rtol=0.1)
  np.testing.assert_allclose(null.std(axis=0), real.std(axis=0), rtol=0.15)
  # and the share of no-contact readings
  np.testing.assert_allclose((null == 0).mean(axis=0), (real == 0).mean(axis=0),
                             atol=0.05)


def test_force_null_draws_whole_3d_frames():
  episodes = _run(_load('force_null', seed=2), 2)
  frames = {f.tobytes() for f in episodes[0]['real'][1:]}
  assert all(f.tobytes() in frames for f in episodes[1]['obs'])
  assert episodes[1]['obs'].shape[1:] == (3, 3)


def test_null_is_seeded_by_the_environment():
  a = _run(_load('touch_null', seed=3), 2)
  b = _run(_load('touch_null', seed=3), 2)
  c = _run(_load('touch_null', seed=4), 2)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x['obs'], y['obs'])
  assert not np.array_equal(a[1]['obs'], c[1]['obs'])


@pytest.mark.parametrize('level', ['touch_shift', 'force_shift'])
def test_shift_shows_the_previous_episode_rotated(level):
  """Every episode after the first shows the previous one's real readings in
  their own order, from one offset, wrapping around; offsets vary."""
  episodes = _run(_load(level, seed=1, time_limit=1.5), 4)
  offsets = []
  for e in range(1, len(episodes)):
    previous = episodes[e - 1]['real'][1:]          # its recorded steps, T
    shown = episodes[e]['obs']                      # T + 1 observations
    n = len(previous)
    matches = [o for o in range(n) if np.array_equal(
        shown, previous[(o + np.arange(len(shown))) % n])]
    assert len(matches) == 1, (e, matches)
    offsets.append(matches[0])
    assert not np.array_equal(shown[:-1], episodes[e]['real'][:-1])
  assert len(set(offsets)) > 1, offsets
  # The first episode shows the reference episode in order, not its own.
  first = episodes[0]
  assert not np.array_equal(first['obs'], first['real'])


def test_shift_keeps_the_time_structure():
  """The shifted channel is as smooth in time as the real one (lag-1
  autocorrelation), where the redrawn null is not."""
  def lag1(x):
    x = x - x.mean()
    return float((x[1:] * x[:-1]).sum() / (x * x).sum())

  shift = _run(_load('touch_shift', seed=2), 3)
  null = _run(_load('touch_null', seed=2), 3)
  for e in (1, 2):
    real = lag1(shift[e - 1]['real'][1:, 0, 0])
    assert real > 0.3
    assert lag1(shift[e]['obs'][:, 0, 0]) == pytest.approx(real, abs=0.05)
    assert abs(lag1(null[e]['obs'][:, 0, 0])) < 0.15


@pytest.mark.parametrize('level', ['touch_zeros', 'force_zeros'])
def test_zeros_show_zero(level):
  episodes = _run(_load(level, seed=3), 2)
  for e in episodes:
    assert np.abs(e['real']).max() > 10.0     # N: the pads touch the ball
    assert e['obs'].shape[1:] == (3, 1 if level.startswith('touch') else 3)
    np.testing.assert_array_equal(e['obs'], 0.0)
  # The sensor model acts on what the level shows: zeros read the bias.
  biased = _run(_load(level, seed=3, sensor_bias=2.5), 1)[0]
  np.testing.assert_array_equal(biased['obs'], 2.5)


def test_controls_are_named_by_channel_and_kind():
  assert sensing.NULL_LEVELS == ('touch_null', 'force_null', 'touch_shift',
                                 'force_shift', 'touch_zeros', 'force_zeros')
  assert [sensing.channel(lv) for lv in sensing.NULL_LEVELS] == ['touch', 'force'] * 3
  assert [sensing.control(lv) for lv in sensing.ALL_SENSING_LEVELS] == [
      None, None, None, 'null', 'null', 'shift', 'shift', 'zeros', 'zeros']


# ---------------------------------------------------------------------------
# Input scaling.


def test_tactile_scaling_is_off_by_default():
  scaling = sensing.TactileInput()
  assert not scaling.on and scaling.scale is None and scaling.transform == 'none'
  assert not sensing.TactileInput(tactile_transform=None).on


@pytest.mark.parametrize('level', ['force', 'touch_null', 'force_shift'])
def test_tactile_scale_divides_exactly(level):
  plain = _run(_load(level, seed=4), 2)
  scaled = _run(_load(level, seed=4, tactile_scale=37.5), 2)
  for p, e in zip(plain, scaled):
    np.testing.assert_array_equal(p['qpos'], e['qpos'])
    np.testing.assert_array_equal(e['obs'], p['obs'] / 37.5)
    assert np.abs(p['obs']).max() > 10.0


def test_tactile_transform_log1p_after_scale_and_sensor_model(plain_force):
  episodes = _corrupted(plain_force, tactile_scale=10.0, tactile_transform='log1p',
                        sensor_bias=-1.5)
  for e in episodes:
    x = (e['real'] - 1.5) / 10.0
    np.testing.assert_array_equal(e['obs'], np.sign(x) * np.log1p(np.abs(x)))
  unscaled = _corrupted(plain_force, tactile_transform='log1p')
  np.testing.assert_array_equal(
      unscaled[0]['obs'], np.sign(plain_force[0]['real'])
      * np.log1p(np.abs(plain_force[0]['real'])))


@pytest.mark.parametrize('name,value', [
    ('tactile_scale', 0.0), ('tactile_scale', float('inf')), ('tactile_scale', '10'),
    ('tactile_transform', 'sqrt'), ('tactile_gain', 2.0)])
def test_tactile_input_bad_values(name, value):
  with pytest.raises(ValueError) as e:
    sensing.TactileInput(**{name: value})
  assert name in str(e.value) and '\n' not in str(e.value)


# ---------------------------------------------------------------------------
# Sensor models.


def test_sensor_model_is_off_by_default():
  model = sensing.SensorModel()
  assert not model.corrupts and model.delay == 0 and model.saturation is None
  for level in ('touch', 'force'):
    env = _load(level)
    for finger in env.task.hand.fingers:
      obs = getattr(finger.observables, level)
      assert obs.corruptor is None and obs.delay is None
    episode = _run(env, 1)[0]
    np.testing.assert_array_equal(episode['obs'], episode['real'])


@pytest.fixture(scope='module')
def plain_force():
  """Two episodes of the grasp under plain `force`, seed 7."""
  return _run(_load('force', seed=7), 2)


def _corrupted(plain, level='force', **options):
  """Runs `level` with options; asserts the physics equals `plain`."""
  episodes = _run(_load(level, seed=7, **options), 2)
  for p, e in zip(plain, episodes):
    np.testing.assert_array_equal(p['qpos'], e['qpos'])
    np.testing.assert_array_equal(p['real'], e['real'])
  return episodes


def test_sensor_noise(plain_force):
  episodes = _corrupted(plain_force, sensor_noise=2.0)
  err = np.concatenate([e['obs'] - e['real'] for e in episodes]).ravel()
  assert abs(err.mean()) < 0.15          # N; se of the mean ~0.05
  assert err.std() == pytest.approx(2.0, rel=0.05)
  # independent between episodes and channels
  assert not np.array_equal(episodes[0]['obs'] - episodes[0]['real'],
                            episodes[1]['obs'] - episodes[1]['real'])


def test_sensor_noise_rel(plain_force):
  episodes = _corrupted(plain_force, sensor_noise_rel=0.1)
  obs = np.concatenate([e['obs'] for e in episodes]).ravel()
  real = np.concatenate([e['real'] for e in episodes]).ravel()
  big = np.abs(real) > 20.0              # N
  assert big.sum() > 500
  assert ((obs - real)[big] / real[big]).std() == pytest.approx(0.1, rel=0.1)
  zero = real == 0.0
  np.testing.assert_array_equal(obs[zero], 0.0)


def test_sensor_bias(plain_force):
  episodes = _corrupted(plain_force, sensor_bias=-1.5)
  for e in episodes:
    np.testing.assert_allclose(e['obs'], e['real'] - 1.5, rtol=0, atol=1e-12)


def test_sensor_saturation(plain_force):
  episodes = _corrupted(plain_force, sensor_saturation=100.0)
  real = np.concatenate([e['real'] for e in episodes])
  assert (np.abs(real) > 100.0).any()    # the limit is reached
  for e in episodes:
    np.testing.assert_array_equal(e['obs'], np.clip(e['real'], -100.0, 100.0))


def test_sensor_quantization(plain_force):
  episodes = _corrupted(plain_force, sensor_quantization=5.0)
  for e in episodes:
    steps = e['obs'] / 5.0
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert np.all(np.abs(e['obs'] - e['real']) <= 2.5 + 1e-9)


def test_sensor_dropout(plain_force):
  episodes = _corrupted(plain_force, sensor_dropout=0.25)
  obs = np.concatenate([e['obs'] for e in episodes])
  real = np.concatenate([e['real'] for e in episodes])
  dropped = np.all(obs == 0.0, axis=2) & np.any(real != 0.0, axis=2)
  kept = np.all(obs == real, axis=2)
  assert np.all(dropped | kept)          # a reading is lost whole, or exact
  assert dropped.mean() == pytest.approx(0.25, abs=0.04)   # se ~0.014


@pytest.mark.parametrize('delay', [1, 3])
def test_sensor_delay(plain_force, delay):
  episodes = _corrupted(plain_force, sensor_delay=delay)
  for e in episodes:
    # Step t shows the reading of step t - delay; before that, zeros
    # (Composer's default padding).
    np.testing.assert_array_equal(e['obs'][delay:], e['real'][:-delay])
    np.testing.assert_array_equal(e['obs'][:delay], 0.0)


def test_sensor_delay_padding_with_the_first_reading():
  from dm_control import composer  # pylint: disable=g-import-not-at-top
  env = hand_suite.load(
      'hand', 'roll',
      task_kwargs={'sensing': 'force', 'random': 7, 'sensor_delay': 2,
                   'time_limit': 0.5},
      environment_kwargs={'delayed_observation_padding':
                          composer.ObservationPadding.INITIAL_VALUE})
  episode = _run(env, 1)[0]
  np.testing.assert_array_equal(episode['obs'][:2],
                                np.stack([episode['real'][0]] * 2))
  np.testing.assert_array_equal(episode['obs'][2:], episode['real'][:-2])


def test_sensor_options_combine_in_the_documented_order(plain_force):
  options = dict(sensor_bias=3.0, sensor_saturation=50.0,
                 sensor_quantization=4.0)
  episodes = _corrupted(plain_force, **options)
  for e in episodes:
    expected = np.round(np.clip(e['real'] + 3.0, -50.0, 50.0) / 4.0) * 4.0
    np.testing.assert_allclose(e['obs'], expected, rtol=0, atol=1e-9)


def test_sensor_model_on_touch_and_seeding():
  options = dict(sensor_noise=1.0, sensor_dropout=0.1)
  a = _run(_load('touch', seed=8, **options), 2)
  b = _run(_load('touch', seed=8, **options), 2)
  c = _run(_load('touch', seed=9, **options), 1)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x['obs'], y['obs'])
  assert a[0]['obs'].shape[1:] == (3, 1)
  assert not np.array_equal(a[0]['obs'] - a[0]['real'],
                            c[0]['obs'] - c[0]['real'])


@pytest.mark.parametrize('delay', [pytest.param(0, marks=SLOW), 2])
def test_all_options_fast_path_equals_composer(delay):
  options = dict(sensor_noise=1.0, sensor_noise_rel=0.05, sensor_bias=0.5,
                 sensor_dropout=0.1, sensor_quantization=0.5,
                 sensor_saturation=300.0, sensor_delay=delay)
  for level in ('force', 'touch_null'):
    fast = _run(_load(level, seed=6, fast_step=True, **options), 2)
    slow = _run(_load(level, seed=6, fast_step=False, **options), 2)
    for x, y in zip(fast, slow):
      for key in x:
        np.testing.assert_array_equal(x[key], y[key], err_msg=f'{level} {key}')


@pytest.mark.parametrize('name,value', [
    ('sensor_noise', -1.0), ('sensor_delay', 0.5), ('sensor_dropout', 1.5),
    ('sensor_saturation', -3.0), ('sensor_bias', 'big'), ('sensor_gain', 2.0)])
def test_sensor_model_bad_values(name, value):
  with pytest.raises(ValueError) as e:
    sensing.SensorModel(**{name: value})
  assert name in str(e.value) and '\n' not in str(e.value)


def test_cost_measurement_runs(capsys):
  """`python -m hand_suite --cost_rounds=R` prints one row per configuration."""
  from hand_suite import __main__ as cli  # pylint: disable=g-import-not-at-top
  cli.measure_cost(rounds=2, steps=3)
  lines = capsys.readouterr().out.strip().splitlines()
  assert len(lines) == 1 + len(cli.COST_CONFIGS)
  assert lines[1].split()[0] == 'force' and ' 1.00 ' in lines[1]
  labels = {label for label, _, _ in cli.COST_CONFIGS}
  assert set(sensing.NULL_LEVELS) <= labels
  for name in sensing.SENSOR_OPTIONS:
    assert any(label.startswith(name) for label in labels), name
