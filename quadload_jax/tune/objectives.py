"""Objectives that need no surrogate: smooth means over the logged samples (tracking RMS, swing RMS,
control effort).  Each is its own true metric up to a gradient-safe epsilon, so the tuner's value and the
judged value agree (tests compare them with :func:`quadload_jax.simulation.metrics.compute_metrics`).

All take one run's log (leading time axis only; vmap for batches) and the static index of the first sample
the metrics count (``start``: the mission's settle hover is skipped, as in ``metrics.compute_metrics``).
World frame z up, SI units.
"""

from __future__ import annotations

import jax.numpy as jnp

from .surrogates import rotor_forces_cmd

_EPS_M = 1e-9  # m, inside the square roots (gradient-safe at zero error)


def rms_error(log, start: int = 0):
    """Root mean square of the 3-D position error |p_ref - p| over the samples from ``start``, m.

    ``sqrt(mean(|e|^2) + eps^2)`` with eps = 1e-9 m: the metrics' ``sqrt(rms_xy_m^2 + rms_z_m^2)`` to 1e-9 m.
    """
    err = (log.ref_pos - log.quad_pos)[start:]
    return jnp.sqrt(jnp.mean(jnp.sum(err**2, axis=-1)) + _EPS_M**2)


def swing_rms(log, cable_length, start: int = 0):
    """Root mean square of the cable's swing angle from the vertical over the samples from ``start``, deg.

    The angle is ``asin(|(r, s)| / L)`` of the logged load offset (r, s) (m) in the horizontal plane, the
    metrics' ``swing_rms_deg``; the norm carries a 1e-9 m epsilon so that a hanging load has a gradient.
    """
    rs = jnp.sqrt(jnp.sum(log.cable[start:] ** 2, axis=-1) + _EPS_M**2)
    ang = jnp.arcsin(jnp.clip(rs / cable_length, 0.0, 1.0)) * (180.0 / jnp.pi)
    return jnp.sqrt(jnp.mean(ang**2))


def control_effort(log, params, start: int = 0):
    """Mean squared deviation of the commanded rotor thrusts from hover, relative to hover, ().

    ``mean over samples and rotors of ((F_i - F_h) / F_h)^2`` with F_i the commanded thrust of rotor i
    (``surrogates.rotor_forces_cmd``, N) and F_h = (m_q + m_L) g / 4 the thrust per rotor that holds the
    vehicle and its load; 0 for a perfect hover, (0.1)^2 for thrusts 10 % off hover on average.
    """
    forces = rotor_forces_cmd(log, params)[start:]
    f_h = (params.quad_mass + params.load_mass) * params.gravity / 4.0
    return jnp.mean(((forces - f_h) / f_h) ** 2)


def smooth_objectives(log, params, start: int = 0) -> dict:
    """``{'e_rms': m, 'swing_rms': deg, 'effort': ()}`` of one run."""
    return {"e_rms": rms_error(log, start), "swing_rms": swing_rms(log, params.cable_length, start),
            "effort": control_effort(log, params, start)}
