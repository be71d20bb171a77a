"""Fingertip force traces of a rendered episode: a plot and a CSV.

`rendering.video` records, at every control step of an episode, the time, the reward,
the ball's rotation so far and, in the hand domain, the ball's angle and each pad's
touch (1D normal force) and 3D force (pad frame), in N; this module writes them as
``STEM_forces.png`` (per finger the touch and force components against time, the
ball angle below) and ``STEM_traces.csv``.
"""

import csv
import io
import sys
from typing import Dict

import numpy as np

from experiment import layout

FINGER_NAMES = ('finger_0 (index)', 'finger_1 (middle)', 'finger_2 (thumb)')
DPI = 200


def plot_traces(traces: Dict[str, np.ndarray], path: str, title: str) -> str:
  """Plots the fingertip touch and 3D force traces and the ball angle.

  Args:
    traces: The output of `video.rollout` for the hand domain.
    path: PNG file to write (atomically); a PDF beside it is not written.
    title: Figure title.

  Returns:
    ``path``.

  Raises:
    ValueError: If the traces have no force readings (not the hand domain).
  """
  if 'force' not in traces:
    raise ValueError('no fingertip readings: force traces need the hand domain')
  import matplotlib  # pylint: disable=g-import-not-at-top
  if 'matplotlib.pyplot' not in sys.modules:
    matplotlib.use('Agg')
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  t = traces['time']
  fig = Figure(figsize=(9, 9))
  axes = fig.subplots(4, 1, sharex=True)
  for k, ax in enumerate(axes[:3]):
    ax.plot(t, traces['touch'][:, k], color='black', lw=1.8,
            label='touch (normal, 1D)')
    for c, (name, color) in enumerate(zip('xyz', ('tab:red', 'tab:green',
                                                  'tab:blue'))):
      ax.plot(t, traces['force'][:, k, c], color=color, lw=1,
              label=f'force {name} (3D, pad frame)')
    ax.set_ylabel(f'{FINGER_NAMES[k]}\nforce (N)', fontsize=8)
    ax.grid(alpha=0.3)
  axes[0].legend(fontsize=7, ncol=4, loc='upper right')
  axes[3].plot(t, traces['ball_angle'], color='tab:purple', lw=1.4,
               label='ball angle about +Y')
  axes[3].plot(t, traces['rotation_rad'], color='tab:gray', lw=1, ls='--',
               label='rotation so far (Σ reward × dt)')
  axes[3].set_ylabel('ball (rad)', fontsize=8)
  axes[3].set_xlabel('time (s)')
  axes[3].legend(fontsize=7, loc='best')
  axes[3].grid(alpha=0.3)
  fig.suptitle(title, fontsize=10)
  buf = io.BytesIO()
  fig.savefig(buf, format='png', dpi=DPI, bbox_inches='tight')
  layout.atomic_write(path, buf.getvalue())
  return path


def traces_csv(traces: Dict[str, np.ndarray]) -> bytes:
  """The readings of `video.rollout` at every control step, as CSV bytes (floats exact)."""
  columns = ['time_s', 'reward', 'rotation_rad']
  has_hand = 'force' in traces
  if has_hand:
    columns.append('ball_angle_rad')
    columns += [f'touch_{k}' for k in range(3)]
    columns += [f'force_{k}_{c}' for k in range(3) for c in 'xyz']
  buf = io.StringIO()
  writer = csv.writer(buf, lineterminator='\n')
  writer.writerow(columns)
  for i in range(traces['time'].size):
    row = [traces['time'][i], traces['reward'][i], traces['rotation_rad'][i]]
    if has_hand:
      row.append(traces['ball_angle'][i])
      row += list(traces['touch'][i])
      row += list(traces['force'][i].reshape(-1))
    writer.writerow([repr(float(v)) for v in row])
  return buf.getvalue().encode()
