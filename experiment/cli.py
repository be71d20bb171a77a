"""The command-line convention shared by our scripts: a bad flag is one line."""

import sys


def one_line_flags_parser(prefix: str):
  """Returns an `app.run` flags_parser that reports a bad flag in one line.

  Args:
    prefix: put before 'error:' (e.g. 'analyze: '), or ''.

  Returns:
    A function argv -> remaining argv; on a flag error it writes
    '<prefix>error: <message> (see --helpshort)' to stderr and exits with status 2.
  """
  def parse(argv):
    from absl import flags  # pylint: disable=g-import-not-at-top
    try:
      return flags.FLAGS(argv)
    except flags.Error as e:
      sys.stderr.write(f'{prefix}error: {one_line(e)} (see --helpshort)\n')
      sys.exit(2)
  return parse


def one_line(error) -> str:
  """An exception's message on one line."""
  return ' '.join(str(error).split())


def run_script(name: str, define_flags, body) -> None:
  """Runs `body(flags)` as the script `name`, under `absl.app.run`.

  The convention of our analysis and rendering scripts: flags are defined only
  here (so importing the module never clashes with another script's flags); a
  bad flag or a stray argument is one line; dm_control's import-time INFO lines
  are off; a ValueError (bad input, a refused directory) is one line
  '<name>: error: <message>' with exit status 1.

  Args:
    name: the script's name, put before each error line.
    define_flags: a function that defines the script's flags.
    body: a function of `absl.flags.FLAGS`; it prints what it wrote.
  """
  from absl import app  # pylint: disable=g-import-not-at-top
  from absl import flags  # pylint: disable=g-import-not-at-top
  from absl import logging  # pylint: disable=g-import-not-at-top
  define_flags()

  def main(argv):
    if len(argv) > 1:
      raise SystemExit(f'{name}: error: unexpected arguments {" ".join(argv[1:])}')
    logging.set_verbosity(logging.WARNING)
    try:
      body(flags.FLAGS)
    except ValueError as e:
      raise SystemExit(f'{name}: error: {one_line(e)}') from None

  app.run(main, flags_parser=one_line_flags_parser(f'{name}: '))
