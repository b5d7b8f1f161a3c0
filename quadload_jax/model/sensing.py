"""What the controllers measure: the plant state with white noise, delivered a whole number of control
periods late (docs/model.md, 'Sensing').

A measurement is an :class:`~quadload_jax.controllers.common.Observation` built from the true state: the
position, velocity, attitude (Euler angles), body rates and acceleration each get independent zero-mean
Gaussian noise of the standard deviations in :class:`Sensing`, drawn afresh at every control instant from a
``jax.random`` key (so a batch of keys is a sweep over noise draws and a run is reproducible).  The load's
cable coordinates are passed through untouched (no controller of the paper measures them).  The latency is a
delay line in the rollout's carry (:func:`delay_init`, :func:`delay_push`): the controller acting at control
instant n sees the measurement taken at instant n - latency.  Zero noise gives the true state exactly
(``x + 0 * z == x``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers.common import Observation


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


def measure(sensing: Sensing, obs: Observation, key) -> Observation:
    """The noisy measurement of a true observation ``obs`` (one run; vmap for batches).

    ``key``: a ``jax.random`` key, used once (the caller folds in the control instant).
    """
    st = obs.state
    k = jax.random.split(key, 5)
    noise = lambda kk, std, x: x + std * jax.random.normal(kk, x.shape, x.dtype)  # noqa: E731
    state = st._replace(
        pos=noise(k[0], sensing.pos_std, st.pos),
        vel=noise(k[1], sensing.vel_std, st.vel),
        euler=noise(k[2], sensing.euler_std, st.euler),
        body_rates=noise(k[3], sensing.rate_std, st.body_rates),
    )
    return Observation(state=state, accel=noise(k[4], sensing.accel_std, obs.accel))


def delay_init(obs: Observation, latency: int):
    """A delay line of ``latency`` (static, >= 1) control periods, filled with ``obs`` (every leaf gets a
    leading axis of length ``latency``, oldest first)."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (latency,) + jnp.shape(x)), obs)


def delay_push(line, obs: Observation):
    """Push the newest measurement ``obs``; return ``(the measurement latency periods old, new line)``."""
    oldest = jax.tree_util.tree_map(lambda b: b[0], line)
    line = jax.tree_util.tree_map(lambda b, x: jnp.concatenate([b[1:], x[None]], axis=0), line, obs)
    return oldest, line
