"""Analysis of hand_suite experiments: statistics, figures, reports, videos.

- `results.stats`: pure numpy/scipy statistics (bootstrap CIs, IQM, t-tests,
  Holm, Hedges' g, probability of improvement).
- `results.analyze`: ``python -m results.analyze --results_dir=DIR`` regenerates
  every figure and table of a sweep from its raw per-run files.
- `results.video`: ``python -m results.video --run_dir=RUN`` renders a trained
  policy with contact forces and plots its fingertip force traces.

Submodules are imported on demand so that ``import results`` stays cheap
(no matplotlib, no MuJoCo).
"""
