"""What the controllers measure: the plant state with white noise, delivered a whole number of control
periods late (docs/model.md, 'Sensing').

A measurement is an :class:`~quadload_jax.controllers.common.Observation` built from the true state: the
position, velocity, attitude (Euler angles), body rates and acceleration each get independent zero-mean
Gaussian noise of the standard deviations in :class:`Sensing`, drawn afresh at every control instant from a
``jax.random`` key (so a batch of keys is a sweep over noise draws and a run is reproducible).  The load's
cable coordinates are passed through untouched (no controller of the paper measures them).  The latency is a
delay line in the rollout's carry (:func:`delay_init`, :func:`delay_swap`): the controller acting at control
instant n sees the measurement taken at instant n - latency.  Zero noise gives the true state exactly
(``x + 0 * z == x``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import draws
from ..controllers.common import Observation
from .dynamics import ScalarState, components, to_scalars, from_scalars


class Sensing(NamedTuple):
    """Standard deviations of the measurement noise; all array leaves (batchable, differentiable).

    Attributes:
      pos_std: vehicle position, world frame, m, (3,).
      vel_std: vehicle velocity, world frame, m/s, (3,).
      euler_std: roll, pitch, yaw, rad, (3,).
      rate_std: body rates (p, q, r), rad/s, (3,).
      accel_std: vehicle acceleration (accelerometer plus known gravity), world frame, m/s^2, (3,).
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


def measure_scalars(sensing: Sensing, y: ScalarState, accel: tuple, key: tuple):
    """The noisy measurement of the true state ``y`` and acceleration ``accel`` (3 scalars, m/s^2 world):
    ``(ScalarState, accel 3-tuple)``, white normal noise of ``sensing``'s standard deviations on position,
    velocity, attitude, body rates and acceleration; the cable is not measured.  ``key``: a word pair of
    :mod:`quadload_jax.model.draws` (``jax.random``'s threefry, bit for bit), used once."""
    k = draws.split(key, 5)

    def noisy(kk, std, xs):
        n = draws.normal(kk, 3, xs[0].dtype)
        return tuple(x + std[j] * n[j] for j, x in enumerate(xs))

    pos = noisy(k[0], sensing.pos_std, (y.px, y.py, y.pz))
    vel = noisy(k[1], sensing.vel_std, (y.vx, y.vy, y.vz))
    euler = noisy(k[2], sensing.euler_std, (y.roll, y.pitch, y.yaw))
    rates = noisy(k[3], sensing.rate_std, (y.wx, y.wy, y.wz))
    acc = noisy(k[4], sensing.accel_std, tuple(accel))
    return ScalarState(*pos, *vel, *euler, *rates, y.cr, y.cs, y.dcr, y.dcs), acc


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
