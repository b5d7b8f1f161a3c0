"""Dryden turbulence (MIL-F-8785C, MIL-HDBK-1797): a seeded filtered-noise wind process of world-frame
velocities (world x, y horizontal, **z up**; SI units), part of :class:`quadload_jax.model.wind.Wind`.

The turbulence has a state (:class:`TurbulenceState`) that a rollout carries through its ``lax.scan``:
:func:`turbulence_init` draws it from the stationary distribution, :func:`turbulence_step` advances it by
``dt`` with one ``jax.random.normal`` draw, :func:`turbulence_velocity` gives the world-frame gust velocity.
:func:`dryden_low_altitude` gives the filters' intensities and scale lengths.  Every ``wind`` argument is a
:class:`~quadload_jax.model.wind.Wind` (its ``mean`` and ``turb_*`` leaves are read).

Turbulence frame.  u is along the horizontal mean wind (world +x when the horizontal mean wind is 0), v is
horizontal and 90 deg to the left of u (e_z x u), w is vertical (world +z).  The airspeed in the forming
filters is V = max(|mean|, airspeed_min): a hovering vehicle's airspeed is the mean wind speed, which may be
0.  Steps and gusts change neither the frame nor V.

Forming filters (time constants T = L / V)::

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + T_u s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) T_v s) / (1 + T_v s)^2      (w: the same with L_w)

with stationary variances sigma_u^2, sigma_v^2, sigma_w^2 and autocorrelations exp(-r) (u) and
exp(-r)(1 - r/2) (v, w), r = tau / T.

Discretisation (exact: the sampled process has the continuous process's covariance at every lag, for any
``dt``).  The state is dimensionless with unit-variance scaling, so sigma only multiplies the output: zero
sigma gives exactly zero turbulence, also in gradients.

* u: first-order Gauss-Markov x' = a x + sqrt(1 - a^2) n, a = exp(-h), h = dt / T_u.
* v, w: the double pole as a cascade z1' = p (-z1 + sqrt(2/p) n(t)), z2' = p (z1 - z2), p = 1/T, output
  sqrt(3/2) (z1 + (1/sqrt(3) - 1) z2), whose transfer function is the (1 + sqrt(3) T s)/(1 + T s)^2 above
  and whose stationary covariance is P = [[1, 1/2], [1/2, 1/2]] (output variance 1).  The transition is
  exp(A dt) = exp(-h) [[1, 0], [h, 1]] in closed form; the discrete noise covariance
  Q = 2 int_0^h exp(-2s) [[1, s], [s, s^2]] ds = [[P1(x), P2(x)/2], [P2(x)/2, P3(x)/2]], x = 2h, with
  P_n the regularised lower incomplete gamma function (a power series for x < 1, the closed form above,
  so no cancellation in float32), and its Cholesky factor in closed form.  Q = P - Phi P Phi^T, so the
  stationary distribution is preserved exactly.

All functions are pure and unjitted; :class:`TurbulenceState` has array leaves only, so a batch is a
``vmap`` and every leaf can be differentiated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import draws
from ..numerics import computed_once

FT = 0.3048  #: one foot, m
KNOT = 1852.0 / 3600.0  #: one knot, m/s

#: MIL-F-8785C wind speed at 20 ft (W20) for light, moderate and severe turbulence: 15, 30, 45 kn, m/s.
W20_LIGHT = 15.0 * KNOT
W20_MODERATE = 30.0 * KNOT
W20_SEVERE = 45.0 * KNOT
W20_LEVELS = {"light": W20_LIGHT, "moderate": W20_MODERATE, "severe": W20_SEVERE}

#: Altitude of the ``dryden:`` terms of :func:`quadload_jax.model.wind_spec.parse_wind`: the paper's 1.5 m hover height, m.
DRYDEN_ALTITUDE = 1.5
DEFAULT_AIRSPEED_MIN = 1.0  #: default floor on V in the forming filters, m/s
_LOW_ALT_MIN_FT, _LOW_ALT_MAX_FT = 10.0, 1000.0


class TurbulenceState(NamedTuple):
    """Dimensionless Dryden filter states (unit-variance scaling; the output is sigma times them).

    Attributes:
      u: first-order state of the longitudinal channel, ().
      v: cascade states (z1, z2) of the lateral channel, (2,).
      w: cascade states (z1, z2) of the vertical channel, (2,).
    """

    u: jnp.ndarray
    v: jnp.ndarray
    w: jnp.ndarray


def dryden_low_altitude(altitude_m, wind_speed_20ft) -> dict:
    """MIL-F-8785C (MIL-HDBK-1797) low-altitude Dryden parameters, for h < 1000 ft.

    With h the altitude in ft and W20 the wind speed at 20 ft: L_w = h, L_u = L_v = h / (0.177 +
    0.000823 h)^1.2 (ft, returned in m); sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 +
    0.000823 h)^0.4 (the unit of W20).  h is clamped to >= 10 ft (the height of the W20 reference is 20 ft
    and the scale lengths vanish at the ground; evaluating no lower than 10 ft is the usual practice, so a
    hovering vehicle at 1.5 m sees the 10 ft values); at 1.5 m this gives
    L_u = L_v = 23.0 m, L_w = 3.05 m.  (MIL-HDBK-1797 writes the lateral filter with 2 L_v and L_u = 2 L_v;
    the forms of this module are MIL-F-8785C's, with L_v = L_u.)

    Args:
      altitude_m: altitude above ground, m (0 <= h <= 304.8 m; floats, NumPy or JAX arrays).
      wind_speed_20ft: W20, m/s (>= 0); :data:`W20_LIGHT`, :data:`W20_MODERATE`, :data:`W20_SEVERE`.

    Returns:
      ``dict(sigma=(..., 3) m/s, length=(..., 3) m)`` for (u, v, w): NumPy float64 for Python/NumPy inputs
      (usable as :func:`~quadload_jax.model.wind.make_wind`'s ``turbulence``), JAX arrays (traceable) for JAX
      inputs.

    Raises:
      ValueError: for concrete inputs out of range (negative, non-finite, above 1000 ft).
    """
    jax_in = isinstance(altitude_m, jax.Array) or isinstance(wind_speed_20ft, jax.Array)
    xp = jnp if jax_in else np
    if not jax_in:
        h, w20 = np.asarray(altitude_m, dtype=float), np.asarray(wind_speed_20ft, dtype=float)
        if not (np.all(np.isfinite(h)) and np.all(h >= 0) and np.all(h <= _LOW_ALT_MAX_FT * FT)):
            raise ValueError(f"low-altitude Dryden needs 0 <= altitude <= {_LOW_ALT_MAX_FT * FT:g} m, "
                             f"got {altitude_m!r}")
        if not (np.all(np.isfinite(w20)) and np.all(w20 >= 0)):
            raise ValueError(f"wind speed at 20 ft must be finite and >= 0 m/s, got {wind_speed_20ft!r}")
    else:
        h, w20 = jnp.asarray(altitude_m), jnp.asarray(wind_speed_20ft)
    h_ft = xp.clip(h / FT, _LOW_ALT_MIN_FT, _LOW_ALT_MAX_FT)
    base = 0.177 + 0.000823 * h_ft
    l_uv = h_ft / base**1.2 * FT
    sigma_w = 0.1 * w20 * xp.ones_like(h_ft)
    sigma_uv = sigma_w / base**0.4
    return dict(sigma=xp.stack([sigma_uv, sigma_uv, sigma_w], axis=-1),
                length=xp.stack([l_uv, l_uv, h_ft * FT], axis=-1))


def safe_norm(v, floor=0.0):
    """|v| over the last axis, ``max(|v|, floor)``, with a finite derivative everywhere (zero, not NaN,
    at v = 0 with the default floor 0)."""
    sq = jnp.sum(v**2, axis=-1)
    pos = sq > floor**2
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), floor)


def horizontal_direction(mean):
    """Unit vector along the horizontal part of ``mean`` (world +x when it is 0), (3,); safe gradients."""
    horiz = mean * jnp.array([1.0, 1.0, 0.0], mean.dtype)
    n = safe_norm(horiz)
    pos = n > 0
    ex = jnp.array([1.0, 0.0, 0.0], mean.dtype)
    return jnp.where(pos, horiz / jnp.where(pos, n, 1.0), ex)


def turbulence_frame(wind):
    """Rotation from the turbulence frame (u, v, w) to the world frame, (3, 3): columns are u_hat (along
    the horizontal mean wind, or +x), v_hat = e_z x u_hat, e_z."""
    u = horizontal_direction(wind.mean)
    v = jnp.stack([-u[1], u[0], jnp.zeros((), u.dtype)])
    return jnp.stack([u, v, jnp.array([0.0, 0.0, 1.0], u.dtype)], axis=1)


def airspeed(wind):
    """Airspeed V of the forming filters: max(|mean|, turb_airspeed_min), m/s, ()."""
    return jnp.maximum(safe_norm(wind.mean), wind.turb_airspeed_min)


def time_constants(wind):
    """Forming-filter time constants (T_u, T_v, T_w) = L / V, s, (3,)."""
    return wind.turb_length / airspeed(wind)


# --------------------------------------------------------------------------------------------- the filters

_C2 = 1.0 / math.sqrt(3.0) - 1.0  # output weight of z2 in the lateral/vertical cascade
_GAIN2 = math.sqrt(1.5)  # normalises the cascade output to unit variance


def _lower_gamma(n: int, x):
    """Regularised lower incomplete gamma P(n, x) = 1 - exp(-x) sum_{k<n} x^k/k!, integer n >= 1, for
    0 <= x <= 100, without cancellation: the series exp(-x) sum_{k>=n} x^k/k! (12 terms) below x = 1."""
    xs = jnp.minimum(x, 1.0)
    tail = jnp.ones_like(xs)
    for k in range(n + 12, n, -1):  # Horner: 1 + x/(n+1) (1 + x/(n+2) (...))
        tail = 1.0 + xs / k * tail
    series = jnp.exp(-xs) * xs**n / math.factorial(n) * tail
    xl = jnp.maximum(x, 1.0)
    partial = sum(xl**k / math.factorial(k) for k in range(n))
    closed = 1.0 - jnp.exp(-xl) * partial
    return jnp.where(x < 1.0, series, closed)


def cascade_factors(h):
    """Transition (a, a h) and Cholesky factor (l11, l21, l22) of the exact discrete cascade over h = dt/T."""
    x = 2.0 * jnp.minimum(h, 50.0)
    q11 = -jnp.expm1(-x)
    q12 = 0.5 * _lower_gamma(2, x)
    q22 = 0.5 * _lower_gamma(3, x)
    l11 = jnp.sqrt(q11)
    l21 = q12 / l11
    det = q11 * q22 - q12 * q12
    l22 = jnp.sqrt(jnp.maximum(det / q11, jnp.finfo(q11.dtype).tiny))
    a = jnp.exp(-h)
    return a, l11, l21, l22


def turbulence_init(wind, key) -> TurbulenceState:
    """Filter states drawn from the stationary distribution (no start-up transient): u ~ N(0, 1), each
    cascade ~ N(0, [[1, 1/2], [1/2, 1/2]]) (Cholesky [[1, 0], [1/2, 1/2]]).  Independent of the wind's
    values (only its dtype), so a batch of winds may share one key.  ``key``: a ``jax.random`` key."""
    n = jax.random.normal(key, (5,), wind.turb_sigma.dtype)
    return TurbulenceState(u=n[0], v=jnp.stack([n[1], 0.5 * (n[1] + n[2])]),
                           w=jnp.stack([n[3], 0.5 * (n[3] + n[4])]))


def turbulence_step(wind, state: TurbulenceState, key, dt: float) -> TurbulenceState:
    """Advance the Dryden filters by ``dt`` s (a static Python float > 0) with one normal draw (5,) from
    ``key`` (a ``jax.random`` key; :func:`turbulence_gust_step`); exact for any dt (module docstring),
    differentiable in sigma, L, V."""
    return turbulence_gust_step(wind, turbulence_constants(wind, dt), state, draws.key_words(key))[0]


class TurbulenceCoefficients(NamedTuple):
    """The exact discrete Dryden filters over one step (constant for a run): the u filter's decay and noise
    gain, and for v and w the cascade's ``(a, l11, l21, l22)`` (:func:`cascade_factors`) and h = dt / T."""

    decay_u: jnp.ndarray
    gain_u: jnp.ndarray
    cascade_v: tuple
    h_v: jnp.ndarray
    cascade_w: tuple
    h_w: jnp.ndarray


def turbulence_coefficients(wind, dt: float) -> TurbulenceCoefficients:
    """:class:`TurbulenceCoefficients` of ``wind`` for a step of ``dt`` s (a static Python float > 0)."""
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"turbulence time step must be > 0 s, got {dt}")
    h = dt / time_constants(wind)
    return TurbulenceCoefficients(jnp.exp(-h[0]), jnp.sqrt(-jnp.expm1(-2.0 * h[0])), cascade_factors(h[1]), h[1],
                                  cascade_factors(h[2]), h[2])


def turbulence_advance(coef: TurbulenceCoefficients, state: TurbulenceState, n) -> TurbulenceState:
    """:func:`turbulence_step` with its coefficients and its standard normal draw ``n`` (5,) given."""
    u = coef.decay_u * state.u + coef.gain_u * n[0]

    def cascade(z, factors, hk, n1, n2):
        a, l11, l21, l22 = factors
        return jnp.stack([a * z[0] + l11 * n1, a * (hk * z[0] + z[1]) + l21 * n1 + l22 * n2])

    return TurbulenceState(u=u, v=cascade(state.v, coef.cascade_v, coef.h_v, n[1], n[2]),
                           w=cascade(state.w, coef.cascade_w, coef.h_w, n[3], n[4]))


def turbulence_body(wind, state: TurbulenceState):
    """Turbulence velocity in the turbulence frame (u, v, w), m/s, (3,)."""
    unit = jnp.stack([state.u, _GAIN2 * (state.v[0] + _C2 * state.v[1]), _GAIN2 * (state.w[0] + _C2 * state.w[1])])
    return wind.turb_sigma * unit


def _to_world(frame, body):
    return tuple(frame[i, 0] * body[0] + frame[i, 1] * body[1] + frame[i, 2] * body[2] for i in range(3))


def turbulence_velocity(wind, state: TurbulenceState):
    """Turbulence (gust) velocity in the world frame, m/s, (3,): :func:`turbulence_frame` times
    :func:`turbulence_body`.  Exactly zero when ``turb_sigma`` is zero."""
    return jnp.stack(_to_world(turbulence_frame(wind), turbulence_body(wind, state)))


class TurbulenceConstants(NamedTuple):
    """What a run's turbulence step needs, computed once per run: the filters' ``coefficients``
    (:class:`TurbulenceCoefficients`) and the turbulence ``frame`` (3, 3)."""

    coefficients: TurbulenceCoefficients
    frame: jnp.ndarray


def turbulence_constants(wind, dt: float) -> TurbulenceConstants:
    """:class:`TurbulenceConstants` of ``wind`` for a step of ``dt`` s (a static Python float > 0)."""
    return TurbulenceConstants(turbulence_coefficients(wind, dt), turbulence_frame(wind))


def turbulence_gust_step(wind, constants: TurbulenceConstants, state: TurbulenceState, key: tuple):
    """One step of the Dryden filters and the gust after it: ``(state, gust velocity, 3 scalars m/s world)``.
    ``key``: a word pair of :mod:`quadload_jax.model.draws` (``jax.random``'s threefry, bit for bit), used for
    one normal draw (5,).  The state and the gust are computed once (every RK4 stage's wind reads the gust)."""
    n = draws.normal(key, 5, wind.turb_sigma.dtype)
    state = computed_once(turbulence_advance(constants.coefficients, state, jnp.stack(n)))
    return state, computed_once(_to_world(constants.frame, turbulence_body(wind, state)))
