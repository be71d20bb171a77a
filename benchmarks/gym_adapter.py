"""A gymnasium view of a dm_env, and stable-baselines3 PPO set up like PPO1.

Benchmark-only (the `bench` extra): stable-baselines3 and gymnasium are never
runtime dependencies of hand_suite or agents.

SB3 gets PPO1's hyperparameters, as our `paper` preset: 256 steps per batch,
minibatch 64, 4 epochs, Adam lr 1e-3 (eps 1e-5) and clip 0.2 both annealed
linearly to 0, entropy 0.01, value coefficient 1 on the MSE, no gradient
clipping (max_grad_norm 1e10), GAE 0.95, gamma 0.99, separate 2x64 tanh MLPs,
observations normalised by a running mean/std clipped to 5 (VecNormalize, no
reward normalisation), time-limit ends reported as `truncated` so that SB3
bootstraps them. Remaining differences: SB3 standardises advantages per
minibatch (PPO1 per batch), updates its observation statistics every step (PPO1
once per batch), uses torch's Adam and its own initialisation, and clips actions
to the action space rather than mapping [-1, 1] onto it.
"""

import numpy as np

from agents import ppo


def wrap(env):
  """Returns a `gymnasium.Env` over a dm_env with flat float32 observations."""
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
      terminated = bool(ts.last() and ts.discount == 0.0)
      truncated = bool(ts.last() and not terminated)
      return obs, float(ts.reward), terminated, truncated, {}

  return DmEnvToGym()


def sb3_ppo(gym_env, seed, monitor=True):
  """stable-baselines3 PPO with PPO1's hyperparameters on one gymnasium env.

  Args:
    gym_env: a gymnasium.Env (e.g. from `wrap`).
    seed: SB3's seed.
    monitor: wrap in SB3's Monitor so that episode returns reach `infos`.

  Returns:
    An untrained `stable_baselines3.PPO`; call `.learn(total_timesteps)`.
  """
  import torch  # pylint: disable=g-import-not-at-top
  from stable_baselines3 import PPO  # pylint: disable=g-import-not-at-top
  from stable_baselines3.common.monitor import Monitor  # pylint: disable=g-import-not-at-top
  from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # pylint: disable=g-import-not-at-top
  venv = VecNormalize(DummyVecEnv([lambda: Monitor(gym_env) if monitor else gym_env]),
                      norm_obs=True, norm_reward=False, clip_obs=5.0, gamma=0.99)
  return PPO('MlpPolicy', venv, n_steps=256, batch_size=64, n_epochs=4,
             learning_rate=lambda f: 1e-3 * f, clip_range=lambda f: 0.2 * f,
             ent_coef=0.01, vf_coef=1.0, max_grad_norm=1e10, gae_lambda=0.95, gamma=0.99,
             policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]),
                                activation_fn=torch.nn.Tanh,
                                optimizer_kwargs=dict(eps=1e-5)),
             seed=seed, device='cpu', verbose=0)
