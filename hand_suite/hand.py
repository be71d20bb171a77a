"""A fixed palm with two adjacent fingers and one opposing thumb.

World coordinates (the hand is attached at the origin of the arena): the palm
is an ellipsoid above the ball; the fingers hang from mounts below it, the
index and middle fingers side by side at x = 0, the thumb opposite at x = 1.

Actuator order (the 9 entries of every action), fixed:

    0 finger_0/flexor   1 finger_0/extensor_mcp   2 finger_0/extensor   (index)
    3 finger_1/flexor   4 finger_1/extensor_mcp   5 finger_1/extensor   (middle)
    6 finger_2/flexor   7 finger_2/extensor_mcp   8 finger_2/extensor   (thumb)
"""

from dm_control import composer
from dm_control import mjcf
from dm_control.composer.observation import observable
import numpy as np

from hand_suite import finger as finger_lib

PALM_POS = (0.48, 0.5, 2.7)         # m, palm centre (authors' model)
PALM_SIZE = (0.65, 0.6, 0.1)        # m, ellipsoid half-sizes (authors' model)
FINGER_MOUNTS = (                   # m, MCP positions (authors' model)
    (0.0, 0.3, 2.2),                # finger_0, index
    (0.0, 0.7, 2.2),                # finger_1, middle
    (1.0, 0.5, 2.2),                # finger_2, thumb (mirrored)
)
FINGER_NAMES = ('index', 'middle', 'thumb')
THUMB_MCP_RANGE = (-90.0, 45.0)     # deg (paper)
THUMB_PIP_RANGE = (0.0, 100.0)      # deg (paper)


class Hand(composer.Entity):
  """The three-finger hand; owns the 9 muscles in the documented order."""

  def _build(self, name='hand', fingers=None, palm_pos=PALM_POS,
             palm_size=PALM_SIZE, mounts=FINGER_MOUNTS, **finger_kwargs):
    """Builds the hand.

    Args:
      name: model name.
      fingers: optional sequence of three `Finger`s to attach instead of the
        default ones (two fingers and a mirrored thumb).
      palm_pos: palm centre (m).
      palm_size: palm ellipsoid half-sizes (m).
      mounts: three MCP positions (m), in the order index, middle, thumb.
      **finger_kwargs: passed to every default `Finger` (for example
        `peak_force`, `proximal_length`, `friction`).

    Raises:
      ValueError: if `fingers` or `mounts` do not have three entries.
    """
    if len(mounts) != 3:
      raise ValueError(f'a hand has 3 finger mounts, got {len(mounts)}')
    if fingers is None:
      fingers = (
          finger_lib.Finger(name='finger_0', **finger_kwargs),
          finger_lib.Finger(name='finger_1', **finger_kwargs),
          finger_lib.Finger(name='finger_2', mirror=True,
                            mcp_range=THUMB_MCP_RANGE, pip_range=THUMB_PIP_RANGE,
                            **finger_kwargs),
      )
    if len(fingers) != 3:
      raise ValueError(f'a hand has 3 fingers, got {len(fingers)}')

    self._mjcf_root = mjcf.RootElement(model=name)
    self._mjcf_root.compiler.angle = 'radian'
    palm = self._mjcf_root.worldbody.add('body', name='palm', pos=palm_pos)
    palm.add('geom', name='palm', type='ellipsoid', size=palm_size,
             rgba=(0.75, 0.6, 0.5, 1))
    self._fingers = tuple(fingers)
    self._mounts = []
    for i, (finger, mount) in enumerate(zip(self._fingers, mounts)):
      # A visual strut from the palm down to the mount (no collision, no mass).
      top = (mount[0], mount[1], palm_pos[2] - palm_size[2])
      self._mjcf_root.worldbody.add(
          'geom', name=f'strut_{i}', type='capsule', size=(0.03,),
          fromto=(*top, *mount), contype=0, conaffinity=0, mass=0, group=1,
          rgba=(0.6, 0.5, 0.45, 1))
      site = self._mjcf_root.worldbody.add('site', name=f'mount_{i}', pos=mount,
                                           size=(0.01,), group=3)
      self._mounts.append(site)
      self.attach(finger, site)

  def _build_observables(self):
    return HandObservables(self)

  @property
  def mjcf_model(self):
    return self._mjcf_root

  @property
  def fingers(self):
    """(finger_0, finger_1, finger_2): index, middle, thumb."""
    return self._fingers

  @property
  def actuators(self):
    """The 9 muscles in the documented order."""
    return tuple(a for f in self._fingers for a in f.actuators)

  @property
  def joints(self):
    """The 6 hinges: (MCP, PIP) of each finger in finger order."""
    return tuple(j for f in self._fingers for j in f.joints)

  @property
  def pad_geoms(self):
    return tuple(f.pad_geom for f in self._fingers)

  def fingertip_touch(self, physics):
    """Touch readings of the three pads, N, shape (3,)."""
    return np.array(physics.bind([f.touch_sensor for f in self._fingers])
                    .sensordata).reshape(3)

  def fingertip_forces(self, physics):
    """3D pad forces in each pad's frame (x palmar), N, shape (3, 3)."""
    return np.array(physics.bind([f.force_sensor for f in self._fingers])
                    .sensordata).reshape(3, 3)

  def fingertip_forces_world(self, physics):
    """3D pad forces rotated into the world frame, N, shape (3, 3)."""
    local = self.fingertip_forces(physics)
    xmat = physics.bind([f.pad_site for f in self._fingers]).xmat.reshape(3, 3, 3)
    return np.einsum('kij,kj->ki', xmat, local)


class HandObservables(composer.Observables):
  """Whole-hand views of the finger readings (off by default; the tasks enable
  the per-finger observables instead)."""

  @composer.observable
  def joint_positions(self):
    """The 6 hinge angles in `Hand.joints` order, rad."""
    return observable.MJCFFeature('qpos', self._entity.joints)

  @composer.observable
  def joint_velocities(self):
    """The 6 hinge velocities, rad/s."""
    return observable.MJCFFeature('qvel', self._entity.joints)

  @composer.observable
  def muscle_activations(self):
    """The 9 muscle activations in actuator order."""
    return observable.MJCFFeature('act', self._entity.actuators)
