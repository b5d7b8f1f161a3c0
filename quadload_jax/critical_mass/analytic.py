"""The paper's critical-mass formulas (Sec. 5 of Zhou, Zhang, Zhang and Liu, "Stabilization and Trajectory
Control of a Quadrotor with Uncertain Suspended Load"), vectorised ``jnp`` for any broadcastable shapes::

    m_cm(U1_max, a) = U1_max cos(atan(a/g)) / g - m_q                      critical_motion_mass
    a_cm(m_L, U1_max) = sqrt(U1_max^2 - ((m_q + m_L) g)^2) / (m_q + m_L)   critical_acceleration

They are exact inverses of each other, (m_q + m_cm) sqrt(g^2 + a^2) = U1_max: the steady force balance of
vehicle and load moving as one rigid body, the cable tilted by atan(a/g).  Where they disagree with the
paper's own figures: ``docs/model.md`` (Critical mass) and ``docs/critical_mass.md``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..model.params import GRAVITY, TABLE1, lift_limit

#: Peak acceleration of the paper's profile (1.0 m edge, 2.5 s + 10 s + 2.5 s), m/s^2.
PAPER_ACCEL = 0.032


def critical_motion_mass(u1_max, accel, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """The paper's critical motion mass m_cm = U1_max cos(atan(a/g))/g - m_q, kg (vectorised).

    Args:
      u1_max: maximum total thrust, N.  accel: desired (horizontal) acceleration, m/s^2.

    Returns:
      m_cm, broadcast shape; ``nan`` where it would be negative (not even the bare vehicle can hover and
      accelerate at ``a``) or where an input is not finite.
    """
    u1 = jnp.asarray(u1_max, dtype=jnp.result_type(float))
    a = jnp.asarray(accel, dtype=u1.dtype)
    m = u1 * jnp.cos(jnp.arctan(a / gravity)) / gravity - quad_mass
    tol = 8.0 * jnp.finfo(m.dtype).eps * quad_mass
    return jnp.where(m >= -tol, jnp.maximum(m, 0.0), jnp.nan)


def critical_vertical_mass(u1_max, accel, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """The critical mass of a climb or a descent at peak acceleration ``a`` (m/s^2): U1_max / (g + a) - m_q,
    kg (vectorised): a climb accelerates upward at a and a descent brakes upward at a, both need
    (m_q + m_L)(g + a) of thrust (the same rigid-body balance as :func:`critical_motion_mass`, along the
    vertical).  ``nan`` where negative."""
    u1 = jnp.asarray(u1_max, dtype=jnp.result_type(float))
    a = jnp.asarray(accel, dtype=u1.dtype)
    m = u1 / (gravity + a) - quad_mass
    tol = 8.0 * jnp.finfo(m.dtype).eps * quad_mass
    return jnp.where(m >= -tol, jnp.maximum(m, 0.0), jnp.nan)


def critical_acceleration(load_mass, u1_max, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """The paper's critical mass-related acceleration a_cm = sqrt(U1_max^2 - (M g)^2)/M, M = m_q + m_L,
    m/s^2 (vectorised): the largest horizontal acceleration vehicle and load can share while holding
    altitude.  ``nan`` where U1_max < M g (the pair cannot even hover)."""
    m = jnp.asarray(load_mass, dtype=jnp.result_type(float))
    u1 = jnp.asarray(u1_max, dtype=m.dtype)
    big_m = quad_mass + m
    d = u1**2 - (big_m * gravity) ** 2
    tol = 8.0 * jnp.finfo(d.dtype).eps * u1**2  # exactly at the hover limit: 0, not nan from round-off
    return jnp.where(d >= -tol, jnp.sqrt(jnp.maximum(d, 0.0)) / big_m, jnp.nan)


def thrust_for_critical_mass(m_cm, accel, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """Inverse of :func:`critical_motion_mass` in U1_max: (m_q + m_cm) sqrt(g^2 + a^2), N."""
    m = jnp.asarray(m_cm, dtype=jnp.result_type(float))
    a = jnp.asarray(accel, dtype=m.dtype)
    return (quad_mass + m) * jnp.sqrt(gravity**2 + a**2)


def hover_limit(u1_max, quad_mass=TABLE1["quad_mass"], gravity=GRAVITY):
    """Heaviest load the thrust limit can hold in hover, U1_max/g - m_q, kg (= m_cm at a = 0)."""
    return lift_limit(jnp.asarray(u1_max, dtype=jnp.result_type(float)), quad_mass, gravity)
