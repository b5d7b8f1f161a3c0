"""A library of reference missions beyond the paper's square: circle, lemniscate (figure-8), minimum-snap
polynomials through waypoints (a 3-D climb or descent is one of them) and sampled trajectories read from a
CSV.  World frame z up, SI units, yaw in rad.

Every mission is a NamedTuple of array leaves, so a batch of missions of one kind (one static shape) is a
``vmap``, and its parameters can be differentiated; :func:`mission_reference` evaluates any of them (and the
square, :class:`quadload_jax.missions.square.Mission`) at time t, traceable.

* :class:`Orbit` (``circle``, ``lemniscate``): a closed curve flown ``laps`` times.  The path parameter
  (phase, rad) follows a rest-to-rest time warp: the phase rate rises from 0 to 2 pi / period over
  ``ramp_time`` s with a smoothstep (3u^2 - 2u^3) rate profile, cruises, and falls back the same way, so
  position, velocity and acceleration are continuous and the mission starts and ends in hover.  Circle:
  start + R (cos phi - 1, sin phi, 0), radius R through ``start`` with its centre R along -x, flown
  counter-clockwise seen from above (first towards +y); lemniscate of Gerono: start + (A sin phi,
  (A/2) sin 2 phi, 0), a figure-8 centred on ``start``.
* :class:`Polynomial`: piecewise degree-7 polynomials per axis (``coeffs`` (n_seg, 3, 8), ``knots``
  (n_seg + 1,) s), e.g. the minimum-snap path through waypoints of :func:`min_snap` (rest-to-rest, continuous
  to the 6th derivative at interior waypoints); :mod:`quadload_jax.missions.polynomial`, re-exported here.
* :class:`Sampled`: (t, pos, vel, acc) samples, linearly interpolated (``waypoints`` CSVs of sampled
  trajectories).

A settle hover of ``settle_time`` s at the start comes first, and a hover of ``hover_time`` s at the end.

Yaw: a constant (``yaw`` rad; a sampled path's per sample), or a :class:`~quadload_jax.heading.Heading`
(``yaw="heading"``): the yaw follows the heading of the horizontal reference velocity, continuous and held
at rest (an orbit's in closed form, the tangent of its curve; :mod:`quadload_jax.heading`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .heading import Heading, heading_yaw, is_heading
from .polynomial import (DEGREE, Polynomial, allocate_times, min_snap, polynomial_mission,  # noqa: F401
                         polynomial_reference, snap_optimal)  # (the polynomial missions, re-exported)
from .square import Mission, Reference, edge_duration, peak_acceleration as square_peak, reference as square_reference


class Orbit(NamedTuple):
    """A circle (``shape = 0``) or a lemniscate of Gerono (``shape = 1``) flown ``laps`` times.

    Attributes (all arrays):
      start: where the vehicle hovers at t = 0 and ends, world, m, (3,).
      size: circle radius R, or the lemniscate's half-width A (its half-height A / 2), m, ().
      period: one lap at cruise rate, s, ().  laps: laps at cruise rate (the ramps add half a lap's time
        each at half the rate), ().  ramp_time: duration of the rate ramp-up (and -down), s, ().
      shape: 0 circle, 1 lemniscate (float leaf; a batch holds one shape).  yaw: constant yaw, rad, (), or
        ``Heading()``: the yaw follows the tangent (circle: phi + pi/2; lemniscate: the continuous angle of
        (cos phi, cos 2 phi)), so it holds the first and last motion's heading in the hovers.
      settle_time: hover before, s, ().  hover_time: hover after, s, ().
    """

    start: jnp.ndarray
    size: jnp.ndarray
    period: jnp.ndarray
    laps: jnp.ndarray
    ramp_time: jnp.ndarray
    shape: jnp.ndarray
    yaw: jnp.ndarray
    settle_time: jnp.ndarray
    hover_time: jnp.ndarray


class Sampled(NamedTuple):
    """Sampled reference: ``t`` (n,) s ascending from 0, ``pos``/``vel``/``acc`` (n, 3) world, linear in
    between, held at the last sample after it; ``yaw`` rad (n,) or a :class:`~quadload_jax.heading.Heading`;
    ``settle_time`` s before t = 0."""

    t: jnp.ndarray
    pos: jnp.ndarray
    vel: jnp.ndarray
    acc: jnp.ndarray
    yaw: jnp.ndarray
    settle_time: jnp.ndarray


# ---------------------------------------------------------------------------------------------------------
# Orbits


def orbit(kind: str = "circle", size: float = 1.0, period: float = 8.0, laps: float = 2.0,
          ramp_time: float | None = None, start=(0.0, 0.0, 1.5), yaw: float | str = 0.0, settle_time: float = 0.0,
          hover_time: float = 10.0, dtype=None) -> Orbit:
    """A circle or lemniscate mission (class docstring); ``ramp_time`` default: one period; ``yaw`` rad or
    ``'heading'``.  ValueError for a non-positive size, period or ramp, negative laps or hovers."""
    if kind not in ("circle", "lemniscate"):
        raise ValueError(f"orbit kind must be circle or lemniscate, got {kind!r}")
    ramp_time = float(period) if ramp_time is None else ramp_time
    for name, v in (("radius" if kind == "circle" else "size", size), ("period", period), ("ramp", ramp_time)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{kind}: {name} must be positive and finite, got {v}")
    for name, v in (("laps", laps), ("settle_time", settle_time), ("hover_time", hover_time)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{kind}: {name} must be >= 0 and finite, got {v}")
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return Orbit(f(start), f(size), f(period), f(laps), f(ramp_time), f(0.0 if kind == "circle" else 1.0),
                 Heading() if is_heading(yaw) else f(yaw), f(settle_time), f(hover_time))


def _smoothstep_integral(u):
    """Integral of the smoothstep 3u^2 - 2u^3 from 0 to u (u in [0, 1]): u^3 - u^4 / 2."""
    return u**3 - 0.5 * u**4


def orbit_phase(m: Orbit, t):
    """(phi, dphi/dt, d2phi/dt2) of the orbit's time warp at mission time t (after the settle hover)."""
    w = 2.0 * jnp.pi / m.period
    tr = m.ramp_time
    tc = m.laps * m.period  # cruise duration
    t_end = 2.0 * tr + tc
    tt = jnp.clip(t, 0.0, t_end)
    # ramp up: rate w s(u), u = tt / tr
    u1 = jnp.clip(tt / tr, 0.0, 1.0)
    phi_up = w * tr * _smoothstep_integral(u1)
    rate_up = w * (3 * u1**2 - 2 * u1**3)
    acc_up = w * (6 * u1 - 6 * u1**2) / tr
    phi_r = w * tr * 0.5  # phase covered by one ramp
    # cruise
    phi_c = phi_r + w * (tt - tr)
    # ramp down: mirror
    u3 = jnp.clip((t_end - tt) / tr, 0.0, 1.0)
    phi_dn = 2.0 * phi_r + w * tc - w * tr * _smoothstep_integral(u3)
    rate_dn = w * (3 * u3**2 - 2 * u3**3)
    acc_dn = -w * (6 * u3 - 6 * u3**2) / tr
    up, down = tt < tr, tt > tr + tc
    phi = jnp.where(up, phi_up, jnp.where(down, phi_dn, phi_c))
    rate = jnp.where(up, rate_up, jnp.where(down, rate_dn, w))
    acc = jnp.where(up, acc_up, jnp.where(down, acc_dn, 0.0))
    inside = (t >= 0.0) & (t <= t_end)
    return phi, jnp.where(inside, rate, 0.0), jnp.where(inside, acc, 0.0)


def _orbit_curve(m: Orbit, phi):
    """Offset from ``start`` and its first two derivatives in phi, (3,) each."""
    r = m.size
    s, c = jnp.sin(phi), jnp.cos(phi)
    s2, c2 = jnp.sin(2 * phi), jnp.cos(2 * phi)
    z = jnp.zeros_like(phi)
    circle = (jnp.stack([r * (c - 1.0), r * s, z]), jnp.stack([-r * s, r * c, z]), jnp.stack([-r * c, -r * s, z]))
    lem = (jnp.stack([r * s, 0.5 * r * s2, z]), jnp.stack([r * c, r * c2, z]), jnp.stack([-r * s, -2 * r * s2, z]))
    pick = m.shape > 0.5
    return tuple(jnp.where(pick, b, a) for a, b in zip(circle, lem))


def _orbit_heading(m: Orbit, phi):
    """Direction of the tangent d(offset)/d(phi), rad, continuous in phi: the circle's phi + pi/2; the
    lemniscate's tangent (cos phi, cos 2 phi) never points along +y (cos phi = 0 gives cos 2 phi = -1), so
    its angle measured with the cut of atan2 turned to +y is continuous: atan2(cos phi, -cos 2 phi) - pi/2,
    within [-5 pi/4, pi/4] (the figure-8's tangent turns back: no net turn per lap)."""
    lem = jnp.arctan2(jnp.cos(phi), -jnp.cos(2 * phi)) - 0.5 * jnp.pi
    return jnp.where(m.shape > 0.5, lem, phi + 0.5 * jnp.pi)


def orbit_reference(m: Orbit, t) -> Reference:
    """Reference of an :class:`Orbit` at time t s (traceable)."""
    phi, dphi, ddphi = orbit_phase(m, t - m.settle_time)
    p, dp, ddp = _orbit_curve(m, phi)
    yaw = _orbit_heading(m, phi) if isinstance(m.yaw, Heading) else m.yaw
    return Reference(pos=m.start + p, vel=dp * dphi, acc=ddp * dphi**2 + dp * ddphi, yaw=yaw)


# ---------------------------------------------------------------------------------------------------------
# Sampled


def sampled_reference(m: Sampled, t) -> Reference:
    """Reference of a :class:`Sampled` mission at time t s (linear interpolation, held at the ends)."""
    tm = t - m.settle_time

    def interp(y):
        return jnp.stack([jnp.interp(tm, m.t, y[:, i]) for i in range(y.shape[1])])

    vel = interp(m.vel)
    yaw = heading_yaw(m.yaw, tm, vel) if isinstance(m.yaw, Heading) else jnp.interp(tm, m.t, m.yaw)
    return Reference(pos=interp(m.pos), vel=vel, acc=interp(m.acc), yaw=yaw)


# ---------------------------------------------------------------------------------------------------------
# Any mission


def mission_reference(mission, t) -> Reference:
    """Reference of any mission (the square :class:`~quadload_jax.missions.square.Mission`, :class:`Orbit`,
    :class:`Polynomial`, :class:`Sampled`) at time t s; dispatch on the (static) type."""
    if isinstance(mission, Mission):
        return square_reference(mission, t)
    if isinstance(mission, Orbit):
        return orbit_reference(mission, t)
    if isinstance(mission, Polynomial):
        return polynomial_reference(mission, t)
    if isinstance(mission, Sampled):
        return sampled_reference(mission, t)
    raise TypeError(f"not a mission: {type(mission).__name__}")


#: :func:`mission_reference` compiled as one program: a mission's start evaluated outside a trace (a command's
#: setup) costs one small compile instead of one per operation (~30 for the square)
_reference_program = jax.jit(mission_reference)


def start_yaw(mission):
    """The reference yaw at t = 0, rad (0 for the paper's square; a heading mission's first direction)."""
    return _reference_program(mission, jnp.zeros((), _dtype(mission))).yaw


def start_point(mission):
    """Where the mission starts (hover point at t = 0), world, m, (3,)."""
    if isinstance(mission, (Mission, Orbit)):
        return mission.start
    return _reference_program(mission, jnp.zeros((), _dtype(mission))).pos


def _on_host(tree):
    """``tree`` with NumPy leaves: a formula of a few operators evaluated on concrete values outside a trace
    in NumPy (the same IEEE arithmetic), not as one compiled program per operation."""
    return jax.tree_util.tree_map(np.asarray, tree)


def _dtype(mission):
    return jnp.asarray(mission.settle_time).dtype


def total_duration(mission) -> float:
    """The mission's length with its hovers, s (concrete)."""
    from .square import mission_duration

    if isinstance(mission, Mission):
        return mission_duration(mission)
    if isinstance(mission, Orbit):
        return float(mission.settle_time + 2 * mission.ramp_time + mission.laps * mission.period
                     + mission.hover_time)
    if isinstance(mission, Polynomial):
        return float(mission.settle_time + mission.knots[-1] + mission.hover_time)
    return float(mission.settle_time + mission.t[-1])


def phase_times(mission) -> np.ndarray:
    """Times (s, ascending) where the reference's acceleration profile changes character: the orbit's ramp
    starts and ends, the polynomial's waypoints, the sampled mission's start and end (for the metrics'
    windows)."""
    settle = float(mission.settle_time)
    if isinstance(mission, Orbit):
        tr, tc = float(mission.ramp_time), float(mission.laps * mission.period)
        return settle + np.array([0.0, tr, tr + tc, 2 * tr + tc])
    if isinstance(mission, Polynomial):
        return settle + np.asarray(mission.knots, float)
    return settle + np.array([0.0, float(mission.t[-1])])


def peak_specific_thrust(mission, n: int = 4001) -> float:
    """max_t |a_ref(t) + g e_z| over the mission, m/s^2: the thrust per kg of vehicle and load the reference
    demands at its worst instant (for a reachability check; NaN where the reference is not finite).  Exact
    for the square (+-a along each edge) and a sampled path (linear between its samples, so the peak is at
    one); a polynomial's at ``n // 8`` instants over each segment, an orbit's at ``n`` over the mission."""
    with np.errstate(all="ignore"):
        if isinstance(mission, Mission):
            a = float(square_peak(_on_host(mission))) * np.asarray(mission.directions, float)
            acc = np.concatenate([a, -a, np.zeros((1, 3))])
        elif isinstance(mission, Sampled):
            acc = np.asarray(mission.acc, float)
        elif isinstance(mission, Polynomial):  # d2/dtau2 of sum_i c_i tau^i, NumPy float64
            c, i = np.asarray(mission.coeffs, float), np.arange(2, DEGREE + 1)
            tau = np.diff(np.asarray(mission.knots, float))[:, None] * np.linspace(0.0, 1.0, max(n // 8, 2))
            acc = np.einsum("naj,nkj->nka", c[:, :, 2:] * (i * (i - 1)), tau[..., None] ** (i - 2)).reshape(-1, 3)
        else:
            acc = reference_samples(mission, n)[2]
        need = np.sqrt(acc[:, 0] ** 2 + acc[:, 1] ** 2 + (acc[:, 2] + 9.81) ** 2)
    return float(np.max(need)) if np.all(np.isfinite(need)) else math.nan


def scale_mission(mission, k):
    """``mission`` with its displacements about the start multiplied by ``k`` (timing unchanged), so its
    velocities and accelerations scale by ``k`` too: the square's edge length, an orbit's size, a polynomial's
    or sampled trajectory's offsets from its first point.  Traceable in ``k`` (vmap over an array of scales
    gives a batch of missions of one kind)."""
    k = jnp.asarray(k, _dtype(mission))
    if isinstance(mission, Mission):
        return mission._replace(edge_length=mission.edge_length * k)
    if isinstance(mission, Orbit):
        return mission._replace(size=mission.size * k)
    if isinstance(mission.yaw, Heading):  # the heading is unchanged; the speed scale of its blend scales
        mission = mission._replace(yaw=mission.yaw._replace(speed=k * mission.yaw.speed))
    if isinstance(mission, Polynomial):
        start = mission.coeffs[0, :, 0]
        c0 = start + k * (mission.coeffs[:, :, 0] - start)
        return mission._replace(coeffs=jnp.concatenate([c0[..., None], k * mission.coeffs[:, :, 1:]], axis=-1))
    p0 = mission.pos[0]
    return mission._replace(pos=p0 + k * (mission.pos - p0), vel=k * mission.vel, acc=k * mission.acc)


def reference_samples(mission, n: int = 20001):
    """The reference at ``n`` instants evenly over the mission (:func:`total_duration`, hovers included):
    ``(t (n,) s, pos (n, 3) m, acc (n, 3) m/s^2)``, world frame z up, NumPy (e.g. the thrust per kg a copy
    scaled by k demands: max_t |k acc + g e_z|)."""
    ts = jnp.linspace(0.0, total_duration(mission), int(n), dtype=_dtype(mission))
    ref = _references(mission, ts)
    return np.asarray(ts, float), np.asarray(ref.pos, float), np.asarray(ref.acc, float)


#: :func:`mission_reference` at every time of an array (one compilation per kind and shape of mission).
_references = jax.jit(lambda m, ts: jax.vmap(lambda t: mission_reference(m, t))(ts))


def peak_acceleration(mission, n: int = 20001) -> float:
    """max_t |a_ref(t)| over the mission, m/s^2 (the 3-D norm of the reference acceleration, world frame,
    sampled at ``n`` instants evenly over :func:`total_duration`, hovers included; concrete).  The square's
    is its edges' 0.032 m/s^2 per m of edge exactly; an orbit's at least R (2 pi / period)^2 (the cruise).
    :func:`scale_mission` by k multiplies it by k, so k = a / peak_acceleration gives a peak of a."""
    return float(np.max(np.linalg.norm(reference_samples(mission, n)[2], axis=1)))


def motion_end(mission):
    """When the reference comes to rest for good (the start of the final hover), s from t = 0 (settle hover
    included; traceable in the mission's leaves)."""
    if isinstance(mission, Mission):
        return mission.settle_time + mission.directions.shape[0] * edge_duration(mission)
    if isinstance(mission, Orbit):
        return mission.settle_time + 2.0 * mission.ramp_time + mission.laps * mission.period
    if isinstance(mission, Polynomial):
        return mission.settle_time + mission.knots[-1]
    return mission.settle_time + mission.t[-1]
