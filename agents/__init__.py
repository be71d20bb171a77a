"""Learners for hand_suite: a hand-written PyTorch PPO (``agents.ppo``)."""
