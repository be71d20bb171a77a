"""Frames to a file: a text label drawn on a frame, and an MP4 or GIF writer.

The MP4 is H.264 through imageio-ffmpeg; where no encoder is available the frames
become a GIF instead (``--format=auto``) and a message says so. The finished file is
moved into place with the one atomic writer (`experiment.layout.atomic_write`), so a
half-written video never appears under its final name.
"""

import os
import shutil
import sys
import tempfile
from typing import List, Sequence

import numpy as np

from experiment import layout

FORMATS = ('auto', 'mp4', 'gif')


def _font(size: int):
  from PIL import ImageFont  # pylint: disable=g-import-not-at-top
  try:
    return ImageFont.load_default(size=size)
  except TypeError:  # Pillow < 10.1: bitmap font, fixed size
    return ImageFont.load_default()


def label_frame(frame: np.ndarray, lines: Sequence[str]) -> np.ndarray:
  """Draws text lines on a dark band at the top-left of an RGB frame.

  Args:
    frame: uint8 array of shape (height, width, 3).
    lines: The text lines.

  Returns:
    A new uint8 array of the same shape.
  """
  from PIL import Image, ImageDraw  # pylint: disable=g-import-not-at-top
  image = Image.fromarray(np.ascontiguousarray(frame))
  draw = ImageDraw.Draw(image, 'RGBA')
  size = max(10, frame.shape[0] // 28)
  font = _font(size)
  pad, step = size // 2, int(size * 1.25)
  width = max(draw.textlength(line, font=font) for line in lines)
  draw.rectangle([0, 0, width + 2 * pad, len(lines) * step + 2 * pad],
                 fill=(0, 0, 0, 150))
  for i, line in enumerate(lines):
    draw.text((pad, pad + i * step), line, fill=(255, 255, 255), font=font)
  return np.asarray(image)


class VideoWriter:
  """Streams frames to an MP4 in a scratch directory, or collects them for a GIF.

  `close` moves the finished file into place with the one atomic writer, so a
  half-written video never appears under its final name.
  """

  def __init__(self, out: str, fps: float, fmt: str):
    """Opens the writer.

    Args:
      out: The video path; its extension is replaced by .mp4 or .gif.
      fps: Frame rate of the file.
      fmt: One of `FORMATS`: 'auto' (MP4, else GIF with a message on stderr),
        'mp4' (ValueError without an encoder) or 'gif'.
    """
    stem, _ = os.path.splitext(out)
    self.fps = fps
    self.frames = 0
    self.message = None
    self._writer = None
    self._scratch = None
    self._gif_frames: List[np.ndarray] = []
    if fmt in ('auto', 'mp4'):
      try:
        import imageio  # pylint: disable=g-import-not-at-top
        import imageio_ffmpeg  # pylint: disable=g-import-not-at-top
        imageio_ffmpeg.get_ffmpeg_exe()
        self.path = stem + '.mp4'
        self._scratch = tempfile.mkdtemp(prefix='hand_suite_video_')
        self._tmp = os.path.join(self._scratch, 'video.mp4')
        self._writer = imageio.get_writer(
            self._tmp, format='FFMPEG', fps=fps, codec='libx264',
            quality=8, macro_block_size=2, ffmpeg_log_level='error')
      except (ImportError, RuntimeError, OSError) as e:
        self._cleanup()
        if fmt == 'mp4':
          raise ValueError(f'no MP4 encoder available ({e}); use --format=gif '
                           'or install imageio-ffmpeg') from e
        self.message = (f'no MP4 encoder available ({e}); writing a GIF '
                        'instead')
        print(self.message, file=sys.stderr)
    if self._writer is None:
      self.path = stem + '.gif'

  def append(self, frame: np.ndarray) -> None:
    if self._writer is not None:
      self._writer.append_data(frame)
    else:
      self._gif_frames.append(frame)
    self.frames += 1

  def close(self) -> str:
    """Finishes the file (atomically) and returns its path."""
    if self._writer is not None:
      self._writer.close()
      with open(self._tmp, 'rb') as f:
        data = f.read()
      self._cleanup()
    else:
      import imageio.v3 as iio  # pylint: disable=g-import-not-at-top
      data = iio.imwrite('<bytes>', np.stack(self._gif_frames), extension='.gif',
                         duration=1000.0 / self.fps, loop=0)
    layout.atomic_write(self.path, data)
    return self.path

  def abort(self) -> None:
    try:
      if self._writer is not None:
        self._writer.close()
    finally:
      self._cleanup()

  def _cleanup(self) -> None:
    if self._scratch is not None:
      shutil.rmtree(self._scratch, ignore_errors=True)  # our own scratch copy
      self._scratch = None
