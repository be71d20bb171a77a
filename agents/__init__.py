"""Learners for hand_suite: a hand-written PyTorch PPO (``agents.ppo``, presets ``paper``
and ``modern``; its batched networks in ``agents.networks``, its trained agent and file
format in ``agents.policy``, its config and dm_env boundary in the torch-free
``agents.config`` and ``agents.envspec``) and the project's one atomic file writer
(``agents.atomic``)."""
