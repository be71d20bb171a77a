"""Analysis of hand_suite experiments: tables, figures, a report.

Runs are read only through `experiment.layout`. One concern per module:

- `results.measures`: a condition's runs and their per-run measures (primary: the
  mean return of the last 10 training episodes), with units from config.json.
- `results.stats`: pure numpy/scipy statistics (Student and Welch tests each with
  its interval, Mann-Whitney, Wilson and Newcombe intervals and Fisher's exact test
  for the runs that learn, Holm, effect sizes).
- `results.bootstrap`: percentile bootstrap CIs and the IQM, a level's summary.
- `results.power`: the power of Student's t-test and the runs it needs.
- `results.tables`: per-level, per-pair and power tables as CSV and Markdown.
- `results.figures`: learning curves, box plots, the utility across conditions.
- `results.conditions`: one-parameter sweeps across task conditions.
- `results.trimming`: the authors' trimming of runs, its false-positive rate, and
  their tables.
- `results.report`: REPORT.md.
- `results.analyze`: ``python -m results.analyze --results_dir=DIR`` regenerates
  all of the above from the raw run files.

Videos of trained runs are the `rendering` package's. Submodules are imported on demand
so that ``import results`` stays cheap.
"""
