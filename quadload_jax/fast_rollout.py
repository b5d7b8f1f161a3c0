"""The rollout's fast path: the paper's closed loop on scalars (taken by :func:`quadload_jax.rollout.rollout`
where it covers the run; ``SimConfig(fast=False)`` forces the reference path).

Same structure, carry, logs, statuses and online metrics as the reference rollout -- log samples <- controller
updates <- RK4 physics steps -- with the hot loop reformulated for throughput:

- the state is a :class:`~quadload_jax.flat_plant.FlatState` of 16 scalars (a vmapped batch is a structure of
  contiguous (B,) arrays), the vector field :func:`~quadload_jax.flat_plant.flat_vector_field`;
- the attitude's sines and cosines are polynomials (:mod:`quadload_jax.numerics`), computed once per stage
  and shared by the controller and the first RK4 stage;
- the controller is the flat form of the law (:mod:`quadload_jax.controllers.flat`): the command's rate in
  closed form, the reference's own rates from one ``jax.jvp`` of the mission reference per step;
- the mixer's clipped thrusts are the plant's inputs directly, held over the control period;
- per-run constants of the vector field are computed once (:class:`~quadload_jax.flat_plant.FlatConstants`).

The real vehicle's parts have flat forms too (:mod:`quadload_jax.fast_realism`): the attitude-priority mixer,
motor dynamics (evaluated once per physics step at the three RK4 stage times), drag, wind and pushes (the
turbulence filter is the reference's, stepped once per control period), measurement noise with the reference's
draws, and the measurement delay as a ring buffer.

The hybrid taut/slack cable and the ground (:mod:`quadload_jax.fast_cable`) take the flat taut step wherever no
event happens and the reference's event step (``cable_events.hybrid_step``) in the steps and for the members
that have one.

Covered: a rigid or hybrid cable (with or without the ground; a slack start with the hybrid one), either mixer,
motor dynamics, air, sensing and latency, no load schedule or release, a controller with a ``flat`` form (or
``VIA_APPLY``: its own ``apply``, the MPC).  The elastic cable, load schedules and releases take the reference
path.  A log sample is
computed as the reference path computes it (from the sample's state, with the reference vector field), so logs
and metrics mean the same things.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import fast_realism as fr
from . import flat_random as frand
from .model import plant
from .controllers.common import Observation
from .controllers.flat import VIA_APPLY, FlatObservation
from .model.cable import make_cable_params, taut_cable_state
from .model.environment import external_at, run_environment_and_keys
from .fast_cable import hybrid_physics_step
from .numerics import computed_once
from .flat_plant import (Inputs, attitude_trig, flat_constants, flat_rk4_step, flatten_state, forces_to_inputs,
                         forces_to_speeds, mix_clip, unflatten_state)
from .metrics import online_finalize, online_init, online_update
from .model.rotors import motor_speed
from .model.wind import turbulence_init, turbulence_velocity
from .missions.library import mission_reference
from .rollout_types import Log, RolloutResult, SimConfig


def covers(controller, config: SimConfig, *, load_schedule=None, init_cable=None,
           release_time=None) -> bool:
    """Whether the fast path runs this configuration (module docstring); static."""
    model = config.model
    return bool(config.fast and controller.flat is not None and model.mixer in ("clip", "priority")
                and model.cable in ("rigid", "hybrid") and load_schedule is None and release_time is None
                and (model.cable == "hybrid" or (init_cable is None and not model.ground)))


def _finite(y) -> jnp.ndarray:
    """Whether every leaf of ``y`` is finite, as one value computed once (0 x is NaN for x = +-inf or NaN)."""
    probe = 0.0 * y[0]
    for v in y[1:]:
        probe = probe + 0.0 * v
    return ~jnp.isnan(computed_once(probe))


def _per_member(tree, member_value):
    """``tree`` with every leaf made to vary over the enclosing vmap's batch like ``member_value`` (the same
    values: a select on a per-member predicate that is always true).  A scan carry that starts shared (zeros)
    and turns per-member after a step makes vmap batch the loop body once more to find that out, and the
    nested scans multiply those passes (the hybrid cable's event step: 24 s of tracing against 18 s with the
    status, the peak tension and impulse and the metrics marked; the controller's state and the turbulence are
    left as they are, where a shared value, e.g. one key's gust, stays shared)."""
    same = member_value == member_value  # True (False only for NaN, where the select still keeps the leaf)
    return jax.tree_util.tree_map(lambda x: jnp.where(same | ~same, x, x), tree)


def _mix(mixer: str, params, cmd: Inputs):
    """``(rotor thrusts Forces, status bits)`` of the named mixer (``_mix_status`` of the reference loop)."""
    if mixer == "clip":
        forces, saturated = mix_clip(params, cmd)
        return forces, jnp.where(saturated, plant.STATUS_SATURATED, 0).astype(jnp.int32)
    m = fr.mix_priority(params, cmd)
    bits = (jnp.where(m.saturated, plant.STATUS_SATURATED, 0) | jnp.where(m.thrust_given_up,
            plant.STATUS_THRUST_GIVEN_UP, 0) | jnp.where(m.torque_given_up, plant.STATUS_TORQUE_GIVEN_UP, 0))
    return m.forces, bits.astype(jnp.int32)


def fast_rollout(params, gains, mission, init_state: plant.State, controller, config: SimConfig, *,
                 episodes=None, keep_log: bool = True, band_deg: float = 0.2, batch_axis=None, environment=None,
                 key=None, init_rotor_speeds=None, cable_params=None, init_cable=None) -> RolloutResult:
    """:func:`quadload_jax.rollout.rollout` for a configuration the fast path :func:`covers` (pure, unjitted;
    the same arguments, result and semantics).  ``init_state`` is one run's :class:`~quadload_jax.model.plant.State`.
    A controller whose ``flat`` is :data:`~quadload_jax.controllers.flat.VIA_APPLY` is called through its own
    ``apply`` on the unflattened state (with ``batch_axis`` where it takes one).  A hybrid cable's physics step
    is :func:`quadload_jax.fast_cable.hybrid_physics_step`."""
    dt = config.dt
    model = config.model
    k = controller.control_every
    flat = controller.flat
    n_ctrl_per_log = config.log_every // k
    n_log = config.n_steps() // config.log_every
    dtype = init_state.vel.dtype
    dt_ctrl = k * dt
    const = flat_constants(params)
    via_apply = flat == VIA_APPLY
    batch_kw = {"batch_axis": batch_axis} if controller.takes_batch_axis else {}
    motors, aero, sensing, latency = model.motors, model.aero, model.sensing, int(model.latency)
    observed = sensing or latency > 0
    environment, key_turb0, key_run = run_environment_and_keys(model, environment, key, dtype)
    run_words = frand.key_words(key_run)  # the per-instant draws: jax.random's, bit for bit (flat_random)
    turbulence = aero and model.turbulence
    turb = fr.turbulence_constants(environment.wind, dt_ctrl) if turbulence else None
    stage_times = (jnp.zeros((), dtype), jnp.asarray(0.5 * dt, dtype), jnp.asarray(dt, dtype))
    hybrid, ground = model.cable == "hybrid", model.ground
    if hybrid and cable_params is None:
        cable_params = make_cable_params(dtype=dtype)

    def ref_fn(tt):
        return mission_reference(mission, tt)

    def reference_with_rate(t):
        tt = jnp.asarray(t, dtype)
        return jax.jvp(ref_fn, (tt,), (jnp.ones_like(tt),))

    def physics_step(y, drive, forces, ex, status, i, trig=None):
        """One RK4 step; ``drive``: the held Inputs, or with motors the commanded speeds (4-tuple); ``forces``:
        the mixer's rotor thrusts (read by the hybrid cable's reference step)."""
        w0 = ex.get("w")
        if motors:
            inputs, w_next = fr.stage_inputs(params, ex["w"], drive, stage_times)
            ex = dict(ex, w=w_next)
        else:
            inputs = drive
        ext = None
        t = i * dt
        if aero:
            ext = tuple(fr.external_at(environment, t + tl, ex["gust"]) for tl in stage_times)
        if not hybrid:
            y_next, aux = flat_rk4_step(const, y, inputs, dt, trig, ext)
            finite = _finite(y_next)
            bits = plant.step_status(aux.cable_tension, aux.zeta_sq, y.roll, y.pitch, y.pz)
        else:
            if motors:
                speeds_at = lambda tl: motor_speed(jnp.stack(w0), jnp.stack(drive), params.motor_tau,  # noqa: E731
                                                   params.motor_rate_max, tl)
            else:
                speeds_at = lambda tl: forces_to_speeds(params, forces)  # noqa: E731
            gust = jnp.stack(ex["gust"]) if aero else None
            ext_at = (lambda tl: external_at(environment, t + tl, gust)) if aero else None  # noqa: E731
            hs = hybrid_physics_step(params, const, y, ex["cable"], inputs, dt, speeds_at=speeds_at,
                                     external_at=ext_at, ext=ext, trig=trig, restitution=cable_params.restitution,
                                     friction=cable_params.friction if ground else None, batch_axis=batch_axis)
            y_next, cst = hs.state, hs.cable
            bits = plant.step_status(hs.tension, hs.zeta_sq, y.roll, y.pitch, y.pz) & ~plant.STATUS_LOAD_ABOVE
            bits = bits | jnp.where(cst.slack, plant.STATUS_CABLE_SLACKENED, 0)
            if ground:  # the vehicle stops on the ground: a fatal event for a mission
                hit = y_next.pz < 0.0
                y_next = y_next._replace(pz=jnp.maximum(y_next.pz, 0.0),
                                         vz=jnp.where(hit, jnp.maximum(y_next.vz, 0.0), y_next.vz))
                bits = bits | jnp.where(hit, plant.STATUS_HIT_GROUND, 0)
            finite = _finite(y_next) & hs.cable_finite
            cst = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), cst, ex["cable"])
            ex = dict(ex, cable=cst, tension_peak=jnp.maximum(ex["tension_peak"], hs.peak_tension),
                      impulse=ex["impulse"] + hs.impulse)
        bits = bits.astype(jnp.int32) | jnp.where(finite, 0, plant.STATUS_NONFINITE).astype(jnp.int32)
        y_next = type(y)(*[jnp.where(finite, a, b) for a, b in zip(y_next, y)])
        return y_next, ex, status | bits

    def control_step(carry, _):
        y, ctrl_state, prev_vel, ex, status, i = carry
        t = i * dt
        trig = attitude_trig(y)
        accel = ((y.vx - prev_vel[0]) / dt, (y.vy - prev_vel[1]) / dt, (y.vz - prev_vel[2]) / dt)
        seen, seen_accel, seen_trig = y, accel, trig
        key_i = frand.fold_in(run_words, i) if (sensing or turbulence) else None
        if sensing:
            seen, seen_accel = fr.measure(environment.sensing, y, accel, frand.fold_in(key_i, 0))
        if latency > 0:
            (seen, seen_accel), line = fr.delay_swap(ex["line"], seen, seen_accel, (i // k) % latency)
            ex = dict(ex, line=line)
        if observed:
            seen_trig = attitude_trig(seen)
        if turbulence:
            tstate, gust = fr.turbulence_step(environment.wind, turb, ex["turb"], frand.fold_in(key_i, 1))
            ex = dict(ex, turb=tstate, gust=gust)
        if via_apply:
            obs = Observation(state=unflatten_state(seen), accel=jnp.stack(seen_accel))
            u, ctrl_state, info = controller.apply(gains, params, ctrl_state, obs, ref_fn, t, dt_ctrl, **batch_kw)
            cmd, euler_d = Inputs(*[u[j] for j in range(4)]), tuple(info["desired_euler"][j] for j in range(3))
        else:
            ref, dref = reference_with_rate(t)
            cmd, ctrl_state, euler_d = flat.apply(gains, params, ctrl_state,
                                                  FlatObservation(seen, seen_accel, seen_trig), ref, dref, dt_ctrl)
        forces, mix_bits = _mix(model.mixer, params, cmd)
        status = status | mix_bits
        if motors:
            drive = computed_once(tuple(fr.rotor_speed(params, f) for f in forces))
        else:
            drive = computed_once(forces_to_inputs(params, forces))
        # the held command over the control period; the velocity one step before its end is the next
        # measurement's (as the reference path)
        y_end, ex, status = physics_step(y, drive, forces, ex, status, i, trig)
        if k > 1:
            def hold(c, j):
                yy, ee, ss = physics_step(c[0], drive, forces, c[1], c[2], i + j)
                return (yy, ee, ss), None

            (y_end, ex, status), _ = jax.lax.scan(hold, (y_end, ex, status), jnp.arange(1, k - 1))
            last_vel = (y_end.vx, y_end.vy, y_end.vz)
            y_end, ex, status = physics_step(y_end, drive, forces, ex, status, i + k - 1)
        else:
            last_vel = (y.vx, y.vy, y.vz)
        y = y_end
        measured = (jnp.stack([seen.px, seen.py, seen.pz]), jnp.stack([seen.roll, seen.pitch, seen.yaw]))
        out = (jnp.stack(list(cmd)), forces, jnp.stack(list(euler_d)), measured if observed else None)
        return (y, ctrl_state, last_vel, ex, status, i + k), out

    def log_step(outer, _):
        carry, acc = outer
        y, _, _, ex, status, i = carry
        t = i * dt
        w_now, gust_now, cable_now = ex.get("w"), ex.get("gust"), ex.get("cable")
        if hybrid:  # the log interval's peak tension and jerk impulse
            zero = jnp.zeros((), dtype)
            carry = (*carry[:3], dict(ex, tension_peak=zero, impulse=zero), *carry[4:])
        carry, (cmds, forces, desired, seen) = jax.lax.scan(control_step, carry, None, length=n_ctrl_per_log)
        forces0 = jax.tree_util.tree_map(lambda f: f[0], forces)
        state = unflatten_state(y)
        rotor_speeds = forces_to_speeds(params, forces0)
        if motors:  # the speed the first RK4 stage uses (as the reference path)
            rotor_speeds = motor_speed(jnp.stack(list(w_now)), rotor_speeds, params.motor_tau, params.motor_rate_max,
                                       jnp.zeros((), dtype))
        ext = external_at(environment, t, jnp.stack(gust_now)) if aero else None
        _, aux = plant.vector_field(params, state, rotor_speeds, ext)
        ref = ref_fn(t)
        load_pos, load_vel = plant.load_position(params, state), plant.load_velocity(params, state)
        tension = aux.cable_tension
        if hybrid:
            load_pos = jnp.where(cable_now.slack, cable_now.load_pos, load_pos)
            load_vel = jnp.where(cable_now.slack, cable_now.load_vel, load_vel)
            tension = jnp.where(cable_now.slack, 0.0, jnp.maximum(tension, 0.0))
        row = Log(t=jnp.asarray(t, dtype), quad_pos=state.pos, quad_vel=state.vel, euler=state.euler,
                  body_rates=state.body_rates, cable=state.cable, cable_rate=state.cable_rate,
                  load_pos=load_pos, load_vel=load_vel,
                  load_mass=params.load_mass, cable_tension=tension, controls=aux.inputs,
                  controls_cmd=cmds[0], rotor_speeds=rotor_speeds, ref_pos=ref.pos, ref_vel=ref.vel, ref_acc=ref.acc,
                  desired_euler=desired[0], status=status,
                  measured_pos=seen[0][0] if observed else None, measured_euler=seen[1][0] if observed else None,
                  wind=ext.wind if aero else None,
                  cable_tension_peak=carry[3]["tension_peak"] if hybrid else None,
                  cable_impulse=carry[3]["impulse"] if hybrid else None)
        if episodes is not None:
            acc = online_update(acc, row, episodes, config.log_every * dt, params.cable_length, params.gravity,
                                band_deg)
        return (carry, acc), (row if keep_log else None)

    # the reference init gives the controller's initial state
    ref_ctrl0 = controller.init(gains, params, Observation(init_state, jnp.zeros(3, dtype)), ref_fn,
                                jnp.zeros((), dtype))
    y0 = flatten_state(init_state)
    ex0 = {}
    if motors:
        if init_rotor_speeds is None:
            init_rotor_speeds = jnp.minimum(plant.hover_rotor_speeds(params), params.rotor_speed_max)
        w0 = jnp.asarray(init_rotor_speeds, dtype) * jnp.ones(4, dtype)
        ex0["w"] = tuple(w0[j] for j in range(4))
    if latency > 0:
        zero = jnp.zeros((), dtype)
        ex0["line"] = fr.delay_init(y0, (zero, zero, zero), latency)
    if hybrid:
        ex0["cable"] = taut_cable_state(params, init_state) if init_cable is None else init_cable
        ex0["tension_peak"] = ex0["impulse"] = jnp.zeros((), dtype)
    if turbulence:
        tstate = turbulence_init(environment.wind, key_turb0)
        ex0["turb"] = tstate
        gust0 = turbulence_velocity(environment.wind, tstate)
        ex0["gust"] = tuple(gust0[j] for j in range(3))
    elif aero:  # no filters (PlantModel.turbulence): the gust stays zero
        ex0["gust"] = tuple(jnp.zeros((), dtype) for _ in range(3))
    carry0 = (y0, ref_ctrl0 if via_apply else flat.init(gains, params, ref_ctrl0), (y0.vx, y0.vy, y0.vz), ex0,
              jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    acc0 = online_init(episodes, dtype) if episodes is not None else None
    if batch_axis is not None:  # the carried values that start as constants vary over the batch from the start
        y_0, c_0, v_0, ex_0, st_0, i_0 = carry0
        peaks = {name: _per_member(ex_0[name], y0.px) for name in ("tension_peak", "impulse") if name in ex_0}
        carry0 = (y_0, c_0, v_0, dict(ex_0, **peaks), _per_member(st_0, y0.px), i_0)
        acc0 = _per_member(acc0, y0.px)
    body = jax.checkpoint(log_step, prevent_cse=False) if config.checkpoint else log_step
    ((y, _, _, _, status, _), acc), log = jax.lax.scan(body, (carry0, acc0), None, length=n_log)
    metrics = online_finalize(acc, episodes, band_deg) if episodes is not None else None
    return RolloutResult(log=log, final_state=unflatten_state(y), status=status, metrics=metrics)
