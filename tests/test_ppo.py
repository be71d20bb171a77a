"""Tests of agents/ppo.py on a tiny dm_env point mass (no simulator mocks)."""

import collections
import dataclasses
import math
import os
import sys

import dm_env
from dm_env import specs
import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from agents import ppo  # noqa: E402

torch.set_num_threads(1)


class PointMass(dm_env.Environment):
  """A 1-D point mass that must reach the target at 0.

  x_{t+1} = clip(x_t + 0.1 * u_t, -2, 2), u in [-1, 1] (or the given bounds);
  reward -x^2; 40-step episodes ending at a time limit (discount 1), or, with
  ``terminal=True``, ending with discount 0 as soon as |x| < 0.05.
  """

  def __init__(self, seed=0, horizon=40, minimum=-1.0, maximum=1.0, dtype=np.float64,
               extra_obs=False, terminal=False, nan_reward_at=None):
    self._rng = np.random.RandomState(seed)
    self._horizon, self._terminal = horizon, terminal
    self._min, self._max, self._dtype = minimum, maximum, dtype
    self._extra, self._nan_at, self._count = extra_obs, nan_reward_at, 0
    self._x, self._t = 0.0, 0

  def _obs(self):
    obs = collections.OrderedDict(position=np.array([self._x]),
                                  target=np.zeros(1))
    if self._extra:
      obs['extra'] = np.ones(2)
    return obs

  def reset(self):
    self._x = self._rng.uniform(-1.0, 1.0)
    self._t = 0
    return dm_env.restart(self._obs())

  def step(self, action):
    u = float(np.asarray(action).ravel()[0])
    u = 2.0 * (u - self._min) / (self._max - self._min) - 1.0 if np.isfinite(self._max) else u
    self._x = float(np.clip(self._x + 0.1 * u, -2.0, 2.0))
    self._t += 1
    self._count += 1
    reward = -self._x ** 2
    if self._nan_at is not None and self._count >= self._nan_at:
      reward = float('nan')
    if self._terminal and abs(self._x) < 0.05:
      return dm_env.termination(reward, self._obs())
    if self._t >= self._horizon:
      return dm_env.truncation(reward, self._obs())
    return dm_env.transition(reward, self._obs())

  def observation_spec(self):
    spec = collections.OrderedDict(position=specs.Array((1,), np.float64, 'position'),
                                   target=specs.Array((1,), np.float64, 'target'))
    if self._extra:
      spec['extra'] = specs.Array((2,), np.float64, 'extra')
    return spec

  def action_spec(self):
    if np.issubdtype(self._dtype, np.integer):
      return specs.DiscreteArray(3, name='u')
    return specs.BoundedArray((1,), self._dtype, self._min, self._max, 'u')


def _small_cfg(**kw):
  d = dict(steps_per_batch=128, minibatch_size=32, epochs=2)
  d.update(kw)
  return ppo.PPOConfig(**d)


def _returns(env, cfg, steps, seed):
  out = []
  ppo.train(env, cfg, steps, seed, on_episode=lambda r: out.append(r['return']))
  return out


# ------------------------------------------------------------------ config


def test_presets_and_unknown_preset():
  assert ppo.PPOConfig.paper() == ppo.PPOConfig.preset('paper')
  assert set(ppo.PRESETS) >= {'paper', 'cleanrl'}
  cfg = ppo.PPOConfig.paper()
  assert (cfg.gamma, cfg.gae_lambda, cfg.steps_per_batch, cfg.epochs, cfg.minibatch_size,
          cfg.learning_rate, cfg.adam_eps, cfg.clip_range, cfg.entropy_coef) == (
              0.99, 0.95, 256, 4, 64, 1e-3, 1e-5, 0.2, 0.01)
  with pytest.raises(ValueError, match='paper'):
    ppo.PPOConfig.preset('nope')
  with pytest.raises(ValueError, match='advantage_norm'):
    ppo.PPOConfig(advantage_norm='x')
  assert ppo.PPOConfig.from_dict(cfg.to_dict()) == cfg


# ------------------------------------------------------------------ GAE


def test_gae_hand_computed_time_limit_bootstraps_terminal_does_not():
  gamma, lam = 0.9, 0.5
  # Steps 0,1: one episode ending at a time limit after step 1 (bootstrap V=10).
  # Step 2: a terminal end (its next value 100 must be ignored). Step 3: the batch
  # ends mid-episode; next value 4 bootstraps.
  r = np.array([1.0, 2.0, 3.0, 4.0])
  v = np.array([0.5, 1.0, 2.0, 3.0])
  nv = np.array([1.0, 10.0, 100.0, 4.0])
  term = np.array([False, False, True, False])
  ends = np.array([False, True, True, False])
  adv, ret = ppo.compute_gae(r, v, nv, term, ends, gamma, lam)
  d3 = 4.0 + 0.9 * 4.0 - 3.0  # 4.6
  d2 = 3.0 - 2.0  # terminal: no bootstrap -> 1.0
  d1 = 2.0 + 0.9 * 10.0 - 1.0  # time limit: bootstrap -> 10.0
  d0 = 1.0 + 0.9 * 1.0 - 0.5  # 1.4
  expected = np.array([d0 + gamma * lam * d1, d1, d2, d3])
  np.testing.assert_allclose(adv, expected)
  np.testing.assert_allclose(ret, expected + v)
  np.testing.assert_allclose(expected, [1.4 + 0.45 * 10.0, 10.0, 1.0, 4.6])
  # Batched over members (trailing axis) gives the per-member results.
  adv2, _ = ppo.compute_gae(np.stack([r, r], 1), np.stack([v, v], 1), np.stack([nv, nv], 1),
                            np.stack([term, term], 1), np.stack([ends, ends], 1), gamma, lam)
  np.testing.assert_allclose(adv2[:, 1], expected)
  with pytest.raises(ValueError, match='shape'):
    ppo.compute_gae(r, v[:3], nv, term, ends, gamma, lam)


# ------------------------------------------------------------------ clipped objective


def _policy_grad(ratio, adv, clip=0.2):
  """Gradient of the clipped policy loss w.r.t. the policy parameters for one sample."""
  torch.manual_seed(0)
  layout = ppo._Layout(2, 1, (8,))
  params = ppo._Params(layout, torch.zeros(1, layout.size), with_grad=True)
  ppo._init_member(layout, params.flat, ppo.PPOConfig(policy_init_gain=1.0),
                   torch.Generator().manual_seed(0))
  obs = torch.tensor([[[0.3, -0.2]]])
  act = torch.tensor([[[0.5]]])
  with torch.no_grad():
    mean = ppo._policy_mean(obs, params.layers('pi'), 1)
    logp = ppo._gaussian_log_prob(act, mean, params.t['log_std'].unsqueeze(1))
  old = logp - math.log(ratio)  # so that pi / pi_old == ratio
  loss, *_rest, r, _ = ppo.ppo_loss(params.layers('pi'), params.layers('vf'), params.t['log_std'],
                                    obs, act, torch.tensor([[adv]]), torch.zeros(1, 1), old,
                                    clip, 0.0, 0.0)
  assert r.item() == pytest.approx(ratio, rel=1e-5)
  params.grad.zero_()
  loss.sum().backward()
  return params.grad.abs().sum().item()


@pytest.mark.parametrize('ratio,adv,blocked', [
    (1.5, 1.0, True),    # above 1 + clip with A > 0: the clip blocks further increase
    (0.5, -1.0, True),   # below 1 - clip with A < 0: the clip blocks further decrease
    (1.5, -1.0, False),  # above 1 + clip but A < 0: gradient flows (pessimistic bound)
    (0.5, 1.0, False),   # below 1 - clip but A > 0: gradient flows
    (1.1, 1.0, False),   # inside the clip range
    (0.9, -1.0, False),
])
def test_clipped_objective_gradient(ratio, adv, blocked):
  g = _policy_grad(ratio, adv)
  if blocked:
    assert g == 0.0
  else:
    assert g > 1e-4


# ------------------------------------------------------------------ observations


def test_flatten_follows_spec_order_for_nested_mixed_shapes():
  spec = collections.OrderedDict(
      z=specs.Array((2,), np.float64),
      a=collections.OrderedDict(q=specs.Array((2, 2), np.float64),
                                b=specs.Array((), np.float64)),
      m=specs.Array((1,), np.int32))
  keys = ppo.observation_keys(spec)
  assert keys == ('z', ('a', 'q'), ('a', 'b'), 'm')
  obs = {'m': np.array([7], np.int32), 'a': {'b': np.float64(5.0),
                                             'q': np.array([[1.0, 2.0], [3.0, 4.0]])},
         'z': np.array([-1.0, -2.0])}
  flat = ppo.flatten_observation(obs, keys)
  assert flat.dtype == np.float32
  np.testing.assert_array_equal(flat, [-1, -2, 1, 2, 3, 4, 5, 7])
  out = np.zeros(8, np.float32)
  ppo.flatten_observation(obs, keys, out=out)
  np.testing.assert_array_equal(out, flat)


# ------------------------------------------------------------------ learning


def test_learns_point_mass():
  returns = _returns(PointMass(seed=0), ppo.PPOConfig.paper(), 12_000, seed=0)
  first, last = np.mean(returns[:20]), np.mean(returns[-20:])
  # Random actions: about -14 per episode; reaching and holding 0: about -3.
  assert last > first + 3.0, (first, last)
  assert last > -6.0, (first, last)


def test_terminal_episodes_and_records():
  records = []
  ppo.train(PointMass(seed=1, terminal=True), _small_cfg(), 256, 0,
            on_episode=records.append)
  assert records and [r['episode'] for r in records] == list(range(1, len(records) + 1))
  assert all(set(r) == {'episode', 'steps', 'return', 'length', 'wall_time_s'} for r in records)
  assert sum(r['length'] for r in records) == records[-1]['steps']


def test_on_update_diagnostics():
  diags = []
  ppo.train(PointMass(), _small_cfg(), 256, 0, on_update=lambda i, d: diags.append((i, d)))
  assert [d['update'] for _, d in diags] == [1, 2]
  assert all(i is None for i, _ in diags)
  keys = {'update', 'steps', 'learning_rate', 'clip_range', 'policy_loss', 'value_loss',
          'entropy', 'approx_kl', 'clip_fraction', 'explained_variance', 'samples_per_s'}
  assert keys <= set(diags[0][1])
  assert diags[0][1]['learning_rate'] == pytest.approx(1e-3)
  assert diags[1][1]['learning_rate'] == pytest.approx(0.5e-3)
  assert diags[1][1]['clip_range'] == pytest.approx(0.1)


# ------------------------------------------------------------------ reproducibility


def test_same_seed_same_returns_and_different_seed_differs():
  cfg = _small_cfg()
  a = _returns(PointMass(seed=3), cfg, 640, 5)
  b = _returns(PointMass(seed=3), cfg, 640, 5)
  c = _returns(PointMass(seed=3), cfg, 640, 6)
  assert a == b
  assert a != c


def test_batched_members_equal_solo_runs_bit_identical():
  cfg = _small_cfg()
  seeds = [11, 12, 13]
  batched = {i: [] for i in range(3)}
  agents = ppo.train_batched([PointMass(seed=s) for s in seeds], cfg, 512, seeds,
                             on_episode=lambda i, r: batched[i].append(r['return']))
  for i, s in enumerate(seeds):
    solo = []
    agent = ppo.train(PointMass(seed=s), cfg, 512, s,
                      on_episode=lambda r: solo.append(r['return']))
    assert solo == batched[i]  # bit-identical, not approximately equal
    assert torch.equal(agent._params.flat, agents[i]._params.flat)


def test_batched_envs_must_match():
  with pytest.raises(ValueError, match='differs'):
    ppo.train_batched([PointMass(), PointMass(extra_obs=True)], _small_cfg(), 128, [0, 1])
  with pytest.raises(ValueError, match='one seed per env'):
    ppo.train_batched([PointMass(), PointMass()], _small_cfg(), 128, [0])


# ------------------------------------------------------------------ save / load


def test_save_load_act_identical(tmp_path):
  env = PointMass(seed=2)
  agent = ppo.train(env, _small_cfg(), 256, 0)
  path = str(tmp_path / 'agent.pt')
  agent.save(path)
  assert os.listdir(tmp_path) == ['agent.pt']  # no temp file left behind
  loaded = ppo.load(path, env=PointMass())
  obs = [PointMass(seed=k).reset().observation for k in range(5)]
  for o in obs:
    np.testing.assert_array_equal(agent.act(o, deterministic=True),
                                  loaded.act(o, deterministic=True))
  # Stochastic: same generator state -> same samples.
  a1 = [agent.act(o) for o in obs]
  a2 = [loaded.act(o) for o in obs]
  np.testing.assert_array_equal(a1, a2)
  assert all(-1.0 <= a[0] <= 1.0 for a in a1)
  assert agent.value(obs[0]) == loaded.value(obs[0])
  assert loaded.config == agent.config


def test_load_into_different_spec_raises(tmp_path):
  path = str(tmp_path / 'agent.pt')
  ppo.train(PointMass(), _small_cfg(), 128, 0).save(path)
  with pytest.raises(ValueError, match='observation spec'):
    ppo.load(path, env=PointMass(extra_obs=True))
  with pytest.raises(ValueError, match='action spec maximum'):
    ppo.load(path, env=PointMass(minimum=-1.0, maximum=2.0))


def test_action_mapping_to_bounds():
  env = PointMass(minimum=0.0, maximum=1.0)  # muscle-like [0, 1]
  agent = ppo.train(env, _small_cfg(learning_rate=1e-12), 128, 0)  # ~untrained
  obs = env.reset().observation
  # Policy head starts near 0 -> deterministic action near the middle of [0, 1].
  assert agent.act(obs, deterministic=True)[0] == pytest.approx(0.5, abs=0.05)
  samples = np.array([agent.act(obs)[0] for _ in range(200)])
  assert samples.min() >= 0.0 and samples.max() <= 1.0
  assert 0.2 < samples.std() < 0.5  # std 1 in [-1, 1] space, halved by the map, clipped


# ------------------------------------------------------------------ bad input


def test_bad_inputs():
  with pytest.raises(TypeError, match='dm_env.Environment'):
    ppo.train(object(), None, 128, 0)
  with pytest.raises(ValueError, match='finite'):
    ppo.train(PointMass(minimum=-np.inf, maximum=np.inf), None, 128, 0)
  with pytest.raises(ValueError, match='effectively'):
    ppo.train(PointMass(minimum=-1e10, maximum=1e10), None, 128, 0)
  with pytest.raises(ValueError, match='discrete|floating'):
    ppo.train(PointMass(dtype=np.int64), None, 128, 0)
  with pytest.raises(ValueError, match='total_steps'):
    ppo.train(PointMass(), None, 0, 0)


def test_nan_reward_stops_training_naming_the_update():
  env = PointMass(nan_reward_at=300)  # the reward becomes NaN during the 2nd batch of 256
  with pytest.raises(FloatingPointError, match='update 2'):
    ppo.train(env, _small_cfg(steps_per_batch=256), 1024, 0)


def test_nan_parameters_injected_from_callback_name_the_update(monkeypatch):
  captured = {}
  real_params = ppo._Params

  class Spy(real_params):
    def __init__(self, *a, **k):
      super().__init__(*a, **k)
      captured.setdefault('flat', self.flat)

  monkeypatch.setattr(ppo, '_Params', Spy)

  def on_update(i, d):
    if d['update'] == 3:
      with torch.no_grad():
        captured['flat'][0, 0] = float('nan')

  with pytest.raises(FloatingPointError, match='update 4'):
    ppo.train(PointMass(), _small_cfg(), 128 * 6, 0, on_update=on_update)


def test_normc_init_unit_norm_per_unit_and_heads():
  """PPO1's normc: every unit's incoming weight vector has norm = gain."""
  layout = ppo._Layout(5, 3, (64, 64))
  row = torch.zeros(1, layout.size)
  cfg = dataclasses.replace(ppo.PPOConfig.paper(), init='normc', hidden_init_gain=1.0)
  ppo._init_member(layout, row, cfg, torch.Generator().manual_seed(0))
  v = layout.views(row)
  np.testing.assert_allclose(v['pi0w'][0].norm(dim=0).numpy(), 1.0, rtol=1e-5)  # per unit
  np.testing.assert_allclose(v['pi2w'][0, :, :3].norm(dim=0).numpy(), 0.01, rtol=1e-5)
  np.testing.assert_allclose(v['vf2w'][0, :, :1].norm(dim=0).numpy(), 1.0, rtol=1e-5)
  assert float(v['vf2w'][0, :, 1:].abs().sum()) == 0.0  # padding column
  assert float(v['log_std'].abs().sum()) == 0.0


def test_cleanrl_preset_runs_with_per_member_grad_clip():
  cfg = dataclasses.replace(ppo.PPOConfig.preset('cleanrl'), steps_per_batch=128,
                            minibatch_size=32, epochs=2)
  seeds = [0, 1]
  batched = {0: [], 1: []}
  ppo.train_batched([PointMass(seed=s) for s in seeds], cfg, 256, seeds,
                    on_episode=lambda i, r: batched[i].append(r['return']))
  solo = _returns(PointMass(seed=1), cfg, 256, 1)
  assert solo == batched[1]  # grad-norm clipping is per member
