"""A real two-node Ray cluster on this machine, and sweeps run across it.

Two `ray start` processes with their own temporary directories and ports, the second
joining the first by its address and running in a UTS namespace of its own, so that
its hostname (`node-b`) differs from the head's and each run's config.json names the
node that trained it. The driver runs `run_experiment.py` from an empty directory:
our code reaches the workers only through the runtime env's working_dir. Shown here:
the per-node probe refuses a node whose installed packages differ; files come back to
the driver from both nodes; the results equal the local launcher's; killing the
second node's raylet and its worker mid-sweep loses only that node's unfinished run,
and a rerun completes. docs/experiments.md gives the same commands.

Every process a node starts stays in the session of its `ray start --block`, which
the fixture stops (and every process left in that session) even when a test fails.
"""

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import pytest

from experiment import layout
from experiment import reaper
import test_experiment_sweeps as sweeps  # pylint: disable=g-bad-import-order

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    os.geteuid() != 0, reason='node B runs in a UTS namespace of its own, which needs root')]

RAY = os.path.join(os.path.dirname(sys.executable), 'ray')
HEAD_HOST = socket.gethostname()
NODE_B = 'node-b'
# Tiny runs: 100-step episodes (1 s trials), one evaluation episode, one run per task.
SWEEP = ('--task=roll', '--sensing=force', '--task_kwargs=time_limit=1', '--group_size=1',
         '--eval_episodes=1', '--analyze=false')
STARTED = 'Ray runtime started'
NODE_PORTS = ('--node-manager-port', '--object-manager-port', '--runtime-env-agent-port',
              '--dashboard-agent-grpc-port', '--dashboard-agent-listen-port',
              '--metrics-export-port')


def free_ports(n):
  """n distinct TCP ports that are free on 127.0.0.1 now."""
  with contextlib.ExitStack() as stack:
    socks = [stack.enter_context(socket.socket()) for _ in range(n)]
    for s in socks:
      s.bind(('127.0.0.1', 0))
    return [s.getsockname()[1] for s in socks]


class Node:
  """One `ray start --block` in a session of its own; `stop()` ends all of it."""

  def __init__(self, temp_dir, address=None, hostname=None, env=None):
    ports = free_ports(len(NODE_PORTS) + 2)
    args = [RAY, 'start', '--block', f'--temp-dir={temp_dir}', '--num-cpus=1',
            '--object-store-memory=100000000', '--node-ip-address=127.0.0.1',
            '--disable-usage-stats', *(f'{flag}={port}' for flag, port in zip(NODE_PORTS, ports))]
    if address is None:
      self.address = f'127.0.0.1:{ports[-2]}'
      args += ['--head', f'--port={ports[-2]}', f'--ray-client-server-port={ports[-1]}',
               '--include-dashboard=false']
    else:
      self.address = address
      args.append(f'--address={address}')
    if hostname:
      args = ['unshare', '--uts', 'sh', '-c', f'hostname {hostname} && exec "$@"', 'sh', *args]
    os.makedirs(temp_dir, exist_ok=True)
    self.log = open(os.path.join(temp_dir, 'ray_start.log'), 'w+', encoding='utf-8')  # pylint: disable=consider-using-with
    # Started from the temporary directory: no node process runs in the repository.
    self.process = subprocess.Popen(args, cwd=temp_dir, env=env or node_env(),
                                    stdout=self.log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
    self.wait_started()

  def wait_started(self, timeout=300):
    deadline = time.time() + timeout
    while time.time() < deadline:
      self.log.seek(0)
      text = self.log.read()
      if STARTED in text:
        return
      if self.process.poll() is not None:
        break
      time.sleep(0.5)
    self.stop()
    raise RuntimeError(f'ray start did not start (exit {self.process.returncode}):\n'
                       + text[-3000:])

  def processes(self):
    """(pid, start time) of every living process of this node."""
    own = [(self.process.pid, reaper.start_time(self.process.pid))]
    found = {p for p in reaper.descendants(self.process.pid)}
    for name in os.listdir('/proc'):  # re-parented ones stay in the session
      if name.isdigit() and _session(int(name)) == self.process.pid:
        found.add((int(name), reaper.start_time(int(name))))
    return [p for p in own + sorted(found) if p[1] is not None]

  def find(self, prefix):
    """Pids of this node's processes whose command line starts with `prefix`."""
    return [pid for pid, _ in self.processes() if _cmdline(pid).startswith(prefix)]

  def stop(self):
    """SIGTERM to `ray start` (which stops its node), then SIGKILL to what is left."""
    if self.process.poll() is None:
      self.process.send_signal(signal.SIGTERM)
      try:
        self.process.wait(20)
      except subprocess.TimeoutExpired:
        pass
    reaper.stop(self.processes())
    if self.process.poll() is None:
      self.process.kill()
      self.process.wait(10)
    deadline = time.time() + 10  # until the killed ones are gone (they write logs)
    while time.time() < deadline and any(reaper.alive(p) for p in self.processes()):
      time.sleep(0.2)
    self.log.close()


def _session(pid):
  try:
    with open(f'/proc/{pid}/stat', 'rb') as f:
      text = f.read().decode('utf-8', 'replace')
  except OSError:
    return None
  return int(text[text.rindex(')') + 2:].split()[4])


def _cmdline(pid):
  try:
    with open(f'/proc/{pid}/cmdline', 'rb') as f:
      return f.read().replace(b'\0', b' ').decode('utf-8', 'replace')
  except OSError:
    return ''


def node_env(extra_path=None):
  env = {k: v for k, v in os.environ.items() if not k.startswith('RAY_')}
  env['RAY_DASHBOARD_STARTUP_TIMEOUT_S'] = '300'  # Ray's 60 s is short on a loaded machine
  env.pop('PYTHONPATH', None)  # the nodes get our code from the driver's working_dir only
  if extra_path:
    env['PYTHONPATH'] = extra_path
  return env


def wait_for_nodes(address, alive):
  """Waits until the cluster at `address` has exactly `alive` living nodes."""
  import ray  # pylint: disable=g-import-not-at-top
  ray.init(address=address, log_to_driver=False)
  try:
    deadline = time.time() + 120
    while time.time() < deadline:
      if sum(bool(n.get('Alive')) for n in ray.nodes()) == alive:
        return
      time.sleep(0.5)
    raise RuntimeError(f'the cluster did not reach {alive} living nodes: {ray.nodes()}')
  finally:
    ray.shutdown()


@pytest.fixture(scope='module')
def cluster():
  """A head (this host's name) and node B (hostname `node-b`) joined to it.

  The temporary directories are short: a node's socket paths inside them must fit
  in the 107 bytes of an AF_UNIX address.
  """
  root = tempfile.mkdtemp(prefix='ray-', dir='/tmp')
  nodes = {}
  try:
    nodes['head'] = Node(os.path.join(root, 'head'))
    nodes['b'] = Node(os.path.join(root, 'b'), address=nodes['head'].address,
                      hostname=NODE_B)
    wait_for_nodes(nodes['head'].address, 2)
    nodes['root'] = root
    yield nodes
  finally:
    for name in ('b', 'head'):
      if name in nodes:
        nodes[name].stop()
    shutil.rmtree(root, ignore_errors=True)


def driver(address, results_dir, *args):
  """Starts run_experiment.py on the cluster from an empty working directory; its
  output goes to files beside the results directory."""
  cwd = os.path.join(os.path.dirname(results_dir), 'driver_cwd')
  os.makedirs(cwd, exist_ok=True)
  logs = [open(os.path.join(cwd, name), 'w+', encoding='utf-8')  # pylint: disable=consider-using-with
          for name in ('stdout', 'stderr')]
  proc = subprocess.Popen(
      [sys.executable, sweeps.SCRIPT, *SWEEP, *args, '--launcher=ray',
       f'--ray_address={address}', f'--results_dir={results_dir}'],
      cwd=cwd, env=node_env(), stdout=logs[0], stderr=logs[1], stdin=subprocess.DEVNULL)
  proc.logs = logs
  return proc


def finish(proc, timeout=600):
  """(exit code, stdout, stderr) of a `driver` process once it ends."""
  try:
    proc.wait(timeout)
  finally:
    if proc.poll() is None:
      proc.kill()
      proc.wait(10)
  texts = []
  for f in proc.logs:
    f.seek(0)
    texts.append(f.read())
    f.close()
  return (proc.returncode, *texts)


CONDITION = 'roll__time_limit=1'


def run_ids(n):
  return [f'{CONDITION}/force/{k}' for k in range(n)]


def hosts(results_dir):
  """run_id -> the host that trained it, for each finished run."""
  out = {}
  level_dir = os.path.join(results_dir, CONDITION, 'force')
  for name in sorted(os.listdir(level_dir)) if os.path.isdir(level_dir) else ():
    path = os.path.join(level_dir, name)  # (not the driver's staging directories)
    if name.startswith(layout.RUN_PREFIX) and layout.run_status(path) == 'finished':
      out[f'{CONDITION}/force/{name[len(layout.RUN_PREFIX):]}'] = (
          layout.read_config(path)['host'])
  return out


def test_the_probe_refuses_a_node_whose_packages_differ(cluster, tmp_path):
  # Node C's Python finds another dm-env first (a distribution of version 0.0.1 on its
  # PYTHONPATH): the same code, other installed packages.
  other = tmp_path / 'other_site'
  (other / 'dm_env-0.0.1.dist-info').mkdir(parents=True)
  (other / 'dm_env-0.0.1.dist-info' / 'METADATA').write_text(
      'Metadata-Version: 2.1\nName: dm-env\nVersion: 0.0.1\n')
  node_c = Node(os.path.join(cluster['root'], 'c'), address=cluster['head'].address,
                hostname='node-c', env=node_env(str(other)))
  try:
    wait_for_nodes(cluster['head'].address, 3)
    code, out, err = finish(driver(cluster['head'].address, str(tmp_path / 'refused'),
                                   '--num_runs=1', '--total_steps=256'))
  finally:
    node_c.stop()
  wait_for_nodes(cluster['head'].address, 2)
  assert code != 0, out + err
  text = out + err
  assert 'Ray workers run other versions than this driver' in text, text[-3000:]
  assert 'node-c: dm_env: driver' in text and 'worker 0.0.1' in text, text[-3000:]
  assert f'{HEAD_HOST}:' not in text.split('other versions')[1] and f'{NODE_B}:' not in text
  assert not os.path.isdir(tmp_path / 'refused' / CONDITION)  # no run was started


@pytest.fixture(scope='module')
def local_runs(tmp_path_factory):
  """The same sweep on the local launcher: 2 runs, one process each."""
  out = str(tmp_path_factory.mktemp('local') / 'sweep')
  proc = sweeps.run_cli([*SWEEP, '--num_runs=2', '--total_steps=1024', '--workers=2',
                         f'--results_dir={out}'], cwd=os.path.dirname(out))
  assert proc.returncode == 0, proc.stdout + proc.stderr
  return out


def test_files_return_from_both_nodes_and_equal_the_local_launchers(cluster, local_runs,
                                                                    tmp_path):
  out = str(tmp_path / 'sweep')
  code, stdout, stderr = finish(driver(cluster['head'].address, out, '--num_runs=2',
                                       '--total_steps=1024'))
  assert code == 0, stdout + stderr
  # Two one-CPU nodes, two one-run tasks at once: one on each node.
  assert sorted(hosts(out).values()) == sorted([HEAD_HOST, NODE_B]), hosts(out)
  sweeps.assert_same_runs(out, local_runs, run_ids(2))
  sweeps.no_staging_left(out)


def _raylets(node):
  return [pid for pid, _ in node.processes()
          if os.path.basename(_cmdline(pid).split(' ')[0]) == 'raylet']


def _training(node):
  return [pid for pid, _ in node.processes() if _cmdline(pid).startswith('ray::_ray_group')]


def _signal(processes, sig):
  for process in processes:
    if reaper.alive(process):
      with contextlib.suppress(ProcessLookupError):
        os.kill(process[0], sig)


def test_killing_node_bs_raylet_loses_only_its_unfinished_run(cluster, local_runs,
                                                               tmp_path):
  out = str(tmp_path / 'sweep')
  args = ('--num_runs=6', '--total_steps=1024')
  raylets = _raylets(cluster['b'])
  assert len(raylets) == 1, cluster['b'].processes()
  proc = driver(cluster['head'].address, out, *args)
  try:
    # Once node B has written a run and is training another, freeze the node (SIGSTOP to
    # each of its processes) so that its run in flight cannot end, let the driver write
    # what has already come back, then kill B's raylet and the worker that trains the
    # run. (A worker outlives its raylet by up to a second, long enough to finish and
    # return one of these tiny runs; the run it trains is "unfinished" only if it dies.)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
      if NODE_B in hosts(out).values() and _training(cluster['b']):
        # The list is taken while the raylet lives: its agents leave the node's session
        # tree once it dies, and must still be continued.
        frozen = cluster['b'].processes()
        _signal(frozen, signal.SIGSTOP)
        time.sleep(1)
        training = _training(cluster['b'])
        if training:
          break
        _signal(frozen, signal.SIGCONT)  # it ended just before the freeze
      time.sleep(0.1)
    else:
      pytest.fail('node B never trained a second run while the sweep ran')
    before = hosts(out)
    for pid in raylets + training:
      os.kill(pid, signal.SIGKILL)
    _signal(frozen, signal.SIGCONT)  # the rest of B sees its raylet gone and exits
  finally:
    code, stdout, stderr = finish(proc)
  after = hosts(out)
  lost = sorted(set(run_ids(6)) - set(after))
  assert code == 1, stdout + stderr
  assert len(lost) == 1, (lost, stdout)   # the one run node B was training
  assert f'FAILED {lost[0]}' in stdout and 'may pass on a rerun' in stdout, stdout
  assert all(after[r] == host for r, host in before.items())   # nothing written is lost
  assert all(after[r] == HEAD_HOST for r in set(after) - set(before))  # B was gone
  wait_for_nodes(cluster['head'].address, 1)
  # A rerun (the head alone) trains the lost run and leaves the others untouched.
  kept = {r: sweeps.file_hashes(out, r) for r in after}
  code, stdout, stderr = finish(driver(cluster['head'].address, out, *args))
  assert code == 0, stdout + stderr
  assert f'done {lost[0]}:' in stdout, stdout
  assert {r: sweeps.file_hashes(out, r) for r in after} == kept
  assert hosts(out)[lost[0]] == HEAD_HOST
  sweeps.assert_same_runs(out, local_runs, run_ids(2))
