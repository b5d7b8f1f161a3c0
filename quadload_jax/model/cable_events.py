"""The hybrid taut/slack cable's fixed step: transitions located inside the step (:func:`hybrid_step`).

Frames, units and the two modes: :mod:`quadload_jax.model.cable`.  One step of length dt from local time 0:

* **taut start**: an RK4 step of :func:`quadload_jax.model.plant.vector_field` (the rigid-rod model, unchanged:
  without a transition the result is today's step, same arithmetic).  If the tension at the start or at
  the end of the step is negative, the zero of T(tau) -- T evaluated at the end of a taut RK4 sub-step of
  length tau -- is located on [0, dt] by ``iterations`` Illinois (modified regula falsi) iterations,
  keeping the side where T >= 0; the state there is converted to the Cartesian load and the free dynamics
  are integrated over the rest of the step by one RK4 sub-step.
* **slack start**: an RK4 step of :func:`quadload_jax.model.cable.free_vector_field`.  If ``|d|^2 - L^2 > 0`` at
  the end, its zero (after free RK4 sub-steps) is located the same way, keeping the side ``|d| <= L``; the
  positions are put on ``|d| = L`` (moved along n, the centre of mass kept: this removes the root
  finder's residual), the impulse :func:`quadload_jax.model.cable.tautening_impulse` is applied, and the rest of
  the step is integrated taut (plastic: e = 0, or the end of a bounce sequence,
  :func:`quadload_jax.model.cable.bounce_ends`, for a load below the vehicle, u >= 0) or free again (e > 0:
  the load rebounds).  A bounce sequence ends where the rebound ``e u`` is at most ``a dt``, a the
  separation's acceleration in free flight at the event
  (:func:`quadload_jax.model.cable.separation_acceleration`, the relative acceleration of load and vehicle
  along the cable: about F / m_q for a load hanging below a vehicle of thrust F): such a rebound returns
  within two steps, and ending it removes at most ``mu (a dt)^2 / 2`` J (mu the reduced mass) that the
  rest of the sequence (with e = 1 an endless chatter) would carry.
* At most **one switch per step**: a second event within the same step is taken up by the next step (a
  tension that dips below zero and recovers within one step is not seen).  A slack step that still ends
  with ``|d| > L`` (a second crossing) is projected back onto ``|d| = L`` with the separating radial
  velocity removed by a plastic impulse (added to the step's impulse), so ``|d| <= L`` holds at every step
  end (to rounding).  A load that reaches the cable length above the vehicle's horizontal plane
  (``d_z > -ZMIN L``, where the taut chart does not exist) stays in the Cartesian mode, held by these
  impulses.
* With ``friction`` given, the ground (:func:`quadload_jax.model.cable.ground_contact`) acts on the Cartesian
  load at the end of the step; a taut load that ends below z = 0 goes slack first.

Branches are ``lax.cond`` (only the taken one runs under plain jit; under ``vmap`` both run and are
selected, unless ``batch_axis`` names the batch: then a branch runs only in steps where some member takes it,
:func:`~quadload_jax.model.integrators.batch_cond`), iteration counts are static: the step jits, vmaps and differentiates.  Gradients do not go
through the root iterations: the event time gets the implicit-function derivative ``dtau = -df / f'``
(:func:`_at_root`).  Every RK4 step and sub-step runs its four stages in a ``lax.scan``
(:func:`quadload_jax.model.integrators.rk4_rolled`: the arithmetic of ``rk4_step``, one traced copy of the vector
field), which keeps the compiled program and its compile time small (about 4x smaller, 2x faster).
The global error is of fourth order in dt (tests/test_cable.py measures it against an event-driven
reference: 3.98).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from . import plant
from .cable import (CableState, bounce_ends, cartesian_from_chart, chart_from_cartesian, free_vector_field,
                    ground_contact, separation_acceleration, sync_chart, tautening_impulse)
from .integrators import batch_cond, rk4_rolled, tree_where as _tree_where
from .params import Params
from .plant import State
from .wind import safe_norm as _norm

#: Illinois iterations per located event (static).  The test scenario needs 5 for the full accuracy in
#: float64 at dt = 4e-3 ... 5e-4 s; 8 leaves room for sharper tension changes within a step.
ROOT_ITERATIONS = 8
#: Smallest -d_z / L for which a tautened cable enters the taut chart (the chart needs the load below).
ZMIN = 1e-2


class CableEvents(NamedTuple):
    """What happened in one hybrid step (leaves shape (), with leading batch axes under vmap).

    Attributes:
      went_slack: bool, the step started taut and ended slack.
      went_taut: bool, the step started slack and ended taut.
      peak_tension: largest tension evaluated in the taut part of the step (RK4 stages, the step's end),
        N (0 for a step spent slack).  Not the jerk, which is an impulse:
      impulse: J of the tautening jerk(s) in the step, N s (0 if none).
      event_time: local time of the located switch or jerk in [0, dt], s (dt when there was none).
    """

    went_slack: jnp.ndarray
    went_taut: jnp.ndarray
    peak_tension: jnp.ndarray
    impulse: jnp.ndarray
    event_time: jnp.ndarray


def _illinois(fn, fa, b, fb, n, probe=False):
    """Root of ``fn`` on [0, b] with fa = fn(0) <= 0 < fb = fn(b): the end a of the final bracket where
    f <= 0 (0 if f > 0 on the whole bracket, e.g. fa > 0).  Illinois: regula falsi, halving the retained
    end's value when one side is kept twice.  With ``probe``, one more evaluation at a + delta
    (delta = 10 sqrt(eps) b) gives ``(a, slope)``, the forward-difference rate of f at a.  Not differentiated
    (see :func:`_at_root`)."""
    fn_c, consts = jax.closure_convert(fn, b)  # the closure's tracers as arguments, to stop their gradients
    consts = [lax.stop_gradient(x) for x in consts]
    delta = 10.0 * jnp.sqrt(jnp.finfo(b.dtype).eps) * b

    def body(i, carry):
        a, fa, b, fb, side, ta, fp = carry  # ta: the true f(a) (fa is Illinois' weight); fp: f(a + delta)
        den = fb - fa
        last = i == n
        c = jnp.where(last, a + delta, jnp.clip(a - fa * (b - a) / jnp.where(den > 0, den, 1.0), a, b))
        fc = fn_c(c, *consts)
        up = (fc > 0) | last  # c replaces b (the probe replaces nothing)
        nfa = jnp.where(up, jnp.where(side == 1, 0.5 * fa, fa), fc)
        nfb = jnp.where(last, fb, jnp.where(up, fc, jnp.where(side == -1, 0.5 * fb, fb)))
        return (jnp.where(up, a, c), nfa, jnp.where(up & ~last, c, b), nfb, jnp.where(up, 1, -1).astype(jnp.int32),
                jnp.where(up, ta, fc), jnp.where(last, fc, fp))

    init = lax.stop_gradient((jnp.zeros_like(b), fa, b, fb, jnp.zeros((), jnp.int32), fa, fa))
    a, _, _, _, _, ta, fp = lax.fori_loop(0, n + int(probe), body, init)
    return (a, (fp - ta) / delta) if probe else a


def _at_root(tau0, y, dy, f, slope, found):
    """Event time and state with the implicit-function derivative: the values are ``(tau0, y)`` (tau0 from
    :func:`_illinois`, y the sub-step's state there, dy its time derivative, f the event function there,
    slope its (non-differentiated) rate); the tangents are ``dtau = -df / slope`` and ``dy + dtau y'``, so
    gradients see the event move without differentiating the iterations."""
    slope = lax.stop_gradient(slope)
    tau = tau0 - jnp.where(found, (f - lax.stop_gradient(f)) / jnp.where(slope > 0, slope, jnp.inf), 0.0)
    return tau, jax.tree_util.tree_map(lambda yi, di: yi + (tau - tau0) * di, y, dy)


def _project(params: Params, state: State, lp, lv):
    """Put ``|d| > L`` back on L (the centre of mass kept) and remove the separating radial velocity
    (plastic impulse); no change where ``|d| <= L``.  Returns ``(state, lp, lv, J)``."""
    m_q, m_l = params.quad_mass, params.load_mass
    d = lp - state.pos
    dist = _norm(d, 1e-9)
    n = d / dist
    out = dist > params.cable_length
    excess = jnp.where(out, dist - params.cable_length, 0.0)
    pos, lp = state.pos + (m_l / (m_q + m_l)) * excess * n, lp - (m_q / (m_q + m_l)) * excess * n
    vq, vl, j = tautening_impulse(m_q, m_l, state.vel, lv, n, 0.0)
    j = jnp.where(out, j, 0.0)
    vq, vl = jnp.where(out, vq, state.vel), jnp.where(out, vl, lv)
    return state._replace(pos=pos, vel=vq), lp, vl, j


class _StepFields(NamedTuple):
    """The step's vector fields and branch rule: ``params``, the rotor speeds and external forces as functions
    of local time (``rotor_speeds_at``, ``ext``), the batch axis name, the step ``h`` s and a zero, ()."""

    params: Params
    rotor_speeds_at: Callable
    ext: Callable
    batch_axis: Any
    h: jnp.ndarray
    zero: jnp.ndarray

    def cond(self, pred, true_fn, false_fn, all_branch=False):  # events are rare: no separate all-true branch
        """:func:`~quadload_jax.model.integrators.batch_cond` over the step's batch axis."""
        return batch_cond(pred, true_fn, false_fn, self.batch_axis, all_branch)

    def taut_f(self, t0):
        """The rigid-rod vector field ``(tl, state) -> (state', aux)`` of a sub-step starting at t0 s."""
        return lambda tl, y: plant.vector_field(self.params, y, self.rotor_speeds_at(t0 + tl), self.ext(t0 + tl))

    def free_f(self, t0):
        """The free (slack) vector field on ``(state, load_pos, load_vel)`` of a sub-step starting at t0 s."""
        def f(tl, y):
            s, lp, lv = y
            return free_vector_field(self.params, s, lp, lv, self.rotor_speeds_at(t0 + tl), self.ext(t0 + tl))
        return f

    def tension(self, t, y):
        """Rigid-rod cable tension of the taut state ``y`` at local time t, N, ()."""
        return plant.vector_field(self.params, y, self.rotor_speeds_at(t), self.ext(t))[1].cable_tension

    def gap(self, y):
        """Event function of a slack state ``(state, load_pos, load_vel)``: |d|^2 - L^2, m^2, ()."""
        return jnp.sum((y[1] - y[0].pos) ** 2) - self.params.cable_length**2


def _from_taut(fs: _StepFields, state: State, iterations):
    """The step's taut part from local time 0: one taut RK4 step, or, where the tension is negative at its
    start or end, the taut sub-step up to the located zero of the tension.  Returns ``(tau, state,
    load_pos, load_vel, taut, impulse, peak_tension, aux)`` (the load in Cartesian form)."""
    params, h, zero = fs.params, fs.h, fs.zero
    y1, stages = rk4_rolled(fs.taut_f(zero), state, h)
    t_stage = stages.cable_tension
    t0, t_end = t_stage[0], fs.tension(h, y1)
    aux = jax.tree_util.tree_map(lambda x: x[0], stages)._replace(cable_tension=jnp.maximum(t0, 0.0))
    switch = (t0 < 0) | (t_end < 0)

    def located():
        def fn(tau):
            return -fs.tension(tau, rk4_rolled(fs.taut_f(zero), state, tau)[0])

        tau0, slope = _illinois(fn, -t0, h, -t_end, iterations, probe=True)
        ya, _ = rk4_rolled(fs.taut_f(zero), state, tau0)
        dya, auxa = fs.taut_f(zero)(tau0, ya)
        tau, ya = _at_root(tau0, ya, dya, -auxa.cable_tension, slope, t0 >= 0)
        return (tau, sync_chart(ya, *cartesian_from_chart(params, ya)), *cartesian_from_chart(params, ya))

    tau, y, lp, lv = fs.cond(switch, located, lambda: (h, y1, *cartesian_from_chart(params, y1)))
    times = jnp.stack([zero, 0.5 * h, 0.5 * h, h])
    peak = jnp.where(switch, jnp.max(jnp.where(times <= tau, t_stage, 0.0)), jnp.maximum(jnp.max(t_stage), t_end))
    return tau, y, lp, lv, ~switch, zero, jnp.maximum(peak, 0.0), aux


def _from_slack(fs: _StepFields, state: State, cstate: CableState, e, iterations):
    """The step's slack part from local time 0: one free RK4 step, or, where the load reaches the cable
    length, the free sub-step up to the located crossing, the positions put on |d| = L and the tautening
    jerk (restitution ``e``) applied.  Returns ``(tau, state, load_pos, load_vel, taut, impulse,
    peak_tension, aux)``."""
    params, h, zero = fs.params, fs.h, fs.zero
    length, m_q, m_l = params.cable_length, params.quad_mass, params.load_mass
    y0 = (sync_chart(state, cstate.load_pos, cstate.load_vel), cstate.load_pos, cstate.load_vel)
    z1, stages = rk4_rolled(fs.free_f(zero), y0, h)
    aux = jax.tree_util.tree_map(lambda x: x[0], stages)

    def located():
        def fn(tau):
            return fs.gap(rk4_rolled(fs.free_f(zero), y0, tau)[0])

        tau0 = _illinois(fn, fs.gap(y0), h, fs.gap(z1), iterations)
        za, _ = rk4_rolled(fs.free_f(zero), y0, tau0)
        dza, _ = fs.free_f(zero)(tau0, za)
        slope = 2.0 * jnp.sum((za[1] - za[0].pos) * (za[2] - za[0].vel))  # d/dt |d|^2
        tau, (sa, lpa, lva) = _at_root(tau0, za, dza, fs.gap(za), slope, fs.gap(y0) <= 0)
        d = lpa - sa.pos
        n = d / _norm(d, 1e-9)
        excess = _norm(d, 1e-9) - length  # the root finder's residual (<= 0): onto |d| = L
        sa = sa._replace(pos=sa.pos + (m_l / (m_q + m_l)) * excess * n)
        lpa = lpa - (m_q / (m_q + m_l)) * excess * n
        u = jnp.sum(n * (lva - sa.vel))
        a_sep = separation_acceleration(n, lva - sa.vel, dza[2] - dza[0].vel, length)
        to_taut = bounce_ends(e, u, a_sep, h) & (u >= 0) & (n[2] <= -ZMIN)
        vq, vl, j = tautening_impulse(m_q, m_l, sa.vel, lva, n, jnp.where(to_taut, 0.0, e))
        sb = sync_chart(sa._replace(vel=vq), lpa, vl)
        sb = _tree_where(to_taut, chart_from_cartesian(params, sb, lpa, vl), sb)
        return tau, sb, lpa, vl, to_taut, j

    return (*fs.cond(fs.gap(z1) > 0, located, lambda: (h, *z1, jnp.zeros((), bool), zero)), zero, aux)


def _rest_of_step(fs: _StepFields, tau, y, lp, lv, taut, peak):
    """The rest of the step, (tau, dt], in the mode after the event (nothing to do without one): ``(state,
    load_pos, load_vel, peak_tension)``."""
    params, h = fs.params, fs.h

    def rest():
        def taut_rest():
            y2, st = rk4_rolled(fs.taut_f(tau), y, h - tau)
            return (y2, *cartesian_from_chart(params, y2), jnp.maximum(peak, jnp.max(st.cable_tension)))

        def free_rest():
            (s2, lp2, lv2), _ = rk4_rolled(fs.free_f(tau), (y, lp, lv), h - tau)
            return s2, lp2, lv2, peak

        return fs.cond(taut, taut_rest, free_rest, all_branch=True)

    return fs.cond(tau < h, rest, lambda: (y, lp, lv, peak))


def hybrid_step(params: Params, state: State, cstate: CableState, rotor_speeds_at, dt, external_at=None,
                restitution=0.0, friction=None, iterations=ROOT_ITERATIONS, batch_axis=None):
    """One fixed step of the hybrid taut/slack cable (module docstring): ``(state, cstate, aux, events)``.

    Args:
      params: plant parameters (vmap for batches).
      state: the plant :class:`~quadload_jax.model.plant.State` (authoritative while taut).
      cstate: :class:`~quadload_jax.model.cable.CableState` (its load authoritative while slack).
      rotor_speeds_at: ``tl -> (4,)`` rotor speeds rad/s at local time tl in [0, dt] (e.g. the motor lag
        ``motor_speed(w0, cmd, tau, rate, tl)``, or a constant).
      dt: step, s.
      external_at: ``tl -> External`` (wind and pushes, as ``plant.vector_field``) or None.
      restitution: e in [0, 1] of the tautening jerk, shape () (array leaf: vmap/grad).
      friction: None (no ground) or the load/ground Coulomb coefficient, shape ().
      iterations: Illinois iterations per located event (static int).
      batch_axis: the axis name of an enclosing ``vmap`` over a batch of runs (static; None: none).  With
        it the event location, the slack and taut branches and the rest of the step run only in steps
        where some member of the batch needs them (:func:`~quadload_jax.model.integrators.batch_cond`); the
        results are the same.

    Returns:
      ``(new_state, new_cstate, aux, events)``: the State and CableState after the step (each mode's
      fields consistent with the other's), the :class:`~quadload_jax.model.plant.PlantAux` of the step's first
      stage in the mode it started in (``cable_tension`` clipped at 0: a negative taut tension only
      triggers the switch), and :class:`CableEvents`.
    """
    dtype = state.vel.dtype
    h = jnp.asarray(dt, dtype)
    e = jnp.asarray(restitution, dtype)
    ext = (lambda tl: None) if external_at is None else external_at
    zero = jnp.zeros((), dtype)
    fs = _StepFields(params, rotor_speeds_at, ext, batch_axis, h, zero)

    def from_taut():
        return _from_taut(fs, state, iterations)

    def from_slack():
        return _from_slack(fs, state, cstate, e, iterations)

    tau, y, lp, lv, taut, j, peak, aux = fs.cond(cstate.slack, from_slack, from_taut, all_branch=True)
    y, lp, lv, peak = _rest_of_step(fs, tau, y, lp, lv, taut, peak)
    s_p, lp_p, lv_p, j2 = _project(params, y, lp, lv)  # slack: keep |d| <= L (a second crossing)
    new_state = _tree_where(taut, y, sync_chart(s_p, lp_p, lv_p))
    new_c = CableState(~taut, jnp.where(taut, lp, lp_p), jnp.where(taut, lv, lv_p))
    j = j + jnp.where(taut, 0.0, j2)
    if friction is not None:
        hit = new_c.load_pos[2] < 0.0
        lp, lv, _ = ground_contact(new_c.load_pos, new_c.load_vel, h, friction)
        new_c = CableState(new_c.slack | hit, jnp.where(hit, lp, new_c.load_pos), jnp.where(hit, lv, new_c.load_vel))
        new_state = _tree_where(new_c.slack, sync_chart(new_state, new_c.load_pos, new_c.load_vel), new_state)
    events = CableEvents(went_slack=~cstate.slack & new_c.slack, went_taut=cstate.slack & ~new_c.slack,
                         peak_tension=jnp.maximum(peak, 0.0), impulse=j, event_time=tau)
    return new_state, new_c, aux, events
