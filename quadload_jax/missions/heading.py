"""A reference yaw that follows the heading of the horizontal reference velocity (``yaw=heading`` in a
mission spec): psi(t) = atan2(v_y, v_x), unwrapped (continuous, no 2 pi jumps), world frame z up, rad.

An orbit's heading is the tangent of its curve, in closed form (:mod:`quadload_jax.missions`); a
polynomial or sampled path carries a :class:`Heading`: knots of its unwrapped heading, found once from
fine float64 samples of its velocity (:func:`heading_knots`), and at run time (:func:`heading_yaw`, traceable)

    psi(t) = psi_k(t) + w(|v_xy|) atan2(e_k x v, e_k . v),     e_k = (cos psi_k, sin psi_k),

psi_k the knots' linear interpolation (held before the first and after the last): within 0.3 rad of the
heading wherever the path moves, so the correction's atan2 stays far from its cut and psi is exactly
atan2(v_y, v_x) mod 2 pi wherever w = 1.  The weight w rises (smoothstep in |v_xy|^2) from 0 at
:data:`LOW` to 1 at :data:`HIGH` of the path's peak horizontal speed: at rest and through a stop (a
reversal) the yaw is psi_k, which holds the heading of the first motion before it, the last after it, and
turns linearly across a stop, so the yaw is continuous and finite everywhere, gradients included (no
square root or atan2 is evaluated at v = 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

#: Fractions of the peak horizontal speed: below LOW the yaw is the knots' interpolation, above HIGH the
#: exact heading of the velocity (a smoothstep blend in between).
LOW, HIGH = 0.0025, 0.005
#: Largest heading change between two knots, rad (the interpolation is within this of the heading).
KNOT_STEP = 0.2
#: Largest heading change between two fine samples the knots are found from, rad (refined until met).
SAMPLE_STEP = 0.05


class Heading(NamedTuple):
    """The yaw follows the heading of the horizontal reference velocity.

    All None (an orbit): the heading of its curve's tangent, in closed form.  Otherwise (a polynomial or
    sampled path):
      t: (K,) s, mission time of the knots (from the end of the settle hover), ascending.
      angle: (K,) rad, the unwrapped heading at the knots.
      speed: () m/s, the path's peak horizontal speed (the blend's scale; scaled with the mission).
    """

    t: jnp.ndarray | None = None
    angle: jnp.ndarray | None = None
    speed: jnp.ndarray | None = None


def is_heading(yaw) -> bool:
    """A mission's ``yaw`` argument asks for the heading: the string ``'heading'`` (any case, spaces around);
    an angle (rad) is not.  ValueError for another string."""
    if isinstance(yaw, str) and yaw.strip().lower() != "heading":
        raise ValueError(f"yaw must be an angle (rad) or 'heading', got {yaw!r}")
    return isinstance(yaw, str)


def _moving_headings(t, v):
    """Indices of the samples moving faster than LOW x peak, their unwrapped headings, the peak speed."""
    s = np.hypot(v[:, 0], v[:, 1])
    peak = float(s.max()) if s.size else 0.0
    idx = np.nonzero(s >= LOW * peak)[0]
    return idx, np.unwrap(np.arctan2(v[idx, 1], v[idx, 0])), peak


def heading_knots(vel_xy, t_end: float, times=(), n: int = 4001, max_n: int = 1_000_000, dtype=None) -> Heading:
    """The :class:`Heading` of a path whose horizontal velocity (m/s, world) at mission times t (NumPy
    array, s) is ``vel_xy(t)`` -> (len(t), 2), over [0, ``t_end``] s (NumPy float64).

    The velocity is sampled at ``n`` instants (and at ``times``, e.g. a sampled path's own), refined by
    halving the intervals until the heading turns by at most :data:`SAMPLE_STEP` between two consecutive
    moving samples; the knots are the first and last moving samples, those on either side of a stop, and
    those on either side of every change of the heading by :data:`KNOT_STEP`.  ValueError (one line) for a
    path without horizontal motion, or one that turns too fast to sample."""
    t = np.union1d(np.linspace(0.0, float(t_end), int(n)), np.asarray(times, float))
    while True:
        v = np.asarray(vel_xy(t), float)
        idx, h, peak = _moving_headings(t, v)
        if not (np.isfinite(peak) and peak > 1e-6):
            raise ValueError("yaw=heading needs horizontal motion (the path's horizontal speed is zero)")
        adjacent = np.diff(idx) == 1
        turn = float(np.max(np.abs(np.diff(h))[adjacent], initial=0.0))
        if turn <= SAMPLE_STEP or t.size >= max_n:
            break
        t = np.union1d(t, 0.5 * (t[1:] + t[:-1]))
    if turn > 0.5:
        raise ValueError(f"yaw=heading: the path's heading turns by {turn:.2g} rad within {t_end / t.size:.2g} s "
                         "at speed: too fast to follow")
    bins = np.floor((h - h[0]) / KNOT_STEP)
    change = np.nonzero(np.diff(bins) != 0)[0]
    gap = np.nonzero(~adjacent)[0]
    keep = np.unique(np.concatenate([[0, idx.size - 1], change, change + 1, gap, gap + 1]).astype(int))
    f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
    return Heading(f(t[idx[keep]]), f(h[keep]), f(peak))


def sampled_heading(t, vel, dtype=None) -> Heading:
    """The :class:`Heading` of sampled velocities ``vel`` (n, 3) m/s at times ``t`` (n,) s, linear in
    between (as :func:`quadload_jax.missions.sampled_reference` interpolates them; NumPy)."""
    t, vel = np.asarray(t, float), np.asarray(vel, float)
    return heading_knots(lambda s: np.stack([np.interp(s, t, vel[:, i]) for i in (0, 1)], axis=1), t[-1],
                         times=t, dtype=dtype)


def heading_yaw(h: Heading, tm, vel):
    """Yaw (rad, ()) following the heading of the horizontal velocity ``vel`` (3,) m/s at mission time
    ``tm`` s (module docstring; traceable, finite derivatives everywhere)."""
    ref = jnp.interp(tm, h.t, h.angle)
    c, s = jnp.cos(ref), jnp.sin(ref)
    vx, vy = vel[0], vel[1]
    s2 = vx * vx + vy * vy
    lo2, hi2 = (LOW * h.speed) ** 2, (HIGH * h.speed) ** 2
    u = jnp.clip((s2 - lo2) / (hi2 - lo2), 0.0, 1.0)
    moving = s2 > lo2
    corr = jnp.arctan2(jnp.where(moving, c * vy - s * vx, 0.0), jnp.where(moving, c * vx + s * vy, 1.0))
    return ref + u * u * (3.0 - 2.0 * u) * corr
