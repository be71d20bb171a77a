"""A hand-written PyTorch PPO for any ``dm_env`` environment, batched over seeds.

The file reads top to bottom like CleanRL's ``ppo_continuous_action.py``: the
networks, the observation normaliser, GAE, the training loop (rollout,
advantages, update), the trained ``Agent`` and save/load. The config
(``PPOConfig`` and its presets, ``agents/config.py``) and the dm_env boundary
(observation keys, flattening, spec checks, ``agents/envspec.py``) are torch-free
modules, re-exported here, so that the experiment driver checks a sweep's flags
and envs without importing torch. Every choice, with its stable-baselines source
line, is in ``docs/ppo.md``.

Presets
    ``paper`` is stable-baselines (v2) PPO1 with
    ``stable_baselines.common.policies.MlpPolicy`` and all defaults, as the
    authors' script calls it: gamma 0.99, GAE lambda 0.95, 256 steps per batch,
    4 epochs of shuffled minibatches of 64, Adam 1e-3 (MpiAdam's formula, epsilon
    1e-5), clip 0.2, entropy 0.01, MSE value loss with coefficient 1, learning
    rate and clip range annealed linearly, separate 2 x 64 tanh MLPs with
    orthogonal init (sqrt 2 hidden, 0.01 policy head, 1 value head, biases 0),
    state-independent log-std 0, the Gaussian sampled in the raw action space and
    clipped to the bounds before ``env.step`` (the unclipped sample is stored),
    no observation filter, advantages standardised per batch, every episode end
    terminal, and the first action of each batch drawn by the previous batch's
    policy (PPO1's segment generator samples it before the update).
    ``modern`` departs from PPO1 where a published implementation does and the
    departure can be defended (each a ``PPOConfig`` field, off in ``paper``).

Batched Monte Carlo members
    Every layer holds one weight tensor of shape (N, in, out) and one bias of shape
    (N, 1, out) and is applied with ``torch.baddbmm``, so N independent trainings
    (seeds) share one forward/backward and one Adam call. Each member has its own
    seed, its own ``torch.Generator`` (initialisation, action noise, minibatch
    permutations), its own observation normaliser and its own environment. The loss
    is the SUM over members of each member's mean loss, so each member's gradient is
    its solo gradient; Adam is elementwise, so its state is per member too. Member i
    of a batch of N therefore computes the same numbers as its solo run up to the
    rounding of the matrix kernels, which depends on N and the CPU (about 1e-7
    after one update on some CPUs): a result is a function of the config, the
    group composition, the CPU, the library versions and the thread count. The
    same group on the same machine reproduces bit for bit.

Everything runs on CPU in float32 (observation statistics and GAE in float64).
``train`` does not change the torch thread count: set ``torch.set_num_threads(1)``
in the caller for reproducible numbers.
"""

import dataclasses
import hashlib
import io
import json
import math
import pickle
import time
from typing import Any, Callable, Dict, List, Optional, Sequence

import warnings

import numpy as np
import torch

from agents import atomic
# Re-exported (ppo.PPOConfig, ppo.flatten_observation, ...): torch-free modules.
from agents.config import PPOConfig
from agents.config import PRESETS
from agents.envspec import KeyPath  # pylint: disable=unused-import
from agents.envspec import check_env as _check_env
from agents.envspec import _observation_signature
from agents.envspec import _spec_differences
from agents.envspec import flatten_observation
from agents.envspec import nonfinite_keys
from agents.envspec import observation_keys

# --------------------------------------------------------------------------------------
# Networks: flat per-member parameter rows, layers are (N, in, out) views
# --------------------------------------------------------------------------------------

_PAD = 64  # each member's row is padded to a multiple of this many floats (SIMD-neutral)


class _Layout:
  """Where each tensor of one member lives inside its flat parameter row."""

  def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
    self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)
    self.entries = []  # (name, offset, shape)
    offset = 0
    # Output heads are at least 2 wide: torch's bmm takes a different kernel for a
    # width-1 output when the batch is 1, so a solo run (N = 1) would round its value
    # head (and a 1-D action's head) otherwise than the members of a batch. Batched
    # and solo agree only to float tolerance anyway (module docstring); this keeps
    # one avoidable kernel difference out. The padding columns start at 0, get
    # exactly zero gradient and so stay 0.
    self.head_width = {'pi': max(act_dim, 2), 'vf': 2}
    self.out_dim = {'pi': act_dim, 'vf': 1}
    for net in ('pi', 'vf'):
      sizes = (obs_dim,) + self.hidden + (self.head_width[net],)
      for j in range(len(sizes) - 1):
        for kind, shape in (('w', (sizes[j], sizes[j + 1])), ('b', (1, sizes[j + 1]))):
          self.entries.append((f'{net}{j}{kind}', offset, shape))
          offset += _ceil_to(shape[0] * shape[1], _PAD)
    self.entries.append(('log_std', offset, (act_dim,)))
    offset += _ceil_to(act_dim, _PAD)
    self.size = offset
    self.n_layers = len(self.hidden) + 1

  def views(self, flat: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Views of a (N, size) buffer as (N, *shape) tensors."""
    n = flat.shape[0]
    return {name: flat[:, off:off + int(np.prod(shape))].view((n,) + shape)
            for name, off, shape in self.entries}


def _ceil_to(x: int, m: int) -> int:
  return -(-x // m) * m


class _Params:
  """Leaf tensors (views into ``flat``) with their grads as views into ``grad``."""

  def __init__(self, layout: _Layout, flat: torch.Tensor, with_grad: bool):
    self.layout, self.flat = layout, flat
    self.t = {k: v.detach() for k, v in layout.views(flat).items()}
    self.grad = None
    if with_grad:
      self.grad = torch.zeros_like(flat)
      grads = layout.views(self.grad)
      for k, v in self.t.items():
        v.requires_grad_(True)
        v.grad = grads[k]  # autograd accumulates in place into the flat grad buffer
      self.flat.grad = self.grad

  def layers(self, net: str):
    return [(self.t[f'{net}{j}w'], self.t[f'{net}{j}b']) for j in range(self.layout.n_layers)]


class _Adam:
  """PPO1's MpiAdam on one flat (N, P) buffer: elementwise, so per member independent.

  step = -lr * sqrt(1 - b2^t) / (1 - b1^t) * m / (sqrt(v) + eps), exactly as
  stable-baselines' ``common/mpi_adam.py`` (epsilon inside the bias correction;
  ``torch.optim.Adam`` adds it after the correction). Hand-written because
  torch.optim's per-call Python overhead (~150 us) exceeds the arithmetic.
  """

  def __init__(self, flat: torch.Tensor, eps: float, beta1: float = 0.9,
               beta2: float = 0.999):
    self.flat, self.eps, self.beta1, self.beta2 = flat, eps, beta1, beta2
    self.m = torch.zeros_like(flat)
    self.v = torch.zeros_like(flat)
    self.t = 0

  @torch.no_grad()
  def step(self, lr: float) -> None:
    g = self.flat.grad
    self.t += 1
    a = lr * math.sqrt(1.0 - self.beta2 ** self.t) / (1.0 - self.beta1 ** self.t)
    self.m.mul_(self.beta1).add_(g, alpha=1.0 - self.beta1)
    self.v.mul_(self.beta2).addcmul_(g, g, value=1.0 - self.beta2)
    self.flat.addcdiv_(self.m, self.v.sqrt().add_(self.eps), value=-a)


def _init_member(layout: _Layout, row: torch.Tensor, cfg: PPOConfig,
                 generator: torch.Generator) -> None:
  """Initialises one member's row (1, size) from its generator.

  Orthogonal weights as stable-baselines' ``ortho_init`` (hidden gain
  ``hidden_init_gain``, heads ``policy_init_gain`` / ``value_init_gain``), zero
  biases, log-std ``log_std_init``. ``torch.nn.init.orthogonal_`` (QR) draws from
  the same distribution as ``ortho_init`` (SVD of a Gaussian), not the same numbers.
  """
  views = layout.views(row)
  with torch.no_grad():
    for net, head_gain in (('pi', cfg.policy_init_gain), ('vf', cfg.value_init_gain)):
      for j in range(layout.n_layers):
        w = views[f'{net}{j}w'][0]  # (in, out)
        gain = head_gain if j == layout.n_layers - 1 else cfg.hidden_init_gain
        out = layout.out_dim[net] if j == layout.n_layers - 1 else w.shape[1]
        t = torch.empty(out, w.shape[0])  # nn.Linear's (out, in) convention
        torch.nn.init.orthogonal_(t, gain=gain, generator=generator)
        w.zero_()
        w[:, :out].copy_(t.T)
        views[f'{net}{j}b'].zero_()
    views['log_std'].fill_(cfg.log_std_init)


def _mlp(x: torch.Tensor, layers) -> torch.Tensor:
  """Batched tanh MLP: x (N, B, in) -> (N, B, out)."""
  for w, b in layers[:-1]:
    x = torch.tanh(torch.baddbmm(b, x, w))
  w, b = layers[-1]
  return torch.baddbmm(b, x, w)


def _policy_mean(x: torch.Tensor, pi_layers, act_dim: int) -> torch.Tensor:
  """Mean action in [-1, 1] space: (N, B, D) -> (N, B, A)."""
  return _mlp(x, pi_layers)[..., :act_dim]


def _value(x: torch.Tensor, vf_layers) -> torch.Tensor:
  """Value estimate: (N, B, D) -> (N, B)."""
  return _mlp(x, vf_layers)[..., 0]




# The ufunc behind np.clip for float arrays with both bounds (numpy's _methods._clip
# calls exactly this), without np.clip's two Python wrappers (~15 us a call here).
# np.clip (the public wrapper of the same ufunc, so the same results) where
# numpy's private module layout is not the expected one.
_clip = getattr(getattr(getattr(np, '_core', None), 'umath', None), 'clip', np.clip)  # pylint: disable=protected-access


def _to_env_action(u: np.ndarray, cfg: PPOConfig, low: np.ndarray,
                   high: np.ndarray) -> np.ndarray:
  """The env action for Gaussian samples ``u`` (..., A).

  'clip' (PPO1, ``common/runners.py``): ``clip(u, low, high)``. 'affine':
  ``u`` clipped to [-1, 1] and mapped onto [low, high].
  """
  if cfg.action_map == 'clip':
    return _clip(u, low, high)
  return low + (_clip(u, -1.0, 1.0) + 1.0) * (0.5 * (high - low))


_LOG_2PI = math.log(2.0 * math.pi)

# Leaves are strided views into the flat buffer, so autograd notes (once) that their
# grads do not have "its" preferred layout; that is intended (grads accumulate in place
# into the flat grad buffer), so silence that one message.
warnings.filterwarnings('ignore', message='grad and param do not obey the gradient layout')


def _gaussian_log_prob(actions, mean, log_std):
  """Diagonal Gaussian log-density summed over the last axis (no torch.distributions)."""
  z = (actions - mean) * torch.exp(-log_std)
  return -0.5 * (z * z).sum(-1) - log_std.sum(-1) - 0.5 * _LOG_2PI * actions.shape[-1]


def _gaussian_entropy(log_std):
  """Entropy of a diagonal Gaussian, summed over the last axis."""
  return log_std.sum(-1) + 0.5 * (1.0 + _LOG_2PI) * log_std.shape[-1]


def ppo_loss(pi_layers, vf_layers, log_std, obs, actions, advantages, returns, old_log_prob,
             clip: float, entropy_coef: float, value_coef: float):
  """PPO1's per-member loss on one minibatch (all tensors batched over members).

  loss_i = -mean(min(r A, clip(r, 1 - c, 1 + c) A)) - entropy_coef * H
           + value_coef * mean((V - R)^2),   r = exp(log pi(a|s) - log pi_old(a|s)).

  Args:
    pi_layers, vf_layers: [(W (N, in, out), b (N, 1, out)), ...] of the two MLPs.
    log_std: (N, A) state-independent log-std.
    obs: (N, B, D) network inputs; actions: (N, B, A) unclipped samples.
    advantages, returns, old_log_prob: (N, B).
    clip: clip range c. entropy_coef, value_coef: loss coefficients.

  Returns:
    (loss (N,), policy_loss (N,), value_loss (N,), entropy (N,), ratio (N, B),
    log_ratio (N, B)); sum ``loss`` over members before ``backward``.
  """
  mean = _policy_mean(obs, pi_layers, actions.shape[-1])
  logp = _gaussian_log_prob(actions, mean, log_std.unsqueeze(1))
  logratio = logp - old_log_prob
  ratio = torch.exp(logratio)
  policy_loss = -torch.min(ratio * advantages,
                           ratio.clamp(1.0 - clip, 1.0 + clip) * advantages).mean(1)
  v = _value(obs, vf_layers)
  value_loss = (v - returns).square().mean(1)
  entropy = _gaussian_entropy(log_std)
  loss = policy_loss - entropy_coef * entropy + value_coef * value_loss
  return loss, policy_loss, value_loss, entropy, ratio, logratio


# --------------------------------------------------------------------------------------
# Observation normaliser
# --------------------------------------------------------------------------------------


class ObsNormalizer:
  """SB3 VecNormalize's observation filter, one per member (float64 statistics).

  ``update`` merges one observation per member into a running mean and variance
  (the parallel algorithm of SB3's ``RunningMeanStd``: mean 0, variance 1 and count
  1e-4 before any data); ``normalize`` returns
  ``clip((x - mean) / sqrt(var + 1e-8), -clip, clip)`` as float32.
  """

  def __init__(self, n: int, dim: int, clip: float, count_eps: float = 1e-4,
               var_eps: float = 1e-8):
    self.mean = np.zeros((n, dim))
    self.var = np.ones((n, dim))
    self.count = np.full((n, 1), count_eps)
    self.clip, self.var_eps = float(clip), float(var_eps)

  def update(self, x: np.ndarray) -> None:
    """Merges x, shape (N, dim): one observation per member."""
    delta = x.astype(np.float64) - self.mean
    total = self.count + 1.0
    self.mean = self.mean + delta / total
    self.var = (self.var * self.count + np.square(delta) * self.count / total) / total
    self.count = total

  def normalize(self, x: np.ndarray) -> np.ndarray:
    """x: (..., N, dim) -> float32, same shape."""
    z = (x - self.mean) / np.sqrt(self.var + self.var_eps)
    return np.clip(z, -self.clip, self.clip).astype(np.float32)

  def state(self, i: int) -> Dict[str, Any]:
    """Member i's statistics (copies)."""
    return dict(mean=self.mean[i].copy(), var=self.var[i].copy(),
                count=float(self.count[i, 0]))

  @classmethod
  def from_state(cls, state: Dict[str, Any], clip: float) -> 'ObsNormalizer':
    """A one-member normaliser with the statistics of ``state``."""
    mean = np.asarray(state['mean'], np.float64)
    norm = cls(1, mean.shape[0], clip)
    norm.mean[0], norm.var[0] = mean, np.asarray(state['var'], np.float64)
    norm.count[0, 0] = float(state['count'])
    return norm


# --------------------------------------------------------------------------------------
# GAE
# --------------------------------------------------------------------------------------


def compute_gae(rewards, values, next_values, dones_terminal, episode_ends, gamma: float,
                lam: float):
  """Generalised advantage estimation over a batch with time on axis 0.

  ``next_values[t]`` is the value of the observation that follows step t in its
  episode: V(obs[t+1]) inside an episode, V(final observation) at an episode end,
  V(obs after the batch) at the last step of the batch. A terminal step ignores
  it; a non-terminal episode end (a time limit) bootstraps from it. An episode end
  of either kind stops the lambda recursion.

  Args:
    rewards: (T, ...) rewards r_t.
    values: (T, ...) V(obs_t).
    next_values: (T, ...) as above.
    dones_terminal: (T, ...) bool, True where the step is treated as terminal.
    episode_ends: (T, ...) bool, True where the step ends an episode (any LAST).
    gamma: discount.
    lam: GAE lambda.

  Returns:
    (advantages, returns), each shaped like ``rewards`` (float64 numpy; returns =
    advantages + values).

  Raises:
    ValueError: shapes differ.
  """
  rewards = np.asarray(rewards, dtype=np.float64)
  values = np.asarray(values, dtype=np.float64)
  next_values = np.asarray(next_values, dtype=np.float64)
  term = np.asarray(dones_terminal, dtype=bool)
  ends = np.asarray(episode_ends, dtype=bool)
  shapes = {a.shape for a in (rewards, values, next_values, term, ends)}
  if len(shapes) != 1:
    raise ValueError(f'compute_gae: all inputs must have one shape, got {sorted(shapes)}')
  deltas = rewards + gamma * np.where(term, 0.0, next_values) - values
  carry = gamma * lam * (~ends)
  adv = np.empty_like(rewards)
  last = np.zeros(rewards.shape[1:])
  for t in range(rewards.shape[0] - 1, -1, -1):
    last = deltas[t] + carry[t] * last
    adv[t] = last
  return adv, adv + values


# --------------------------------------------------------------------------------------
# Training: rollout -> advantages -> update, repeated
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Batch:
  """One rollout of N members, time-major.

  ``inputs[t]`` is exactly the array the policy and the value function received
  for step t (the observation, normalised if the config says so);
  ``next_inputs[t]`` is the input of the observation that followed step t (the
  final observation at an episode end, the first of the next batch at t = T-1).
  """
  observations: np.ndarray  # (T, N, D) raw flat observations acted on
  inputs: np.ndarray  # (T, N, D) float32 network inputs
  next_inputs: np.ndarray  # (T, N, D)
  actions: np.ndarray  # (T, N, A) unclipped Gaussian samples: mean + std * noise
  noise: np.ndarray  # (T, N, A) the standard normal draws behind them
  rewards: np.ndarray  # (T, N) float64
  ends: np.ndarray  # (T, N) bool: LAST
  terminals: np.ndarray  # (T, N) bool: LAST with discount 0


class _Net:
  """One batch of members' networks, parameters and optimiser."""

  def __init__(self, layout: _Layout, cfg: PPOConfig, gens: List[torch.Generator]):
    n = len(gens)
    self.layout, self.act_dim = layout, layout.act_dim
    self.params = _Params(layout, torch.zeros(n, layout.size), with_grad=True)
    for i in range(n):
      _init_member(layout, self.params.flat[i:i + 1], cfg, gens[i])
    self.pi, self.vf = self.params.layers('pi'), self.params.layers('vf')
    self.log_std = self.params.t['log_std']  # (N, A)
    self.adam = _Adam(self.params.flat, cfg.adam_eps)

  def policy_mean(self, x: torch.Tensor) -> torch.Tensor:
    return _policy_mean(x, self.pi, self.act_dim)

  def values(self, x: np.ndarray) -> np.ndarray:
    """V of time-major inputs (T, N, D) -> (T, N), computed member-major."""
    # Member-major contiguous copies: each member's rows are reduced in the same
    # order whatever N is (a strided layout would change the summation order).
    with torch.no_grad():
      xm = torch.from_numpy(np.ascontiguousarray(x.transpose(1, 0, 2)))
      return _value(xm, self.vf).T.numpy()


class _Envs:
  """The member envs and what carries over from one rollout to the next."""

  def __init__(self, envs, keys, cfg: PPOConfig, act_sig: Dict[str, Any]):
    self.envs, self.keys, self.cfg = envs, keys, cfg
    self.act_shape = tuple(act_sig['shape'])
    self.low = np.asarray(act_sig['minimum'], np.float64)
    self.high = np.asarray(act_sig['maximum'], np.float64)
    first = [e.reset() for e in envs]
    n = len(envs)
    self.obs_dim = flatten_observation(first[0].observation, keys).shape[0]
    self.obs = np.zeros((n, self.obs_dim), np.float32)  # the current raw observations
    for i, ts in enumerate(first):
      flatten_observation(ts.observation, keys, out=self.obs[i])
    self.normalizer = None
    if cfg.normalize_observations:
      self.normalizer = ObsNormalizer(n, self.obs_dim, cfg.obs_clip)
      self.normalizer.update(self.obs)  # VecNormalize.reset updates with the first obs
    self.inputs = self.network_input(self.obs)  # network input of the current observations
    self.carried_action = None  # PPO1: first action of the next batch, drawn before the update
    self.ep_return = [0.0] * n  # Python floats: float64 sums, without numpy scalars
    self.ep_len = [0] * n
    self.ep_count = [0] * n

  def network_input(self, raw: np.ndarray) -> np.ndarray:
    """The network input for raw observations (normalised if the config says so)."""
    return raw.copy() if self.normalizer is None else self.normalizer.normalize(raw)


def _rollout(envs: _Envs, net: _Net, gens, t_len: int, steps_done: int, start: float,
             on_episode) -> Batch:
  """Steps every member's env ``t_len`` times with the current policy."""
  n, d, a_dim = len(envs.envs), envs.obs_dim, net.act_dim
  b = Batch(observations=np.zeros((t_len, n, d), np.float32),
            inputs=np.zeros((t_len, n, d), np.float32),
            next_inputs=np.zeros((t_len, n, d), np.float32),
            actions=np.zeros((t_len, n, a_dim), np.float32),
            noise=np.zeros((t_len, n, a_dim), np.float32),
            rewards=np.zeros((t_len, n)), ends=np.zeros((t_len, n), bool),
            terminals=np.zeros((t_len, n), bool))
  noise = np.stack([torch.randn(t_len + 1, a_dim, generator=g).numpy() for g in gens], 1)
  act_std = np.exp(net.log_std.detach().numpy())  # (N, A), fixed during the rollout
  following = np.zeros((n, d), np.float32)  # raw obs after the step (final obs at an end)

  def sample(inputs, z):
    with torch.inference_mode():
      mean = net.policy_mean(torch.from_numpy(inputs).unsqueeze(1)).squeeze(1).numpy()
    return mean + act_std * z

  members, keys, act_shape = list(enumerate(envs.envs)), envs.keys, envs.act_shape
  ep_return, ep_len, cfg = envs.ep_return, envs.ep_len, envs.cfg
  for t in range(t_len):
    b.observations[t], b.inputs[t] = envs.obs, envs.inputs
    if t == 0 and envs.carried_action is not None:
      a, b.noise[t] = envs.carried_action
    else:
      a, b.noise[t] = sample(b.inputs[t], noise[t]), noise[t]
    b.actions[t] = a
    env_a = _to_env_action(a.astype(np.float64), cfg, envs.low, envs.high)
    rewards, resets = b.rewards[t], []
    for i, env in members:
      ts = env.step(env_a[i].reshape(act_shape))
      rewards[i] = ts.reward
      ep_return[i] += float(ts.reward)  # a float64 sum, as numpy's
      ep_len[i] += 1
      flatten_observation(ts.observation, keys, out=following[i])
      if ts.last():
        b.ends[t, i] = True
        b.terminals[t, i] = ts.discount == 0.0
        envs.ep_count[i] += 1
        if on_episode is not None:
          on_episode(i, dict(episode=envs.ep_count[i], steps=steps_done + t + 1,
                             **{'return': ep_return[i]}, length=ep_len[i],
                             wall_time_s=time.perf_counter() - start))
        ep_return[i], ep_len[i] = 0.0, 0
        resets.append((i, env.reset().observation))
    np.copyto(envs.obs, following)
    for i, observation in resets:  # the obs returned: the reset's at an episode end
      flatten_observation(observation, keys, out=envs.obs[i])
    if envs.normalizer is not None:
      envs.normalizer.update(envs.obs)  # as VecNormalize: the obs returned (reset at an end)
      envs.inputs = envs.normalizer.normalize(envs.obs)
      b.next_inputs[t] = envs.normalizer.normalize(following)
    else:
      envs.inputs = envs.obs.copy()
      np.copyto(b.next_inputs[t], following)
  envs.carried_action = ((sample(envs.inputs, noise[t_len]), noise[t_len])
                         if envs.cfg.stale_first_action else None)
  return b


def _advantages(net: _Net, b: Batch, cfg: PPOConfig):
  """(values, advantages, returns), each (T, N), from the rollout's parameters."""
  values = net.values(b.inputs)
  next_values = net.values(b.next_inputs)
  terminal = b.terminals if cfg.bootstrap_time_limit else b.ends
  adv, ret = compute_gae(b.rewards, values, next_values, terminal, b.ends, cfg.gamma,
                         cfg.gae_lambda)
  return values, adv, ret


def _standardize(x: torch.Tensor, eps: float, correction: int) -> torch.Tensor:
  """Per member (rows): (x - mean) / (std + eps)."""
  return (x - x.mean(1, keepdim=True)) / (x.std(1, correction=correction, keepdim=True) + eps)


def _update(net: _Net, gens, b: Batch, adv: np.ndarray, ret: np.ndarray, lr: float,
            clip: float, cfg: PPOConfig, update: int) -> torch.Tensor:
  """``cfg.epochs`` epochs of shuffled minibatches; returns mean stats (5, N)."""
  t_len = adv.shape[0]
  n_mb = t_len // cfg.minibatch_size

  def member_major(x, dtype=np.float32):
    return torch.from_numpy(np.ascontiguousarray(np.swapaxes(x, 0, 1), dtype=dtype))

  obs, act = member_major(b.inputs), member_major(b.actions)  # (N, T, D), (N, T, A)
  adv_t, ret_t = member_major(adv), member_major(ret)  # (N, T)
  if cfg.advantage_norm == 'batch':  # PPO1: numpy std (no Bessel correction)
    adv_t = _standardize(adv_t, cfg.advantage_eps, correction=0)
  with torch.no_grad():  # PPO1's assign_old_eq_new: the ratio starts at 1
    old_logp = _gaussian_log_prob(act, net.policy_mean(obs), net.log_std.unsqueeze(1))
  # One (N, T, F) table per batch, permuted once per epoch; minibatches are slices.
  table = torch.cat([obs, act, adv_t[..., None], ret_t[..., None], old_logp[..., None]], 2)
  d, a_end = obs.shape[2], obs.shape[2] + act.shape[2]
  stats = torch.zeros(5, len(gens))  # policy_loss, value_loss, entropy, approx_kl, clip_frac
  for _ in range(cfg.epochs):
    perms = torch.stack([torch.randperm(t_len, generator=g) for g in gens])
    shuffled = table.gather(1, perms[..., None].expand(-1, -1, table.shape[2]))
    for k in range(n_mb):
      mb = shuffled[:, k * cfg.minibatch_size:(k + 1) * cfg.minibatch_size]
      mb_adv = mb[..., a_end]
      if cfg.advantage_norm == 'minibatch':  # SB3: torch std (Bessel-corrected)
        mb_adv = _standardize(mb_adv, cfg.advantage_eps, correction=1)
      loss_i, policy_loss, value_loss, entropy, ratio, logratio = ppo_loss(
          net.pi, net.vf, net.log_std, mb[..., :d], mb[..., d:a_end], mb_adv,
          mb[..., a_end + 1], mb[..., a_end + 2], clip, cfg.entropy_coef, cfg.value_coef)
      if not bool(torch.isfinite(loss_i).all()):
        bad = torch.nonzero(~torch.isfinite(loss_i)).flatten().tolist()
        raise FloatingPointError(f'non-finite loss at update {update} (member(s) {bad}); '
                                 'check rewards and observations for NaN/inf')
      net.params.grad.zero_()
      loss_i.sum().backward()
      if cfg.max_grad_norm is not None:
        norms = net.params.grad.norm(dim=1, keepdim=True)
        net.params.grad.mul_((cfg.max_grad_norm / (norms + 1e-6)).clamp_(max=1.0))
      net.adam.step(lr)
      with torch.no_grad():
        stats[0] += policy_loss
        stats[1] += value_loss
        stats[2] += entropy
        stats[3] += ((ratio - 1.0) - logratio).mean(1)
        stats[4] += ((ratio - 1.0).abs() > clip).float().mean(1)
  return stats / max(cfg.epochs * n_mb, 1)


def train(env, cfg: Optional[PPOConfig], total_steps: int, seed: int,
          on_episode: Optional[Callable[[Dict[str, Any]], None]] = None,
          on_update: Optional[Callable[[Optional[int], Dict[str, Any]], None]] = None
          ) -> 'Agent':
  """Trains one PPO agent on one dm_env environment.

  Args:
    env: a ``dm_env.Environment`` with (nested) dict or array observations and a
      float ``BoundedArray`` action spec with finite bounds.
    cfg: the PPOConfig (None: ``PPOConfig.paper()``).
    total_steps: env steps to train for; rounded up to whole batches.
    seed: seeds the learner's torch.Generator (seed the env yourself).
    on_episode: called as ``on_episode(record)`` at every episode end, record =
      dict(episode, steps, return, length, wall_time_s).
    on_update: called as ``on_update(None, diagnostics)`` after every update.

  Returns:
    The trained ``Agent``.

  Raises:
    TypeError: env is not a dm_env.Environment.
    ValueError: unsupported action spec or bad arguments.
    FloatingPointError: NaN/inf in the loss or parameters (names the update).
  """
  wrap_ep = None if on_episode is None else (lambda i, rec: on_episode(rec))
  wrap_up = None if on_update is None else (lambda i, d: on_update(None, d))
  return train_batched([env], cfg, total_steps, [seed], wrap_ep, wrap_up)[0]


def _check_envs(envs, seeds, total_steps):
  if not envs:
    raise ValueError('envs must hold at least one environment')
  if len(envs) != len(seeds):
    raise ValueError(f'need one seed per env: {len(envs)} envs, {len(seeds)} seeds')
  if len({id(e) for e in envs}) != len(envs):
    raise ValueError('each member needs its own env instance (the same object appears twice)')
  if int(total_steps) < 1:
    raise ValueError(f'total_steps must be >= 1, got {total_steps}')
  keys, act_sig = _check_env(envs[0])
  obs_sig = _observation_signature(envs[0].observation_spec())
  for j, e in enumerate(envs[1:], 1):
    _, a_j = _check_env(e)
    diffs = _spec_differences(obs_sig, act_sig, _observation_signature(e.observation_spec()), a_j)
    if diffs:
      raise ValueError(f'envs[{j}] spec differs from envs[0]: ' + '; '.join(diffs))
  return keys, obs_sig, act_sig


def train_batched(envs: Sequence[Any], cfg: Optional[PPOConfig], total_steps: int,
                  seeds: Sequence[int],
                  on_episode: Optional[Callable[[int, Dict[str, Any]], None]] = None,
                  on_update: Optional[Callable[[int, Dict[str, Any]], None]] = None,
                  on_rollout: Optional[Callable[[Dict[str, Any]], None]] = None
                  ) -> List['Agent']:
  """Trains N independent PPO agents (one per seed and env) with batched networks.

  Member i computes what ``train(envs[i], cfg, total_steps, seeds[i])`` computes, up
  to float rounding that depends on N and the CPU (see the module docstring).

  Args:
    envs: N dm_env environments with identical specs (one per member, own seeds).
    cfg: the PPOConfig (None: ``PPOConfig.paper()``).
    total_steps: env steps per member; rounded up to whole batches.
    seeds: N ints, one per member.
    on_episode: ``on_episode(member_index, record)`` at every episode end.
    on_update: ``on_update(member_index, diagnostics)`` for every member after every
      update; diagnostics keys: update, steps, learning_rate, clip_range,
      policy_loss, value_loss, entropy, approx_kl, clip_fraction,
      explained_variance, samples_per_s (all members together),
      member_samples_per_s.
    on_rollout: ``on_rollout(info)`` after each rollout's advantages, before the
      update: info = dict(update, batch (a ``Batch``), values, advantages,
      returns (each (T, N)), value_fn and policy_fn (network inputs (N, B, D) ->
      values (N, B) / policy means (N, B, A), with the rollout's parameters),
      log_std (N, A)).
      For inspection; do not modify.

  Returns:
    A list of N ``Agent``.

  Raises:
    TypeError: an env is not a dm_env.Environment.
    ValueError: specs differ between envs, unsupported action spec, bad arguments.
    FloatingPointError: NaN/inf in the loss or parameters (names update and member).
  """
  cfg = PPOConfig.paper() if cfg is None else cfg
  if not isinstance(cfg, PPOConfig):
    raise TypeError(f'cfg must be a PPOConfig or None, got {type(cfg).__name__}')
  envs, seeds, total_steps = list(envs), [int(s) for s in seeds], int(total_steps)
  keys, obs_sig, act_sig = _check_envs(envs, seeds, total_steps)
  n, t_len = len(envs), cfg.steps_per_batch

  state = _Envs(envs, keys, cfg, act_sig)
  gens = [torch.Generator().manual_seed(s) for s in seeds]
  net = _Net(_Layout(state.obs_dim, int(np.prod(state.act_shape)), cfg.hidden_sizes), cfg, gens)
  n_updates = -(-total_steps // t_len)
  steps, start = 0, time.perf_counter()

  for update in range(1, n_updates + 1):
    _check_finite_params(net.params.flat, update, 'before the rollout (changed from outside?)')
    frac = max(1.0 - (update - 1) * t_len / total_steps, 0.0)  # PPO1: before the rollout
    lr = cfg.learning_rate * (frac if cfg.anneal_lr else 1.0)
    clip = cfg.clip_range * (frac if cfg.anneal_clip else 1.0)

    batch = _rollout(state, net, gens, t_len, steps, start, on_episode)
    steps += t_len
    values, adv, ret = _advantages(net, batch, cfg)
    if on_rollout is not None:
      on_rollout(dict(update=update, batch=batch, values=values, advantages=adv,
                      returns=ret, value_fn=_value_fn(net), policy_fn=_policy_fn(net),
                      log_std=net.log_std.detach().numpy().copy()))
    stats = _update(net, gens, batch, adv, ret, lr, clip, cfg, update).tolist()
    _check_finite_params(net.params.flat, update, 'after the optimisation')

    if on_update is not None:
      explained_var = _explained_variance(values, ret)
      wall = time.perf_counter() - start
      for i in range(n):
        on_update(i, dict(update=update, steps=steps, learning_rate=lr, clip_range=clip,
                          policy_loss=stats[0][i], value_loss=stats[1][i],
                          entropy=stats[2][i], approx_kl=stats[3][i],
                          clip_fraction=stats[4][i],
                          explained_variance=float(explained_var[i]),
                          samples_per_s=n * steps / wall, member_samples_per_s=steps / wall))

  return [Agent(cfg, keys, obs_sig, act_sig, net.params.flat[i:i + 1].detach().clone(),
                None if state.normalizer is None else state.normalizer.state(i),
                gens[i].get_state(), steps_trained=steps) for i in range(n)]


def _value_fn(net: _Net):
  def value_fn(x):
    with torch.no_grad():
      return _value(torch.as_tensor(np.asarray(x, np.float32)), net.vf).numpy()
  return value_fn


def _policy_fn(net: _Net):
  def policy_fn(x):
    with torch.no_grad():
      return net.policy_mean(torch.as_tensor(np.asarray(x, np.float32))).numpy()
  return policy_fn


def _check_finite_params(flat: torch.Tensor, update: int, when: str) -> None:
  finite = torch.isfinite(flat).all(1)
  if not bool(finite.all()):
    bad = torch.nonzero(~finite).flatten().tolist()
    raise FloatingPointError(f'non-finite parameters at update {update} {when} '
                             f'(member(s) {bad})')


def _explained_variance(values: np.ndarray, returns: np.ndarray) -> np.ndarray:
  """Per member 1 - Var[R - V] / Var[R] over a (T, N) batch (nan where Var[R] = 0)."""
  var_r = returns.var(0)
  with np.errstate(divide='ignore', invalid='ignore'):
    return np.where(var_r > 0, 1.0 - (returns - values).var(0) / var_r, np.nan)


# --------------------------------------------------------------------------------------
# The trained agent, save and load
# --------------------------------------------------------------------------------------

_FORMAT = 'agents.ppo/3'  # 3: with the SHA-256 of its contents, verified on load
_UNVERIFIED_FORMAT = 'agents.ppo/2'  # before the checksum: loads, with a warning
_DIGESTED = ('format', 'config', 'observation_keys', 'observation_signature',
             'action_signature', 'steps_trained')


def _digest(state: Dict[str, Any]) -> str:
  """SHA-256 of an agent file's contents: weights, normaliser, generator, config, specs.

  Computed from the values (tensor bytes, canonical JSON), so the file's zip
  container may differ while the agent is the same.
  """
  h = hashlib.sha256()
  h.update(json.dumps({k: state[k] for k in _DIGESTED}, sort_keys=True).encode())
  h.update(state['params'].detach().contiguous().numpy().tobytes())
  norm = state['normalizer']
  if norm is not None:
    h.update(norm['mean'].contiguous().numpy().tobytes())
    h.update(norm['var'].contiguous().numpy().tobytes())
    h.update(repr(float(norm['count'])).encode())
  h.update(state['generator_state'].contiguous().numpy().tobytes())
  return h.hexdigest()


class Agent:
  """A trained PPO policy: acts on dm_env observation dicts (no gradients)."""

  def __init__(self, cfg: PPOConfig, keys, obs_signature, action_signature,
               flat: torch.Tensor, normalizer_state: Optional[Dict[str, Any]],
               generator_state: torch.Tensor, steps_trained: int = 0):
    self.config = cfg
    self.observation_keys = tuple(k if isinstance(k, str) else tuple(k) for k in keys)
    self.observation_signature = [(str(a), [int(s) for s in b]) for a, b in obs_signature]
    self.action_signature = dict(action_signature)
    self.steps_trained = int(steps_trained)
    obs_dim = sum(int(np.prod(s)) for _, s in self.observation_signature)
    act_dim = int(np.prod(self.action_signature['shape']))
    self._layout = _Layout(obs_dim, act_dim, cfg.hidden_sizes)
    if tuple(flat.shape) != (1, self._layout.size):
      raise ValueError(f'parameter row has shape {tuple(flat.shape)}, expected '
                       f'{(1, self._layout.size)} for this config and spec')
    if cfg.normalize_observations != (normalizer_state is not None):
      raise ValueError('normalizer state must be given exactly when the config normalises')
    self._params = _Params(self._layout, flat, with_grad=False)
    self._normalizer = (None if normalizer_state is None
                        else ObsNormalizer.from_state(normalizer_state, cfg.obs_clip))
    if self._normalizer is not None and self._normalizer.mean.shape != (1, obs_dim):
      raise ValueError(f'normalizer has {self._normalizer.mean.shape[1]} entries, expected '
                       f'{obs_dim}')
    self.generator = torch.Generator()
    self.generator.set_state(generator_state)
    self._low = np.asarray(self.action_signature['minimum'], np.float64)
    self._high = np.asarray(self.action_signature['maximum'], np.float64)
    self._act_shape = tuple(self.action_signature['shape'])
    self._buf = np.zeros((1, obs_dim), np.float32)
    self._pi_layers = self._params.layers('pi')
    self._vf_layers = self._params.layers('vf')

  def _observe(self, observation) -> torch.Tensor:
    """The network input for one observation as a (1, 1, D) tensor."""
    flatten_observation(observation, self.observation_keys, out=self._buf[0])
    if not np.isfinite(self._buf).all():
      raise ValueError(_nonfinite_message(observation, self.observation_keys))
    x = self._buf if self._normalizer is None else self._normalizer.normalize(self._buf)
    return torch.from_numpy(x.copy())[None]

  def act(self, observation, deterministic: bool = False) -> np.ndarray:
    """Chooses an action for one observation.

    Args:
      observation: a TimeStep's observation (dict as in the training env's spec).
      deterministic: use the mean action instead of sampling.

    Returns:
      A float64 array in the env's action space (spec shape, within its bounds).
      Stochastic actions draw from ``agent.generator``.

    Raises:
      ValueError: the observation holds NaN, inf or a value beyond float32 (the
        message names the keys), as ``env.step`` refuses such actions.
    """
    with torch.inference_mode():
      a = _policy_mean(self._observe(observation), self._pi_layers,
                       self._layout.act_dim)[0, 0]
      if not deterministic:
        a = a + torch.exp(self._params.t['log_std'][0]) * torch.randn(
            a.shape, generator=self.generator)
      a = a.numpy().astype(np.float64)
    return _to_env_action(a, self.config, self._low, self._high).reshape(self._act_shape)

  def value(self, observation) -> float:
    """The value estimate V(observation)."""
    with torch.inference_mode():
      return float(_value(self._observe(observation), self._vf_layers)[0, 0])

  def check_env(self, env) -> None:
    """Raises ValueError naming what differs if ``env``'s specs differ from training."""
    _, act_sig = _check_env(env)
    diffs = _spec_differences(self.observation_signature, self.action_signature,
                              _observation_signature(env.observation_spec()), act_sig)
    if diffs:
      raise ValueError('env spec differs from the one the agent was trained on: '
                       + '; '.join(diffs))

  def to_bytes(self) -> bytes:
    """The contents of the file ``save`` writes."""
    norm = None
    if self._normalizer is not None:
      s = self._normalizer.state(0)
      norm = dict(mean=torch.from_numpy(s['mean']), var=torch.from_numpy(s['var']),
                  count=s['count'])
    state = dict(
        format=_FORMAT, config=self.config.to_dict(),
        observation_keys=[k if isinstance(k, str) else list(k) for k in self.observation_keys],
        observation_signature=[[a, list(b)] for a, b in self.observation_signature],
        action_signature=self.action_signature, steps_trained=self.steps_trained,
        params=self._params.flat.detach().clone(), normalizer=norm,
        generator_state=self.generator.get_state())
    state['sha256'] = _digest(state)
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()

  def save(self, path: str) -> None:
    """Saves everything needed to act exactly as now (``agents.atomic.atomic_write``).

    The file stores the SHA-256 of its contents (weights, normaliser, generator,
    config, specs), which ``load`` verifies.

    Args:
      path: destination file (conventionally ``*.pt``); its directory must exist.
    """
    atomic.atomic_write(path, self.to_bytes())


class BatchedPolicy:
  """Deterministic actions of N trained agents from one batched forward.

  The agents' parameter rows are stacked into (N, in, out) layers and applied with
  the same ``torch.baddbmm`` kernels as training acts with, so member i's action
  is ``agents[i].act(observation, deterministic=True)`` up to the rounding of the
  batched kernels (identical to N=1 on some CPUs, ~1e-7 apart on others; see the
  module docstring). Observations are flattened and normalised per member exactly
  as ``Agent.act`` does. The agents' current parameters are copied at
  construction: build a new one after changing them.

  Args:
    agents: N ``Agent`` with the same config and the same observation and action
      specs (e.g. the members of one ``train_batched`` group).

  Raises:
    ValueError: no agents, or their configs or specs differ.
  """

  def __init__(self, agents: Sequence['Agent']):
    agents = list(agents)
    if not agents:
      raise ValueError('BatchedPolicy needs at least one agent')
    first = agents[0]
    for j, a in enumerate(agents[1:], 1):
      if a.config != first.config:
        raise ValueError(f'agents[{j}] has another config than agents[0]')
      diffs = _spec_differences(first.observation_signature, first.action_signature,
                                a.observation_signature, a.action_signature)
      if a.observation_keys != first.observation_keys:
        diffs.append('observation keys differ')
      if diffs:
        raise ValueError(f'agents[{j}] spec differs from agents[0]: ' + '; '.join(diffs))
    self.config, self.n = first.config, len(agents)
    self._keys = first.observation_keys
    self._layout = first._layout  # pylint: disable=protected-access
    flat = torch.cat([a._params.flat.detach() for a in agents])  # pylint: disable=protected-access
    self._pi_layers = _Params(self._layout, flat, with_grad=False).layers('pi')
    self._normalizer = None
    if first.config.normalize_observations:
      self._normalizer = ObsNormalizer(self.n, self._layout.obs_dim, first.config.obs_clip)
      for i, a in enumerate(agents):
        norm = a._normalizer  # pylint: disable=protected-access
        self._normalizer.mean[i], self._normalizer.var[i] = norm.mean[0], norm.var[0]
        self._normalizer.count[i] = norm.count[0]
    self._low, self._high = first._low, first._high  # pylint: disable=protected-access
    self._act_shape = first._act_shape  # pylint: disable=protected-access
    self._buf = np.zeros((self.n, self._layout.obs_dim), np.float32)

  def act(self, observations: Sequence[Any]) -> List[Optional[np.ndarray]]:
    """Deterministic actions for one observation per member.

    Args:
      observations: N TimeStep observations, in member order; None for a member
        that needs no action this call (e.g. its episodes are over).

    Returns:
      N float64 arrays in the env's action space (spec shape, within its bounds),
      None where the observation was None.

    Raises:
      ValueError: an observation holds NaN, inf or a value beyond float32 (the
        message names the member and the keys).
    """
    if len(observations) != self.n:
      raise ValueError(f'need {self.n} observations (None for members without), got '
                       f'{len(observations)}')
    buf = self._buf
    for i, obs in enumerate(observations):
      if obs is None:
        buf[i] = 0.0  # computed and discarded: members do not mix in a batched forward
      else:
        flatten_observation(obs, self._keys, out=buf[i])
        if not np.isfinite(buf[i]).all():
          raise ValueError(f'member {i}: {_nonfinite_message(obs, self._keys)}')
    x = buf if self._normalizer is None else self._normalizer.normalize(buf)
    with torch.inference_mode():
      mean = _policy_mean(torch.from_numpy(x.copy()).unsqueeze(1), self._pi_layers,
                          self._layout.act_dim)[:, 0]
      u = mean.numpy().astype(np.float64)
    env_a = _to_env_action(u, self.config, self._low, self._high)
    return [None if obs is None else env_a[i].reshape(self._act_shape)
            for i, obs in enumerate(observations)]


def _nonfinite_message(observation, keys) -> str:
  names = nonfinite_keys(observation, keys) or ['(an entry)']
  return (f'observation is not finite in {", ".join(names)} (NaN, inf, or beyond '
          'float32, the precision the policy computes in)')


def act_batched(agents: Sequence['Agent'], observations: Sequence[Any]
                ) -> List[Optional[np.ndarray]]:
  """``BatchedPolicy(agents).act(observations)``: deterministic actions of N agents.

  For many steps build one ``BatchedPolicy`` and call its ``act`` (this re-stacks
  the parameters on every call).
  """
  return BatchedPolicy(agents).act(observations)


def load(path: str, env=None) -> Agent:
  """Loads an Agent saved by ``Agent.save``.

  Args:
    path: the file.
    env: optional dm_env environment to check the specs against.

  Returns:
    The Agent (same weights, normaliser, config, specs and generator state).

  Raises:
    FileNotFoundError: no such file.
    ValueError: the file is empty, corrupt, not an agent file of this format, or
      its contents do not match the SHA-256 stored in it (one line naming the
      path), or ``env``'s spec differs (says what). A file of the format before the
      checksum (agents.ppo/2) loads unverified, with a warning.
  """
  try:
    state = torch.load(path, map_location='cpu', weights_only=True)
  except FileNotFoundError:
    raise
  except Exception as e:  # torch raises many types for a damaged file  # pylint: disable=broad-except
    # torch's unpickling message advises weights_only=False, which is wrong
    # (and unsafe) here: name the kind of damage instead.
    lines = str(e).strip().splitlines()
    detail = ('not a torch file as Agent.save writes it'
              if isinstance(e, pickle.UnpicklingError) or not lines else lines[0])
    raise ValueError(f'{path} is not a readable agent file ({type(e).__name__}: {detail}); '
                     'retrain or restore it') from None
  if not isinstance(state, dict) or state.get('format') not in (_FORMAT, _UNVERIFIED_FORMAT):
    found = state.get('format') if isinstance(state, dict) else type(state).__name__
    raise ValueError(f'{path} is not an agents.ppo file of format {_FORMAT} (found {found!r})')
  if state['format'] == _UNVERIFIED_FORMAT:
    warnings.warn(f'{path} has no checksum (format {_UNVERIFIED_FORMAT}, saved before '
                  'checksums): loaded unverified', stacklevel=2)
  else:
    try:
      intact = state.get('sha256') == _digest(state)
    except (KeyError, TypeError, AttributeError, RuntimeError, ValueError):
      intact = False
    if not intact:
      raise ValueError(f'{path} is damaged: its contents do not match the SHA-256 stored '
                       'in it (weights, normaliser, generator, config or specs changed '
                       'since it was saved); retrain or restore it')
  try:
    keys = [k if isinstance(k, str) else tuple(k) for k in state['observation_keys']]
    norm = state['normalizer']
    if norm is not None:
      norm = dict(mean=norm['mean'].numpy(), var=norm['var'].numpy(), count=norm['count'])
    agent = Agent(PPOConfig.from_dict(state['config']), keys, state['observation_signature'],
                  state['action_signature'], state['params'], norm,
                  state['generator_state'], state.get('steps_trained', 0))
  except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as e:
    raise ValueError(f'{path} is a damaged agents.ppo file ({type(e).__name__}: {e})') from None
  if env is not None:
    agent.check_env(env)
  return agent
