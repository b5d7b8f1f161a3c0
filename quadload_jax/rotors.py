"""Rotor model and mixer (the paper's Eq. 6; the thrust limit: docs/model.md, 'Rotors and thrust limit').

Rotor i gives thrust ``F_i = b w_i^2`` along the body z axis and reaction torque ``Q_i = d w_i^2``.
The generalised inputs are

    U1 = F1 + F2 + F3 + F4          total thrust, N
    U2 = -F1 + F3                   roll force pair, N   (roll torque  l*U2, N m)
    U3 = -F2 + F4                   pitch force pair, N  (pitch torque l*U3, N m)
    U4 = Q1 - Q2 + Q3 - Q4          yaw torque, N m

The mixer inverts this map, clips every rotor to [0, w_max] and reports what the clipped rotors
actually produce, which is what the plant applies.
"""

from __future__ import annotations

import jax.numpy as jnp

from .params import Params


def rotor_forces_to_inputs(params: Params, forces):
    """Rotor thrusts F (..., 4) N -> generalised inputs U = (U1 N, U2 N, U3 N, U4 N m), shape (..., 4)."""
    c = params.drag_coeff / params.thrust_coeff  # Q_i / F_i, m
    f1, f2, f3, f4 = forces[..., 0], forces[..., 1], forces[..., 2], forces[..., 3]
    return jnp.stack([f1 + f2 + f3 + f4, f3 - f1, f4 - f2, c * (f1 - f2 + f3 - f4)], axis=-1)


def inputs_to_rotor_forces(params: Params, inputs):
    """Exact inverse of Eq. 6: U (..., 4) -> rotor thrusts F (..., 4), N (may be negative or too large)."""
    c = params.drag_coeff / params.thrust_coeff
    u1, u2, u3, u4 = inputs[..., 0], inputs[..., 1], inputs[..., 2], inputs[..., 3]
    q = u1 / 4.0
    y = u4 / (4.0 * c)
    return jnp.stack([q - u2 / 2.0 + y, q - u3 / 2.0 - y, q + u2 / 2.0 + y, q + u3 / 2.0 - y], axis=-1)


def rotor_speeds_to_inputs(params: Params, rotor_speeds):
    """Rotor speeds w (..., 4) rad/s -> generalised inputs U (..., 4) via F_i = b w_i^2."""
    return rotor_forces_to_inputs(params, params.thrust_coeff * rotor_speeds**2)


def mix(params: Params, inputs):
    """Commanded U (..., 4) -> (rotor_speeds (..., 4) rad/s in [0, w_max], saturated (...,) bool).

    Each rotor's thrust is clipped to [0, b w_max^2]; ``saturated`` is True where any rotor was clipped.
    ``rotor_speed_max = inf`` means no upper limit (rotors still cannot push downwards).
    """
    forces = inputs_to_rotor_forces(params, inputs)
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    clipped = jnp.clip(forces, 0.0, f_max)
    saturated = jnp.any(clipped != forces, axis=-1)
    # sqrt(0) has an infinite derivative: keep gradients finite where a rotor is off.
    safe = jnp.where(clipped > 0, clipped, 1.0)
    speeds = jnp.where(clipped > 0, jnp.sqrt(safe / params.thrust_coeff), 0.0)
    return speeds, saturated
