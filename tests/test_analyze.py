"""Tests of results.analyze on synthetic results directories."""

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as scipy_stats

from results import analyze
from results import stats

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LEVELS = ('none', 'touch', 'force')
N_RESAMPLES = 300  # keeps the tests fast; the CLI default is 10000


def _write_csv(path, header, rows):
  with open(path, 'w', newline='') as f:
    w = csv.writer(f)
    w.writerow(header)
    w.writerows(rows)


def make_results_dir(root, tasks=('roll',), levels=LEVELS, n_runs=6,
                     n_episodes=20, eval_k=3, lengths=None, seed=0):
  """Writes a sweep-like directory with synthetic learning curves.

  Final returns grow with the level index, so the levels differ. ``lengths``
  optionally gives each run's episode count (cycled over runs).
  """
  rng = np.random.default_rng(seed)
  os.makedirs(root, exist_ok=True)
  with open(os.path.join(root, 'manifest.json'), 'w') as f:
    json.dump({'flags': {'runs': n_runs}, 'versions': {'numpy': np.__version__},
               'git_commit': 'deadbeef', 'host': 'test'}, f)
  i = 0
  for task in tasks:
    for li, level in enumerate(levels):
      for k in range(n_runs):
        run = os.path.join(root, task, level, f'run_{k}')
        os.makedirs(run)
        n = n_episodes if lengths is None else lengths[i % len(lengths)]
        i += 1
        final = rng.normal(400 + 300 * li, 150)
        ret = final * (1 - np.exp(-np.arange(1, n + 1) / 5)) + rng.normal(
            0, 50, n)
        _write_csv(os.path.join(run, 'episodes.csv'), analyze.EPISODE_COLUMNS,
                   [[e + 1, 1000 * (e + 1), r, r * 0.01, 0.5 * (e + 1)]
                    for e, r in enumerate(ret)])
        ev = final + rng.normal(0, 20, eval_k)
        _write_csv(os.path.join(run, 'eval.csv'), analyze.EVAL_COLUMNS,
                   [[e, r, r * 0.01] for e, r in enumerate(ev)])
        with open(os.path.join(run, 'config.json'), 'w') as f:
          json.dump({'task': task, 'sensing': level, 'seed': k}, f)
  return root


def _read_stats(path):
  with open(path, newline='') as f:
    return list(csv.DictReader(f))


def _final_rewards(root, task, levels=LEVELS, common=None):
  last, ev = {}, {}
  for level in levels:
    level_dir = os.path.join(root, task, level)
    runs = sorted(os.listdir(level_dir), key=lambda s: int(s.split('_')[1]))
    last[level], ev[level] = [], []
    for r in runs:
      with open(os.path.join(level_dir, r, 'episodes.csv')) as f:
        rows = list(csv.DictReader(f))
      idx = -1 if common is None else common - 1
      last[level].append(float(rows[idx]['return']))
      with open(os.path.join(level_dir, r, 'eval.csv')) as f:
        ev[level].append(np.mean([float(x['return']) for x in
                                  csv.DictReader(f)]))
  return {'last_episode': last, 'eval': ev}


def _run_cli(*args):
  env = dict(os.environ, PYTHONPATH=REPO)
  return subprocess.run([sys.executable, '-m', 'results.analyze', *args],
                        capture_output=True, text=True, cwd=REPO, env=env,
                        timeout=120, check=False)


@pytest.fixture(scope='module')
def analysed(tmp_path_factory):
  """One synthetic two-task sweep, analysed once for several tests."""
  root = make_results_dir(str(tmp_path_factory.mktemp('a') / 'sweep'),
                          tasks=('roll', 'roll_spring'))
  return root, analyze.analyze(root, n_resamples=N_RESAMPLES)


def test_analysis_writes_every_file_and_scipy_pvalues(analysed):
  root, summary = analysed
  expected = ['REPORT.md']
  for task in ('roll', 'roll_spring'):
    expected += [f'{task}_stats.csv', f'{task}_stats.md']
    for fig in ('learning_curve', 'final_last_episode', 'final_eval'):
      expected += [f'figures/{task}_{fig}.png', f'figures/{task}_{fig}.pdf']
  for rel in expected:
    path = os.path.join(root, rel)
    assert os.path.isfile(path) and os.path.getsize(path) > 0, rel
  assert sorted(os.path.relpath(f, root) for f in summary['files']) == sorted(
      expected)
  assert not [f for f in os.listdir(root) if f.endswith('.tmp')]
  assert not [f for f in os.listdir(os.path.join(root, 'figures'))
              if f.endswith('.tmp')]

  for task in ('roll', 'roll_spring'):
    rows = _read_stats(os.path.join(root, f'{task}_stats.csv'))
    finals = _final_rewards(root, task)
    for measure, values in finals.items():
      level_rows = {r['level']: r for r in rows
                    if r['measure'] == measure and r['kind'] == 'level'}
      assert list(level_rows) == list(LEVELS)
      for level in LEVELS:
        r = level_rows[level]
        assert int(r['n']) == 6
        assert float(r['mean']) == pytest.approx(np.mean(values[level]))
        assert float(r['median']) == pytest.approx(np.median(values[level]))
        assert float(r['iqm']) == pytest.approx(
            scipy_stats.trim_mean(values[level], 0.25))
      pairs = [r for r in rows if r['measure'] == measure
               and r['kind'] == 'pair']
      assert [(r['level_x'], r['level_y']) for r in pairs] == [
          ('touch', 'none'), ('force', 'none'), ('force', 'touch')]
      for r in pairs:
        x, y = values[r['level_x']], values[r['level_y']]
        student = scipy_stats.ttest_ind(x, y, equal_var=True)
        welch = scipy_stats.ttest_ind(x, y, equal_var=False)
        assert float(r['p_student']) == pytest.approx(student.pvalue,
                                                      rel=1e-12)
        assert float(r['t_student']) == pytest.approx(student.statistic,
                                                      rel=1e-12)
        assert float(r['p_welch']) == pytest.approx(welch.pvalue, rel=1e-12)
      np.testing.assert_allclose(
          [float(r['p_student_holm']) for r in pairs],
          stats.holm([float(r['p_student']) for r in pairs]))

  report = open(os.path.join(root, 'REPORT.md')).read()
  for task in ('roll', 'roll_spring'):
    for fig in ('learning_curve', 'final_last_episode', 'final_eval'):
      assert f'(figures/{task}_{fig}.png)' in report
  assert 'highest mean' in report and 'significant' in report
  assert 'deadbeef' in report and 'no extreme run is dropped' in report
  assert "last training episode (the paper's measure)" in report
  # The synthetic force level is far above none: the report says so.
  assert '`force` has the highest mean' in report


def test_png_is_print_quality(analysed):
  from PIL import Image  # pylint: disable=g-import-not-at-top
  root, _ = analysed
  with Image.open(os.path.join(root, 'figures', 'roll_final_eval.png')) as im:
    dpi = im.info.get('dpi', (0, 0))
  assert dpi[0] == pytest.approx(analyze.DPI, abs=1)


def test_unequal_lengths_use_common_length_and_warn(tmp_path):
  root = make_results_dir(str(tmp_path / 'sweep'), n_runs=3,
                          lengths=[20, 15, 20, 18])
  result = _run_cli(f'--results_dir={root}', '--n_resamples=200')
  assert result.returncode == 0, result.stderr
  assert 'WARNING' in result.stderr and 'common first 15' in result.stderr
  assert 'Traceback' not in result.stderr
  rows = _read_stats(os.path.join(root, 'roll_stats.csv'))
  finals = _final_rewards(root, 'roll', common=15)['last_episode']
  for r in rows:
    if r['measure'] == 'last_episode' and r['kind'] == 'level':
      assert float(r['mean']) == pytest.approx(np.mean(finals[r['level']]))
  assert 'unequal lengths' in open(os.path.join(root, 'REPORT.md')).read()


def test_other_domain_levels_and_incomplete_runs(tmp_path):
  # A dm_control domain whose rotation column is NaN (as the sweep writes it)
  # and whose steps column holds per-episode lengths, with an extra sensing
  # directory (ordered after the known ones) and a run still in progress (no
  # eval.csv yet), which is skipped with a warning.
  root = make_results_dir(str(tmp_path / 'sweep'), tasks=('cartpole_balance',),
                          levels=('extra', 'none'), n_runs=3)
  for r in range(3):
    path = os.path.join(root, 'cartpole_balance', 'extra', f'run_{r}',
                        'episodes.csv')
    rows = _read_stats(path)
    for row in rows:
      row['rotation_rad'] = 'nan'
      row['steps'] = 1000
    _write_csv(path, analyze.EPISODE_COLUMNS,
               [[row[c] for c in analyze.EPISODE_COLUMNS] for row in rows])
  os.remove(os.path.join(root, 'cartpole_balance', 'none', 'run_2',
                         'eval.csv'))
  with pytest.warns(analyze.AnalysisWarning, match='1 incomplete'):
    summary = analyze.analyze(root, n_resamples=N_RESAMPLES)
  t = summary['tasks']['cartpole_balance']
  assert t['levels'] == ['none', 'extra']
  assert t['n_runs'] == {'none': 2, 'extra': 3}
  assert t['rotation_per_return'] is None
  rows = _read_stats(os.path.join(root, 'cartpole_balance_stats.csv'))
  assert {r['rotation_rad_mean'] for r in rows if r['level'] == 'extra'
          and r['measure'] == 'last_episode'} == {
      'nan'}
  assert os.path.isfile(os.path.join(
      root, 'figures', 'cartpole_balance_final_eval.png'))
  # Same seed, same tables: the analysis is reproducible.
  stats_a = analyze._stats_rows('eval', {'a': np.arange(5.0), 'b': np.ones(5)},
                                {'a': np.zeros(5), 'b': np.zeros(5)}, 200,
                                0.95, np.random.default_rng(0))
  stats_b = analyze._stats_rows('eval', {'a': np.arange(5.0), 'b': np.ones(5)},
                                {'a': np.zeros(5), 'b': np.zeros(5)}, 200,
                                0.95, np.random.default_rng(0))
  assert stats_a == stats_b


def test_cumulative_samples():
  np.testing.assert_array_equal(
      analyze._cumulative_samples(np.array([1000., 2000, 3000])),
      [1000, 2000, 3000])
  np.testing.assert_array_equal(
      analyze._cumulative_samples(np.array([1000., 1000, 1000])),
      [1000, 2000, 3000])


def test_empty_dir_clear_message(tmp_path):
  empty = tmp_path / 'empty'
  empty.mkdir()
  with pytest.raises(ValueError, match='no complete runs'):
    analyze.analyze(str(empty))
  result = _run_cli(f'--results_dir={empty}')
  assert result.returncode != 0
  assert 'no complete runs' in result.stderr
  assert 'Traceback' not in result.stderr


def test_foreign_dir_clear_message(tmp_path):
  foreign = tmp_path / 'foreign'
  (foreign / 'src' / 'pkg').mkdir(parents=True)
  (foreign / 'README.txt').write_text('not a sweep')
  (foreign / 'src' / 'pkg' / 'module.py').write_text('x = 1\n')
  (foreign / 'a' / 'b' / 'run_0').mkdir(parents=True)  # incomplete
  result = _run_cli(f'--results_dir={foreign}')
  assert result.returncode != 0
  assert 'no complete runs' in result.stderr
  assert '1 incomplete' in result.stderr
  assert 'run_experiment.py' in result.stderr  # says what is expected
  assert 'Traceback' not in result.stderr
  missing = _run_cli(f'--results_dir={tmp_path / "nope"}')
  assert missing.returncode != 0 and 'not a directory' in missing.stderr
  assert 'Traceback' not in missing.stderr


def test_malformed_csv_names_file_and_columns(tmp_path):
  root = make_results_dir(str(tmp_path / 'sweep'), n_runs=2)
  bad = os.path.join(root, 'roll', 'none', 'run_1', 'episodes.csv')
  _write_csv(bad, ['episode', 'reward'], [[0, 1.0]])
  with pytest.raises(ValueError, match=r'episodes\.csv.*missing column'):
    analyze.analyze(root, n_resamples=N_RESAMPLES)
  result = _run_cli(f'--results_dir={root}')
  assert result.returncode != 0 and 'missing column' in result.stderr
  assert 'Traceback' not in result.stderr
