"""The analysis and rendering scripts' command-line convention (experiment/cli.py):
a stray argument, a bad flag or bad input is one line naming the script."""

import os
import subprocess
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# script -> its required flag, pointing at a directory that does not exist.
SCRIPTS = {'results.analyze': '--results_dir', 'results.ablate': '--results_dir',
           'results.study': '--reference_dir', 'rendering.video': '--run_dir'}


def _run(module, *args, cwd):
  env = dict(os.environ, PYTHONPATH=REPO, MUJOCO_GL='egl')
  return subprocess.run([sys.executable, '-m', module, *args], capture_output=True,
                        text=True, cwd=cwd, env=env, timeout=300, check=False)


def _lines(result):
  return [line for line in result.stderr.splitlines() if line.strip()]


@pytest.mark.slow  # real processes
@pytest.mark.parametrize('module', sorted(SCRIPTS))
def test_a_stray_argument_and_a_missing_directory_are_one_line(module, tmp_path):
  name = module.split('.')[1]
  missing = str(tmp_path / 'missing')
  stray = _run(module, f'{SCRIPTS[module]}={missing}', 'stray', cwd=tmp_path)
  assert stray.returncode == 1
  assert _lines(stray) == [f'{name}: error: unexpected arguments stray']
  bad = _run(module, f'{SCRIPTS[module]}={missing}', cwd=tmp_path)
  assert bad.returncode == 1, bad.stderr
  assert len(_lines(bad)) == 1 and _lines(bad)[0].startswith(f'{name}: error: ')
  assert missing in bad.stderr
  assert 'Traceback' not in bad.stderr
