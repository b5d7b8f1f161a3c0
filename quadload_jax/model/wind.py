"""Wind: a world-frame velocity field in time (world x, y horizontal, **z up**; SI units).

The wind at time ``t`` is the sum of

* a constant **mean** wind, m/s;
* permanent **steps**: from ``step_time[j]`` on, ``step_velocity[j]`` is added;
* discrete **gusts** of the MIL-F-8785C "1 - cosine" shape, v = A/2 (1 - cos(2 pi (t - t0)/D)) for
  t0 <= t <= t0 + D and 0 otherwise (peak A at t0 + D/2, back to zero at the end);
* **Dryden turbulence** (MIL-F-8785C, MIL-HDBK-1797), a seeded filtered-noise process.

:func:`wind_at` gives the deterministic part (mean + steps + gusts), :func:`wind_velocity` the total.  The
turbulence -- its state, frame, forming filters and their exact discretisation -- is
:mod:`quadload_jax.model.turbulence`; its names are available here too.

All functions are pure and unjitted; :class:`Wind` and :class:`TurbulenceState` have array leaves only,
so a batch of winds is a ``vmap`` and every leaf can be differentiated.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .turbulence import (DEFAULT_AIRSPEED_MIN, DRYDEN_ALTITUDE, FT, KNOT, W20_LEVELS,  # noqa: F401  (also wind.*)
                         W20_LIGHT, W20_MODERATE, W20_SEVERE, TurbulenceCoefficients, TurbulenceConstants,
                         TurbulenceState, airspeed, cascade_factors, dryden_low_altitude, horizontal_direction,
                         safe_norm, time_constants, turbulence_advance, turbulence_body, turbulence_coefficients,
                         turbulence_constants, turbulence_frame, turbulence_gust_step, turbulence_init,
                         turbulence_step, turbulence_velocity)


class Wind(NamedTuple):
    """A wind field; every leaf an array (S steps and G gusts are static shapes, possibly 0).

    Attributes:
      mean: constant wind, world frame, m/s, (3,).
      step_time: time each step starts, s, (S,).
      step_velocity: velocity each step adds from its start on, world frame, m/s, (S, 3).
      gust_start: t0 of each 1 - cosine gust, s, (G,).
      gust_duration: D of each gust (> 0), s, (G,).
      gust_velocity: peak velocity A of each gust (reached at t0 + D/2), world frame, m/s, (G, 3).
      turb_sigma: Dryden intensities (sigma_u, sigma_v, sigma_w) in the turbulence frame, m/s, (3,).
      turb_length: Dryden scale lengths (L_u, L_v, L_w), m, (3,), > 0.
      turb_airspeed_min: floor on the airspeed V used in the forming filters, m/s, (), > 0.
    """

    mean: jnp.ndarray
    step_time: jnp.ndarray
    step_velocity: jnp.ndarray
    gust_start: jnp.ndarray
    gust_duration: jnp.ndarray
    gust_velocity: jnp.ndarray
    turb_sigma: jnp.ndarray
    turb_length: jnp.ndarray
    turb_airspeed_min: jnp.ndarray


# --------------------------------------------------------------------------------------------- building


def _vector(name: str, value, unit: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers ({unit}), got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be three finite numbers ({unit}), got {value!r}")
    return v


def _number(name: str, value, unit: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number ({unit}), got {value!r}")
    return v


def make_wind(mean=(0.0, 0.0, 0.0), steps=(), gusts=(), turbulence=None, dtype=None) -> Wind:
    """Build a validated :class:`Wind`.

    Args:
      mean: constant wind (vx, vy, vz), world frame, m/s.
      steps: sequence of ``(t, (vx, vy, vz))``: from t s on, the velocity (m/s) is added.
      gusts: sequence of ``(t0, duration, (vx, vy, vz))``: a 1 - cosine gust from t0 s lasting duration s
        (> 0), peak velocity (m/s) at t0 + duration/2.
      turbulence: ``None`` (none) or ``dict(sigma=(3,) m/s >= 0, length=(3,) m > 0, airspeed_min=1.0 m/s > 0)``,
        e.g. :func:`dryden_low_altitude`'s result.
      dtype: floating dtype of the leaves (default: JAX's default float).

    Raises:
      ValueError: (one line) on non-finite values, negative sigma, non-positive length, duration or
        airspeed_min, malformed entries or unknown turbulence keys.
    """
    mean = _vector("mean wind", mean, "m/s")
    st, sv = [], []
    for k, entry in enumerate(steps):
        try:
            t, vel = entry
        except (TypeError, ValueError):
            raise ValueError(f"step {k} must be (t, (vx, vy, vz)), got {entry!r}") from None
        st.append(_number(f"step {k} time", t, "s"))
        sv.append(_vector(f"step {k} velocity", vel, "m/s"))
    g0, gd, gv = [], [], []
    for k, entry in enumerate(gusts):
        try:
            t0, dur, vel = entry
        except (TypeError, ValueError):
            raise ValueError(f"gust {k} must be (t0, duration, (vx, vy, vz)), got {entry!r}") from None
        g0.append(_number(f"gust {k} start", t0, "s"))
        d = _number(f"gust {k} duration", dur, "s")
        if d <= 0:
            raise ValueError(f"gust {k} duration must be > 0 s, got {dur!r}")
        gd.append(d)
        gv.append(_vector(f"gust {k} velocity", vel, "m/s"))
    if turbulence is None:
        sigma, length, vmin = np.zeros(3), np.ones(3), DEFAULT_AIRSPEED_MIN
    else:
        if not isinstance(turbulence, dict):
            raise ValueError(f"turbulence must be None or dict(sigma=, length=, airspeed_min=), got {turbulence!r}")
        unknown = set(turbulence) - {"sigma", "length", "airspeed_min"}
        if unknown or "sigma" not in turbulence or "length" not in turbulence:
            raise ValueError(f"turbulence needs keys sigma, length (optionally airspeed_min), got {sorted(turbulence)}")
        sigma = _vector("turbulence sigma", turbulence["sigma"], "m/s")
        length = _vector("turbulence length", turbulence["length"], "m")
        vmin = _number("turbulence airspeed_min", turbulence.get("airspeed_min", DEFAULT_AIRSPEED_MIN), "m/s")
        if np.any(sigma < 0):
            raise ValueError(f"turbulence sigma must be >= 0 m/s, got {sigma.tolist()}")
        if np.any(length <= 0):
            raise ValueError(f"turbulence length must be > 0 m, got {length.tolist()}")
        if vmin <= 0:
            raise ValueError(f"turbulence airspeed_min must be > 0 m/s, got {vmin}")
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return Wind(
        mean=f(mean),
        step_time=f(np.asarray(st, dtype=float).reshape(len(st))),
        step_velocity=f(np.asarray(sv, dtype=float).reshape(len(sv), 3)),
        gust_start=f(np.asarray(g0, dtype=float).reshape(len(g0))),
        gust_duration=f(np.asarray(gd, dtype=float).reshape(len(gd))),
        gust_velocity=f(np.asarray(gv, dtype=float).reshape(len(gv), 3)),
        turb_sigma=f(sigma),
        turb_length=f(length),
        turb_airspeed_min=f(vmin),
    )


def calm(dtype=None) -> Wind:
    """No wind: zero mean, no steps, no gusts, zero turbulence intensities."""
    return make_wind(dtype=dtype)


# ------------------------------------------------------------------------------------- deterministic part


def wind_at(wind: Wind, t):
    """Deterministic wind (mean + steps + gusts) at time ``t`` s (scalar, may be traced), world, m/s, (3,)."""
    t = jnp.asarray(t, wind.mean.dtype)
    on = (t >= wind.step_time).astype(wind.mean.dtype)
    steps = on @ wind.step_velocity
    tau = (t - wind.gust_start) / wind.gust_duration
    inside = (tau >= 0) & (tau <= 1)
    shape = jnp.where(inside, 0.5 * (1.0 - jnp.cos(2.0 * jnp.pi * tau)), 0.0)
    return wind.mean + steps + shape @ wind.gust_velocity


def with_mean_speed(wind: Wind, speed) -> Wind:
    """``wind`` with a horizontal mean wind of magnitude ``speed`` m/s (scalar; may be traced, e.g. under
    ``vmap`` over an array of speeds) along the current horizontal mean's direction (world +x when it is
    0); the vertical mean is dropped.  A negative traced speed reverses the direction; a concrete negative
    or non-finite speed is a ValueError."""
    if isinstance(speed, (int, float)) and not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"mean wind speed must be a finite number >= 0 m/s, got {speed!r}")
    s = jnp.asarray(speed, wind.mean.dtype)
    return wind._replace(mean=s * horizontal_direction(wind.mean))


def wind_velocity(wind: Wind, t, state: TurbulenceState | None = None):
    """Total wind at time ``t`` s: :func:`wind_at` plus, when ``state`` is given, the turbulence, world, m/s, (3,)."""
    v = wind_at(wind, t)
    return v if state is None else v + turbulence_velocity(wind, state)
