"""What a result depends on besides its config: package versions, source, CPU, commit.

Results are a function of (config, group composition, CPU, library versions, one torch
thread): the same run on another CPU can differ in the last bits (e.g. AVX2 against
AVX-512 kernels), so every manifest and config.json records `cpu_info()` and
`package_versions()`, and the Ray launcher refuses workers whose `environment()`
differs from the driver's.
"""

import functools
import hashlib
import importlib.metadata
import os
import platform
import subprocess
import sys
from typing import Any, Dict

# Distributions that results depend on: ours and what training imports.
PACKAGES = (('hand_suite', 'hand_suite'), ('torch', 'torch'), ('mujoco', 'mujoco'),
            ('dm_control', 'dm-control'), ('dm_env', 'dm-env'), ('numpy', 'numpy'),
            ('absl', 'absl-py'))
OUR_PACKAGES = ('hand_suite', 'agents', 'experiment')

# The version of the numbers our code computes. Bump it with any change to the
# learner, the environment or the tasks that alters a run's results, even in the
# last bit; keep it for a change that leaves every run bit for bit the same (checked
# on each x86-64 vendor with benchmarks/ab_group.py). Each run's config.json and each
# results directory's manifest record it: a sweep refuses to add runs to a directory
# of another version, and the rule for a finished run refuses a run whose version is
# not its directory's. Runs and manifests written before it was recorded are of
# `FIRST_NUMERICS`. Version 2: the acting forward in numpy (`agents.networks.PolicyForward`).
NUMERICS = 2
FIRST_NUMERICS = 1

# x86-64 micro-architecture levels (the x86-64 psABI), as /proc/cpuinfo flag names.
_ISA_LEVELS = (
    ('x86-64-v2', ('cx16', 'lahf_lm', 'popcnt', 'pni', 'sse4_1', 'sse4_2', 'ssse3')),
    ('x86-64-v3', ('avx', 'avx2', 'bmi1', 'bmi2', 'f16c', 'fma', 'abm', 'movbe', 'xsave')),
    ('x86-64-v4', ('avx512f', 'avx512bw', 'avx512cd', 'avx512dq', 'avx512vl')),
)


def repo_root() -> str:
  """Returns the directory that holds our packages (the repository root)."""
  return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def package_versions() -> Dict[str, str]:
  """Returns the installed versions of `PACKAGES` ('unknown' if not installed)."""
  out = {}
  for name, dist in PACKAGES:
    try:
      out[name] = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
      out[name] = 'unknown'
  return out


LOCK_FILE = os.path.join('requirements', 'lock.txt')  # the tested set, in the repository


def lock_digest() -> str:
  """Returns the sha256 of the repository's lock file, or 'none' if it has none.

  Recorded beside `package_versions()`: it names the tested set the README installs.
  """
  try:
    with open(os.path.join(repo_root(), LOCK_FILE), 'rb') as f:
      return hashlib.sha256(f.read()).hexdigest()
  except OSError:
    return 'none'


@functools.lru_cache(maxsize=None)
def source_digest() -> str:
  """Returns a sha256 over the Python sources of our packages (path and contents).

  Read once per process, so that a process's runs all record the sources as they were
  when it first asked (a worker asks as it starts a group, before training), not as
  an edit made on disk during a long group leaves them.
  """
  root = repo_root()
  digest = hashlib.sha256()
  for package in OUR_PACKAGES:
    for directory, dirs, files in os.walk(os.path.join(root, package)):
      dirs[:] = sorted(d for d in dirs if not d.startswith(('.', '__')))
      for name in sorted(f for f in files if f.endswith('.py')):
        path = os.path.join(directory, name)
        digest.update(os.path.relpath(path, root).encode() + b'\0')
        with open(path, 'rb') as f:
          digest.update(f.read() + b'\0')
  return digest.hexdigest()


def cpu_info() -> Dict[str, Any]:
  """Returns the CPU model and instruction-set level of this machine.

  Returns:
    dict(model, isa_level ('x86-64-v1'..'x86-64-v4', or the machine name off x86-64),
    avx512f (bool), torch_capability (the SIMD kernels torch dispatches to)).
  """
  model, flags = '', set()
  try:
    with open('/proc/cpuinfo', encoding='utf-8') as f:
      for line in f:
        key, _, value = line.partition(':')
        key = key.strip()
        if key == 'model name' and not model:
          model = value.strip()
        elif key == 'flags' and not flags:
          flags = set(value.split())
  except OSError:
    pass
  model = model or platform.processor() or platform.machine()
  level = platform.machine()
  if flags:
    level = 'x86-64-v1'
    for name, required in _ISA_LEVELS:
      if not set(required) <= flags:
        break
      level = name
  try:
    import torch  # pylint: disable=g-import-not-at-top
    capability = torch.backends.cpu.get_cpu_capability()
  except Exception:  # pylint: disable=broad-except
    capability = 'unknown'
  return dict(model=model, isa_level=level, avx512f='avx512f' in flags,
              torch_capability=capability)


def environment() -> Dict[str, Any]:
  """Returns what must match between a Ray driver and its workers.

  Returns:
    dict(python, versions (`package_versions`), source (`source_digest`)).
  """
  return dict(python=sys.version.split()[0], versions=package_versions(),
              source=source_digest())


def environment_differences(driver: Dict[str, Any], worker: Dict[str, Any]) -> list:
  """Lists 'name: driver X, worker Y' for every difference between two `environment()`s."""
  out = []
  if driver.get('python') != worker.get('python'):
    out.append(f'python: driver {driver.get("python")}, worker {worker.get("python")}')
  a, b = driver.get('versions', {}), worker.get('versions', {})
  for name in sorted(set(a) | set(b)):
    if a.get(name) != b.get(name):
      out.append(f'{name}: driver {a.get(name)}, worker {b.get(name)}')
  if driver.get('source') != worker.get('source'):
    out.append(f'source of {"/".join(OUR_PACKAGES)}: driver {driver.get("source", "")[:12]}'
               f', worker {worker.get("source", "")[:12]}')
  return out


def git_commit() -> str:
  """Returns the repository's HEAD commit (with '+dirty' if modified) or 'unknown'."""
  try:
    root = repo_root()
    commit = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=root, capture_output=True,
                            text=True, timeout=10, check=True).stdout.strip()
    dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'],
                           cwd=root, capture_output=True, text=True, timeout=10,
                           check=True).stdout.strip()
    return commit + ('+dirty' if dirty else '')
  except Exception:  # pylint: disable=broad-except
    return 'unknown'
