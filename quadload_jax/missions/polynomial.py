"""Piecewise polynomial missions: degree-7 pieces per axis through waypoints, the minimum-snap path of
:func:`min_snap` (rest-to-rest, continuous to the 6th derivative at interior waypoints), its segment times
and its reference at time t (traceable).  World frame z up, SI units, yaw in rad or a
:class:`~quadload_jax.missions.heading.Heading`.  The other missions, and what every mission answers:
:mod:`quadload_jax.missions.library`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .heading import Heading, heading_knots, heading_yaw, is_heading
from .square import Reference

#: Degree of each segment (8 coefficients).
DEGREE = 7


class Polynomial(NamedTuple):
    """Piecewise polynomial reference: ``coeffs`` (n_seg, 3, 8) in powers of the local time (c0 + c1 tau +
    ... + c7 tau^7, tau s from the segment's start), ``knots`` (n_seg + 1,) s from the end of the settle
    hover (knots[0] = 0), ``yaw`` rad () or a :class:`~quadload_jax.heading.Heading`, ``settle_time`` s,
    ``hover_time`` s (after the last knot)."""

    coeffs: jnp.ndarray
    knots: jnp.ndarray
    yaw: jnp.ndarray
    settle_time: jnp.ndarray
    hover_time: jnp.ndarray


def _derivative_row(k: int, tau: float, n: int = DEGREE + 1) -> np.ndarray:
    """Row r with r @ c = the k-th derivative at tau of sum_i c_i tau^i."""
    row = np.zeros(n)
    for i in range(k, n):
        row[i] = math.factorial(i) / math.factorial(i - k) * tau ** (i - k)
    return row


def _snap_cost(T: float, n: int = DEGREE + 1) -> np.ndarray:
    """Q with c^T Q c = integral_0^T (d^4 p / dt^4)^2 dt."""
    q = np.zeros((n, n))
    for i in range(4, n):
        for j in range(4, n):
            ci = math.factorial(i) / math.factorial(i - 4)
            cj = math.factorial(j) / math.factorial(j - 4)
            q[i, j] = ci * cj * T ** (i + j - 7) / (i + j - 7)
    return q


def _constraints(n: int, T: np.ndarray, continuity: int):
    """Rows and right-hand-side waypoint indices (-1: zero) of a rest-to-rest path through n + 1 waypoints:
    positions at every segment's ends, velocity, acceleration and jerk zero at both ends, derivatives 1 ..
    ``continuity`` continuous at the interior waypoints."""
    m = DEGREE + 1
    N = n * m
    rows, idx = [], []

    def row(seg, k, tau):
        r = np.zeros(N)
        r[seg * m:(seg + 1) * m] = _derivative_row(k, tau)
        return r

    for k in (1, 2, 3):
        rows.append(row(0, k, 0.0)); idx.append(-1)  # noqa: E702
        rows.append(row(n - 1, k, T[-1])); idx.append(-1)  # noqa: E702
    for s in range(n):
        rows.append(row(s, 0, 0.0)); idx.append(s)  # noqa: E702
        rows.append(row(s, 0, T[s])); idx.append(s + 1)  # noqa: E702
        if s < n - 1:
            for k in range(1, continuity + 1):
                rows.append(row(s, k, T[s]) - row(s + 1, k, 0.0)); idx.append(-1)  # noqa: E702
    return np.array(rows), np.array(idx)


def snap_optimal(waypoints, durations, continuity: int = 3) -> np.ndarray:
    """The least-snap path (integral of |d^4 p/dt^4|^2) through ``waypoints`` with segment ``durations``
    among degree-7 pieces continuous to the ``continuity``-th derivative, rest-to-rest: the equality-
    constrained quadratic programme solved by its KKT system (NumPy float64).  coeffs (n, 3, 8)."""
    wp = np.asarray(waypoints, float)
    T = np.asarray(durations, float).ravel()
    n, m = T.size, DEGREE + 1
    A, idx = _constraints(n, T, continuity)
    Q = np.zeros((n * m, n * m))
    for k in range(n):
        Q[k * m:(k + 1) * m, k * m:(k + 1) * m] = _snap_cost(T[k])
    kkt = np.block([[2.0 * Q, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
    out = np.zeros((n, 3, m))
    for axis in range(3):
        b = np.where(idx >= 0, wp[np.maximum(idx, 0), axis], 0.0)
        sol = np.linalg.lstsq(kkt, np.concatenate([np.zeros(n * m), b]), rcond=None)[0]
        out[:, axis, :] = sol[:n * m].reshape(n, m)
    return out


def min_snap(waypoints, durations) -> np.ndarray:
    """Minimum-snap coefficients through ``waypoints`` (n + 1, 3) m with segment ``durations`` (n,) s,
    rest-to-rest (velocity, acceleration and jerk zero at both ends).  With the interior derivatives free,
    the minimiser of the snap integral satisfies p^(8) = 0 on every segment and is continuous to the 6th
    derivative at the waypoints (the Euler-Lagrange conditions): the clamped C^6 septic spline, which these
    conditions determine uniquely; solved as that square linear system (NumPy float64).  Equal to
    :func:`snap_optimal` with ``continuity=3`` (tested).  Returns coeffs (n, 3, 8)."""
    wp = np.asarray(waypoints, float)
    T = np.asarray(durations, float).ravel()
    n = T.size
    if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] != n + 1:
        raise ValueError("waypoints must be (n + 1, 3) for n segment durations")
    if not np.all(np.isfinite(T)) or np.any(T <= 0):
        raise ValueError("segment durations must be positive and finite")
    A, idx = _constraints(n, T, 6)
    out = np.zeros((n, 3, DEGREE + 1))
    for axis in range(3):
        b = np.where(idx >= 0, wp[np.maximum(idx, 0), axis], 0.0)
        out[:, axis, :] = np.linalg.solve(A, b).reshape(n, DEGREE + 1)
    return out


def allocate_times(waypoints, speed: float, min_time: float = 1.0) -> np.ndarray:
    """Segment durations for ``waypoints`` (n + 1, 3): distance / ``speed`` m/s, stretched for the rest-to-
    rest ends (x 1.5 on the first and last segment), at least ``min_time`` s each."""
    wp = np.asarray(waypoints, float)
    d = np.linalg.norm(np.diff(wp, axis=0), axis=1)
    T = np.maximum(d / float(speed), float(min_time))
    T[0] *= 1.5
    T[-1] *= 1.5
    return T


def polynomial_mission(waypoints, durations=None, speed: float = 1.0, yaw: float | str = 0.0,
                       settle_time: float = 0.0, hover_time: float = 10.0, dtype=None) -> Polynomial:
    """The minimum-snap :class:`Polynomial` through ``waypoints`` (n + 1, 3) m, the segment ``durations``
    (s) given or allocated from ``speed`` (:func:`allocate_times`); ``yaw`` rad, or ``'heading'``
    (:func:`~quadload_jax.heading.heading_knots`; ValueError for a path without horizontal motion)."""
    wp = np.asarray(waypoints, float)
    if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2 or not np.all(np.isfinite(wp)):
        raise ValueError("waypoints must be at least two finite (x, y, z) points")
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive and finite, got {speed}")
    T = allocate_times(wp, speed) if durations is None else np.asarray(durations, float)
    coeffs = min_snap(wp, T)
    knots = np.concatenate([[0.0], np.cumsum(T)])
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    if is_heading(yaw):
        yaw = heading_knots(lambda t: _poly_velocity(coeffs, knots, t), knots[-1], times=knots, dtype=dtype)
    return Polynomial(f(coeffs), f(knots), yaw if isinstance(yaw, Heading) else f(yaw), f(settle_time),
                      f(hover_time))


def _poly_velocity(coeffs: np.ndarray, knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Horizontal velocity (len(t), 2) m/s of the piecewise polynomial at times t in [0, knots[-1]] (NumPy)."""
    k = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, coeffs.shape[0] - 1)
    tau = t - knots[k]
    c = coeffs[k][:, :2, 1:] * np.arange(1, DEGREE + 1)  # (len(t), 2, 7): derivative's coefficients
    return np.sum(c * tau[:, None, None] ** np.arange(DEGREE), axis=-1)


def polynomial_reference(m: Polynomial, t) -> Reference:
    """Reference of a :class:`Polynomial` at time t s (traceable; hover at the ends)."""
    tm = t - m.settle_time
    n = m.coeffs.shape[0]
    tt = jnp.clip(tm, 0.0, m.knots[-1])
    k = jnp.clip(jnp.searchsorted(m.knots, tt, side="right") - 1, 0, n - 1)
    tau = tt - m.knots[k]
    c = m.coeffs[k]  # (3, 8)
    powers = jnp.arange(DEGREE + 1, dtype=c.dtype)

    def horner(a):  # sum_i a[:, i] tau^i (no tau ** 0, whose derivative at tau = 0 is 0 * inf)
        out = a[:, -1]
        for i in range(a.shape[1] - 2, -1, -1):
            out = out * tau + a[:, i]
        return out

    pos = horner(c)
    d1 = horner(c[:, 1:] * powers[1:])
    d2 = horner(c[:, 2:] * (powers[2:] * (powers[2:] - 1)))
    inside = (tm >= 0.0) & (tm <= m.knots[-1])
    vel = jnp.where(inside, d1, 0.0)
    yaw = heading_yaw(m.yaw, tm, vel) if isinstance(m.yaw, Heading) else m.yaw
    return Reference(pos=pos, vel=vel, acc=jnp.where(inside, d2, 0.0), yaw=yaw)
