"""Videos and fingertip force traces of a trained policy.

Usage::

  python -m rendering.video --run_dir=RUN [--out=FILE.mp4] [--episodes=1]
      [--steps=N] [--fps=25] [--width=640] [--height=480] [--format=auto]
      [--fast]

``RUN`` is a run directory of a sweep (``DIR/<condition>/<sensing>/run_<k>/`` with
``config.json`` and ``policy.pt``, read through `experiment.layout` and
`agents.ppo.load`). The policy acts deterministically (its mean action) in a fresh
environment of the run's condition (its task and ``task_kwargs``, built by
`experiment.worker.make_env`) seeded with the run's evaluation seed (or
``--seed``). A missing, corrupt or foreign ``policy.pt`` is refused with one line. Rendering is headless: ``MUJOCO_GL`` defaults to ``egl`` (set
here before MuJoCo is imported). Each frame shows MuJoCo's contact points and
contact force arrows and is labelled with the task, the sensing level, the
time and the rotation of the ball so far (the sum of rewards x control
timestep, i.e. the ``rotation_rad`` of the sweep's CSVs).

Outputs (``STEM`` is ``--out`` without its extension; default
``RUN/video.mp4``)::

  STEM.mp4            H.264 via imageio-ffmpeg; if no encoder is available a
                      GIF STEM.gif is written instead and a message says so
  STEM_forces.png     per finger: touch (1D normal force) and the 3D pad force
                      components against time, and the ball angle below
  STEM_traces.csv     the same readings at every control step

(the video file through `rendering.frames`, the plot and CSV through
`rendering.traces`).

With ``--episodes=E > 1`` the episodes follow each other in one video and the
plot and CSV get an ``_ep<e>`` suffix per episode. One frame is rendered every
``round(1 / (fps x control_timestep))`` control steps (at least 1), so a video
plays in real time; an episode of S steps gives ``ceil(S / stride)`` frames.
Software EGL (this machine) renders a 640 x 480 frame in about 0.4 s, 0.1 s
with ``--fast`` (no shadows, reflections or skybox): a full 10 s episode at
25 fps (250 frames) takes about 2 minutes, or 30 s with ``--fast``; the command
shows a progress bar of the frames on stderr. A bad flag (``--fps=nan``, an
``--out`` under a file) is refused in one line before anything is rendered.
"""

import math
import os
import sys
from typing import Callable, Dict, Optional, Sequence

os.environ.setdefault('MUJOCO_GL', 'egl')  # before mujoco / dm_control load

# pylint: disable=g-import-not-at-top,wrong-import-position
import numpy as np

from experiment import cli
from experiment import layout
from rendering import frames
from rendering import traces as traces_lib
# pylint: enable=g-import-not-at-top,wrong-import-position

DEFAULT_FORCE_SCALE = 0.02  # m of arrow per N (MuJoCo's default is 0.005)


def read_config(run_dir: str) -> dict:
  """Reads a run's config.json (through `experiment.layout`) and checks policy.pt.

  Args:
    run_dir: The run directory.

  Returns:
    The config dict with at least ``domain``, ``task``, ``sensing`` and
    ``task_kwargs``.

  Raises:
    ValueError: If the directory, config.json or policy.pt is missing or the
      config is corrupt (the message names the path).
  """
  import hand_suite  # pylint: disable=g-import-not-at-top
  if not os.path.isdir(run_dir):
    raise ValueError(f'run_dir {run_dir!r} is not a directory')
  for name in (layout.CONFIG, layout.POLICY):
    if not os.path.isfile(os.path.join(run_dir, name)):
      raise ValueError(f'{run_dir} has no {name}; expected a run directory '
                       'DIR/<condition>/<sensing>/run_<k>/ written by '
                       'run_experiment.py')
  config = layout.read_config(run_dir)
  parts = os.path.normpath(os.path.abspath(run_dir)).split(os.sep)
  config.setdefault('sensing', parts[-2] if len(parts) >= 2 else 'none')
  if 'task' not in config:
    raise ValueError(f'{os.path.join(run_dir, layout.CONFIG)} has no "task" entry')
  config.setdefault('domain', hand_suite.DOMAIN)
  config.setdefault('task_kwargs', {})
  return config


def eval_seed(config: dict) -> int:
  """The run's evaluation seed (``seeds.eval``; older configs: ``eval_env_seed``)."""
  return int(layout.recorded_seeds(config).get('eval', 0))


def make_env(config: dict, seed: Optional[int] = None):
  """Builds the environment a run was trained in (`experiment.worker.make_env`).

  Args:
    config: A run config (``domain``, ``task``, ``sensing``, ``task_kwargs``).
    seed: Environment seed; default the run's evaluation seed.

  Returns:
    A dm_env.Environment.

  Raises:
    ValueError: For an unknown domain, task, sensing level or task keyword (from
      the environment's own loader).
  """
  from experiment import worker  # pylint: disable=g-import-not-at-top
  return worker.make_env(config['domain'], config['task'], config['task_kwargs'],
                         config['sensing'], eval_seed(config) if seed is None else seed)


def load_agent(run_dir: str, env):
  """Loads a run's policy.pt; a corrupt or foreign file is one clear ValueError.

  Args:
    run_dir: The run directory.
    env: The run's environment (the agent's specs are checked against it).

  Returns:
    The `agents.ppo.Agent`.

  Raises:
    ValueError: The file is corrupt, empty, not an agent, or does not fit ``env``.
  """
  from agents import ppo  # pylint: disable=g-import-not-at-top
  path = os.path.join(run_dir, layout.POLICY)
  try:
    return ppo.load(path, env=env)
  except ValueError as e:
    # torch's own messages span several lines
    raise ValueError(f'cannot use the policy of {run_dir}: {cli.one_line(e)}') from None


def _scene_option():
  from dm_control.mujoco import wrapper  # pylint: disable=g-import-not-at-top
  from dm_control.mujoco.wrapper.mjbindings import enums  # pylint: disable=g-import-not-at-top
  option = wrapper.core.MjvOption()
  option.flags[enums.mjtVisFlag.mjVIS_CONTACTPOINT] = True
  option.flags[enums.mjtVisFlag.mjVIS_CONTACTFORCE] = True
  return option


def rollout(env, agent, steps: Optional[int] = None,
            on_frame: Optional[Callable[[np.ndarray], None]] = None,
            stride: int = 1, width: int = 640, height: int = 480,
            camera=None, force_scale: float = DEFAULT_FORCE_SCALE,
            label: Sequence[str] = (), fast: bool = False
            ) -> Dict[str, np.ndarray]:
  """Runs one deterministic episode, recording readings and rendering frames.

  Args:
    env: The run's environment.
    agent: An agent with ``act(observation, deterministic=True)``.
    steps: Number of control steps (default: until the episode ends).
    on_frame: Called with each labelled frame; None renders nothing.
    stride: Render after every ``stride``-th control step (1, 1 + stride, ...).
    width: Frame width in pixels.
    height: Frame height in pixels.
    camera: Camera name or id; default the model's ``front`` camera if it has
      one, else MuJoCo's free camera.
    force_scale: Length of the contact force arrows in m per N.
    label: Lines written on every frame above the time and rotation line.
    fast: Turn off shadows, reflections and the skybox (about 4x faster
      with software EGL).

  Returns:
    Dict of arrays over the steps: ``time`` (s), ``reward``, ``rotation_rad``
    (cumulative reward x control timestep), and for the hand domain also
    ``ball_angle`` (rad), ``touch`` (steps, 3) and ``force`` (steps, 3, 3) in
    N (pad frames).

  Raises:
    ValueError: If ``steps`` or ``stride`` is not positive.
  """
  if steps is not None and steps < 1:
    raise ValueError(f'steps must be >= 1, got {steps}')
  if stride < 1:
    raise ValueError(f'stride must be >= 1, got {stride}')
  timestep = env.reset()
  physics = env.physics  # after reset: the first reset may compile a new one
  dt = float(env.control_timestep())
  task = getattr(env, 'task', None)
  hand = getattr(task, 'hand', None)
  ball = getattr(task, 'ball', None)
  has_hand = hasattr(hand, 'fingertip_forces') and hasattr(ball, 'angle')
  if on_frame is not None:
    option = _scene_option()
    physics.model.vis.map.force = force_scale
    flags = ({'shadow': False, 'reflection': False, 'skybox': False}
             if fast else None)
    if camera is None:
      try:
        physics.model.name2id('front', 'camera')
        camera = 'front'
      except Exception:  # pylint: disable=broad-except
        camera = -1
  out = {k: [] for k in ('time', 'reward', 'rotation_rad', 'ball_angle',
                         'touch', 'force')}
  total, i = 0.0, 0
  while not timestep.last() and (steps is None or i < steps):
    timestep = env.step(agent.act(timestep.observation, deterministic=True))
    total += float(timestep.reward or 0.0)
    out['time'].append((i + 1) * dt)
    out['reward'].append(float(timestep.reward or 0.0))
    out['rotation_rad'].append(total * dt)
    if has_hand:
      out['ball_angle'].append(ball.angle(physics))
      out['touch'].append(np.asarray(hand.fingertip_touch(physics)))
      out['force'].append(np.asarray(hand.fingertip_forces(physics)))
    if on_frame is not None and i % stride == 0:
      frame = physics.render(height, width, camera_id=camera,
                             scene_option=option, render_flag_overrides=flags)
      status = (f't = {(i + 1) * dt:5.2f} s   rotation so far: '
                f'{total * dt:+.2f} rad' if has_hand else
                f't = {(i + 1) * dt:5.2f} s   return so far: {total:.1f}')
      on_frame(frames.label_frame(frame, list(label) + [status]))
    i += 1
  result = {k: np.asarray(v, dtype=np.float64) for k, v in out.items()
            if len(v) or k in ('time', 'reward', 'rotation_rad')}
  return result


def render_run(run_dir: str, out: Optional[str] = None, episodes: int = 1,
               steps: Optional[int] = None, fps: float = 25.0,
               width: int = 640, height: int = 480, fmt: str = 'auto',
               seed: Optional[int] = None,
               force_scale: float = DEFAULT_FORCE_SCALE,
               fast: bool = False, progress: bool = False) -> dict:
  """Renders episodes of a run's trained policy and plots its force traces.

  Args:
    run_dir: The run directory (config.json and policy.pt).
    out: Video path; its extension is replaced by .mp4 or .gif (default
      ``run_dir/video.mp4``).
    episodes: Number of episodes, one after the other in the video.
    steps: Control steps per episode (default: the whole episode).
    fps: Target frame rate; frames are rendered every
      ``max(1, round(1 / (fps * control_timestep)))`` steps.
    width: Frame width in pixels (<= the model's offscreen width).
    height: Frame height in pixels.
    fmt: One of 'auto' (MP4, else GIF with a message), 'mp4', 'gif'.
    seed: Environment seed (default: the run's evaluation seed).
    force_scale: Contact force arrow length, m per N.
    fast: Render without shadows, reflections and skybox (about 4x faster).
    progress: Show a progress bar of the frames on stderr (the CLI does).

  Returns:
    Dict with ``video`` (path), ``frames`` (count), ``fps`` (of the file),
    ``stride``, ``traces_png`` and ``traces_csv`` (lists of paths, one per
    episode; the PNGs are empty lists outside the hand domain), ``rotation_rad``
    (per episode) and ``message`` (the fallback note or None).

  Raises:
    ValueError: For a bad run directory or argument (the message names the
      valid choices), or an agent that does not fit the environment.
  """
  if fmt not in frames.FORMATS:
    raise ValueError(f'unknown format {fmt!r}; valid formats: '
                     f'{", ".join(frames.FORMATS)}')
  if episodes < 1:
    raise ValueError(f'episodes must be >= 1, got {episodes}')
  if steps is not None and steps < 1:
    raise ValueError(f'steps must be >= 1, got {steps}')
  if not (math.isfinite(fps) and fps > 0) or width < 16 or height < 16:
    raise ValueError(f'need a finite fps > 0 and width, height >= 16; got fps={fps}, '
                     f'width={width}, height={height}')
  out = out or os.path.join(run_dir, 'video.mp4')
  _check_out_dir(out)
  config = read_config(run_dir)
  env = make_env(config, seed)
  agent = load_agent(run_dir, env)
  env.reset()  # builds the physics
  offscreen = env.physics.model.vis.global_
  if width > offscreen.offwidth or height > offscreen.offheight:
    raise ValueError(f'frame {width}x{height} exceeds the model\'s offscreen '
                     f'buffer {offscreen.offwidth}x{offscreen.offheight}')
  dt = float(env.control_timestep())
  stride = max(1, int(round(1.0 / (fps * dt))))
  os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
  stem = os.path.splitext(out)[0]
  import hand_suite  # pylint: disable=g-import-not-at-top
  task_name = config.get('condition') or (
      config['task'] if config['domain'] == hand_suite.DOMAIN else
      f'{config["domain"]}/{config["task"]}')
  writer = frames.VideoWriter(out, 1.0 / (stride * dt), fmt)
  pngs, csvs, rotations = [], [], []
  from experiment import worker  # pylint: disable=g-import-not-at-top
  episode_steps = min(steps, worker.episode_steps(env)) if steps else worker.episode_steps(env)
  bar = progress_bar(episodes * -(-episode_steps // stride), progress)

  def on_frame(frame):
    writer.append(frame)
    bar.update(1)

  try:
    for e in range(episodes):
      label = [f'{task_name} | sensing: {config["sensing"]}'
               + (f' | episode {e + 1}/{episodes}' if episodes > 1 else '')]
      traces = rollout(env, agent, steps, on_frame, stride, width, height,
                       force_scale=force_scale, label=label, fast=fast)
      rotations.append(float(traces['rotation_rad'][-1]))
      suffix = f'_ep{e}' if episodes > 1 else ''
      csv_path = f'{stem}_traces{suffix}.csv'
      layout.atomic_write(csv_path, traces_lib.traces_csv(traces))
      csvs.append(csv_path)
      if 'force' in traces:
        pngs.append(traces_lib.plot_traces(
            traces, f'{stem}_forces{suffix}.png',
            f'{task_name}, sensing {config["sensing"]}, '
            f'{os.path.basename(os.path.normpath(run_dir))}, episode {e + 1}: '
            f'fingertip forces and ball angle'))
    video = writer.close()
  except BaseException:
    writer.abort()
    raise
  finally:
    bar.close()
  return {'video': video, 'frames': writer.frames, 'fps': writer.fps,
          'stride': stride, 'traces_png': pngs, 'traces_csv': csvs,
          'rotation_rad': rotations, 'message': writer.message}


def _check_out_dir(out: str) -> None:
  """Refuses, in one line, an output path whose directory cannot exist."""
  probe = os.path.dirname(os.path.abspath(out))
  while not os.path.lexists(probe):
    probe = os.path.dirname(probe)
  if not os.path.isdir(probe):
    raise ValueError(f'cannot write {out}: {probe} is a file, not a directory; choose '
                     'another --out')
  if os.path.isdir(out):
    raise ValueError(f'cannot write {out}: it is a directory; give a file name such as '
                     f'{os.path.join(out, "video.mp4")}')


def progress_bar(total: int, show: bool):
  """A tqdm bar of `total` frames on stderr, or a silent stand-in."""
  import tqdm  # pylint: disable=g-import-not-at-top
  return tqdm.tqdm(total=total, unit='frame', desc='rendering', file=sys.stderr,
                   dynamic_ncols=True, mininterval=0.5, disable=not show)


def _define_flags():
  # Defined only when run as a script (see results/analyze.py).
  from absl import flags  # pylint: disable=g-import-not-at-top
  flags.DEFINE_string('run_dir', None, 'Run directory (config.json, policy.pt).',
                      required=True)
  flags.DEFINE_string('out', None, 'Video file (default RUN/video.mp4).')
  flags.DEFINE_integer('episodes', 1, 'Episodes to render.', lower_bound=1)
  flags.DEFINE_integer('steps', None, 'Control steps per episode (default: '
                       'the whole episode).', lower_bound=1)
  flags.DEFINE_float('fps', 25.0, 'Target frame rate (real time).')
  flags.DEFINE_integer('width', 640, 'Frame width (pixels).')
  flags.DEFINE_integer('height', 480, 'Frame height (pixels).')
  flags.DEFINE_enum('format', 'auto', list(frames.FORMATS),
                    'auto: MP4, or GIF if no encoder; or force one.')
  flags.DEFINE_integer('seed', None, 'Env seed (default: the run\'s eval seed).')
  flags.DEFINE_float('force_scale', DEFAULT_FORCE_SCALE,
                     'Contact force arrow length (m per N).')
  flags.DEFINE_boolean('fast', False, 'No shadows, reflections or skybox '
                       '(about 4x faster with software EGL).')
  return flags.FLAGS


def main(f):
  """CLI body: renders the run and prints the files written."""
  try:
    result = render_run(f.run_dir, f.out, f.episodes, f.steps, f.fps, f.width,
                        f.height, f['format'].value, f.seed, f.force_scale,
                        f.fast, progress=True)
  except OSError as e:  # disk full, permission
    where = f' {e.filename}' if getattr(e, 'filename', None) else ''
    raise SystemExit(f'video: error: cannot write{where}: {e.strerror or e}') from None
  print(f'wrote {result["video"]} ({result["frames"]} frames at '
        f'{result["fps"]:g} fps, one per {result["stride"]} control steps)')
  for path in result['traces_png'] + result['traces_csv']:
    print(f'wrote {path}')
  print('rotation per episode (rad): '
        + ', '.join(f'{r:+.3f}' for r in result['rotation_rad']))


if __name__ == '__main__':
  cli.run_script('video', _define_flags, main)
