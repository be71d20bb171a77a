"""A gymnasium view of a dm_env, and stable-baselines3 PPO set up like our presets.

Benchmark-only (the `bench` extra): stable-baselines3 and gymnasium are never
runtime dependencies of hand_suite or agents.

`sb3_ppo(env, seed, preset)` gives SB3's PPO the hyperparameters of our preset
(PPO1's): 256 steps per batch, minibatch 64, 4 epochs, Adam lr 1e-3 (eps 1e-5)
and clip 0.2 both annealed linearly to 0, entropy 0.01, value coefficient 1 on
the MSE, no gradient clipping (max_grad_norm inf), GAE 0.95, gamma 0.99,
separate 2x64 tanh MLPs with SB3's orthogonal initialisation (sqrt 2 hidden, 0.01
policy head, 1 value head), log-std 0, Gaussian sampled in the action space and
clipped to the bounds (the unclipped sample is stored).

The preset's departures are read from our `PPOConfig` itself, so the two stay
matched when a preset changes:

- ``normalize_observations``: VecNormalize(norm_obs, no reward normalisation,
  clip 10: our normaliser is the same algorithm); off in both presets;
- ``action_map='affine'`` (``modern``): actions rescaled to [-1, 1];
- ``bootstrap_time_limit`` (``modern``): time-limit ends reported as
  ``truncated`` so SB3 bootstraps them; otherwise (``paper``) every episode end
  is ``terminated`` (PPO1 bootstraps nothing).

What SB3 cannot be told to do like PPO1 (docs/ppo.md lists these): it standardises
advantages per minibatch (PPO1: per batch), uses torch's Adam (epsilon outside the
bias correction), evaluates the learning-rate schedule after the rollout rather
than before it, and samples the first action of a batch with the current policy.
"""

import numpy as np

from agents import ppo


def wrap(env, time_limit_terminal=False):
  """Returns a `gymnasium.Env` over a dm_env with flat float32 observations.

  Args:
    env: a dm_env.Environment with a bounded action spec.
    time_limit_terminal: report every episode end as ``terminated`` (PPO1's
      treatment); otherwise a LAST step with discount > 0 is ``truncated``.
  """
  import gymnasium as gym  # pylint: disable=g-import-not-at-top

  class DmEnvToGym(gym.Env):
    """dm_env -> gymnasium: LAST with discount 0 is terminated, else truncated."""
    metadata = {'render_modes': []}

    def __init__(self):
      self._env = env
      self._keys = ppo.observation_keys(env.observation_spec())
      spec = env.action_spec()
      dim = ppo.flatten_observation(env.reset().observation, self._keys).shape[0]
      self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
      self.action_space = gym.spaces.Box(
          np.broadcast_to(spec.minimum, spec.shape).astype(np.float32),
          np.broadcast_to(spec.maximum, spec.shape).astype(np.float32), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
      super().reset(seed=seed)
      return ppo.flatten_observation(self._env.reset().observation, self._keys), {}

    def step(self, action):
      ts = self._env.step(np.asarray(action, np.float64))
      obs = ppo.flatten_observation(ts.observation, self._keys)
      terminated = bool(ts.last() and (time_limit_terminal or ts.discount == 0.0))
      truncated = bool(ts.last() and not terminated)
      return obs, float(ts.reward), terminated, truncated, {}

  return DmEnvToGym()


def sb3_ppo(dm_environment, seed, preset='paper', monitor=True):
  """stable-baselines3 PPO configured like our preset on one dm_env.

  Args:
    dm_environment: a dm_env.Environment.
    seed: SB3's seed.
    preset: one of `ppo.PRESETS` (see the module docstring).
    monitor: wrap in SB3's Monitor so that episode returns reach `infos`.

  Returns:
    An untrained `stable_baselines3.PPO`; call `.learn(total_timesteps)`.

  Raises:
    ValueError: unknown preset.
  """
  import gymnasium as gym  # pylint: disable=g-import-not-at-top
  import torch  # pylint: disable=g-import-not-at-top
  from stable_baselines3 import PPO  # pylint: disable=g-import-not-at-top
  from stable_baselines3.common.monitor import Monitor  # pylint: disable=g-import-not-at-top
  from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # pylint: disable=g-import-not-at-top
  cfg = ppo.PPOConfig.preset(preset)  # ValueError naming the presets
  env = wrap(dm_environment, time_limit_terminal=not cfg.bootstrap_time_limit)
  if monitor:
    env = Monitor(env)
  if cfg.action_map == 'affine':
    env = gym.wrappers.RescaleAction(env, -1.0, 1.0)
  venv = DummyVecEnv([lambda: env])
  if cfg.normalize_observations:
    venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=cfg.obs_clip)
  lr0, clip0 = cfg.learning_rate, cfg.clip_range
  hidden = list(cfg.hidden_sizes)
  return PPO('MlpPolicy', venv, n_steps=cfg.steps_per_batch, batch_size=cfg.minibatch_size,
             n_epochs=cfg.epochs,
             learning_rate=(lambda f: lr0 * f) if cfg.anneal_lr else lr0,
             clip_range=(lambda f: clip0 * f) if cfg.anneal_clip else clip0,
             ent_coef=cfg.entropy_coef, vf_coef=cfg.value_coef,
             max_grad_norm=cfg.max_grad_norm or float('inf'), gae_lambda=cfg.gae_lambda,
             gamma=cfg.gamma, normalize_advantage=True,
             policy_kwargs=dict(net_arch=dict(pi=hidden, vf=hidden),
                                activation_fn=torch.nn.Tanh, ortho_init=True,
                                log_std_init=cfg.log_std_init,
                                optimizer_kwargs=dict(eps=cfg.adam_eps)),
             seed=seed, device='cpu', verbose=0)
