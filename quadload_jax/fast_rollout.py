"""The rollout's fast path: the paper's closed loop on scalars (taken by :func:`quadload_jax.rollout.rollout`
where it covers the run; ``SimConfig(fast=False)`` forces the reference path).

Same structure, carry, logs, statuses and online metrics as the reference rollout -- log samples <- controller
updates <- RK4 physics steps -- with the hot loop reformulated for throughput:

- the state is a :class:`~quadload_jax.flat_plant.FlatState` of 16 scalars (a vmapped batch is a structure of
  contiguous (B,) arrays), the vector field :func:`~quadload_jax.flat_plant.flat_vector_field`;
- the attitude's sines and cosines are polynomials (:mod:`quadload_jax.fast_trig`), computed once per stage
  and shared by the controller and the first RK4 stage;
- the controller is the flat form of the law (:mod:`quadload_jax.controllers.flat`): the command's rate in
  closed form, the reference's own rates from one ``jax.jvp`` of the mission reference per step;
- the mixer's clipped thrusts are the plant's inputs directly, held over the control period;
- per-run constants of the vector field are computed once (:class:`~quadload_jax.flat_plant.FlatConstants`).

Covered: rigid cable, clipping mixer, no motor dynamics, air, sensing or latency, no load schedule, release or
slack start, a controller with a ``flat`` form (or ``VIA_APPLY``: its own ``apply``, the MPC).  A log sample is
computed as the reference path computes it (from the sample's state, with the reference vector field), so logs
and metrics mean the same things.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import plant
from .controllers.common import Observation
from .controllers.flat import VIA_APPLY, FlatObservation
from .fusion import computed_once
from .flat_plant import (Inputs, attitude_trig, flat_constants, flat_rk4_step, flatten_state, forces_to_inputs,
                         forces_to_speeds, mix_clip, unflatten_state)
from .metrics import online_finalize, online_init, online_update
from .missions import mission_reference
from .rollout_types import Log, RolloutResult, SimConfig


def covers(controller, config: SimConfig, *, load_schedule=None, init_cable=None,
           release_time=None) -> bool:
    """Whether the fast path runs this configuration (module docstring); static."""
    model = config.model
    return bool(config.fast and controller.flat is not None and model.mixer == "clip" and not model.motors
                and not model.aero and not model.sensing and int(model.latency) == 0 and model.cable == "rigid"
                and not model.ground and load_schedule is None and init_cable is None and release_time is None)


def _finite(y) -> jnp.ndarray:
    """Whether every leaf of ``y`` is finite, as one value computed once (0 x is NaN for x = +-inf or NaN)."""
    probe = 0.0 * y[0]
    for v in y[1:]:
        probe = probe + 0.0 * v
    return ~jnp.isnan(computed_once(probe))


def fast_rollout(params, gains, mission, init_state: plant.State, controller, config: SimConfig, *,
                 episodes=None, keep_log: bool = True, band_deg: float = 0.2, batch_axis=None) -> RolloutResult:
    """:func:`quadload_jax.rollout.rollout` for a configuration the fast path :func:`covers` (pure, unjitted;
    the same arguments, result and semantics).  ``init_state`` is one run's :class:`~quadload_jax.plant.State`.
    A controller whose ``flat`` is :data:`~quadload_jax.controllers.flat.VIA_APPLY` is called through its own
    ``apply`` on the unflattened state (with ``batch_axis`` where it takes one)."""
    dt = config.dt
    k = controller.control_every
    flat = controller.flat
    n_ctrl_per_log = config.log_every // k
    n_log = config.n_steps() // config.log_every
    dtype = init_state.vel.dtype
    dt_ctrl = k * dt
    const = flat_constants(params)
    via_apply = flat == VIA_APPLY
    batch_kw = {"batch_axis": batch_axis} if controller.takes_batch_axis else {}

    def ref_fn(tt):
        return mission_reference(mission, tt)

    def reference_with_rate(t):
        tt = jnp.asarray(t, dtype)
        return jax.jvp(ref_fn, (tt,), (jnp.ones_like(tt),))

    def physics_step(y, inputs, status, trig=None):
        y_next, aux = flat_rk4_step(const, y, inputs, dt, trig)
        finite = _finite(y_next)
        bits = (plant.step_status(aux.cable_tension, aux.zeta_sq, y.roll, y.pitch, y.pz)
                | jnp.where(finite, 0, plant.STATUS_NONFINITE).astype(jnp.int32))
        y_next = type(y)(*[jnp.where(finite, a, b) for a, b in zip(y_next, y)])
        return y_next, status | bits

    def control_step(carry, _):
        y, ctrl_state, prev_vel, status, i = carry
        t = i * dt
        trig = attitude_trig(y)
        accel = ((y.vx - prev_vel[0]) / dt, (y.vy - prev_vel[1]) / dt, (y.vz - prev_vel[2]) / dt)
        if via_apply:
            obs = Observation(state=unflatten_state(y), accel=jnp.stack(accel))
            u, ctrl_state, info = controller.apply(gains, params, ctrl_state, obs, ref_fn, t, dt_ctrl, **batch_kw)
            cmd, euler_d = Inputs(*[u[j] for j in range(4)]), tuple(info["desired_euler"][j] for j in range(3))
        else:
            ref, dref = reference_with_rate(t)
            cmd, ctrl_state, euler_d = flat.apply(gains, params, ctrl_state, FlatObservation(y, accel, trig), ref,
                                                  dref, dt_ctrl)
        forces, saturated = mix_clip(params, cmd)
        status = status | jnp.where(saturated, plant.STATUS_SATURATED, 0).astype(jnp.int32)
        inputs = computed_once(forces_to_inputs(params, forces))
        # the held command over the control period; the velocity one step before its end is the next
        # measurement's (as the reference path)
        y_end, status = physics_step(y, inputs, status, trig)
        if k > 1:
            def hold(c, _):
                return physics_step(c[0], inputs, c[1]), None

            (y_end, status), _ = jax.lax.scan(hold, (y_end, status), None, length=k - 2)
            last_vel = (y_end.vx, y_end.vy, y_end.vz)
            y_end, status = physics_step(y_end, inputs, status)
        else:
            last_vel = (y.vx, y.vy, y.vz)
        y = y_end
        out = (jnp.stack(list(cmd)), forces, jnp.stack(list(euler_d)))
        return (y, ctrl_state, last_vel, status, i + k), out

    def log_step(outer, _):
        carry, acc = outer
        y, _, _, status, i = carry
        t = i * dt
        carry, (cmds, forces, desired) = jax.lax.scan(control_step, carry, None, length=n_ctrl_per_log)
        forces0 = jax.tree_util.tree_map(lambda f: f[0], forces)
        state = unflatten_state(y)
        rotor_speeds = forces_to_speeds(params, forces0)
        _, aux = plant.vector_field(params, state, rotor_speeds)
        ref = ref_fn(t)
        row = Log(t=jnp.asarray(t, dtype), quad_pos=state.pos, quad_vel=state.vel, euler=state.euler,
                  body_rates=state.body_rates, cable=state.cable, cable_rate=state.cable_rate,
                  load_pos=plant.load_position(params, state), load_vel=plant.load_velocity(params, state),
                  load_mass=params.load_mass, cable_tension=aux.cable_tension, controls=aux.inputs,
                  controls_cmd=cmds[0], rotor_speeds=rotor_speeds, ref_pos=ref.pos, ref_vel=ref.vel, ref_acc=ref.acc,
                  desired_euler=desired[0], status=status)
        if episodes is not None:
            acc = online_update(acc, row, episodes, config.log_every * dt, params.cable_length, params.gravity,
                                band_deg)
        return (carry, acc), (row if keep_log else None)

    # the reference init gives the controller's initial state
    ref_ctrl0 = controller.init(gains, params, Observation(init_state, jnp.zeros(3, dtype)), ref_fn,
                                jnp.zeros((), dtype))
    y0 = flatten_state(init_state)
    carry0 = (y0, ref_ctrl0 if via_apply else flat.init(gains, params, ref_ctrl0), (y0.vx, y0.vy, y0.vz),
              jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    acc0 = online_init(episodes, dtype) if episodes is not None else None
    body = jax.checkpoint(log_step, prevent_cse=False) if config.checkpoint else log_step
    ((y, _, _, status, _), acc), log = jax.lax.scan(body, (carry0, acc0), None, length=n_log)
    metrics = online_finalize(acc, episodes, band_deg) if episodes is not None else None
    return RolloutResult(log=log, final_state=unflatten_state(y), status=status, metrics=metrics)
