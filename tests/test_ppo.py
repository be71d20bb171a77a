"""Tests of agents/ppo.py, agents/networks.py and agents/policy.py.

On a tiny dm_env point mass (no simulator mocks).
"""

import collections
import dataclasses
import io
import math
import os
import struct
import sys
from typing import Tuple
import zipfile

import dm_env
from dm_env import specs
import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from agents import atomic  # noqa: E402
from agents import networks  # noqa: E402
from agents import ppo  # noqa: E402

torch.set_num_threads(1)
# Leaves are views into one flat buffer on purpose (agents/ppo.py says why).
pytestmark = pytest.mark.filterwarnings('ignore:grad and param do not obey')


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


class Counter(dm_env.Environment):
  """Emits a counter: the k-th observation this env emits (reset or step) is k.

  Episode lengths cycle through ``lengths``; odd-numbered episodes end with
  discount 0 (terminal), even-numbered ones with discount 1 (a time limit). The
  reward of a step is 1 + its observation / 100. Every emitted observation and
  whether it was LAST is logged.
  """

  def __init__(self, lengths=(5, 9, 3, 12, 7)):
    self._lengths, self._k, self._t, self._episode = lengths, 0, 0, 0
    self.log = []  # (value, is_last)

  def _emit(self, last):
    obs = {'count': np.array([float(self._k)])}
    self.log.append((float(self._k), last))
    self._k += 1
    return obs

  def reset(self):
    self._t = 0
    return dm_env.restart(self._emit(False))

  def step(self, action):
    self._t += 1
    length = self._lengths[self._episode % len(self._lengths)]
    if self._t < length:
      return dm_env.transition(1.0 + self._k / 100.0, self._emit(False))
    self._episode += 1
    reward = 1.0 + self._k / 100.0
    if self._episode % 2 == 1:
      return dm_env.termination(reward, self._emit(True))
    return dm_env.truncation(reward, self._emit(True))

  def observation_spec(self):
    return {'count': specs.Array((1,), np.float64, 'count')}

  def action_spec(self):
    return specs.BoundedArray((1,), np.float64, -1.0, 1.0, 'u')


def _small_cfg(preset='paper', **kw):
  """A preset on small batches; 'modern+obs_norm' is modern with the normaliser on."""
  d = dict(steps_per_batch=128, minibatch_size=32, epochs=2)
  if preset == 'modern+obs_norm':
    preset, d['normalize_observations'] = 'modern', True
  d.update(kw)
  return dataclasses.replace(ppo.PPOConfig.preset(preset), **d)


def _returns(env, cfg, steps, seed):
  out = []
  ppo.train(env, cfg, steps, seed, on_episode=lambda r: out.append(r['return']))
  return out


def _params(agent):
  return agent._params.flat.detach().clone()


# ------------------------------------------------------------------ config


def test_presets_and_unknown_preset():
  assert ppo.PRESETS == ('paper', 'modern')
  assert ppo.PPOConfig.paper() == ppo.PPOConfig.preset('paper') == ppo.PPOConfig()
  cfg = ppo.PPOConfig.paper()
  # stable-baselines PPO1 defaults (ppo1/pposgd_simple.py:52-54).
  assert (cfg.gamma, cfg.gae_lambda, cfg.steps_per_batch, cfg.epochs, cfg.minibatch_size,
          cfg.learning_rate, cfg.adam_eps, cfg.clip_range, cfg.entropy_coef) == (
              0.99, 0.95, 256, 4, 64, 1e-3, 1e-5, 0.2, 0.01)
  # PPO1 behaviour: raw-space clipping, no filter, every end terminal, per-batch std.
  assert (cfg.action_map, cfg.normalize_observations, cfg.bootstrap_time_limit,
          cfg.advantage_norm, cfg.advantage_eps, cfg.stale_first_action) == (
              'clip', False, False, 'batch', 0.0, True)
  m = ppo.PPOConfig.modern()
  assert (m.action_map, m.normalize_observations, m.bootstrap_time_limit,
          m.advantage_norm, m.stale_first_action) == ('affine', False, True, 'minibatch', False)
  assert dataclasses.replace(m, action_map='clip',
                             bootstrap_time_limit=False, advantage_norm='batch',
                             advantage_eps=0.0, stale_first_action=True) == cfg
  with pytest.raises(ValueError, match='paper, modern'):
    ppo.PPOConfig.preset('nope')
  with pytest.raises(ValueError, match='advantage_norm'):
    ppo.PPOConfig(advantage_norm='x')
  with pytest.raises(ValueError, match='action_map'):
    ppo.PPOConfig(action_map='tanh')
  for c in (cfg, m):
    assert ppo.PPOConfig.from_dict(c.to_dict()) == c


# ------------------------------------------------------------------ GAE


def _lambda_return(r, nv, term, ends, gamma, lam, t):
  """The lambda-return from the weighted n-step returns (not GAE's recursion)."""
  n_max = 0
  while True:  # the segment from t to its episode end or the batch end
    n_max += 1
    if ends[t + n_max - 1] or t + n_max == len(r):
      break

  def g(n):  # n-step return, bootstrapping from next_values[t + n - 1]
    boot = 0.0 if term[t + n - 1] else nv[t + n - 1]
    return sum(gamma ** k * r[t + k] for k in range(n)) + gamma ** n * boot

  return ((1 - lam) * sum(lam ** (n - 1) * g(n) for n in range(1, n_max))
          + lam ** (n_max - 1) * g(n_max))


def test_gae_equals_lambda_return_time_limit_bootstraps_terminal_does_not():
  gamma, lam = 0.9, 0.5
  # Steps 0,1: an episode ending at a time limit after step 1 (bootstrap V=10).
  # Step 2: a terminal end (its next value 100 must be ignored). Steps 3-5: the batch
  # ends mid-episode; next value 4 bootstraps.
  r = np.array([1.0, 2.0, 3.0, 4.0, -1.0, 0.5])
  v = np.array([0.5, 1.0, 2.0, 3.0, 1.5, -0.5])
  nv = np.array([1.0, 10.0, 100.0, 1.5, -0.5, 4.0])
  term = np.array([False, False, True, False, False, False])
  ends = np.array([False, True, True, False, False, False])
  adv, ret = ppo.compute_gae(r, v, nv, term, ends, gamma, lam)
  expected = [_lambda_return(r, nv, term, ends, gamma, lam, t) for t in range(6)]
  np.testing.assert_allclose(ret, expected, rtol=1e-12)
  np.testing.assert_allclose(adv, ret - v, rtol=1e-12)
  assert ret[2] == pytest.approx(3.0)  # terminal: the reward alone
  assert ret[1] == pytest.approx(2.0 + 0.9 * 10.0)  # time limit: r + gamma V(final)
  # Batched over members (trailing axis) gives the per-member results.
  adv2, _ = ppo.compute_gae(np.stack([r, r], 1), np.stack([v, v], 1), np.stack([nv, nv], 1),
                            np.stack([term, term], 1), np.stack([ends, ends], 1), gamma, lam)
  np.testing.assert_allclose(adv2[:, 1], adv)
  with pytest.raises(ValueError, match='shape'):
    ppo.compute_gae(r, v[:3], nv, term, ends, gamma, lam)


# ------------------------------------------------------------------ distributions, Adam, normaliser


def test_log_prob_and_entropy_match_torch_distributions():
  g = torch.Generator().manual_seed(0)
  mean = torch.randn(3, 7, 4, generator=g)
  log_std = torch.randn(3, 1, 4, generator=g) * 0.5
  actions = mean + torch.randn(3, 7, 4, generator=g) * 2.0
  ref = torch.distributions.Normal(mean, log_std.exp())
  torch.testing.assert_close(networks.gaussian_log_prob(actions, mean, log_std),
                             ref.log_prob(actions).sum(-1), rtol=1e-5, atol=1e-5)
  torch.testing.assert_close(networks.gaussian_entropy(log_std[:, 0]),
                             ref.entropy()[:, 0].sum(-1), rtol=1e-5, atol=1e-5)


def _run_adam(opt_step, flat, grads):
  out = []
  for gr in grads:
    flat.grad = gr.clone()
    opt_step()
    out.append(flat.detach().clone())
  return out


def test_adam_is_mpi_adams_formula_and_differs_from_torch_adam_only_by_epsilon():
  g = torch.Generator().manual_seed(1)
  grads = [torch.randn(2, 50, generator=g) * 10.0 ** torch.randint(-7, 1, (2, 50), generator=g)
           for _ in range(6)]
  lr, eps, b1, b2 = 1e-3, 1e-5, 0.9, 0.999
  start = torch.randn(2, 50, generator=g)

  def ours(eps):
    flat = start.clone()
    adam = networks.Adam(flat, eps)
    return _run_adam(lambda: adam.step(lr), flat, grads)

  # MpiAdam (stable_baselines/common/mpi_adam.py) in float64 numpy.
  p, m, v = start.double().numpy(), np.zeros((2, 50)), np.zeros((2, 50))
  formula = []
  for t, gr in enumerate(grads, 1):
    gr = gr.double().numpy()
    step = lr * np.sqrt(1 - b2 ** t) / (1 - b1 ** t)
    m, v = b1 * m + (1 - b1) * gr, b2 * v + (1 - b2) * gr * gr
    p = p - step * m / (np.sqrt(v) + eps)
    formula.append(p.copy())
  for a, b in zip(ours(eps), formula):
    np.testing.assert_allclose(a.numpy(), b, rtol=0, atol=1e-6)

  def torch_adam(eps):
    flat = start.clone().requires_grad_(False)
    opt = torch.optim.Adam([flat], lr=lr, betas=(b1, b2), eps=eps)
    return _run_adam(opt.step, flat, grads)

  # Without epsilon the two formulas are the same algebra.
  for a, b in zip(ours(0.0), torch_adam(0.0)):
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
  # With it they differ where |g| is near eps: torch adds eps after the bias
  # correction, MpiAdam before, so ours equals torch's Adam with eps / sqrt(1 - b2^t).
  ours_eps, torch_eps = ours(eps), torch_adam(eps)
  assert float((ours_eps[0] - torch_eps[0]).abs().max()) > 1e-4
  torch.testing.assert_close(ours_eps[0], torch_adam(eps / math.sqrt(1 - b2))[0],
                             rtol=0, atol=1e-6)


def test_obs_normalizer_matches_numpy_mean_and_std_of_the_fed_data():
  rng = np.random.RandomState(0)
  data = rng.normal([3.0, -200.0, 0.0], [0.5, 40.0, 1e-3], size=(500, 2, 3))
  norm = networks.ObsNormalizer(2, 3, clip=10.0)
  for x in data:
    norm.update(x)
  np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-6)
  # The prior (variance 1 at count 1e-4) moves the variance by ~1e-4 / 500 absolute.
  np.testing.assert_allclose(norm.var, data.var(0), rtol=1e-5, atol=1e-6)
  x = data[-1] + np.array([0.0, 0.0, 1.0])  # the last entry is far out: clipped at 10
  z = norm.normalize(x)
  assert z.dtype == np.float32
  expected = np.clip((x - data.mean(0)) / np.sqrt(data.var(0) + 1e-8), -10, 10)
  np.testing.assert_allclose(z, expected, rtol=1e-4, atol=1e-4)
  assert np.all(z[:, 2] == 10.0)


def test_orthogonal_init_gains_as_mlp_policy():
  """MlpPolicy (ortho_init): orthonormal columns x gain: sqrt 2 hidden, 0.01 pi, 1 vf."""
  layout = networks.Layout(5, 3, (64, 64))
  row = torch.zeros(1, layout.size)
  networks.init_member(layout, row, ppo.PPOConfig.paper(), torch.Generator().manual_seed(0))
  v = layout.views(row)
  w = v['pi1w'][0]  # (64, 64)
  torch.testing.assert_close(w.T @ w, 2.0 * torch.eye(64), rtol=0, atol=1e-5)
  w0 = v['vf0w'][0]  # (5, 64): orthonormal rows (fan-in < fan-out)
  torch.testing.assert_close(w0 @ w0.T, 2.0 * torch.eye(5), rtol=0, atol=1e-5)
  np.testing.assert_allclose(v['pi2w'][0, :, :3].norm(dim=0).numpy(), 0.01, rtol=1e-5)
  np.testing.assert_allclose(v['vf2w'][0, :, :1].norm(dim=0).numpy(), 1.0, rtol=1e-5)
  assert float(v['vf2w'][0, :, 1:].abs().sum()) == 0.0  # padding column
  assert float(v['log_std'].abs().sum()) == 0.0
  assert float(v['pi0b'].abs().sum()) == 0.0


# ------------------------------------------------------------------ clipped objective


def _policy_grad(ratio, adv, clip=0.2):
  """Gradient of the clipped policy loss w.r.t. the policy parameters for one sample."""
  torch.manual_seed(0)
  layout = networks.Layout(2, 1, (8,))
  params = networks.Params(layout, torch.zeros(1, layout.size), with_grad=True)
  networks.init_member(layout, params.flat, ppo.PPOConfig(policy_init_gain=1.0),
                       torch.Generator().manual_seed(0))
  obs = torch.tensor([[[0.3, -0.2]]])
  act = torch.tensor([[[0.5]]])
  with torch.no_grad():
    mean = networks.policy_mean(obs, params.layers('pi'), 1)
    logp = networks.gaussian_log_prob(act, mean, params.t['log_std'].unsqueeze(1))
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


# ------------------------------------------------------------------ rollout across batches


def _train_counter(preset, n_members=2, batches=4, **kw):
  """Trains on Counter envs (batches of 16) and records every on_rollout call."""
  cfg = _small_cfg(preset, steps_per_batch=16, minibatch_size=8, epochs=2,
                   learning_rate=1e-2, **kw)
  envs = [Counter(lengths=(5, 9, 3, 12, 7)[i:] + (5, 9, 3, 12, 7)[:i])
          for i in range(n_members)]
  infos = []

  def on_rollout(info):  # value_fn / policy_fn hold the current parameters: use them now
    b = info['batch']
    x = np.ascontiguousarray(b.inputs.transpose(1, 0, 2))
    nx = np.ascontiguousarray(b.next_inputs.transpose(1, 0, 2))
    # The raw observation the next batch starts from (its first acted-on one).
    x0 = np.array([[[_stream(e)[0][len(infos) * 16 + 16]] for e in envs]], np.float32)
    infos.append(dict(batch=b, values=info['values'], returns=info['returns'],
                      v=info['value_fn'](x).T, v_next=info['value_fn'](nx).T,
                      std=np.exp(info['log_std']),
                      means=info['policy_fn'](x).transpose(1, 0, 2),
                      next_first_mean=info['policy_fn'](x0.transpose(1, 0, 2))[:, 0, 0]))
  ppo.train_batched(envs, cfg, 16 * batches, list(range(n_members)), on_rollout=on_rollout)
  return envs, infos


def _stream(env):
  """(acted-on observations, final observations) in emission order."""
  acted = [v for v, last in env.log if not last]
  finals = [v for v, last in env.log if last]
  return np.array(acted), np.array(finals)


@pytest.mark.parametrize('preset', ['paper', 'modern', 'modern+obs_norm'])
def test_policy_and_value_receive_exactly_the_emitted_observations(preset):
  envs, infos = _train_counter(preset)
  assert len(infos) == 4  # 3 batch boundaries
  for i, env in enumerate(envs):
    acted, finals = _stream(env)
    obs = np.concatenate([d['batch'].observations[:, i, 0] for d in infos])
    inputs = np.concatenate([d['batch'].inputs[:, i, 0] for d in infos])
    ends = np.concatenate([d['batch'].ends[:, i] for d in infos])
    next_in = np.concatenate([d['batch'].next_inputs[:, i, 0] for d in infos])
    terminals = np.concatenate([d['batch'].terminals[:, i] for d in infos])
    assert ends.sum() >= 4 and 0 < terminals.sum() < ends.sum()  # both kinds of end
    # The observations acted on are the emitted ones, in order (the log also holds
    # the observation after the last step, which the next batch would act on).
    np.testing.assert_array_equal(obs, acted[:64])
    if preset != 'modern+obs_norm':
      expect_in, expect_final = acted[:64], finals[:ends.sum()]
    else:  # VecNormalize's stream: every acted-on observation, normalised with
      # the statistics including itself; a final observation with those of the
      # reset observation that follows it.
      c0 = 1e-4

      def normalized(x, seen):
        n = len(seen)
        mu = seen.sum() / (n + c0)
        var = (c0 + ((seen - seen.mean()) ** 2).sum() + seen.mean() ** 2 * c0 * n / (n + c0)
               ) / (n + c0)
        return np.clip((x - mu) / np.sqrt(var + 1e-8), -10, 10)

      expect_in = np.array([normalized(acted[j], acted[:j + 1]) for j in range(64)])
      end_pos = np.nonzero(ends)[0]
      expect_final = np.array([normalized(f, acted[:j + 2]) for f, j in zip(finals, end_pos)])
    np.testing.assert_allclose(inputs, expect_in, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(next_in[ends], expect_final, rtol=1e-5, atol=1e-6)
    # Inside an episode the next input is the next step's input.
    np.testing.assert_array_equal(next_in[:-1][~ends[:-1]], inputs[1:][~ends[:-1]])
  for k, d in enumerate(infos):
    b = d['batch']
    x = np.ascontiguousarray(b.inputs.transpose(1, 0, 2))
    # The values are V of those inputs (same kernel and shapes: bit for bit).
    np.testing.assert_array_equal(d['values'], d['v'])
    # The actions are the policy's means of those inputs plus std x their noise.
    # PPO1 draws the first action of a batch before the update, with the previous
    # parameters (its mean and std).
    means = b.actions[:, :, 0] - d['std'][None, :, 0] * b.noise[:, :, 0]
    if preset == 'paper' and k > 0:
      np.testing.assert_allclose(means[1:], d['means'][1:, :, 0], atol=1e-5)
      prev = infos[k - 1]['next_first_mean']
      stale = b.actions[0, :, 0] - infos[k - 1]['std'][:, 0] * b.noise[0, :, 0]
      np.testing.assert_allclose(stale, prev, atol=1e-5)
      assert np.all(np.abs(prev - d['means'][0, :, 0]) > 1e-4)  # not the new policy's
    else:
      np.testing.assert_allclose(means, d['means'][..., 0], atol=1e-5)
    assert 0.3 < np.std(b.noise) < 3.0


@pytest.mark.parametrize('preset', ['paper', 'modern'])
def test_time_limit_bootstraps_in_modern_terminal_in_paper(preset):
  _, infos = _train_counter(preset, n_members=1)
  gamma = 0.99
  n_trunc = 0
  for d in infos:
    b = d['batch']
    v_next = d['v_next']
    for t in np.nonzero(b.ends[:, 0])[0]:
      r, ret = b.rewards[t, 0], d['returns'][t, 0]
      if preset == 'modern' and not b.terminals[t, 0]:
        n_trunc += 1
        assert abs(gamma * v_next[t, 0]) > 1e-3  # the check below can tell
        assert ret == pytest.approx(r + gamma * v_next[t, 0], rel=1e-6)
      else:
        assert ret == pytest.approx(r, rel=1e-6)
  assert preset == 'paper' or n_trunc >= 2


# ------------------------------------------------------------------ learning


@pytest.mark.parametrize('preset', ['paper', 'modern'])
def test_learns_point_mass(preset):
  returns = _returns(PointMass(seed=0), ppo.PPOConfig.preset(preset), 12_000, seed=0)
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


def _train_group(preset, seeds, steps=384, **kw):
  rets = {i: [] for i in range(len(seeds))}
  agents = ppo.train_batched([PointMass(seed=s) for s in seeds], _small_cfg(preset, **kw),
                             steps, seeds, on_episode=lambda i, r: rets[i].append(r['return']))
  return rets, [_params(a) for a in agents]


@pytest.mark.parametrize('preset', ['paper', 'modern', 'modern+obs_norm'])
def test_same_group_twice_is_bit_identical_and_another_seed_differs(preset):
  """Same seeds, composition, machine and thread count: identical bits."""
  r1, p1 = _train_group(preset, [5, 6, 7])
  r2, p2 = _train_group(preset, [5, 6, 7])
  assert r1 == r2
  assert all(torch.equal(a, b) for a, b in zip(p1, p2))
  r3, p3 = _train_group(preset, [5, 6, 8])
  assert r3[2] != r1[2] and not torch.equal(p3[2], p1[2])
  assert r3[0] == r1[0]  # members do not leak into each other (same N, same kernels)


def test_batched_member_equals_its_solo_run_to_float_tolerance():
  """Not bitwise: bmm kernels for N=3 and N=1 round differently on some CPUs.

  float32 rounding (~6e-8 relative) seeds differences of ~1e-7 after one update
  (measured on AMD EPYC); after 3 updates of Adam with lr 1e-3 they stay far below
  1e-4, while a bug (another member's data, seed or gradient leaking in) moves
  parameters by ~1e-3 per update, and another seed by ~1e-1.
  """
  seeds = [11, 12, 13]
  rets, params = _train_group('modern+obs_norm', seeds)
  for i, s in enumerate(seeds):
    solo_rets, solo_params = _train_group('modern+obs_norm', [s])
    np.testing.assert_allclose(solo_rets[0], rets[i], rtol=1e-4)
    torch.testing.assert_close(solo_params[0], params[i], rtol=0, atol=1e-4)
  assert float((params[0] - params[1]).abs().max()) > 1e-2


def test_grad_norm_clipping_is_per_member():
  rets, params = _train_group('modern', [0, 1], steps=256, max_grad_norm=0.01)
  solo_rets, solo_params = _train_group('modern', [1], steps=256, max_grad_norm=0.01)
  torch.testing.assert_close(solo_params[0], params[1], rtol=0, atol=1e-4)
  _, unclipped = _train_group('modern', [1], steps=256)
  assert float((unclipped[0] - solo_params[0]).abs().max()) > 1e-3  # the clip did act


def test_batched_envs_must_match():
  with pytest.raises(ValueError, match='differs'):
    ppo.train_batched([PointMass(), PointMass(extra_obs=True)], _small_cfg(), 128, [0, 1])
  with pytest.raises(ValueError, match='one seed per env'):
    ppo.train_batched([PointMass(), PointMass()], _small_cfg(), 128, [0])


# ------------------------------------------------------------------ save / load


@pytest.mark.parametrize('preset', ['paper', 'modern', 'modern+obs_norm'])
def test_save_load_act_identical(tmp_path, monkeypatch, preset):
  env = PointMass(seed=2)
  agent = ppo.train(env, _small_cfg(preset), 256, 0)
  path = str(tmp_path / 'agent.pt')
  writes = []
  real = atomic.atomic_write
  monkeypatch.setattr(atomic, 'atomic_write',
                      lambda p, data: (writes.append(p), real(p, data)))
  agent.save(path)
  assert writes == [path]  # through the project's one atomic writer
  assert os.listdir(tmp_path) == ['agent.pt']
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


def test_load_damaged_empty_or_foreign_file_raises_value_error_naming_it(tmp_path):
  good = str(tmp_path / 'good.pt')
  ppo.train(PointMass(), _small_cfg(), 128, 0).save(good)
  data = open(good, 'rb').read()
  cases = {'empty.pt': b'', 'truncated.pt': data[:len(data) // 2],
           'garbage.pt': b'not a torch file at all\n' * 10}
  buf = io.BytesIO()
  torch.save({'weights': torch.zeros(3)}, buf)
  cases['foreign.pt'] = buf.getvalue()
  buf = io.BytesIO()
  torch.save(torch.zeros(3), buf)
  cases['tensor.pt'] = buf.getvalue()
  state = torch.load(good, weights_only=True)
  state['params'] = state['params'][:, :10]
  buf = io.BytesIO()
  torch.save(state, buf)
  cases['wrong_shape.pt'] = buf.getvalue()
  for name, contents in cases.items():
    path = str(tmp_path / name)
    with open(path, 'wb') as f:
      f.write(contents)
    with pytest.raises(ValueError) as e:
      ppo.load(path)
    assert path in str(e.value), (name, str(e.value))
    # One line, and not torch's advice to load with weights_only=False.
    assert '\n' not in str(e.value) and 'weights_only' not in str(e.value), name
  with pytest.raises(FileNotFoundError):
    ppo.load(str(tmp_path / 'missing.pt'))


def _entry_holding(data: bytes, content: bytes) -> Tuple[int, int]:
  """(offset, size) of the stored bytes of the zip entry whose contents are `content`."""
  with zipfile.ZipFile(io.BytesIO(data)) as z:
    for info in z.infolist():
      name_len, extra_len = struct.unpack('<HH', data[info.header_offset + 26:
                                                      info.header_offset + 30])
      offset = info.header_offset + 30 + name_len + extra_len
      if info.file_size == len(content) and data[offset:offset + len(content)] == content:
        return offset, info.file_size
  raise AssertionError('no zip entry holds these bytes')


def test_a_flipped_bit_in_the_weights_is_refused_in_one_line(tmp_path):
  agent = ppo.train(PointMass(), _small_cfg('modern', normalize_observations=True), 256, 0)
  good = str(tmp_path / 'good.pt')
  agent.save(good)
  data = open(good, 'rb').read()
  state = torch.load(good, weights_only=True)
  assert len(state['sha256']) == 64
  obs = PointMass(seed=3).reset().observation
  np.testing.assert_array_equal(ppo.load(good).act(obs, deterministic=True),
                                agent.act(obs, deterministic=True))
  for what, tensor in (('weights', state['params']),
                       ('normaliser', state['normalizer']['mean'])):
    offset, size = _entry_holding(data, tensor.numpy().tobytes())
    flipped = bytearray(data)
    flipped[offset + size // 2] ^= 0x01  # one bit, inside the entry's stored bytes
    path = str(tmp_path / f'flipped_{what}.pt')
    with open(path, 'wb') as f:
      f.write(bytes(flipped))
    with zipfile.ZipFile(path) as z:
      assert z.testzip() is not None  # the damage is real: the entry's CRC fails
    with pytest.raises(ValueError) as e:
      ppo.load(path)
    message = str(e.value)
    assert path in message and 'SHA-256' in message and '\n' not in message, (what, message)


def test_act_on_a_non_finite_observation_names_the_keys():
  env = PointMass(extra_obs=True)
  agent = ppo.train(env, _small_cfg(), 128, 0)
  obs = dict(env.reset().observation)
  key = sorted(obs)[-1]
  for bad in (np.nan, np.inf, 1e300):  # 1e300: finite, but beyond float32
    broken = dict(obs)
    broken[key] = np.full_like(np.asarray(obs[key], np.float64), bad)
    with pytest.raises(ValueError, match=f'observation is not finite in {key}'):
      agent.act(broken)
    with pytest.raises(ValueError, match=f'member 0: observation is not finite in {key}'):
      ppo.BatchedPolicy([agent]).act([broken])
  agent.act(obs)  # a finite observation still acts


def test_load_into_different_spec_raises(tmp_path):
  path = str(tmp_path / 'agent.pt')
  ppo.train(PointMass(), _small_cfg(), 128, 0).save(path)
  with pytest.raises(ValueError, match='observation spec'):
    ppo.load(path, env=PointMass(extra_obs=True))
  with pytest.raises(ValueError, match='action spec maximum'):
    ppo.load(path, env=PointMass(minimum=-1.0, maximum=2.0))


def test_action_maps_paper_clips_raw_samples_modern_maps_affinely():
  env = PointMass(minimum=0.0, maximum=1.0)  # muscle-like [0, 1]
  obs = env.reset().observation
  paper = ppo.train(env, _small_cfg('paper', learning_rate=1e-12), 128, 0)  # ~untrained
  # PPO1: mean ~0 in the env's units, std 1, clipped to [0, 1]: about half exactly 0.
  assert paper.act(obs, deterministic=True)[0] == pytest.approx(0.0, abs=0.05)
  s = np.array([paper.act(obs)[0] for _ in range(400)])
  assert 0.4 < np.mean(s == 0.0) < 0.6 and 0.1 < np.mean(s == 1.0) < 0.22
  modern = ppo.train(env, _small_cfg('modern', learning_rate=1e-12), 128, 0)
  # [-1, 1] -> [0, 1]: the mean maps to the middle, std 1 is halved, then clipped.
  assert modern.act(obs, deterministic=True)[0] == pytest.approx(0.5, abs=0.05)
  s = np.array([modern.act(obs)[0] for _ in range(400)])
  assert s.min() >= 0.0 and s.max() <= 1.0
  assert 0.25 < np.mean(s == 0.0) + np.mean(s == 1.0) < 0.4  # P(|z| > 1) = 0.32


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
  real_params = networks.Params

  class Spy(real_params):
    def __init__(self, *a, **k):
      super().__init__(*a, **k)
      captured.setdefault('flat', self.flat)

  monkeypatch.setattr(networks, 'Params', Spy)

  def on_update(i, d):
    if d['update'] == 3:
      with torch.no_grad():
        captured['flat'][0, 0] = float('nan')

  with pytest.raises(FloatingPointError, match='update 4'):
    ppo.train(PointMass(), _small_cfg(), 128 * 6, 0, on_update=on_update)


# ------------------------------------------------------------------ batched acting


@pytest.mark.parametrize('preset', ['paper', 'modern', 'modern+obs_norm'])
def test_batched_policy_acts_as_each_agent_alone(preset):
  """Tolerance, not bitwise: the N-member kernels may round unlike N=1 on some CPUs."""
  agents = ppo.train_batched([PointMass(seed=s) for s in range(3)], _small_cfg(preset),
                             256, [4, 5, 6])
  policy = ppo.BatchedPolicy(agents)
  for k in range(4):
    obs = [PointMass(seed=10 * k + i).reset().observation for i in range(3)]
    batched = policy.act(obs)
    solo = [a.act(o, deterministic=True) for a, o in zip(agents, obs)]
    for b, s in zip(batched, solo):
      assert b.shape == s.shape == (1,) and b.dtype == s.dtype == np.float64
      np.testing.assert_allclose(b, s, rtol=0, atol=1e-4)
    # Members do not mix: the same call with a member left out (None) gives the
    # others' actions unchanged (same N, same kernels).
    partial = policy.act([obs[0], None, obs[2]])
    assert partial[1] is None
    np.testing.assert_array_equal(partial[0], batched[0])
    np.testing.assert_array_equal(partial[2], batched[2])
    np.testing.assert_array_equal(ppo.act_batched(agents, obs), batched)
  assert abs(float(batched[0][0]) - float(batched[1][0])) > 1e-6  # own parameters each
  # A group of one is Agent.act exactly.
  one = ppo.BatchedPolicy(agents[1:2])
  for k in range(4):
    o = PointMass(seed=k).reset().observation
    np.testing.assert_array_equal(one.act([o])[0], agents[1].act(o, deterministic=True))


def test_batched_policy_refuses_mixed_agents():
  a = ppo.train(PointMass(), _small_cfg(), 128, 0)
  b = ppo.train(PointMass(extra_obs=True), _small_cfg(), 128, 0)
  c = ppo.train(PointMass(), _small_cfg('modern'), 128, 0)
  with pytest.raises(ValueError, match='at least one'):
    ppo.BatchedPolicy([])
  with pytest.raises(ValueError, match='spec differs'):
    ppo.BatchedPolicy([a, b])
  with pytest.raises(ValueError, match='another config'):
    ppo.BatchedPolicy([a, c])
  with pytest.raises(ValueError, match='need 1 observations'):
    ppo.BatchedPolicy([a]).act([])
