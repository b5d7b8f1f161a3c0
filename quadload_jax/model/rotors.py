"""Rotor model and mixer (the paper's Eq. 6; the thrust limit: docs/model.md, 'Rotors and thrust limit').

Rotor i gives thrust ``F_i = b w_i^2`` along the body z axis and reaction torque ``Q_i = d w_i^2``.
The generalised inputs are

    U1 = F1 + F2 + F3 + F4          total thrust, N
    U2 = -F1 + F3                   roll force pair, N   (roll torque  l*U2, N m)
    U3 = -F2 + F4                   pitch force pair, N  (pitch torque l*U3, N m)
    U4 = Q1 - Q2 + Q3 - Q4          yaw torque, N m

The mixer inverts this map, clips every rotor to [0, w_max] and reports what the clipped rotors
actually produce, which is what the plant applies.

``mix_priority`` is the attitude-priority mixer instead (the desaturation of PX4 / Betaflight airmode).
Write the rotor forces as ``F_i = q + r_i + s_i y`` with collective ``q = U1/4``, roll/pitch part
``r = (-U2/2, -U3/2, +U2/2, +U3/2)``, yaw part ``y = U4/(4c)``, ``c = d/b``, ``s = (+1, -1, +1, -1)``,
and ``F_max = b w_max^2`` (may be inf).  When the command is infeasible it gives things up in this order:

  a. roll/pitch last: with ``h = max(|U2|, |U3|)/2``, if ``2h > F_max`` then U2 and U3 are scaled by
     ``F_max/(2h)`` (direction kept; torque given up), the yaw part is 0 and ``q = F_max/2``.
  b. yaw next: the offsets ``r_i + s_i y`` span ``max(2 max(a, b), a + b + 2|y|)`` with ``a = |U2|/2``,
     ``b = |U3|/2``, so with roll/pitch exact some collective fits all four rotors iff
     ``a + b + 2|y| <= F_max``: ``y' = sign(y) min(|y|, max(0, (F_max - a - b)/2))`` (torque given up
     if ``|y'| < |y|``).
  c. collective first, changed as little as possible: with offsets ``o_i = r_i' + s_i y'``,
     ``q' = clip(U1/4, -min(o), F_max - max(o))`` (thrust given up if ``q' != U1/4``); the total thrust
     stays in [0, 4 F_max].
  d. ``F_i = q' + o_i``, evaluated in the same order as ``inputs_to_rotor_forces``, clipped to
     [0, F_max] only to remove round-off.  A command that ``mix`` does not clip is passed through
     untouched, so there both mixers do the same float operations and give the same rotor speeds bit for
     bit when evaluated alike (both op by op, or both jitted with the parameters as arguments; XLA's
     fusion, e.g. FMA contraction, depends on the whole compiled program).

Motor dynamics (``motor_speed``): each rotor follows its command ``w_c`` by the rate-limited first-order
lag ``dw/dt = clip((w_c - w)/tau, -R, R)``, solved in closed form.  With the error ``e0 = w_c - w0``,
``E = |e0|``: while ``|e| > R tau`` the rotor ramps at the rate R, for ``t1 = max(0, E/R - tau)`` s; then
the error decays as ``exp(-(t - t1)/tau)``:

    e(t) = sign(e0) (E - R min(t, t1)) exp(-max(t - t1, 0)/tau),     w(t) = w_c - e(t).

``tau = 0`` is a pure rate limit (``w_c`` reached at ``t = E/R``), ``R = inf`` a pure lag, and both
together instant rotors (``w(t) = w_c`` for every ``t >= 0``, including 0).  The map composes exactly
(``w(t1 + t2) = w(t2)`` started from ``w(t1)``), so stepping it over a held command is exact.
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


#: The mixers ``mix_with`` knows (a static choice): ``"clip"`` is ``mix``, ``"priority"`` ``mix_priority``.
MIXERS = ("clip", "priority")


def rotor_force_max(params: Params):
    """F_max = b w_max^2, N, shape (); inf for w_max = inf, with a finite (zero) gradient there."""
    w_max = params.rotor_speed_max
    finite = jnp.isfinite(w_max)
    w_safe = jnp.where(finite, w_max, 1.0)
    return jnp.where(finite, params.thrust_coeff * w_safe**2, jnp.inf)


def speeds_from_forces(params: Params, forces):
    """Rotor thrusts F (..., 4) N in [0, F_max] -> speeds sqrt(F/b) rad/s, with finite gradients at F = 0
    (the same operations as ``mix``)."""
    safe = jnp.where(forces > 0, forces, 1.0)
    return jnp.where(forces > 0, jnp.sqrt(safe / params.thrust_coeff), 0.0)


def _priority_forces(params: Params, inputs):
    """The attitude-priority mixer's rotor thrusts: U (..., 4) -> (F (..., 4) N in [0, F_max],
    thrust_given_up (...,) bool, torque_given_up (...,) bool).  The rule: the module docstring."""
    c = params.drag_coeff / params.thrust_coeff
    f_max = rotor_force_max(params)
    u1, u2, u3, u4 = inputs[..., 0], inputs[..., 1], inputs[..., 2], inputs[..., 3]
    q = u1 / 4.0
    y = u4 / (4.0 * c)
    # a. roll/pitch: scale the pair down (keeping its direction) when even it alone does not fit.
    two_h = jnp.maximum(jnp.abs(u2), jnp.abs(u3))
    rp_cut = two_h > f_max  # never with f_max = inf
    scale = jnp.where(rp_cut, f_max / jnp.where(rp_cut, two_h, 1.0), 1.0)
    u2p = jnp.where(rp_cut, u2 * scale, u2)
    u3p = jnp.where(rp_cut, u3 * scale, u3)
    # b. yaw: as much as fits beside the (exact) roll/pitch pair; none when the pair was cut.
    half_a, half_b = jnp.abs(u2p) / 2.0, jnp.abs(u3p) / 2.0
    y_room = jnp.maximum((f_max - half_a - half_b) / 2.0, 0.0)  # inf with f_max = inf
    yaw_cut = jnp.abs(y) > y_room
    yp = jnp.where(rp_cut, 0.0, jnp.where(yaw_cut, jnp.sign(y) * jnp.where(yaw_cut, y_room, 0.0), y))
    # c. collective: the nearest value that keeps all four rotors in [0, F_max].
    offsets = jnp.stack([-u2p / 2.0 + yp, -u3p / 2.0 - yp, u2p / 2.0 + yp, u3p / 2.0 - yp], axis=-1)
    # Pairwise minimum/maximum rather than jnp.min/jnp.max: the reductions' gradient divides by the count
    # of elements equal to the result, which is 0/0 = NaN where XLA recomputes an operand in another fused
    # kernel with different rounding (seen in the closed loop under jit).
    o0, o1, o2, o3 = offsets[..., 0], offsets[..., 1], offsets[..., 2], offsets[..., 3]
    low = -jnp.minimum(jnp.minimum(o0, o1), jnp.minimum(o2, o3))
    high = f_max - jnp.maximum(jnp.maximum(o0, o1), jnp.maximum(o2, o3))  # inf with f_max = inf
    qp = jnp.where(rp_cut, f_max / 2.0, jnp.minimum(jnp.maximum(q, low), high))
    # d. forces in the order inputs_to_rotor_forces uses; the clip only removes round-off.
    forces = jnp.stack(
        [qp - u2p / 2.0 + yp, qp - u3p / 2.0 - yp, qp + u2p / 2.0 + yp, qp + u3p / 2.0 - yp], axis=-1
    )
    forces = jnp.clip(forces, 0.0, f_max)
    # A command that needs no clipping passes through untouched (bit-identical to ``mix``).
    raw = inputs_to_rotor_forces(params, inputs)
    fits = jnp.all(jnp.clip(raw, 0.0, f_max) == raw, axis=-1)
    forces = jnp.where(fits[..., None], raw, forces)
    thrust_given_up = ~fits & (qp != q)
    torque_given_up = ~fits & (rp_cut | yaw_cut)
    return forces, thrust_given_up, torque_given_up


def mix_priority(params: Params, inputs):
    """Attitude-priority mixer: commanded U (..., 4) -> (rotor_speeds (..., 4) rad/s in [0, w_max],
    thrust_given_up (...,) bool, torque_given_up (...,) bool).

    When the rotors cannot produce U it keeps roll/pitch first, then yaw, and moves the total thrust as
    little as possible (the exact rule: the module docstring).  ``thrust_given_up``: U1 was changed;
    ``torque_given_up``: U2/U3 were scaled down or U4 was reduced.  Where ``mix`` clips no rotor the
    speeds are bit-identical to ``mix``'s and both flags are False.  ``rotor_speed_max = inf`` means no
    upper limit (then only the collective is raised where a rotor would push downwards).  Differentiable
    almost everywhere, with finite gradients.
    """
    forces, thrust_given_up, torque_given_up = _priority_forces(params, inputs)
    return speeds_from_forces(params, forces), thrust_given_up, torque_given_up


def mix_with(mixer: str, params: Params, inputs):
    """Mix U (..., 4) with the named mixer (static, one of ``MIXERS``).

    Returns (rotor_speeds (..., 4) rad/s, saturated (...,) bool, thrust_given_up (...,) bool,
    torque_given_up (...,) bool).  ``"clip"``: ``mix``, its ``saturated``, both given-up flags False.
    ``"priority"``: ``mix_priority``; ``saturated`` is True where a rotor ends at 0 or F_max or anything
    was given up.

    Raises:
      ValueError: for an unknown mixer name.
    """
    if mixer == "clip":
        speeds, saturated = mix(params, inputs)
        no = jnp.zeros_like(saturated)
        return speeds, saturated, no, no
    if mixer == "priority":
        forces, thrust_given_up, torque_given_up = _priority_forces(params, inputs)
        f_max = rotor_force_max(params)
        at_limit = jnp.any((forces <= 0.0) | (forces >= f_max), axis=-1)
        saturated = at_limit | thrust_given_up | torque_given_up
        return speeds_from_forces(params, forces), saturated, thrust_given_up, torque_given_up
    raise ValueError(f"unknown mixer {mixer!r}; choose one of {', '.join(MIXERS)}")


def motor_speed(w0, w_cmd, tau, rate_max, elapsed):
    """Rotor speeds (..., 4) rad/s ``elapsed`` s after the command ``w_cmd`` was applied at speeds ``w0``.

    Solves ``dw/dt = clip((w_cmd - w)/tau, -rate_max, rate_max)`` exactly (formula: the module
    docstring): a ramp at ``rate_max`` while ``|w_cmd - w| > rate_max tau``, then the exponential with
    time constant ``tau``.  Never overshoots ``w_cmd``; ``elapsed = 0`` gives ``w0`` except for instant
    rotors (``tau = 0`` and ``rate_max = inf``), which give ``w_cmd`` bit-for-bit at every ``elapsed``.

    Args:
      w0: rotor speeds when the command was applied, rad/s, shape (..., 4).
      w_cmd: commanded rotor speeds, rad/s, shape (..., 4).
      tau: time constant, s (>= 0; 0: no lag), shape () or the batch shape (...).
      rate_max: largest |dw/dt|, rad/s^2 (> 0; inf: no limit), shape () or (...).
      elapsed: time since the command, s (>= 0), shape () or (...); may be traced.

    Differentiable in all arguments with finite gradients, also at ``tau = 0`` and ``rate_max = inf``.
    """
    tau = jnp.asarray(tau)[..., None]  # a trailing rotor axis
    rate = jnp.asarray(rate_max)[..., None]
    t = jnp.asarray(elapsed)[..., None]
    return motor_lag(jnp.asarray(w0), jnp.asarray(w_cmd), tau, rate, t)


def motor_lag(w0, w_cmd, tau, rate_max, elapsed):
    """:func:`motor_speed`'s law elementwise: arrays of one shape (or broadcastable; scalars for one rotor in
    the rollout), rad/s, s, rad/s^2, s -> the rotor speed, rad/s."""
    err = w_cmd - w0
    size = jnp.abs(err)
    direction = jnp.sign(err)
    limited = jnp.isfinite(rate_max)
    rate_safe = jnp.where(limited, rate_max, 1.0)
    lagged = tau > 0
    tau_safe = jnp.where(lagged, tau, 1.0)
    t = elapsed
    # Ramp phase: lasts t1 (0 without a rate limit, so rate_safe * min(t, 0) = 0 then).
    t1 = jnp.where(limited, jnp.maximum(size / rate_safe - tau, 0.0), 0.0)
    # (where, not minimum/maximum: at t = t1 the gradient in t is the right derivative, not half of it)
    err_ramp = err - direction * (rate_safe * jnp.where(t < t1, t, t1))
    err_ramp = jnp.where(err_ramp * err < 0, 0.0, err_ramp)  # round-off at the end of a pure ramp
    # Exponential phase; with tau = 0 the error is gone once the ramp is over (at once without one).
    after = jnp.where(t >= t1, t - t1, 0.0)
    jump = jnp.where((after > 0) | ~limited, 0.0, 1.0)
    decay = jnp.where(lagged, jnp.exp(-after / tau_safe), jump)
    err_t = err_ramp * decay
    # Same value two ways: exact at the start (w0) and at the end (w_cmd) of the response.
    near_start = 2.0 * jnp.abs(err_t) > size
    return jnp.where(near_start, w0 + (err - err_t), w_cmd - err_t)
