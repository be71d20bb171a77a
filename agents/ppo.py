"""A hand-written PyTorch PPO for any ``dm_env`` environment, batched over seeds.

The file reads top to bottom like CleanRL's ``ppo_continuous_action.py``: the
config, the dm_env boundary, the networks, the rollout, GAE, the update, the
training loop, the trained ``Agent`` and save/load. Rationale and sources for
every choice are in ``docs/ppo.md``.

Batched Monte Carlo members
    Every layer holds one weight tensor of shape (N, in, out) and one bias of shape
    (N, 1, out) and is applied with ``torch.baddbmm``, so N independent trainings
    (seeds) share one forward/backward and one Adam call. Each member has its own
    seed, its own ``torch.Generator`` (initialisation, action noise, minibatch
    permutations), its own observation normaliser and its own environment. The loss
    is the SUM over members of each member's mean loss, so each member's gradient is
    exactly its solo gradient; Adam is elementwise, so its state is per member too.
    All parameters of a member live in one flat, 64-float-padded row of a (N, P)
    buffer (the layers are views into it), so every elementwise kernel treats each
    member's numbers identically whatever N is: member i of a batched training is
    bit-identical to the solo training of its seed (tested).

``paper`` preset: stable-baselines PPO1 (``pposgd_simple`` + ``MlpPolicy``)
    gamma 0.99, GAE lambda 0.95, 256 steps per batch, 4 epochs of minibatches of
    64, Adam(lr 1e-3, eps 1e-5), clip 0.2, entropy coefficient 0.01, unclipped MSE
    value loss with coefficient 1, learning rate and clip range annealed linearly
    to 0 over ``total_steps`` (multiplier computed from the steps done before each
    batch), separate policy and value MLPs 2 x 64 tanh, state-independent log-std
    initialised to 0, advantages standardised per batch, no gradient clipping,
    observations normalised by PPO1's running mean/std (float64 sums, count and
    sum of squares initialised to 1e-2, std floored at 0.1, updated once per batch
    with that batch's observations before the epochs, output clipped to [-5, 5]),
    the "old" log-probabilities recomputed at the start of each update with the
    updated normaliser (PPO1's ``assign_old_eq_new``), so the ratio starts at 1.

Deviations from PPO1 (each also in docs/ppo.md)
    1. Action space: PPO1 samples in the raw action space and clips to the bounds.
       Here the policy acts in [-1, 1]: the Gaussian sample is clipped to [-1, 1]
       and mapped affinely onto the ``BoundedArray`` [minimum, maximum] (muscles
       [0, 1]: a = 0.5 * (u + 1)). The log-probability uses the unclipped sample
       (as PPO1). For bounds [-1, 1] (cartpole) this is exactly PPO1.
    2. Time-limit ends bootstrap: a LAST step with discount > 0 bootstraps from
       V(final observation); PPO1 treats every episode end as terminal. A LAST step
       with discount 0 is terminal.
    3. Initialisation: orthogonal (SB3 / CleanRL ``layer_init``: hidden gain sqrt(2),
       policy head 0.01, value head 1.0, biases 0) instead of PPO1's normc (1.0, 0.01,
       1.0). Measured on cartpole/balance, 3 seeds x 1e5 samples, last-10 mean:
       normc 259, orthogonal gain 1 304 (neither learns; random ~290), orthogonal
       sqrt(2) 535 (SB3 607). ``init='normc'`` with ``hidden_init_gain=1.0`` gives
       PPO1's init.
    4. (none for Adam: it is hand-written with PPO1's MpiAdam formula, epsilon
       inside the bias correction; torch.optim.Adam puts it outside.)
    5. Per-batch advantage standardisation divides by ``std + 1e-8`` (PPO1: by
       ``std``) so a constant-reward batch does not divide by zero.
    6. ``approx_kl`` is the k3 estimator mean((r - 1) - log r) of CleanRL; PPO1
       logs the analytic Gaussian KL. Diagnostic only.
    7. Seeding: one ``torch.Generator`` per member instead of a global seed.

Everything runs on CPU in float32 (observation sums in float64). ``train`` does not
change the torch thread count: set ``torch.set_num_threads(1)`` in the caller.
"""

import dataclasses
import io
import math
import os
import tempfile
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import warnings

import dm_env
from dm_env import specs
import numpy as np
import torch

# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PPOConfig:
  """PPO hyperparameters; the defaults are stable-baselines PPO1's (``paper``)."""

  gamma: float = 0.99  # discount factor
  gae_lambda: float = 0.95  # GAE lambda
  steps_per_batch: int = 256  # env steps per member between updates (PPO1: timesteps_per_actorbatch)
  epochs: int = 4  # optimisation epochs over each batch (PPO1: optim_epochs)
  minibatch_size: int = 64  # samples per minibatch; the remainder of a batch is dropped, as in PPO1
  learning_rate: float = 1e-3  # Adam step size at the start (PPO1: optim_stepsize)
  adam_eps: float = 1e-5  # Adam epsilon (PPO1: adam_epsilon)
  anneal_lr: bool = True  # learning rate x max(1 - steps_done / total_steps, 0)  (PPO1 schedule='linear')
  clip_range: float = 0.2  # PPO clip epsilon at the start (PPO1: clip_param)
  anneal_clip: bool = True  # clip range annealed like the learning rate (PPO1 does)
  entropy_coef: float = 0.01  # entropy bonus coefficient (PPO1: entcoeff)
  value_coef: float = 1.0  # coefficient of mean((V - R)^2); PPO1 uses 1 (no 1/2 factor)
  max_grad_norm: Optional[float] = None  # per-member global grad-norm clip; None = off (PPO1)
  advantage_norm: str = 'batch'  # 'batch' (PPO1), 'minibatch' (CleanRL) or 'none'
  hidden_sizes: Tuple[int, ...] = (64, 64)  # tanh hidden layers of each of the two MLPs
  init: str = 'orthogonal'  # 'orthogonal' (SB3, CleanRL) or 'normc' (PPO1: unit norm = gain)
  hidden_init_gain: float = math.sqrt(2.0)  # hidden layers (SB3/CleanRL sqrt(2); PPO1 normc 1.0)
  policy_init_gain: float = 0.01  # gain of the policy mean head (PPO1 and CleanRL: 0.01)
  value_init_gain: float = 1.0  # gain of the value head (PPO1 and CleanRL: 1.0)
  log_std_init: float = 0.0  # initial state-independent log-std (in the [-1, 1] action space)
  normalize_observations: bool = True  # PPO1 MlpPolicy's running mean/std filter
  obs_clip: float = 5.0  # normalised observations are clipped to [-obs_clip, obs_clip]

  def __post_init__(self):
    def check(cond, msg):
      if not cond:
        raise ValueError(f'PPOConfig: {msg}')
    check(0.0 <= self.gamma <= 1.0, f'gamma must be in [0, 1], got {self.gamma}')
    check(0.0 <= self.gae_lambda <= 1.0, f'gae_lambda must be in [0, 1], got {self.gae_lambda}')
    check(self.steps_per_batch >= 1, f'steps_per_batch must be >= 1, got {self.steps_per_batch}')
    check(1 <= self.minibatch_size <= self.steps_per_batch,
          f'minibatch_size must be in [1, steps_per_batch={self.steps_per_batch}], '
          f'got {self.minibatch_size}')
    check(self.epochs >= 1, f'epochs must be >= 1, got {self.epochs}')
    check(self.learning_rate > 0, f'learning_rate must be > 0, got {self.learning_rate}')
    check(self.clip_range > 0, f'clip_range must be > 0, got {self.clip_range}')
    check(self.advantage_norm in _ADV_NORMS,
          f'advantage_norm must be one of {_ADV_NORMS}, got {self.advantage_norm!r}')
    check(len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes),
          f'hidden_sizes must be positive ints, got {self.hidden_sizes}')
    check(self.init in _INITS, f'init must be one of {_INITS}, got {self.init!r}')
    check(self.max_grad_norm is None or self.max_grad_norm > 0,
          f'max_grad_norm must be None or > 0, got {self.max_grad_norm}')

  @classmethod
  def paper(cls) -> 'PPOConfig':
    """stable-baselines PPO1 defaults, as used by the paper."""
    return cls()

  @classmethod
  def preset(cls, name: str) -> 'PPOConfig':
    """Returns the named preset.

    Args:
      name: one of ``PRESETS``.

    Returns:
      The PPOConfig of that preset.

    Raises:
      ValueError: unknown name (the message lists the valid ones).
    """
    if name not in _PRESETS:
      raise ValueError(f'Unknown PPO preset {name!r}; valid presets: {PRESETS}')
    return _PRESETS[name]()

  def to_dict(self) -> Dict[str, Any]:
    """The config as a plain dict (JSON-friendly; tuples become lists)."""
    d = dataclasses.asdict(self)
    d['hidden_sizes'] = list(self.hidden_sizes)
    return d

  @classmethod
  def from_dict(cls, d: Dict[str, Any]) -> 'PPOConfig':
    """Inverse of ``to_dict``.

    Raises:
      ValueError: unknown field names.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
      raise ValueError(f'Unknown PPOConfig fields {sorted(unknown)}; valid: {sorted(names)}')
    d = dict(d)
    if 'hidden_sizes' in d:
      d['hidden_sizes'] = tuple(d['hidden_sizes'])
    return cls(**d)


_ADV_NORMS = ('batch', 'minibatch', 'none')
_INITS = ('normc', 'orthogonal')

_PRESETS = {
    'paper': PPOConfig,
    # CleanRL ppo_continuous_action.py defaults (without its reward normalisation);
    # its loss 0.5 * vf_coef(0.5) * MSE is value_coef 0.25 here.
    'cleanrl': lambda: PPOConfig(
        steps_per_batch=2048, epochs=10, minibatch_size=64, learning_rate=3e-4,
        anneal_clip=False, entropy_coef=0.0, value_coef=0.25, max_grad_norm=0.5,
        advantage_norm='minibatch'),
}
PRESETS = tuple(_PRESETS)

# --------------------------------------------------------------------------------------
# The dm_env boundary
# --------------------------------------------------------------------------------------

KeyPath = Union[str, Tuple[str, ...]]


def observation_keys(observation_spec) -> Tuple[KeyPath, ...]:
  """The key paths of an observation spec, in spec order (nested dicts recursively).

  Args:
    observation_spec: a dict (possibly nested) of ``specs.Array``, or one Array.

  Returns:
    A tuple of keys: a str for a top-level key, a tuple of str for a nested one;
    ``()`` (the empty tuple, one entry) for a bare-array spec.

  Raises:
    TypeError: a leaf is not a ``specs.Array``.
  """
  if isinstance(observation_spec, specs.Array):
    return ((),)
  out = []

  def walk(spec, prefix):
    for k, v in spec.items():
      path = prefix + (k,)
      if isinstance(v, dict):
        walk(v, path)
      elif isinstance(v, specs.Array):
        out.append(path[0] if len(path) == 1 else path)
      else:
        raise TypeError(f'observation spec entry {path} is {type(v).__name__}, '
                        'expected a dm_env.specs.Array or a dict of them')
  if not isinstance(observation_spec, dict):
    raise TypeError('observation_spec must be a dict of dm_env.specs.Array or one Array, '
                    f'got {type(observation_spec).__name__}')
  walk(observation_spec, ())
  return tuple(out)


def _get(obs, key: KeyPath):
  if isinstance(key, str):
    return obs[key]
  for k in key:
    obs = obs[k]
  return obs


def flatten_observation(obs, keys: Sequence[KeyPath], out: Optional[np.ndarray] = None
                        ) -> np.ndarray:
  """Flattens an observation dict into one float32 vector in the order of ``keys``.

  Args:
    obs: a TimeStep's observation (a possibly nested dict of arrays, or an array).
    keys: the key paths from ``observation_keys(env.observation_spec())``.
    out: optional preallocated float32 vector of the right size to write into.

  Returns:
    A 1-D float32 array: each entry raveled (scalars become length 1), concatenated.

  Raises:
    KeyError: a key is missing from ``obs``.
    ValueError: ``out`` has the wrong size.
  """
  arrays = [np.asarray(obs if k == () else _get(obs, k)) for k in keys]
  if out is None:
    return np.concatenate(arrays, axis=None, dtype=np.float32)
  return np.concatenate(arrays, axis=None, out=out, casting='same_kind')


def _observation_signature(observation_spec) -> List[Tuple[str, List[int]]]:
  keys = observation_keys(observation_spec)
  sig = []
  for k in keys:
    spec = observation_spec if k == () else _get(observation_spec, k)
    name = k if isinstance(k, str) else '/'.join(k)
    sig.append((name, [int(s) for s in spec.shape]))
  return sig


def _action_signature(action_spec) -> Dict[str, Any]:
  shape = tuple(int(s) for s in action_spec.shape)
  return dict(shape=list(shape),
              minimum=np.broadcast_to(action_spec.minimum, shape).astype(np.float64).ravel().tolist(),
              maximum=np.broadcast_to(action_spec.maximum, shape).astype(np.float64).ravel().tolist(),
              dtype=np.dtype(action_spec.dtype).name)


_MAX_ABS_BOUND = 1e6  # bounds beyond this are "effectively unbounded" (MuJoCo's 1e10 default)


def _check_env(env) -> Tuple[Tuple[KeyPath, ...], Dict[str, Any]]:
  """Validates one env; returns its observation keys and action signature."""
  if not isinstance(env, dm_env.Environment):
    raise TypeError(f'expected a dm_env.Environment, got {type(env).__name__}')
  spec = env.action_spec()
  if not isinstance(spec, specs.BoundedArray):
    raise ValueError(f'action spec must be a dm_env.specs.BoundedArray (bounded continuous '
                     f'actions), got {type(spec).__name__}')
  if not np.issubdtype(np.dtype(spec.dtype), np.floating):
    raise ValueError(f'action spec dtype must be floating point (continuous actions), got '
                     f'{np.dtype(spec.dtype).name}: discrete actions are not supported')
  lo = np.broadcast_to(spec.minimum, spec.shape).astype(np.float64)
  hi = np.broadcast_to(spec.maximum, spec.shape).astype(np.float64)
  if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
    raise ValueError('action spec bounds must be finite (got minimum '
                     f'{lo.tolist()}, maximum {hi.tolist()})')
  if np.any(np.abs(lo) > _MAX_ABS_BOUND) or np.any(np.abs(hi) > _MAX_ABS_BOUND):
    raise ValueError(f'action spec bounds exceed {_MAX_ABS_BOUND:g} in magnitude: effectively '
                     'unbounded (a MuJoCo actuator without ctrllimited/ctrlrange?)')
  if np.any(hi <= lo):
    raise ValueError(f'action spec needs maximum > minimum everywhere, got {lo.tolist()} .. '
                     f'{hi.tolist()}')
  if int(np.prod(spec.shape)) < 1:
    raise ValueError('action spec has no elements')
  return observation_keys(env.observation_spec()), _action_signature(spec)


def _spec_differences(a_obs, a_act, b_obs, b_act) -> List[str]:
  diffs = []
  if [tuple(x) for x in a_obs] != [tuple(x) for x in b_obs]:
    diffs.append(f'observation spec (key, shape) {[tuple(x) for x in a_obs]} != '
                 f'{[tuple(x) for x in b_obs]}')
  for field in ('shape', 'minimum', 'maximum'):
    if list(a_act[field]) != list(b_act[field]):
      diffs.append(f'action spec {field} {a_act[field]} != {b_act[field]}')
  return diffs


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
    # width-1 output when the batch is 1, which would break batched == solo. The
    # padding columns start at 0, get exactly zero gradient and so stay 0.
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
  ``baselines/common/mpi_adam.py`` (epsilon inside the bias correction). Hand-written
  because torch.optim's per-call Python overhead (~150 us) exceeds the arithmetic.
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
  """Initialises one member's row (1, size) from its generator (normc or orthogonal).

  normc (PPO1's ``tf_util.normc_initializer``): Gaussian, each unit's incoming weight
  vector rescaled to norm ``gain``. orthogonal: ``torch.nn.init.orthogonal_`` in
  nn.Linear's (out, in) convention, as CleanRL's ``layer_init``.
  """
  views = layout.views(row)
  with torch.no_grad():
    for net, head_gain in (('pi', cfg.policy_init_gain), ('vf', cfg.value_init_gain)):
      for j in range(layout.n_layers):
        w = views[f'{net}{j}w'][0]  # (in, out)
        gain = head_gain if j == layout.n_layers - 1 else cfg.hidden_init_gain
        out = layout.out_dim[net] if j == layout.n_layers - 1 else w.shape[1]
        t = torch.empty(out, w.shape[0])  # nn.Linear's (out, in) convention
        if cfg.init == 'orthogonal':
          torch.nn.init.orthogonal_(t, gain=gain, generator=generator)
        else:
          t = torch.randn(out, w.shape[0], generator=generator)
          t = t * (gain / t.norm(dim=1, keepdim=True))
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


def _normalize(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor,
               clip: float) -> torch.Tensor:
  """PPO1's observation filter: clip((x - mean) / std, -clip, clip)."""
  return ((x - mean) / std).clamp_(-clip, clip)


def _to_env_action(u: np.ndarray, low: np.ndarray, half_range: np.ndarray) -> np.ndarray:
  """Maps policy actions in [-1, 1] (clipped) affinely onto [low, low + 2 half_range]."""
  return low + (np.clip(u, -1.0, 1.0) + 1.0) * half_range


_LOG_2PI = math.log(2.0 * math.pi)

# Leaves are strided views into the flat buffer, so autograd notes (once) that their
# grads do not have "its" preferred layout; that is intended (grads accumulate in place
# into the flat grad buffer), so silence that one message.
warnings.filterwarnings('ignore', message='grad and param do not obey the gradient layout')


def _gaussian_log_prob(actions, mean, log_std):
  """Diagonal Gaussian log-density summed over the last axis (no torch.distributions)."""
  z = (actions - mean) * torch.exp(-log_std)
  return -0.5 * (z * z).sum(-1) - log_std.sum(-1) - 0.5 * _LOG_2PI * actions.shape[-1]


def ppo_loss(pi_layers, vf_layers, log_std, obs, actions, advantages, returns, old_log_prob,
             clip: float, entropy_coef: float, value_coef: float):
  """PPO1's per-member loss on one minibatch (all tensors batched over members).

  loss_i = -mean(min(r A, clip(r, 1 - c, 1 + c) A)) - entropy_coef * H
           + value_coef * mean((V - R)^2),   r = exp(log pi(a|s) - log pi_old(a|s)).

  Args:
    pi_layers, vf_layers: [(W (N, in, out), b (N, 1, out)), ...] of the two MLPs.
    log_std: (N, A) state-independent log-std.
    obs: (N, B, D) normalised observations; actions: (N, B, A) unclipped samples.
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
  entropy = log_std.sum(-1) + 0.5 * (1.0 + _LOG_2PI) * log_std.shape[-1]
  loss = policy_loss - entropy_coef * entropy + value_coef * value_loss
  return loss, policy_loss, value_loss, entropy, ratio, logratio


class _Normalizer:
  """PPO1's RunningMeanStd per member: float64 sums, std floored at 0.1."""

  def __init__(self, n: int, dim: int, eps: float = 1e-2):
    self.sum = np.zeros((n, dim))
    self.sumsq = np.full((n, dim), eps)
    self.count = np.full((n,), eps)

  def update(self, x: np.ndarray) -> None:
    """x: (T, N, dim) observations of one batch."""
    x = x.astype(np.float64)
    self.sum += x.sum(0)
    self.sumsq += np.square(x).sum(0)
    self.count += x.shape[0]

  def mean_std(self) -> Tuple[np.ndarray, np.ndarray]:
    mean = (self.sum / self.count[:, None]).astype(np.float32)
    var = (self.sumsq / self.count[:, None]).astype(np.float32) - np.square(mean)
    return mean, np.sqrt(np.maximum(var, np.float32(1e-2)))


# --------------------------------------------------------------------------------------
# GAE
# --------------------------------------------------------------------------------------


def compute_gae(rewards, values, next_values, dones_terminal, episode_ends, gamma: float,
                lam: float):
  """Generalised advantage estimation over a batch with time on axis 0.

  ``next_values[t]`` is the value of the observation that follows step t in its
  episode: V(obs[t+1]) inside an episode, V(final observation) at an episode end,
  V(obs after the batch) at the last step of the batch. A terminal step (LAST with
  discount 0) ignores it; a time-limit end (LAST with discount > 0) bootstraps from
  it. An episode end of either kind stops the lambda recursion.

  Args:
    rewards: (T, ...) rewards r_t.
    values: (T, ...) V(obs_t).
    next_values: (T, ...) as above.
    dones_terminal: (T, ...) bool, True where the step is a true terminal.
    episode_ends: (T, ...) bool, True where the step ends an episode (any LAST).
    gamma: discount.
    lam: GAE lambda.

  Returns:
    (advantages, returns), each shaped like ``rewards`` (float64 numpy for numpy
    input; returns = advantages + values).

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
# Training
# --------------------------------------------------------------------------------------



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


def train_batched(envs: Sequence[Any], cfg: Optional[PPOConfig], total_steps: int,
                  seeds: Sequence[int],
                  on_episode: Optional[Callable[[int, Dict[str, Any]], None]] = None,
                  on_update: Optional[Callable[[int, Dict[str, Any]], None]] = None
                  ) -> List['Agent']:
  """Trains N independent PPO agents (one per seed and env) with batched networks.

  Member i gives the same results as ``train(envs[i], cfg, total_steps, seeds[i])``.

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
  envs, seeds = list(envs), [int(s) for s in seeds]
  if not envs:
    raise ValueError('envs must hold at least one environment')
  if len(envs) != len(seeds):
    raise ValueError(f'need one seed per env: {len(envs)} envs, {len(seeds)} seeds')
  if len({id(e) for e in envs}) != len(envs):
    raise ValueError('each member needs its own env instance (the same object appears twice)')
  if int(total_steps) < 1:
    raise ValueError(f'total_steps must be >= 1, got {total_steps}')
  total_steps = int(total_steps)
  keys, act_sig = _check_env(envs[0])
  obs_sig = _observation_signature(envs[0].observation_spec())
  for j, e in enumerate(envs[1:], 1):
    k_j, a_j = _check_env(e)
    diffs = _spec_differences(obs_sig, act_sig, _observation_signature(e.observation_spec()), a_j)
    if diffs:
      raise ValueError(f'envs[{j}] spec differs from envs[0]: ' + '; '.join(diffs))

  n, t_len = len(envs), cfg.steps_per_batch
  act_shape = tuple(act_sig['shape'])
  act_dim = int(np.prod(act_shape))
  low = np.asarray(act_sig['minimum'], np.float64)
  half_range = 0.5 * (np.asarray(act_sig['maximum'], np.float64) - low)

  # Reset envs first to learn the flat observation size.
  first = [e.reset() for e in envs]
  obs_dim = flatten_observation(first[0].observation, keys).shape[0]
  layout = _Layout(obs_dim, act_dim, cfg.hidden_sizes)

  gens = [torch.Generator().manual_seed(s) for s in seeds]
  params = _Params(layout, torch.zeros(n, layout.size), with_grad=True)
  for i in range(n):
    _init_member(layout, params.flat[i:i + 1], cfg, gens[i])
  pi_layers, vf_layers = params.layers('pi'), params.layers('vf')
  log_std = params.t['log_std']  # (N, A)
  adam = _Adam(params.flat, cfg.adam_eps)
  normalizer = _Normalizer(n, obs_dim)

  # Preallocated rollout buffers, time-major (T, N, ...).
  obs_buf = np.zeros((t_len + 1, n, obs_dim), np.float32)
  final_obs = np.zeros((t_len, n, obs_dim), np.float32)
  act_buf = np.zeros((t_len, n, act_dim), np.float32)
  rew_buf = np.zeros((t_len, n), np.float64)
  term_buf = np.zeros((t_len, n), bool)
  end_buf = np.zeros((t_len, n), bool)
  for i in range(n):
    flatten_observation(first[i].observation, keys, out=obs_buf[0, i])

  ep_return = np.zeros(n)
  ep_len = np.zeros(n, np.int64)
  ep_count = [0] * n
  steps = 0  # per member
  n_updates = -(-total_steps // t_len)
  n_mb = t_len // cfg.minibatch_size
  start = time.perf_counter()

  for update in range(1, n_updates + 1):
    _check_finite_params(params.flat, update, 'before the rollout (changed from outside?)')
    frac = max(1.0 - (update - 1) * t_len / total_steps, 0.0)
    lr = cfg.learning_rate * (frac if cfg.anneal_lr else 1.0)
    clip = cfg.clip_range * (frac if cfg.anneal_clip else 1.0)

    # ---- rollout -------------------------------------------------------------------
    mean_np, std_np = normalizer.mean_std() if cfg.normalize_observations else (
        np.zeros((n, obs_dim), np.float32), np.ones((n, obs_dim), np.float32))
    obs_mean, obs_std = torch.from_numpy(mean_np), torch.from_numpy(std_np)
    noise = np.stack([torch.randn(t_len, act_dim, generator=g).numpy() for g in gens], 1)
    act_std = np.exp(log_std.detach().numpy())  # (N, A), fixed during the rollout
    end_buf[:] = False
    term_buf[:] = False
    with torch.inference_mode():
      for t in range(t_len):
        x = _normalize(torch.from_numpy(obs_buf[t]), obs_mean, obs_std, cfg.obs_clip)
        mean = _policy_mean(x.unsqueeze(1), pi_layers, act_dim).squeeze(1).numpy()
        a = mean + act_std * noise[t]
        act_buf[t] = a
        env_a = _to_env_action(a, low, half_range)
        for i in range(n):
          ts = envs[i].step(env_a[i].reshape(act_shape))
          r = ts.reward
          rew_buf[t, i] = r
          ep_return[i] += r
          ep_len[i] += 1
          if ts.last():
            end_buf[t, i] = True
            term_buf[t, i] = ts.discount == 0.0
            flatten_observation(ts.observation, keys, out=final_obs[t, i])
            ep_count[i] += 1
            if on_episode is not None:
              on_episode(i, dict(episode=ep_count[i], steps=steps + t + 1,
                                 **{'return': float(ep_return[i])}, length=int(ep_len[i]),
                                 wall_time_s=time.perf_counter() - start))
            ep_return[i] = 0.0
            ep_len[i] = 0
            ts = envs[i].reset()
          flatten_observation(ts.observation, keys, out=obs_buf[t + 1, i])
    steps += t_len

    # ---- values, GAE (with the rollout's normaliser, as PPO1's vpred) ------------------
    # Member-major contiguous copies: reductions then run over each member's row in
    # the same order whatever N is (a strided layout would change the summation order).
    obs_t = torch.from_numpy(np.ascontiguousarray(obs_buf[:t_len].transpose(1, 0, 2)))
    next_obs = obs_buf[1:].copy()
    next_obs[end_buf] = final_obs[end_buf]
    with torch.no_grad():
      def value(o):
        return _value(_normalize(o, obs_mean.unsqueeze(1), obs_std.unsqueeze(1), cfg.obs_clip),
                      vf_layers)
      values = value(obs_t).T.numpy()  # (T, N)
      next_values = value(torch.from_numpy(
          np.ascontiguousarray(next_obs.transpose(1, 0, 2)))).T.numpy()
    adv, ret = compute_gae(rew_buf, values, next_values, term_buf, end_buf, cfg.gamma,
                           cfg.gae_lambda)
    explained_var = _explained_variance(values, ret)

    # ---- update ----------------------------------------------------------------------
    if cfg.normalize_observations:
      normalizer.update(obs_buf[:t_len])
      mean_np, std_np = normalizer.mean_std()
      obs_mean, obs_std = torch.from_numpy(mean_np), torch.from_numpy(std_np)
    adv_t = torch.from_numpy(np.ascontiguousarray(adv.T, dtype=np.float32))  # (N, T)
    if cfg.advantage_norm == 'batch':
      adv_t = (adv_t - adv_t.mean(1, keepdim=True)) / (adv_t.std(1, correction=0, keepdim=True) + 1e-8)
    ret_t = torch.from_numpy(np.ascontiguousarray(ret.T, dtype=np.float32))
    act_t = torch.from_numpy(np.ascontiguousarray(act_buf.transpose(1, 0, 2)))  # (N, T, A)
    obs_n = _normalize(obs_t, obs_mean.unsqueeze(1), obs_std.unsqueeze(1),
                       cfg.obs_clip).contiguous()
    with torch.no_grad():
      old_logp = _gaussian_log_prob(act_t, _policy_mean(obs_n, pi_layers, act_dim),
                                    log_std.unsqueeze(1))
    # One (N, T, F) table per batch, permuted once per epoch; minibatches are slices.
    table = torch.cat([obs_n, act_t, adv_t[..., None], ret_t[..., None], old_logp[..., None]], 2)
    d, a_end = obs_dim, obs_dim + act_dim
    stats = torch.zeros(5, n)  # policy_loss, value_loss, entropy, approx_kl, clip_fraction
    for _ in range(cfg.epochs):
      perms = torch.stack([torch.randperm(t_len, generator=g) for g in gens])
      shuffled = table.gather(1, perms[..., None].expand(-1, -1, table.shape[2]))
      for k in range(n_mb):
        mb = shuffled[:, k * cfg.minibatch_size:(k + 1) * cfg.minibatch_size]
        mb_obs, mb_act = mb[..., :d], mb[..., d:a_end]
        mb_adv, mb_ret, mb_old_logp = mb[..., a_end], mb[..., a_end + 1], mb[..., a_end + 2]
        if cfg.advantage_norm == 'minibatch':
          mb_adv = (mb_adv - mb_adv.mean(1, keepdim=True)) / (mb_adv.std(1, keepdim=True) + 1e-8)
        loss_i, policy_loss, value_loss, entropy, ratio, logratio = ppo_loss(
            pi_layers, vf_layers, log_std, mb_obs, mb_act, mb_adv, mb_ret, mb_old_logp, clip,
            cfg.entropy_coef, cfg.value_coef)
        if not bool(torch.isfinite(loss_i).all()):
          bad = torch.nonzero(~torch.isfinite(loss_i)).flatten().tolist()
          raise FloatingPointError(f'non-finite loss at update {update} (member(s) {bad}); '
                                   'check rewards and observations for NaN/inf')
        params.grad.zero_()
        loss_i.sum().backward()
        if cfg.max_grad_norm is not None:
          norms = params.grad.norm(dim=1, keepdim=True)
          params.grad.mul_((cfg.max_grad_norm / (norms + 1e-6)).clamp_(max=1.0))
        adam.step(lr)
        with torch.no_grad():
          stats[0] += policy_loss
          stats[1] += value_loss
          stats[2] += entropy
          stats[3] += ((ratio - 1.0) - logratio).mean(1)
          stats[4] += ((ratio - 1.0).abs() > clip).float().mean(1)
    _check_finite_params(params.flat, update, 'after the optimisation')

    if on_update is not None:
      stats = (stats / max(cfg.epochs * n_mb, 1)).tolist()
      wall = time.perf_counter() - start
      for i in range(n):
        on_update(i, dict(update=update, steps=steps, learning_rate=lr, clip_range=clip,
                          policy_loss=stats[0][i], value_loss=stats[1][i],
                          entropy=stats[2][i], approx_kl=stats[3][i],
                          clip_fraction=stats[4][i],
                          explained_variance=float(explained_var[i]),
                          samples_per_s=n * steps / wall, member_samples_per_s=steps / wall))

  agents = []
  for i in range(n):
    norm_state = dict(sum=normalizer.sum[i].copy(), sumsq=normalizer.sumsq[i].copy(),
                      count=float(normalizer.count[i]))
    agents.append(Agent(cfg, keys, obs_sig, act_sig, params.flat[i:i + 1].detach().clone(),
                        norm_state, gens[i].get_state(), steps_trained=steps))
  return agents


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

_FORMAT = 'agents.ppo/1'


class Agent:
  """A trained PPO policy: acts on dm_env observation dicts (no gradients)."""

  def __init__(self, cfg: PPOConfig, keys, obs_signature, action_signature,
               flat: torch.Tensor, normalizer_state: Dict[str, Any],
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
    self._params = _Params(self._layout, flat, with_grad=False)
    self._norm_state = {k: (np.array(v) if k != 'count' else float(v))
                        for k, v in normalizer_state.items()}
    norm = _Normalizer(1, obs_dim)
    norm.sum[0], norm.sumsq[0], norm.count[0] = (self._norm_state['sum'],
                                                 self._norm_state['sumsq'],
                                                 self._norm_state['count'])
    if cfg.normalize_observations:
      m, s = norm.mean_std()
    else:
      m, s = np.zeros((1, obs_dim), np.float32), np.ones((1, obs_dim), np.float32)
    self._obs_mean, self._obs_std = torch.from_numpy(m), torch.from_numpy(s)
    self.generator = torch.Generator()
    self.generator.set_state(generator_state)
    self._low = np.asarray(self.action_signature['minimum'], np.float64)
    self._half = 0.5 * (np.asarray(self.action_signature['maximum'], np.float64) - self._low)
    self._act_shape = tuple(self.action_signature['shape'])
    self._buf = np.zeros(obs_dim, np.float32)
    self._pi_layers = self._params.layers('pi')
    self._vf_layers = self._params.layers('vf')

  def _observe(self, observation) -> torch.Tensor:
    """The normalised observation as a (1, 1, D) tensor."""
    flatten_observation(observation, self.observation_keys, out=self._buf)
    return _normalize(torch.from_numpy(self._buf)[None, None], self._obs_mean,
                      self._obs_std, self.config.obs_clip)

  def act(self, observation, deterministic: bool = False) -> np.ndarray:
    """Chooses an action for one observation.

    Args:
      observation: a TimeStep's observation (dict as in the training env's spec).
      deterministic: use the mean action instead of sampling.

    Returns:
      A float64 array in the env's action space (spec shape, within its bounds).
      Stochastic actions draw from ``agent.generator``.
    """
    with torch.inference_mode():
      a = _policy_mean(self._observe(observation), self._pi_layers,
                       self._layout.act_dim)[0, 0]
      if not deterministic:
        a = a + torch.exp(self._params.t['log_std'][0]) * torch.randn(
            a.shape, generator=self.generator)
      a = a.numpy().astype(np.float64)
    return _to_env_action(a, self._low, self._half).reshape(self._act_shape)

  def value(self, observation) -> float:
    """The value estimate V(observation)."""
    with torch.inference_mode():
      return float(_value(self._observe(observation), self._vf_layers)[0, 0])

  def check_env(self, env) -> None:
    """Raises ValueError naming what differs if ``env``'s specs differ from training."""
    keys, act_sig = _check_env(env)
    diffs = _spec_differences(self.observation_signature, self.action_signature,
                              _observation_signature(env.observation_spec()), act_sig)
    if diffs:
      raise ValueError('env spec differs from the one the agent was trained on: '
                       + '; '.join(diffs))

  def to_bytes(self) -> bytes:
    """The contents of the file ``save`` writes."""
    state = dict(
        format=_FORMAT, config=self.config.to_dict(),
        observation_keys=[k if isinstance(k, str) else list(k) for k in self.observation_keys],
        observation_signature=[[a, list(b)] for a, b in self.observation_signature],
        action_signature=self.action_signature, steps_trained=self.steps_trained,
        params=self._params.flat.detach().clone(),
        normalizer=dict(sum=torch.from_numpy(self._norm_state['sum']),
                        sumsq=torch.from_numpy(self._norm_state['sumsq']),
                        count=self._norm_state['count']),
        generator_state=self.generator.get_state())
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()

  def save(self, path: str) -> None:
    """Saves everything needed to act exactly as now (atomic: temp file + os.replace).

    Args:
      path: destination file (conventionally ``*.pt``).
    """
    data = self.to_bytes()
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix='.tmp_agent_', dir=directory)
    try:
      with os.fdopen(fd, 'wb') as f:
        f.write(data)
      os.replace(tmp, path)
    except BaseException:
      if os.path.exists(tmp):
        os.unlink(tmp)
      raise


def load(path: str, env=None) -> Agent:
  """Loads an Agent saved by ``Agent.save``.

  Args:
    path: the file.
    env: optional dm_env environment to check the specs against.

  Returns:
    The Agent (same weights, normaliser, config, specs and generator state).

  Raises:
    ValueError: not an agent file, or ``env``'s spec differs (the message says what).
  """
  state = torch.load(path, map_location='cpu', weights_only=True)
  if not isinstance(state, dict) or state.get('format') != _FORMAT:
    raise ValueError(f'{path} is not an agents.ppo file (format {_FORMAT})')
  keys = [k if isinstance(k, str) else tuple(k) for k in state['observation_keys']]
  keys = [() if k == () else k for k in keys]
  norm = state['normalizer']
  agent = Agent(PPOConfig.from_dict(state['config']), keys, state['observation_signature'],
                state['action_signature'], state['params'],
                dict(sum=norm['sum'].numpy(), sumsq=norm['sumsq'].numpy(), count=norm['count']),
                state['generator_state'], state.get('steps_trained', 0))
  if env is not None:
    agent.check_env(env)
  return agent
