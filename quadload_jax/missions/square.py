"""Reference missions: the paper's square (Sec. 4.1) and its one-edge variant (Sec. 5, Fig. 12)
(docs/model.md, 'Mission').

A mission is a pytree of array leaves (start point, edge directions, edge length, phase durations), so
missions can be scaled or batched; the number of edges is static (the leading axis of ``directions``).
Each edge is a rest-to-rest trapezoidal velocity profile: accelerate for ``accel_time``, cruise for
``cruise_time``, decelerate for ``accel_time``; after the last edge the vehicle hovers for
``hover_time``.  An optional hover of ``settle_time`` s at ``start`` comes first (the whole profile is
shifted by it), so the load take-up transient of a controller that knows only m_q is over before the first
manoeuvre; the metrics ignore it (:func:`quadload_jax.simulation.metrics.episodes`).  With the defaults (1.0 m,
2.5 s, 10 s) the cruise speed is 0.08 m/s and the acceleration 0.032 m/s^2, as in the paper, whose text
states 0.5 m per edge but whose profile covers 1.0 m: we keep the profile.  World frame, z up, SI units.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

SQUARE_DIRECTIONS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0))


class Mission(NamedTuple):
    """Piecewise-trapezoidal reference.

    Attributes:
      start: hover point at t = 0, world frame, m, (3,).
      directions: unit direction of each edge, (n_edges, 3); n_edges is static.
      edge_length: distance flown along each edge, m, ().
      accel_time: duration of the acceleration (and of the deceleration) phase, s, ().
      cruise_time: duration of the constant-speed phase, s, ().
      hover_time: hover after the last edge, s, ().
      settle_time: hover at ``start`` before the first edge, s, () (0: the mission starts at t = 0).
    """

    start: jnp.ndarray
    directions: jnp.ndarray
    edge_length: jnp.ndarray
    accel_time: jnp.ndarray
    cruise_time: jnp.ndarray
    hover_time: jnp.ndarray
    settle_time: jnp.ndarray


class Reference(NamedTuple):
    """Reference at one instant (world frame): pos m (3,), vel m/s (3,), acc m/s^2 (3,), yaw rad ()."""

    pos: jnp.ndarray
    vel: jnp.ndarray
    acc: jnp.ndarray
    yaw: jnp.ndarray


def square_mission(
    edge_length: float = 1.0,
    accel_time: float = 2.5,
    cruise_time: float = 10.0,
    hover_time: float = 15.0,
    start=(0.0, 0.0, 1.5),
    directions=SQUARE_DIRECTIONS,
    dtype=None,
    settle_time: float = 0.0,
) -> Mission:
    """The paper's square mission (+x, +y, -x, -y, then hover): 75 s with the defaults.

    ``directions=SQUARE_DIRECTIONS[:1]`` with ``hover_time=60`` gives the mission of Fig. 12;
    ``edge_length=0`` a pure hover.  ``settle_time`` s of hover at ``start`` precede the first edge
    (default 0: today's mission, bit for bit).
    """
    if not (math.isfinite(accel_time) and accel_time > 0):
        raise ValueError(f"accel_time must be positive and finite, got {accel_time}")
    for name, v in (("edge_length", edge_length), ("cruise_time", cruise_time), ("hover_time", hover_time),
                    ("settle_time", settle_time)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be non-negative and finite, got {v}")
    dirs = np.asarray(directions, dtype=float).reshape(-1, 3)
    norms = np.linalg.norm(dirs, axis=1)
    if np.any(norms == 0):
        raise ValueError("edge directions must be non-zero")
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return Mission(
        start=f(start),
        directions=f(dirs / norms[:, None]),
        edge_length=f(edge_length),
        accel_time=f(accel_time),
        cruise_time=f(cruise_time),
        hover_time=f(hover_time),
        settle_time=f(settle_time),
    )


def edge_duration(mission: Mission):
    """Duration of one edge, s: 2 accel_time + cruise_time (15 s by default)."""
    return 2.0 * mission.accel_time + mission.cruise_time


def mission_duration(mission: Mission) -> float:
    """Total duration (initial settle hover + n_edges edges + final hover), s, as a Python float (75 s by
    default)."""
    n = int(np.shape(mission.directions)[0])
    return float(n * edge_duration(mission) + mission.hover_time + mission.settle_time)


def cruise_speed(mission: Mission):
    """Cruise speed, m/s: edge_length / (accel_time + cruise_time)."""
    return mission.edge_length / (mission.accel_time + mission.cruise_time)


def peak_acceleration(mission: Mission):
    """Magnitude of the reference acceleration during the accel/decel phases, m/s^2."""
    return cruise_speed(mission) / mission.accel_time


def _edge_profile(tau, ta, tc, v, a):
    """Distance, speed, acceleration along one edge at local time tau in [0, 2 ta + tc]."""
    t1 = ta
    t2 = ta + tc
    t3 = 2.0 * ta + tc
    # where, not clip: clip's derivative is 1/2 at a boundary, and tau == 0 exactly at the phase start
    tau = jnp.where(tau < 0.0, 0.0, jnp.where(tau > t3, t3, tau))
    in1 = tau < t1
    in2 = (tau >= t1) & (tau < t2)
    d1 = 0.5 * a * tau**2
    d2 = 0.5 * a * ta**2 + v * (tau - t1)
    u = tau - t2
    d3 = 0.5 * a * ta**2 + v * tc + v * u - 0.5 * a * u**2
    dist = jnp.where(in1, d1, jnp.where(in2, d2, d3))
    speed = jnp.where(in1, a * tau, jnp.where(in2, v, jnp.maximum(v - a * u, 0.0)))
    acc = jnp.where(in1, a, jnp.where(in2, 0.0, jnp.where(tau < t3, -a, 0.0)))
    return dist, speed, acc


def reference(mission: Mission, t) -> Reference:
    """Reference position, velocity, acceleration (world, z up) and yaw (0) at time ``t`` s (scalar).

    The edges start at ``mission.settle_time``; before it the reference hovers at ``mission.start`` (zero
    velocity and acceleration).  With ``settle_time = 0`` this is exactly the unshifted profile (t - 0 = t).
    """
    n = mission.directions.shape[0]
    te = edge_duration(mission)
    v = cruise_speed(mission)
    a = peak_acceleration(mission)
    settle = mission.settle_time
    tm = t - settle  # mission time
    k = jnp.clip(jnp.floor(tm / te), 0, n - 1).astype(jnp.int32)
    # t - (k te + settle), not tm - k te: XLA (CPU) contracts a product and a difference into one fused
    # multiply-add, and this is the form that rounds as the unshifted t - k te did when settle = 0
    tau = t - (k * te + settle)
    dist, speed, acc = _edge_profile(tau, mission.accel_time, mission.cruise_time, v, a)
    # Before the edges (the settle hover) the direction is zero: _edge_profile clamps tau < 0 to the accel
    # phase's start (dist = speed = 0, acc = a), and a zero direction makes the reference a hover at start.
    # Written so that a mission without a settle hover runs exactly as before the option existed (tested
    # bit for bit): the test is on tau, not t (a second use of t would change how XLA fuses t's product
    # into the difference above), guarded by settle > 0, and applied to the direction (a select on the
    # acceleration changes how the controllers' sums are fused).
    pre = (settle > 0.0) & (k == 0) & (tau < 0.0)
    # Edges completed before edge k.
    done = (jnp.arange(n) < k).astype(mission.directions.dtype)
    corner = mission.start + mission.edge_length * (done @ mission.directions)
    direction = jnp.where(pre, 0.0, mission.directions[k])
    return Reference(
        pos=corner + dist * direction,
        vel=speed * direction,
        acc=acc * direction,
        yaw=jnp.zeros((), mission.directions.dtype),
    )


def _edges_along(mission: Mission, axis: int) -> list:
    """``(t0, ta, tc, te)`` of every edge that moves along world ``axis``: its start (s, after the settle
    hover), the accel, cruise and whole edge times."""
    dirs = np.asarray(mission.directions)
    ta, tc = float(mission.accel_time), float(mission.cruise_time)
    settle = float(mission.settle_time)
    te = 2 * ta + tc
    return [(settle + k * te, ta, tc, te) for k in range(dirs.shape[0]) if abs(dirs[k, axis]) > 1e-9]


def phase_changes(mission: Mission, axis: int) -> np.ndarray:
    """Times (s, ascending, NumPy) at which the reference acceleration along world ``axis`` (0: x, 1: y)
    changes: start and end of every accel and decel phase of the edges that move along that axis (shifted
    by the mission's ``settle_time``)."""
    out = [t for t0, ta, tc, te in _edges_along(mission, axis) for t in (t0, t0 + ta, t0 + ta + tc, t0 + te)]
    return np.array(sorted(set(out)), dtype=float)


def maneuver_starts(mission: Mission, axis: int) -> np.ndarray:
    """Start times (s) of the paper's stabilisation episodes for the tilt that drives ``axis``: the start of
    the acceleration and of the deceleration phase of every edge along that axis (roll: 15, 27.5, 45, 57.5
    s; pitch: 0, 12.5, 30, 42.5 s on the square; shifted by the mission's ``settle_time``)."""
    return np.array([t for t0, ta, tc, _ in _edges_along(mission, axis) for t in (t0, t0 + ta + tc)], dtype=float)


def quasi_static_tilt(ref_acc, gravity=9.81):
    """(roll, pitch) the reference's horizontal acceleration demands in steady flight, rad, shape (..., 2):
    roll = -atan(a_y / g), pitch = atan(a_x / g) (thrust along body +z, world z up, ZYX Euler angles).

    ``ref_acc``: (..., 3) m/s^2, world frame.  A NumPy array gives a NumPy result (float64), a JAX array
    a JAX one (traceable, differentiable).
    """
    xp = np if isinstance(ref_acc, np.ndarray) else jnp
    return xp.stack([-xp.arctan(ref_acc[..., 1] / gravity), xp.arctan(ref_acc[..., 0] / gravity)], axis=-1)


def quasi_static_swing(ref_acc, cable_length, gravity=9.81):
    """Horizontal cable offset (r, s) of a load at rest relative to a vehicle that accelerates steadily at
    the reference's horizontal acceleration a_h, m, shape (..., 2): (r, s)_qs = -L a_h / sqrt(g^2 + |a_h|^2).

    Derivation: in steady acceleration the load accelerates with the vehicle, m_L a = -m_L g e_z - T d / L,
    so the cable vector d = (r, s, -zeta) (vehicle to load, world z up) is parallel to -(a + g e_z); with
    a = (a_x, a_y, 0) and |d| = L, d = -L (a_x, a_y, g) / sqrt(g^2 + a_x^2 + a_y^2) (the load trails the
    acceleration by atan(|a_h| / g)).

    ``ref_acc``: (..., 3) m/s^2, world frame; ``cable_length`` L, m.  NumPy in, NumPy out; JAX in, JAX out.
    """
    xp = np if isinstance(ref_acc, np.ndarray) else jnp
    a_h = ref_acc[..., :2]
    norm = xp.sqrt(gravity**2 + xp.sum(a_h**2, axis=-1, keepdims=True))
    return -cable_length * a_h / norm
