"""What the controllers measure (docs/model.md, 'Sensing'): one of two sensor models.

*The state sensor* (the default): the plant state with white noise, delivered a whole number of control
periods late.  A measurement is an :class:`~quadload_jax.controllers.common.Observation` built from the true state: the
position, velocity, attitude (Euler angles), body rates and acceleration each get independent zero-mean
Gaussian noise of the standard deviations in :class:`Sensing`, drawn afresh at every control instant from a
``jax.random`` key (so a batch of keys is a sweep over noise draws and a run is reproducible).  The load's
cable coordinates are passed through untouched (no controller of the paper measures them).  The latency is a
delay line in the rollout's carry (:func:`delay_init`, :func:`delay_swap`): the controller acting at control
instant n sees the measurement taken at instant n - latency.  Zero noise gives the true state exactly
(``x + 0 * z == x``).

*Motion capture and an IMU at their own rates* (:class:`SensorSuite`, the realistic preset's): a
motion-capture system samples the vehicle's position and attitude at ``mocap_hz`` (white noise of
``pos_std``/``euler_std`` per sample, ``mocap_latency`` s late) and an IMU its body rates and specific force at
``imu_hz`` (white noise of ``rate_std``/``accel_std`` per sample, ``imu_latency`` s late), on the physics
step's clock whatever the controller's period; :mod:`quadload_jax.model.estimator` turns the two streams into
the state every controller reads.  The draws are keyed by the physics step, so two controllers flown over the
same motion see the same sensor noise.  A controller that reads the load (``Controller.load_sensor``) also
gets the load's motion capture: its horizontal offset from below the attachment point sampled with the
vehicle's samples, as late, with the same position noise (:func:`load_sample`;
:mod:`quadload_jax.simulation.sensors`).
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import draws
from ..controllers.common import Observation
from .estimator import estimator_gains
from .dynamics import ScalarState, attitude_trig, components, from_scalars, rotation, to_scalars


class Sensing(NamedTuple):
    """Standard deviations of the measurement noise; all array leaves (batchable, differentiable).

    Attributes:
      pos_std: vehicle position, world frame, m, (3,) (with a :class:`SensorSuite`: per motion-capture sample).
      vel_std: vehicle velocity, world frame, m/s, (3,) (the state sensor only: a :class:`SensorSuite`
        measures no velocity).
      euler_std: roll, pitch, yaw, rad, (3,) (with a :class:`SensorSuite`: per motion-capture sample).
      rate_std: body rates (p, q, r), rad/s, (3,) (with a :class:`SensorSuite`: the gyro, per IMU sample).
      accel_std: the state sensor: vehicle acceleration (accelerometer plus known gravity), world frame,
        m/s^2, (3,); with a :class:`SensorSuite`: the accelerometer's specific force, body frame, per IMU sample.
    """

    pos_std: jnp.ndarray
    vel_std: jnp.ndarray
    euler_std: jnp.ndarray
    rate_std: jnp.ndarray
    accel_std: jnp.ndarray


def make_sensing(pos_std=0.0, vel_std=0.0, euler_std=0.0, rate_std=0.0, accel_std=0.0, dtype=None) -> Sensing:
    """:class:`Sensing` from numbers or triples (SI units, angles in rad).

    Raises:
      ValueError: a negative or non-finite standard deviation.
    """
    out = {}
    for name, v in (("pos_std", pos_std), ("vel_std", vel_std), ("euler_std", euler_std),
                    ("rate_std", rate_std), ("accel_std", accel_std)):
        a = np.broadcast_to(np.asarray(v, dtype=float), (3,))
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise ValueError(f"{name} must be finite and >= 0, got {a.tolist()}")
        out[name] = jnp.asarray(a, dtype=dtype)
    return Sensing(**out)


def perfect(dtype=None) -> Sensing:
    """No noise."""
    return make_sensing(dtype=dtype)


def scale_noise(sensing: Sensing, scale) -> Sensing:
    """Every standard deviation multiplied by ``scale`` (a scalar array, e.g. a sweep's noise scale)."""
    return jax.tree_util.tree_map(lambda s: s * scale, sensing)


def _noisy(key: tuple | None, groups):
    """Each ``(3 scalars, (3,) standard deviations)`` of ``groups`` with independent white normal noise, the
    group j's draws from ``fold_in(key, j)`` (:func:`quadload_jax.model.draws.split`); ``key`` None: unchanged."""
    if key is None:
        return tuple(tuple(values) for values, _ in groups)
    out = []
    for kk, (values, std) in zip(draws.split(key, len(groups)), groups):
        n = draws.normal(kk, 3, values[0].dtype)
        out.append(tuple(x + std[j] * n[j] for j, x in enumerate(values)))
    return tuple(out)


def measure_scalars(sensing: Sensing, y: ScalarState, accel: tuple, key: tuple):
    """The noisy measurement of the true state ``y`` and acceleration ``accel`` (3 scalars, m/s^2 world):
    ``(ScalarState, accel 3-tuple)``, white normal noise of ``sensing``'s standard deviations on position,
    velocity, attitude, body rates and acceleration; the cable is not measured.  ``key``: a word pair of
    :mod:`quadload_jax.model.draws` (``jax.random``'s threefry, bit for bit), used once."""
    pos, vel, euler, rates, acc = _noisy(key, (((y.px, y.py, y.pz), sensing.pos_std),
                                               ((y.vx, y.vy, y.vz), sensing.vel_std),
                                               ((y.roll, y.pitch, y.yaw), sensing.euler_std),
                                               ((y.wx, y.wy, y.wz), sensing.rate_std),
                                               (tuple(accel), sensing.accel_std)))
    return ScalarState(*pos, *vel, *euler, *rates, y.cr, y.cs, y.dcr, y.dcs), acc


class SensorSuite(NamedTuple):
    """Motion capture and an IMU sampled at their own rates, and the estimator's gains (static: hashable
    Python numbers; a change recompiles).  Made by :func:`sensor_suite`.

    Attributes:
      mocap_hz: motion-capture sample rate, Hz.  mocap_latency: its delivery delay, s.
      imu_hz: IMU sample rate, Hz (its period a whole number of physics steps).  imu_latency: its delay, s.
      position_gain: ``(K_p, K_v)``, the estimator's position and velocity gains per motion-capture
        position innovation (1, 1/s).
      attitude_gain: ``K_att``, its attitude gain per motion-capture attitude innovation (1).
    """

    mocap_hz: float = 120.0
    mocap_latency: float = 0.01
    imu_hz: float = 1000.0
    imu_latency: float = 0.001
    position_gain: tuple = (0.0, 0.0)
    attitude_gain: float = 0.0


#: The motion capture and IMU of the realistic preset (docs/model.md, 'Sensing'): position 0.5 mm and
#: attitude 0.1 deg per sample at 120 Hz, 10 ms late; gyro 1e-4 rad/s/sqrt(Hz) and accelerometer
#: 2e-3 m/s^2/sqrt(Hz) noise densities at 1 kHz, 1 ms late.
MOCAP_POS_STD = 0.5e-3
MOCAP_EULER_STD = math.radians(0.1)
GYRO_DENSITY = 1e-4
ACCEL_DENSITY = 2e-3


def imu_std(density: float, imu_hz: float) -> float:
    """The standard deviation per sample of white noise of ``density`` (unit/sqrt(Hz)) sampled at ``imu_hz``:
    ``density * sqrt(imu_hz)`` (the discrete-time equivalent of a continuous white noise over one sample
    period, the convention of IMU noise datasheets and of Kalibr's IMU model)."""
    return density * math.sqrt(imu_hz)


def sensor_suite(mocap_hz: float = 120.0, mocap_latency: float = 0.01, imu_hz: float = 1000.0,
                 imu_latency: float = 0.001, pos_std: float = 0.0, euler_std: float = 0.0, rate_std: float = 0.0,
                 accel_std: float = 0.0) -> SensorSuite:
    """The :class:`SensorSuite` of the given rates (Hz) and latencies (s), its estimator tuned for the noise
    given (per-sample standard deviations, as :class:`Sensing`'s; a zero takes the realistic preset's:
    :data:`MOCAP_POS_STD`, :data:`MOCAP_EULER_STD`, and :data:`GYRO_DENSITY`/:data:`ACCEL_DENSITY` at
    ``imu_hz``) by :func:`~quadload_jax.model.estimator.estimator_gains`.

    Raises:
      ValueError: a rate that is not finite and > 0, a latency that is not finite and >= 0.
    """
    for name, v in (("mocap_hz", mocap_hz), ("imu_hz", imu_hz)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be finite and > 0 Hz, got {v}")
    for name, v in (("mocap_latency", mocap_latency), ("imu_latency", imu_latency)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0 s, got {v}")
    pos = pos_std or MOCAP_POS_STD
    att = euler_std or MOCAP_EULER_STD
    accel_density = (accel_std / math.sqrt(imu_hz)) if accel_std else ACCEL_DENSITY
    gyro_density = (rate_std / math.sqrt(imu_hz)) if rate_std else GYRO_DENSITY
    kp, kv, ka = estimator_gains(1.0 / mocap_hz, pos, att, accel_density, gyro_density)
    return SensorSuite(float(mocap_hz), float(mocap_latency), float(imu_hz), float(imu_latency),
                       (kp, kv), ka)


class SuiteSteps(NamedTuple):
    """A :class:`SensorSuite` on the physics step's clock of ``dt`` s (static integers).

    Attributes:
      imu_every: physics steps per IMU sample.  imu_delay: the IMU's latency in physics steps.
      mocap_num, mocap_den: ``mocap_hz * dt`` as a fraction; the step ``n`` takes a motion-capture sample when
        ``(n * num) // den`` steps up (the sample times are the physics steps at or after k / mocap_hz).
      mocap_delay: the motion capture's latency in physics steps.
      lag: physics steps between the estimate an innovation is compared with and the newest estimate
        (``mocap_delay - imu_delay``, at least 0).
      cycle: the physics steps after which the sampling pattern and the delay lines repeat.
    """

    imu_every: int
    imu_delay: int
    mocap_num: int
    mocap_den: int
    mocap_delay: int
    lag: int
    cycle: int


def _whole_steps(value: float, dt: float, what: str) -> int:
    n = round(value / dt)
    if abs(n * dt - value) > 1e-9 * max(value, dt):
        raise ValueError(f"{what} ({value:g} s) must be a whole number of physics steps ({dt:g} s)")
    return int(n)


@functools.lru_cache(maxsize=None)
def suite_steps(suite: SensorSuite, dt: float) -> SuiteSteps:
    """:class:`SuiteSteps` of ``suite`` at the physics step ``dt`` s.

    Raises:
      ValueError: an IMU period or a latency that is not a whole number of physics steps, or a motion-capture
        rate above the physics rate.
    """
    imu_every = _whole_steps(1.0 / suite.imu_hz, dt, "the IMU's period")
    if imu_every < 1:
        raise ValueError(f"the IMU's period (1/{suite.imu_hz:g} Hz) must be at least one physics step ({dt:g} s)")
    frac = Fraction(suite.mocap_hz * dt).limit_denominator(1_000_000)
    if frac > 1:
        raise ValueError(f"the motion capture's {suite.mocap_hz:g} Hz is faster than the physics step ({dt:g} s)")
    imu_delay = _whole_steps(suite.imu_latency, dt, "the IMU's latency")
    if imu_delay % imu_every:
        raise ValueError(f"the IMU's latency ({suite.imu_latency:g} s) must be a whole number of its periods")
    mocap_delay = _whole_steps(suite.mocap_latency, dt, "the motion capture's latency")
    lag = max(mocap_delay - imu_delay, 0)
    cycle = math.lcm(frac.denominator, imu_every, *[d for d in (imu_delay, mocap_delay, lag) if d > 0])
    return SuiteSteps(imu_every, imu_delay, frac.numerator, frac.denominator, mocap_delay, lag, cycle)


def mocap_sampled(steps: SuiteSteps, n):
    """Whether the physics step ``n`` (int array, >= 0) takes a motion-capture sample (step 0 does)."""
    return (n == 0) | ((n * steps.mocap_num) // steps.mocap_den > ((n - 1) * steps.mocap_num) // steps.mocap_den)


def mocap_sample(sensing: Sensing | None, y: ScalarState, key: tuple | None):
    """A motion-capture sample of the true state ``y``: ``(position 3-tuple m, Euler angles 3-tuple rad)``, white
    normal noise of ``pos_std``/``euler_std``; ``key`` a word pair (:mod:`quadload_jax.model.draws`), used once
    (None: no noise, and ``sensing`` is not read)."""
    pos, att = (y.px, y.py, y.pz), (y.roll, y.pitch, y.yaw)
    if key is None:
        return pos, att
    return _noisy(key, ((pos, sensing.pos_std), (att, sensing.euler_std)))


def load_sample(sensing: Sensing | None, y: ScalarState, key: tuple | None):
    """A motion-capture sample of the load (a marker on it, as on slung-load rigs): the load's horizontal offset
    ``(r, s)`` from below the attachment point, world frame, m, with white normal noise of ``pos_std[0]`` and
    ``pos_std[1]`` per sample (the motion capture's position noise); ``key`` a word pair, used once (None: no
    noise, and ``sensing`` is not read)."""
    if key is None:
        return y.cr, y.cs
    n = draws.normal(key, 2, y.cr.dtype)
    return y.cr + sensing.pos_std[0] * n[0], y.cs + sensing.pos_std[1] * n[1]


def imu_sample(sensing: Sensing | None, y: ScalarState, accel: tuple, gravity, key: tuple | None):
    """An IMU sample of the true state ``y`` and the vehicle's mean acceleration over the IMU's period ``accel``
    (3 scalars, world, m/s^2): ``(gyro 3-tuple rad/s, specific force 3-tuple m/s^2)``, the body rates and
    ``R^T (a + g e_z)`` in the body frame, each with white normal noise of ``rate_std``/``accel_std``; ``key`` a
    word pair, used once (None: no noise, and ``sensing`` is not read)."""
    rot = rotation(attitude_trig(y))
    a = (accel[0], accel[1], accel[2] + gravity)
    gyro = (y.wx, y.wy, y.wz)
    force = tuple(sum(rot[i][j] * a[i] for i in range(3)) for j in range(3))
    if key is None:
        return gyro, force
    return _noisy(key, ((gyro, sensing.rate_std), (force, sensing.accel_std)))


def measure(sensing: Sensing, obs: Observation, key) -> Observation:
    """The noisy measurement of a true observation ``obs`` (one run; vmap for batches):
    :func:`measure_scalars` of its state.  ``key``: a ``jax.random`` key, used once (the caller folds in
    the control instant)."""
    y, acc = measure_scalars(sensing, to_scalars(obs.state), components(obs.accel),
                             draws.key_words(key))
    return Observation(state=from_scalars(y), accel=jnp.stack(acc))


def delay_init(obs, latency: int):
    """A delay line of ``latency`` (static, >= 1) control periods filled with the observation ``obs`` (any
    pytree: every leaf gets a leading axis of length ``latency``)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (latency,) + jnp.shape(x)), obs)


def delay_swap(line, obs, slot):
    """Read the observation ``latency`` periods old from ``slot`` (the control instant's index modulo the
    latency, an unbatched int) and store the newest, ``obs``, there: ``(old observation, line)``.  A ring
    buffer: one slot read and written per control instant."""
    old = jax.tree_util.tree_map(lambda b: jax.lax.dynamic_index_in_dim(b, slot, keepdims=False), line)
    line = jax.tree_util.tree_map(lambda b, x: jax.lax.dynamic_update_index_in_dim(b, x, slot, 0), line, obs)
    return old, line
