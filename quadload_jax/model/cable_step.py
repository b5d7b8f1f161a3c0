"""The hybrid taut/slack cable and the ground in the rollout: scalar steps for the taut and the slack mode, and
the reference's event step (:func:`quadload_jax.model.cable_events.hybrid_step`) only for the steps and members that
have an event.

The reference step of a taut cable is an RK4 step of the rigid-rod model that it keeps unless the tension at
the step's start or end is negative (then it locates the switch to slack); a slack step is an RK4 step of the
free dynamics that it keeps unless the load ends beyond the cable's length (then it locates the tautening and
applies the jerk); with a ground, a taut load that ends below z = 0 goes slack, and a slack one there is put
on the ground with friction (:func:`quadload_jax.model.cable.ground_contact`).  Almost every step of a mission has
no event.  So :func:`hybrid_physics_step`:

1. takes the scalar step of the member's mode -- the taut one with every stage's tension and the tension at the
   step's end (the vector field at the new state with the inputs and external forces at the step's end: the
   reference's end test), or the free one (:func:`free_flight_step`) with the ground contact -- each only in
   steps where some member of the batch is in that mode (:func:`~quadload_jax.model.integrators.batch_cond`);
2. asks, per member, whether the reference would do anything else: a tension at the start or the end is
   negative, a taut load ends below the ground, or a slack load ends beyond the cable's length;
3. runs the reference step on the reference's vector state only in steps where some member needs it, and
   takes its result for those members.

Without an event the result is the reference's arithmetic reformulated on scalars (the peak tension the
largest of the stage and end tensions, the impulse zero).  The :class:`~quadload_jax.model.cable.CableState` in the
carry holds the Cartesian load while slack; while taut the chart is authoritative and its
``load_pos``/``load_vel`` are those of the last step that ran the reference (:func:`current_cable` gives what
the reference keeps every step).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .cable import CableState, cartesian_derivatives, cartesian_from_chart, ground_contact
from .cable_events import hybrid_step
from .dynamics import (PlantConstants, ScalarState, Inputs, attitude_trig, cable_offset, components, plant_rk4_step,
                             state_derivatives, to_scalars, from_scalars)
from ..numerics import computed_once
from .integrators import batch_cond


class HybridStep(NamedTuple):
    """One fast hybrid step's outcome (leaves shape (), with the batch axis under vmap).

    Attributes:
      state: the :class:`~quadload_jax.model.dynamics.ScalarState` after the step.
      cable: the :class:`~quadload_jax.model.cable.CableState` after it (module docstring: its load fields are
        current while slack).
      tension: N, the first stage's cable tension in the mode the step started in (clipped at 0: a negative
        taut tension only triggers the switch), as the reference step's ``aux``.
      zeta_sq: m^2, that stage's L^2 - r^2 - s^2 (taut) or -d_z |d_z| (slack), for the status bits.
      peak_tension: N, the largest tension in the taut part of the step (>= 0).
      impulse: N s, the tautening jerks' impulse in the step.
      cable_finite: bool, the cable state is finite (only the reference step can make it otherwise).
    """

    state: object
    cable: CableState
    tension: jnp.ndarray
    zeta_sq: jnp.ndarray
    peak_tension: jnp.ndarray
    impulse: jnp.ndarray
    cable_finite: jnp.ndarray


def taut_load(params, y):
    """``(load_pos (3,) m, load_vel (3,) m/s)``, world frame, of the taut chart of the scalar state ``y``."""
    return cartesian_from_chart(params, from_scalars(y))


def current_cable(params, y, cable: CableState) -> CableState:
    """The carry's cable state with the taut chart's load where the cable is taut (what the reference keeps)."""
    lp, lv = taut_load(params, y)
    return CableState(cable.slack, jnp.where(cable.slack, cable.load_pos, lp),
                      jnp.where(cable.slack, cable.load_vel, lv))


def free_flight_step(k: PlantConstants, y: ScalarState, load_pos, load_vel, inputs, dt, trig0=None, ext=None):
    """One classical RK4 step of :func:`quadload_jax.model.cable.cartesian_derivatives` without a cable force
    (the slack mode):
    ``(y_next, load_pos_next, load_vel_next)``; arguments as :func:`hybrid_physics_step`."""
    us = (inputs, inputs, inputs) if isinstance(inputs, Inputs) else tuple(inputs)
    exts = (None, None, None) if ext is None else tuple(ext)
    z0 = (y, tuple(load_pos), tuple(load_vel))

    def stage(z, j, trig=None):
        return computed_once(cartesian_derivatives(k, z[0], z[1], z[2], us[j], attitude_trig(z[0]) if trig is None
                                             else trig, exts[j]))

    def axpy(a, dz):
        return jax.tree_util.tree_map(lambda zi, di: zi + a * di, z0, dz)

    k1 = stage(z0, 0, trig0)
    k2 = stage(axpy(0.5 * dt, k1), 1)
    k3 = stage(axpy(0.5 * dt, k2), 1)
    k4 = stage(axpy(dt, k3), 2)
    return jax.tree_util.tree_map(lambda zi, a, b, c, d: zi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d),
                                  z0, k1, k2, k3, k4)


def hybrid_physics_step(params, const, y, cable: CableState, inputs, dt, *, speeds_at, external_at=None,
                        ext=None, trig=None, restitution=0.0, friction=None, batch_axis=None) -> HybridStep:
    """One physics step of the hybrid cable (module docstring).

    Args:
      params: the run's :class:`~quadload_jax.model.params.Params`.  const: its
        :class:`~quadload_jax.model.dynamics.PlantConstants`.
      y: :class:`~quadload_jax.model.dynamics.ScalarState` at the step's start (world frame z up; SI).
      cable: :class:`~quadload_jax.model.cable.CableState` at the step's start.
      inputs: the held :class:`~quadload_jax.model.dynamics.Inputs`, or a 3-tuple at the stage times 0, dt/2, dt.
      dt: step, s.
      speeds_at: ``tl -> (4,)`` rotor speeds rad/s at local time tl in [0, dt] (the reference step's input).
      external_at: ``tl -> External`` or None (the reference step's).  ext: the scalar externals at 0, dt/2, dt.
      trig: :func:`~quadload_jax.model.dynamics.attitude_trig` of ``y`` when the caller has it.
      restitution: the tautening jerk's e.  friction: the ground's Coulomb coefficient, None: no ground.
      batch_axis: the enclosing vmap's axis name (each branch runs only in steps where a member needs it).

    Returns:
      :class:`HybridStep`.
    """
    dtype = y.vx.dtype
    zero, yes = jnp.zeros((), dtype), jnp.ones((), bool)

    def taut():
        y1, auxes = plant_rk4_step(const, y, inputs, dt, trig, ext, stage_aux=True)
        u_end = inputs if isinstance(inputs, Inputs) else inputs[2]
        t_end = state_derivatives(const, y1, u_end, attitude_trig(y1),
                                  None if ext is None else ext[2])[1].cable_tension
        t0 = auxes[0].cable_tension
        need = (t0 < 0) | (t_end < 0)
        if friction is not None:  # a taut load ending below the ground goes slack on it
            load_z = y1.pz - cable_offset(const, y1)[1]
            need = need | (load_z < 0.0)
        tens = [a.cable_tension for a in auxes]
        peak = jnp.maximum(jnp.maximum(jnp.maximum(tens[0], tens[1]), jnp.maximum(tens[2], tens[3])), t_end)
        return HybridStep(y1, cable, jnp.maximum(t0, 0.0), auxes[0].zeta_sq, jnp.maximum(peak, 0.0), zero,
                          yes), need

    def free():
        lp0, lv0 = components(cable.load_pos), components(cable.load_vel)
        y1, lp, lv = free_flight_step(const, y, lp0, lv0, inputs, dt, trig, ext)
        need = (lp[0] - y1.px) ** 2 + (lp[1] - y1.py) ** 2 + (lp[2] - y1.pz) ** 2 - const.length_sq > 0
        lp, lv = jnp.stack(lp), jnp.stack(lv)
        if friction is not None:  # the load on the ground (cable.ground_contact), as the reference step
            hit = lp[2] < 0.0
            gp, gv, _ = ground_contact(lp, lv, jnp.asarray(dt, dtype), friction)
            lp, lv = jnp.where(hit, gp, lp), jnp.where(hit, gv, lv)
        y1 = y1._replace(cr=lp[0] - y1.px, cs=lp[1] - y1.py, dcr=lv[0] - y1.vx, dcs=lv[1] - y1.vy)
        d_z = lp0[2] - y.pz
        finite = jnp.isfinite(lp[2]) & jnp.isfinite(lv[2])  # (the horizontal parts are in the chart fields of y1)
        return HybridStep(y1, CableState(cable.slack, lp, lv), zero, -d_z * jnp.abs(d_z), zero, zero, finite), need

    scalar, need = batch_cond(cable.slack, free, taut, batch_axis)

    def reference():
        state = from_scalars(y)
        s1, c1, aux, ev = hybrid_step(params, state, current_cable(params, y, cable), speeds_at, dt, external_at,
                                      restitution, friction, batch_axis=batch_axis)
        finite = jnp.all(jnp.isfinite(c1.load_pos)) & jnp.all(jnp.isfinite(c1.load_vel))
        return HybridStep(to_scalars(s1), c1, aux.cable_tension, aux.zeta_sq, ev.peak_tension, ev.impulse,
                          finite)

    return batch_cond(need, reference, lambda: scalar, batch_axis, all_branch=False)
