"""The ball: a sphere on three spring-damped slides and one hinge about +Y.

Degrees of freedom, in this order: slide x, slide y, slide z, hinge y. Each
slide holds the ball near its rest position with a spring-damper of the given
time constant and damping ratio (MuJoCo's `springdamper`, computed by the
compiler from the joint's inertia at the reference pose). The hinge is
frictionless; its torsional spring (`stiffness`) is 0 in Task 1 and 30000 in
Task 2. Units: m, kg, s, rad, N*m/rad.
"""

from dm_control import composer
from dm_control import mjcf
from dm_control.composer.observation import observable

RADIUS = 0.45                  # m (paper)
MASS = 2.8                     # kg (paper; the authors' files used 1.85)
FRICTION = (2.0, 0.005, 0.0001)  # sliding 2 (paper); MuJoCo's torsional/rolling defaults
SLIDE_TIME_CONSTANT = 0.09     # s (authors' model)
SLIDE_DAMPING_RATIO = 1.0      # critically damped (authors' model)
HINGE_STIFFNESS = 0.0          # N*m/rad; Task 2 uses 30000 (paper)


class Ball(composer.Entity):
  """A sphere with three spring-damped slide joints and one Y hinge."""

  def _build(self, name='ball', radius=RADIUS, mass=MASS, friction=FRICTION,
             slide_time_constant=SLIDE_TIME_CONSTANT,
             slide_damping_ratio=SLIDE_DAMPING_RATIO, stiffness=HINGE_STIFFNESS):
    """Builds the ball.

    Args:
      name: model name.
      radius: sphere radius (m).
      mass: mass (kg).
      friction: (sliding, torsional, rolling) friction.
      slide_time_constant: time constant of the slide spring-dampers (s).
      slide_damping_ratio: damping ratio of the slide spring-dampers.
      stiffness: torsional spring of the Y hinge (N*m/rad), 0 for none.

    Raises:
      ValueError: on a non-positive radius, mass or time constant, or a
        negative stiffness or damping ratio.
    """
    for label, value in (('radius', radius), ('mass', mass),
                         ('slide_time_constant', slide_time_constant)):
      if not value > 0:
        raise ValueError(f'{label} must be > 0, got {value}')
    for label, value in (('stiffness', stiffness),
                         ('slide_damping_ratio', slide_damping_ratio)):
      if not value >= 0:
        raise ValueError(f'{label} must be >= 0, got {value}')
    self._radius, self._mass = float(radius), float(mass)
    self._mjcf_root = mjcf.RootElement(model=name)
    self._mjcf_root.compiler.angle = 'radian'
    body = self._mjcf_root.worldbody.add('body', name='ball')
    slide = dict(type='slide', limited=False,
                 springdamper=(slide_time_constant, slide_damping_ratio))
    self._slides = tuple(
        body.add('joint', name=f'slide_{axis}', axis=vec, **slide)
        for axis, vec in (('x', (1, 0, 0)), ('y', (0, 1, 0)), ('z', (0, 0, 1))))
    self._hinge = body.add('joint', name='hinge', type='hinge', axis=(0, 1, 0),
                           limited=False, stiffness=stiffness, frictionloss=0,
                           damping=0)
    self._geom = body.add('geom', name='ball', type='sphere', size=(radius,),
                          mass=mass, friction=friction)
    # A checker texture makes the rotation visible in renders.
    texture = self._mjcf_root.asset.add(
        'texture', name='checker', type='cube', builtin='checker', width=64,
        height=64, rgb1=(0.25, 0.45, 0.8), rgb2=(0.9, 0.9, 0.95))
    material = self._mjcf_root.asset.add('material', name='ball',
                                         texture=texture)
    self._geom.material = material

  def _build_observables(self):
    return BallObservables(self)

  @property
  def mjcf_model(self):
    return self._mjcf_root

  @property
  def radius(self):
    return self._radius

  @property
  def mass(self):
    return self._mass

  @property
  def slides(self):
    """(x, y, z) slide joints."""
    return self._slides

  @property
  def hinge(self):
    """The hinge about +Y; its angle is the rotation the tasks reward."""
    return self._hinge

  @property
  def joints(self):
    """All four joints: slides x, y, z, then the hinge."""
    return self._slides + (self._hinge,)

  @property
  def geom(self):
    return self._geom

  def angle(self, physics):
    """Rotation about +Y, rad."""
    return float(physics.bind(self._hinge).qpos[0])


class BallObservables(composer.Observables):
  """Ball state: displacement, velocity, rotation angle, angular velocity."""

  @composer.observable
  def position(self):
    """Slide displacements (x, y, z) from the rest position, m."""
    return observable.MJCFFeature('qpos', self._entity.slides)

  @composer.observable
  def velocity(self):
    """Slide velocities, m/s."""
    return observable.MJCFFeature('qvel', self._entity.slides)

  @composer.observable
  def angle(self):
    """Hinge angle about +Y, rad, shape (1,)."""
    return observable.MJCFFeature('qpos', [self._entity.hinge])

  @composer.observable
  def angular_velocity(self):
    """Hinge angular velocity, rad/s, shape (1,)."""
    return observable.MJCFFeature('qvel', [self._entity.hinge])
