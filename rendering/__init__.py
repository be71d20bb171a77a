"""Rendering of trained runs: what a policy does, seen and felt.

- `rendering.video`: ``python -m rendering.video --run_dir=RUN`` renders a trained
  run's policy with MuJoCo's contact points and force arrows, and plots its fingertip
  force traces.

Runs are read through `experiment.layout` and their policies through `agents`; the
analysis (`results`) reads only the run files and never renders.
"""
