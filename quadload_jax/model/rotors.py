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

The lag may be asymmetric (``Params.motor_tau_down``): ``tau`` is ``tau_up`` while the rotor speeds up
(``e0 > 0``) and ``tau_down`` while it slows (``e0 < 0``).  The error never changes sign under a held
command, so the sign at the command's start picks the time constant for the whole response and the
solution above stays exact; a negative ``tau_down`` means ``tau_up`` (a symmetric lag).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..numerics import computed_once
from .params import Params


class Inputs(NamedTuple):
    """Generalised inputs produced by the rotors: u1 N (thrust), u2 N, u3 N (roll, pitch pairs), u4 N m."""

    u1: jnp.ndarray
    u2: jnp.ndarray
    u3: jnp.ndarray
    u4: jnp.ndarray


class Forces(NamedTuple):
    """The four rotor thrusts F1..F4, N (each within [0, b w_max^2] after the mixer)."""

    f1: jnp.ndarray
    f2: jnp.ndarray
    f3: jnp.ndarray
    f4: jnp.ndarray


class PriorityMix(NamedTuple):
    """The priority mixer's result: ``forces`` (:class:`Forces`, N, each in [0, F_max]) and the bools
    ``saturated`` (a rotor at 0 or F_max, or anything given up), ``thrust_given_up``, ``torque_given_up``."""

    forces: Forces
    saturated: jnp.ndarray
    thrust_given_up: jnp.ndarray
    torque_given_up: jnp.ndarray


def _split(x) -> tuple:
    return tuple(x[..., j] for j in range(4))


def forces_to_inputs(params: Params, f: Forces) -> Inputs:
    """Eq. 6: rotor thrusts F_i N -> generalised inputs (U1 N, U2 N, U3 N, U4 N m), elementwise."""
    c = params.drag_coeff / params.thrust_coeff  # Q_i / F_i, m
    return Inputs(f.f1 + f.f2 + f.f3 + f.f4, f.f3 - f.f1, f.f4 - f.f2, c * (f.f1 - f.f2 + f.f3 - f.f4))


def inputs_to_forces(params: Params, cmd: Inputs) -> Forces:
    """Exact inverse of Eq. 6, elementwise: the rotor thrusts, N (may be negative or too large); computed
    once (:func:`~quadload_jax.numerics.computed_once`), so that both mixers read the same rounded values
    whatever XLA fuses around them (the priority mixer passes a command the clip passes through bit for bit)."""
    c = params.drag_coeff / params.thrust_coeff
    q = cmd.u1 / 4.0
    y = cmd.u4 / (4.0 * c)
    return computed_once(Forces(q - cmd.u2 / 2.0 + y, q - cmd.u3 / 2.0 - y, q + cmd.u2 / 2.0 + y,
                                q + cmd.u3 / 2.0 - y))


def clip_forces(params: Params, cmd: Inputs):
    """The paper's mixer: commanded inputs -> ``(rotor thrusts Forces, saturated bool)``, each rotor clipped
    to [0, b w_max^2] on its own; ``saturated`` where any was clipped.  Elementwise."""
    raw = inputs_to_forces(params, cmd)
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    clipped = [jnp.clip(f, 0.0, f_max) for f in raw]
    saturated = (clipped[0] != raw[0]) | (clipped[1] != raw[1]) | (clipped[2] != raw[2]) | (clipped[3] != raw[3])
    return Forces(*clipped), saturated


def priority_forces(params: Params, cmd: Inputs) -> PriorityMix:
    """The attitude-priority mixer (the rule: the module docstring), elementwise.  A command the per-rotor
    clip would pass is passed through untouched (bit-identical to :func:`clip_forces` there)."""
    f_max = rotor_force_max(params)
    u1, u2, u3, u4 = cmd
    q = u1 / 4.0
    y = u4 / (4.0 * (params.drag_coeff / params.thrust_coeff))
    # a. roll/pitch: scale the pair down (keeping its direction) when even it alone does not fit
    two_h = jnp.maximum(jnp.abs(u2), jnp.abs(u3))
    rp_cut = two_h > f_max  # never with f_max = inf
    scale = jnp.where(rp_cut, f_max / jnp.where(rp_cut, two_h, 1.0), 1.0)
    u2p = jnp.where(rp_cut, u2 * scale, u2)
    u3p = jnp.where(rp_cut, u3 * scale, u3)
    # b. yaw: as much as fits beside the (exact) roll/pitch pair; none when the pair was cut
    y_room = jnp.maximum((f_max - jnp.abs(u2p) / 2.0 - jnp.abs(u3p) / 2.0) / 2.0, 0.0)  # inf with f_max = inf
    yaw_cut = jnp.abs(y) > y_room
    yp = jnp.where(rp_cut, 0.0, jnp.where(yaw_cut, jnp.sign(y) * jnp.where(yaw_cut, y_room, 0.0), y))
    # c. collective: the nearest value that keeps all four rotors in [0, F_max] (pairwise minimum and maximum:
    # a reduction's gradient divides by the count of elements equal to the result, 0/0 where XLA recomputes
    # an operand with different rounding)
    o0, o1, o2, o3 = -u2p / 2.0 + yp, -u3p / 2.0 - yp, u2p / 2.0 + yp, u3p / 2.0 - yp
    low = -jnp.minimum(jnp.minimum(o0, o1), jnp.minimum(o2, o3))
    high = f_max - jnp.maximum(jnp.maximum(o0, o1), jnp.maximum(o2, o3))  # inf with f_max = inf
    qp = jnp.where(rp_cut, f_max / 2.0, jnp.minimum(jnp.maximum(q, low), high))
    # d. the forces in inputs_to_forces' order; the clip removes round-off only
    mixed = [jnp.clip(f, 0.0, f_max) for f in
             (qp - u2p / 2.0 + yp, qp - u3p / 2.0 - yp, qp + u2p / 2.0 + yp, qp + u3p / 2.0 - yp)]
    raw = inputs_to_forces(params, cmd)
    fits = ((jnp.clip(raw[0], 0.0, f_max) == raw[0]) & (jnp.clip(raw[1], 0.0, f_max) == raw[1])
            & (jnp.clip(raw[2], 0.0, f_max) == raw[2]) & (jnp.clip(raw[3], 0.0, f_max) == raw[3]))
    forces = Forces(*[jnp.where(fits, r, m) for r, m in zip(raw, mixed)])
    thrust_up = ~fits & (qp != q)
    torque_up = ~fits & (rp_cut | yaw_cut)
    at_limit = ((forces.f1 <= 0.0) | (forces.f1 >= f_max) | (forces.f2 <= 0.0) | (forces.f2 >= f_max)
                | (forces.f3 <= 0.0) | (forces.f3 >= f_max) | (forces.f4 <= 0.0) | (forces.f4 >= f_max))
    return PriorityMix(forces, at_limit | thrust_up | torque_up, thrust_up, torque_up)


def rotor_forces_to_inputs(params: Params, forces):
    """Rotor thrusts F (..., 4) N -> generalised inputs U = (U1 N, U2 N, U3 N, U4 N m), shape (..., 4)
    (:func:`forces_to_inputs`)."""
    return jnp.stack(forces_to_inputs(params, Forces(*_split(forces))), axis=-1)


def inputs_to_rotor_forces(params: Params, inputs):
    """Exact inverse of Eq. 6: U (..., 4) -> rotor thrusts F (..., 4), N (:func:`inputs_to_forces`)."""
    return jnp.stack(inputs_to_forces(params, Inputs(*_split(inputs))), axis=-1)


def rotor_speeds_to_inputs(params: Params, rotor_speeds):
    """Rotor speeds w (..., 4) rad/s -> generalised inputs U (..., 4) via F_i = b w_i^2."""
    return rotor_forces_to_inputs(params, params.thrust_coeff * rotor_speeds**2)


def mix(params: Params, inputs):
    """Commanded U (..., 4) -> (rotor_speeds (..., 4) rad/s in [0, w_max], saturated (...,) bool)
    (:func:`clip_forces`).

    Each rotor's thrust is clipped to [0, b w_max^2]; ``saturated`` is True where any rotor was clipped.
    ``rotor_speed_max = inf`` means no upper limit (rotors still cannot push downwards).
    """
    forces, saturated = clip_forces(params, Inputs(*_split(inputs)))
    return speeds_from_forces(params, jnp.stack(forces, axis=-1)), saturated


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
    m = priority_forces(params, Inputs(*_split(inputs)))
    return speeds_from_forces(params, jnp.stack(m.forces, axis=-1)), m.thrust_given_up, m.torque_given_up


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
        m = priority_forces(params, Inputs(*_split(inputs)))
        return speeds_from_forces(params, jnp.stack(m.forces, axis=-1)), m.saturated, m.thrust_given_up, \
            m.torque_given_up
    raise ValueError(f"unknown mixer {mixer!r}; choose one of {', '.join(MIXERS)}")


def motor_speed(w0, w_cmd, tau, rate_max, elapsed, tau_down=None):
    """Rotor speeds (..., 4) rad/s ``elapsed`` s after the command ``w_cmd`` was applied at speeds ``w0``.

    Solves ``dw/dt = clip((w_cmd - w)/tau, -rate_max, rate_max)`` exactly (formula: the module
    docstring): a ramp at ``rate_max`` while ``|w_cmd - w| > rate_max tau``, then the exponential with
    time constant ``tau`` (``tau_down`` instead for a rotor that slows, when given and >= 0).  Never
    overshoots ``w_cmd``; ``elapsed = 0`` gives ``w0`` except for instant rotors (time constant 0 and
    ``rate_max = inf``), which give ``w_cmd`` bit-for-bit at every ``elapsed``.

    Args:
      w0: rotor speeds when the command was applied, rad/s, shape (..., 4).
      w_cmd: commanded rotor speeds, rad/s, shape (..., 4).
      tau: time constant (while speeding up, with ``tau_down``), s (>= 0; 0: no lag), shape () or (...).
      rate_max: largest |dw/dt|, rad/s^2 (> 0; inf: no limit), shape () or (...).
      elapsed: time since the command, s (>= 0), shape () or (...); may be traced.
      tau_down: time constant while slowing, s, shape () or (...) (None or negative: ``tau``).

    Differentiable in all arguments with finite gradients, also at ``tau = 0`` and ``rate_max = inf``.
    """
    tau = jnp.asarray(tau)[..., None]  # a trailing rotor axis
    rate = jnp.asarray(rate_max)[..., None]
    t = jnp.asarray(elapsed)[..., None]
    down = None if tau_down is None else jnp.asarray(tau_down)[..., None]
    return motor_lag(jnp.asarray(w0), jnp.asarray(w_cmd), tau, rate, t, down)


def stage_inputs(params: Params, w0: tuple, w_cmd: tuple, times: tuple):
    """The rotors over one physics step with motor dynamics: ``(inputs at the RK4 stage times (a 3-tuple of
    :class:`Inputs`), the speeds at the last time (4 scalars, rad/s))`` from the speeds ``w0`` at the step's
    start and the held command ``w_cmd`` (4 scalars each, rad/s); ``times``: the stage times from the step's
    start, (0, dt/2, dt) s.  The lag is solved exactly (:func:`motor_lag`), once per stage time."""
    tau, rate, down = params.motor_tau, params.motor_rate_max, params.motor_tau_down
    b = params.thrust_coeff
    speeds = [computed_once(tuple(motor_lag(w0[j], w_cmd[j], tau, rate, tl, down) for j in range(4)))
              for tl in times]
    inputs = tuple(computed_once(forces_to_inputs(params, Forces(*[b * w**2 for w in ws]))) for ws in speeds)
    return inputs, speeds[2]


def motor_lag(w0, w_cmd, tau, rate_max, elapsed, tau_down=None):
    """:func:`motor_speed`'s law elementwise: arrays of one shape (or broadcastable; scalars for one rotor in
    the rollout), rad/s, s, rad/s^2, s (, s) -> the rotor speed, rad/s.  ``tau_down`` (None or negative:
    ``tau``) is the time constant of a rotor whose command is below its speed."""
    err = w_cmd - w0
    if tau_down is not None:  # the sign of the error holds for the whole response: it picks the time constant
        tau = jnp.where((err < 0) & (tau_down >= 0), tau_down, tau)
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
