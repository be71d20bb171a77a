"""Every documented example runs as written, with tiny settings.

The documents are README.md and docs/*.md. The command examples are every
`python run_experiment.py ...`, `python -m results.*`, `python -m rendering.*` and
`python -m hand_suite ...` line of their bash blocks (and of the README's inline code)
and of run_experiment.py's help; a docs page's inline code names commands, it is not an
example. They run in order in one scratch directory (so a later example finds what an
earlier one wrote, as a reader's would), each sweep with `--num_runs=1
--total_steps=2000 --eval_episodes=1 --group_size=1` appended (absl takes a flag's last
value; examples that then coincide run once), `results.ablate` with `--episodes=1`. The
documents' Python blocks run with every `total_steps=<n>` cut to 2000 (a block that
appears twice runs once). The set-up commands (venv, pip) are CI's to run; benchmarks
are not run as tests; `--ray_address=auto` is dropped, so the Ray example starts a local
Ray instead of joining a cluster.
"""

import ast
import glob
import os
import re
import shlex
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # about 3 minutes: some twenty real tiny sweeps

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(REPO, 'README.md')
# The README first, then the docs pages in name order: the order examples run in.
DOCS = [README, *sorted(glob.glob(os.path.join(REPO, 'docs', '*.md')))]
# The flags' help is run_experiment.py's docstring; read, not imported (importing it
# would define its absl flags in this process, beside hand_suite.__main__'s).
with open(os.path.join(REPO, 'run_experiment.py'), encoding='utf-8') as _f:
  HELP = ast.get_docstring(ast.parse(_f.read()))
TINY = ('--num_runs=1', '--total_steps=2000', '--eval_episodes=1', '--group_size=1')
_BLOCK = re.compile(r'```(\w+)\n(.*?)```', re.S)
_CODE = re.compile(r'```(?P<lang>\w*)\n(?P<body>.*?)```|`(?P<inline>[^`\n]+)`', re.S)
_RUNNABLE = ('python run_experiment.py', 'python -m results.', 'python -m rendering.',
             'python -m hand_suite')
_AFTER_SWEEPS = ('results.analyze', 'results.ablate', 'rendering.video', 'results.study')


def _read(path):
  with open(path, encoding='utf-8') as f:
    return f.read()


def _blocks(language, paths=DOCS):
  """The bodies of the documents' code blocks in `language`, in order, once each."""
  out = []
  for path in paths:
    for lang, body in _BLOCK.findall(_read(path)):
      if lang == language and body not in out:
        out.append(body)
  return out


def _commands(text):
  """The runnable example commands of a text: continuation lines joined, comments cut."""
  out = []
  for line in text.replace('\\\n', ' ').splitlines():
    line = line.strip()
    if line.startswith(_RUNNABLE) and '<' not in line:  # '<sweep>': a placeholder
      out.append(shlex.split(line, comments=True))
  return out


def documented_commands():
  """Every example command of the documents (bash blocks; the README's inline code too;
  in order) and of the flags' help, once each."""
  texts = []
  for path in DOCS:
    for match in _CODE.finditer(_read(path)):
      if match.group('lang') == 'bash':
        texts.append(match.group('body'))
      elif match.group('inline') and path == README:
        texts.append(match.group('inline'))
  seen, out = set(), []
  for text in [*texts, HELP]:
    for argv in _commands(text):
      key = tuple(_tiny(argv))  # examples that differ only in what TINY sets run once
      if key not in seen:
        seen.add(key)
        out.append(argv)
  # Sweeps before the analysis examples, as a reader runs them; else in document order.
  return sorted(out, key=lambda argv: argv[1] == '-m' and argv[2] in _AFTER_SWEEPS)


def _tiny(argv):
  """The command as the test runs it: TINY's flags replace the example's own."""
  names = {flag.split('=')[0] for flag in TINY}
  args = [a for a in argv[1:] if a != '--ray_address=auto']
  if args[:2] == ['-m', 'results.ablate']:
    return [a for a in args if not a.startswith('--episodes=')] + ['--episodes=1']
  if args[0] != 'run_experiment.py':
    return args
  return [os.path.join(REPO, 'run_experiment.py'),
          *[a for a in args[1:] if a.split('=')[0] not in names], *TINY]


def _env():
  env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get('PYTHONPATH', ''))
  return env


def test_there_are_examples_of_each_kind():
  commands = [' '.join(c[:3]) for c in documented_commands()]
  assert any(c.startswith('python run_experiment.py') for c in commands)
  assert any(c.startswith('python -m results.analyze') for c in commands)
  assert _blocks('python', [README])
  assert len(_blocks('python')) >= 2


def test_every_documented_command_runs(tmp_path):
  failures = []
  for argv in documented_commands():
    done = subprocess.run([sys.executable, *_tiny(argv)], cwd=tmp_path, env=_env(),
                          capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
      failures.append(f'{shlex.join(argv)}: exit {done.returncode}: '
                      f'{done.stderr.strip().splitlines()[-1:]}')
  assert not failures, '\n'.join(failures)


@pytest.mark.parametrize('index', range(len(_blocks('python'))))
def test_every_documented_python_block_runs(tmp_path, index):
  code = re.sub(r'total_steps=[\d_.e]+', 'total_steps=2000', _blocks('python')[index])
  done = subprocess.run([sys.executable, '-c', code], cwd=tmp_path, env=_env(),
                        capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr
  assert 'GLFWError' not in done.stderr, done.stderr
