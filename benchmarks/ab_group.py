r"""One training group, old code against new, interleaved: CPU time and identical files.

    python benchmarks/ab_group.py --before=REV [--runs=5] [--steps=20000]
        [--eval_episodes=2] [--pairs=3]

Exports git revision REV to a temporary directory, then runs the same group of
`roll`/force `paper` runs (`worker.run_group`: build, train, evaluate, serialise) in
a fresh process from each tree in turn, `--pairs` times, alternating which goes
first. Each process reports the CPU time of `run_group` alone (no interpreter
start-up or imports) and a digest of each run's files without its wall times
(episodes.csv without `wall_time_s`, eval.csv and policy.pt as they are). Prints
each side's median, the ratio new/old, and whether every pair's files are the same
byte for byte.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Run in a fresh process inside one tree: prints {"cpu_s": ..., "digests": {...}}.
CHILD = r'''
import csv, hashlib, inspect, io, json, sys, tempfile, time
from experiment import config as config_lib, worker
runs, steps, episodes = (int(x) for x in sys.argv[1:4])
cfg = config_lib.make_config(tasks='roll', sensing='force', num_runs=runs,
                             total_steps=steps, group_size=runs, eval_episodes=episodes,
                             results_dir=tempfile.mkdtemp())
specs = config_lib.plan_runs(cfg)
events = []
ids = [s.run_id for s in specs]
# Older trees take a faults argument and emit tuples; newer ones emit dataclasses.
args = ((specs, ids, None, events.append)
        if 'faults' in inspect.signature(worker.run_group).parameters
        else (specs, ids, events.append))
cpu = time.process_time()
worker.run_group(*args)
cpu = time.process_time() - cpu
digests = {}
for e in events:
  kind = e[0] if isinstance(e, tuple) else type(e).__name__.lower()
  if kind == 'failure':
    raise SystemExit(f'{kind}: {e}')
  if kind != 'result':
    continue
  run_id, files = ((e[1]['run_id'], e[1]['files']) if isinstance(e, tuple)
                   else (e.run_id, e.files))
  rows = list(csv.reader(io.StringIO(files['episodes.csv'])))
  episodes_text = '\n'.join(','.join(r[:-1]) for r in rows)  # wall_time_s is last
  digests[run_id] = [
      hashlib.sha256(x if isinstance(x, bytes) else x.encode()).hexdigest()
      for x in (episodes_text, files['eval.csv'], files['policy.pt'])]
print(json.dumps({'cpu_s': cpu, 'digests': digests}))
'''


def export(rev):
  """A checkout of `rev` (git archive) in a temporary directory."""
  path = tempfile.mkdtemp(prefix='hand_suite_ab_')
  archive = subprocess.run(['git', '-C', ROOT, 'archive', rev], check=True,
                           capture_output=True).stdout
  subprocess.run(['tar', '-x', '-C', path], input=archive, check=True)
  return path


def run(tree, args):
  env = dict(os.environ, PYTHONPATH=tree)
  done = subprocess.run([sys.executable, '-c', CHILD, str(args.runs), str(args.steps),
                         str(args.eval_episodes)], cwd=tree, env=env, capture_output=True,
                        text=True, check=False)
  if done.returncode:
    raise RuntimeError(f'{tree}: {done.stderr[-3000:]}')
  return json.loads(done.stdout.strip().splitlines()[-1])


def main():
  parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  parser.add_argument('--before', required=True, help='git revision of the old code')
  parser.add_argument('--runs', type=int, default=5)
  parser.add_argument('--steps', type=int, default=20_000)
  parser.add_argument('--eval_episodes', type=int, default=2)
  parser.add_argument('--pairs', type=int, default=3)
  args = parser.parse_args()
  old_tree = export(args.before)
  try:
    times = {'old': [], 'new': []}
    same = True
    for k in range(args.pairs):
      order = (('old', old_tree), ('new', ROOT))[::1 if k % 2 == 0 else -1]
      results = {name: run(tree, args) for name, tree in order}
      for name, result in results.items():
        times[name].append(result['cpu_s'])
      same = same and results['old']['digests'] == results['new']['digests']
      print(f"pair {k + 1}: old {results['old']['cpu_s']:.2f} s, new "
            f"{results['new']['cpu_s']:.2f} s CPU; files identical: "
            f"{results['old']['digests'] == results['new']['digests']}", flush=True)
    old, new = statistics.median(times['old']), statistics.median(times['new'])
    print(f'{args.runs} runs x {args.steps:,} samples, {args.eval_episodes} eval episodes: '
          f'median CPU s old {old:.2f}, new {new:.2f}, new/old {new / old:.3f} '
          f'({old / new:.3f}x as fast); every pair bit-identical: {same}')
  finally:
    shutil.rmtree(old_tree, ignore_errors=True)


if __name__ == '__main__':
  main()
