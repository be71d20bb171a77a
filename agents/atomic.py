"""The one atomic file writer of the project.

A file is written to a temporary name in its own directory, flushed and fsynced,
then moved into place with `os.replace`, so a reader sees either the old file or
the whole new one, never a part. It lives here, in the lowest package that saves
files (`Agent.save`); `experiment.layout` re-exports it for everything else.
"""

import os
import tempfile
from typing import Union

TMP_PREFIX = '.tmp-'  # temporary files of an unfinished write start with this


def atomic_write(path: str, data: Union[bytes, str]) -> None:
  """Writes `data` to `path` atomically (temp file in the same directory + os.replace).

  Args:
    path: destination file; its directory must exist.
    data: the whole contents; `str` is encoded as UTF-8.

  Raises:
    OSError: the write failed (disk full, permission, ...); `path` is unchanged and
      the temporary file is removed.
  """
  if isinstance(data, str):
    data = data.encode('utf-8')
  directory = os.path.dirname(os.path.abspath(path))
  fd, tmp = tempfile.mkstemp(prefix=TMP_PREFIX, dir=directory)
  try:
    with os.fdopen(fd, 'wb') as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
    os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; give the usual permissions
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def current_umask() -> int:
  """The process's file mode creation mask (os.umask can only read it by setting it)."""
  mask = os.umask(0)
  os.umask(mask)
  return mask
