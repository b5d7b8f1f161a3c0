"""The one closed-loop rollout: a pure, jittable ``lax.scan`` over time (everything else reuses it).

Three nested scans: log samples <- controller updates (zero-order hold) <- RK4 physics steps.  The carry
holds the plant state, the controller's state, the held rotor speeds, the last velocity (for the measured
acceleration), a per-run status bitmask (see :mod:`quadload_jax.model.plant`) and, for the parts of the real
vehicle the static :class:`PlantModel` compiles in, the actual rotor speeds (motor lag), the measurement
delay line and the turbulence filter state.  A run whose state turns
non-finite is frozen at its last finite state and flagged, so one diverging member of a batch never
contaminates the others and logs stay plottable.

This general loop is the reference implementation.  Where it covers the run (a rigid or hybrid cable, any
controller with a flat form or the MPC; :func:`quadload_jax.fast_rollout.covers`) :func:`rollout` hands over to the fast path of
:mod:`quadload_jax.fast_rollout`, the same closed loop reformulated for throughput; ``SimConfig(fast=False)``
keeps the reference path (``tests/test_fast_path.py`` holds the two together).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import plant
from .controllers.common import Controller, Observation
from .integrators import rk4_step, tree_where as _tree_where
from .missions.square import Mission
from .missions.library import mission_reference
from .metrics import online_finalize, online_init, online_update
from .model.params import Params
from .model.cable import (CableParams, CableState, cartesian_from_chart, elastic_step, elastic_vector_field,
                    make_cable_params, taut_cable_state)
from .model.cable_events import hybrid_step
from .fast_rollout import covers, fast_rollout
from .model.environment import Environment, external_at, run_environment_and_keys
from .model.rotors import MIXERS, mix, mix_with, motor_speed
from .model.sensing import delay_init, delay_push, measure
from .model.wind import turbulence_init, turbulence_step, turbulence_velocity
from .schedules import LoadSchedule, load_mass_at, make_load_schedule  # noqa: F401  (re-exported)
from .rollout_types import (CABLES, DETACHED_LENGTH, LOG_INTERVAL, Log, PlantModel, RolloutResult,  # noqa: F401
                            SimConfig, log_every_steps)


def _all_finite(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _step_status(aux: plant.PlantAux, state: plant.State):
    return plant.step_status(aux.cable_tension, aux.zeta_sq, state.euler[0], state.euler[1], state.pos[2])


def _mix_status(mixer: str, params: Params, cmd):
    """Mixer output (rotor speeds) and its status bits."""
    if mixer == "clip":  # the paper's path, op for op
        speeds, saturated = mix(params, cmd)
        return speeds, jnp.where(saturated, plant.STATUS_SATURATED, 0).astype(jnp.int32)
    speeds, saturated, thrust_up, torque_up = mix_with(mixer, params, cmd)
    bits = (jnp.where(saturated, plant.STATUS_SATURATED, 0) | jnp.where(thrust_up, plant.STATUS_THRUST_GIVEN_UP, 0)
            | jnp.where(torque_up, plant.STATUS_TORQUE_GIVEN_UP, 0))
    return speeds, bits.astype(jnp.int32)


def rollout(
    params: Params,
    gains,
    mission: Mission,
    init_state: plant.State,
    controller: Controller,
    config: SimConfig = SimConfig(),
    *,
    episodes=None,
    keep_log: bool = True,
    band_deg: float = 0.2,
    load_schedule: LoadSchedule | None = None,
    environment: Environment | None = None,
    key=None,
    init_rotor_speeds=None,
    cable_params: CableParams | None = None,
    init_cable: CableState | None = None,
    release_time=None,
    batch_axis: str | None = None,
) -> RolloutResult:
    """Simulate the closed loop from ``init_state`` for ``config.duration`` seconds.

    Pure and unjitted (jit it, or use :func:`simulate`; vmap it for batches, see
    :mod:`quadload_jax.batch`).  ``params``/``gains``/``mission``/``init_state``/``load_schedule``/
    ``environment``/``key`` are pytrees of arrays; ``controller``, ``config``, ``episodes``, ``keep_log`` and
    ``band_deg`` are static.

    Args:
      episodes: :class:`~quadload_jax.metrics.Episodes` of the mission; when given, the metrics are
        accumulated online in the carry (memory independent of the number of steps).
      keep_log: return the logged series (False: only status, final state and online metrics).
      band_deg: stabilisation band of the online metrics, deg.
      load_schedule: time-varying load mass (replaces ``params.load_mass`` in the plant only).
      environment: sensing noise, wind and pushes (:class:`~quadload_jax.model.environment.Environment`), used
        as ``config.model`` says (None: perfect sensing, calm air, no push).
      key: ``jax.random`` key (``jax.random.PRNGKey(seed)``) of the run's noise and turbulence draws (None:
        ``PRNGKey(0)``); the draw at a control instant is the key folded with the physics step index.
      init_rotor_speeds: rotor speeds at t = 0, rad/s (4,), with motor dynamics (None: the speeds that
        hold vehicle and load in hover, within the speed limit).
      cable_params: restitution, stiffness, damping and ground friction of a hybrid or elastic cable
        (:func:`~quadload_jax.model.cable.make_cable_params`; None: its defaults).
      init_cable: the Cartesian load and mode at t = 0 (:class:`~quadload_jax.model.cable.CableState`; None: taut,
        where ``init_state``'s chart puts the load).  A slack start needs ``init_state``'s cable fields
        synced (:func:`~quadload_jax.model.cable.slack_cable_state`).
      release_time: s; with a hybrid or elastic cable the cable is detached from this time on (the load
        falls freely; None: never).
      batch_axis: the axis name of an enclosing ``vmap`` over runs (:func:`~quadload_jax.batch.batched_rollout`
        gives it): the hybrid cable then runs its event machinery only in steps where a member of the
        batch needs it (same results, :func:`~quadload_jax.integrators.batch_cond`).  None: no named batch.

    Returns:
      :class:`RolloutResult` with ``n_log = n_steps // config.log_every`` logged samples, the first at
      t = 0, each recorded at the start of its log interval.
    """
    dt = config.dt
    model = config.model
    k = controller.control_every
    if config.log_every % k != 0:
        raise ValueError(f"log_every ({config.log_every}) must be a multiple of control_every ({k})")
    if model.mixer not in MIXERS:
        raise ValueError(f"mixer must be one of {MIXERS}, got {model.mixer!r}")
    if model.cable not in CABLES:
        raise ValueError(f"cable must be one of {CABLES}, got {model.cable!r}")
    if model.cable == "rigid" and (release_time is not None or init_cable is not None):
        raise ValueError("a release or a slack start needs a hybrid or elastic cable")
    if model.cable == "rigid" and model.ground:
        raise ValueError("the ground needs a hybrid or elastic cable (a rigid cable cannot rest a load on it)")
    if int(model.latency) != model.latency or model.latency < 0:
        raise ValueError(f"latency must be a whole number of control periods >= 0, got {model.latency!r}")
    n_ctrl_per_log = config.log_every // k
    n_log = config.n_steps() // config.log_every
    if n_log < 1:
        raise ValueError("duration shorter than one log interval")
    if covers(controller, config, load_schedule=load_schedule, init_cable=init_cable, release_time=release_time):
        return fast_rollout(params, gains, mission, init_state, controller, config, episodes=episodes,
                            keep_log=keep_log, band_deg=band_deg, batch_axis=batch_axis, environment=environment,
                            key=key, init_rotor_speeds=init_rotor_speeds, cable_params=cable_params,
                            init_cable=init_cable)
    dtype = init_state.vel.dtype
    ref_fn = lambda tt: mission_reference(mission, tt)  # noqa: E731
    dt_ctrl = k * dt
    motors, aero, sensing, latency = model.motors, model.aero, model.sensing, int(model.latency)
    observed = sensing or latency > 0
    environment, key_turb0, key_run = run_environment_and_keys(model, environment, key, dtype)
    cable, ground = model.cable, model.ground
    if cable != "rigid" and cable_params is None:
        cable_params = make_cable_params(dtype=dtype)

    def attached(p, tt):
        """``p`` with the cable length of a detached cable from ``release_time`` on."""
        if release_time is None:
            return p
        return p._replace(cable_length=jnp.where(tt >= release_time, jnp.asarray(DETACHED_LENGTH, dtype),
                                                 p.cable_length))

    def plant_params(tt):
        if load_schedule is None:
            return params
        return params._replace(load_mass=load_mass_at(load_schedule, tt).astype(params.load_mass.dtype))

    batch_kw = {"batch_axis": batch_axis} if controller.takes_batch_axis else {}

    # The carry's extras (present only for the features compiled in): actual rotor speeds, the delay line,
    # the turbulence filter state and its held gust velocity.
    def physics_step(carry, _):
        state, rotor_cmd, ex, status, i = carry
        t = i * dt
        old_cable = ex.get("cable")
        if cable != "rigid":
            new_state, ex, aux, bits = _cable_step(plant_params(t), state, rotor_cmd, ex, t)
            status = status | bits
        elif not (motors or aero):  # the paper's path, op for op

            def f(tt, y):
                return plant.vector_field(plant_params(tt), y, rotor_cmd)

            new_state, aux = rk4_step(f, t, state, dt)
        else:
            # Local stage times (0, dt/2, dt): exact in any precision, whatever t is.
            def f(tl, y):
                speeds = (motor_speed(ex["w"], rotor_cmd, params.motor_tau, params.motor_rate_max, tl)
                          if motors else rotor_cmd)
                ext = external_at(environment, t + tl, ex["gust"]) if aero else None
                return plant.vector_field(plant_params(t + tl), y, speeds, ext)

            new_state, aux = rk4_step(f, jnp.zeros((), dtype), state, dt)
        if motors:
            ex = dict(ex, w=motor_speed(ex["w"], rotor_cmd, params.motor_tau, params.motor_rate_max,
                                        jnp.asarray(dt, dtype)))
        finite = _all_finite(new_state)
        step_bits = _step_status(aux, state)
        if cable != "rigid":  # the Cartesian load has no chart to leave: only the taut mode's faults count
            step_bits = step_bits & ~plant.STATUS_LOAD_ABOVE
            finite = finite & _all_finite(ex["cable"])
            ex = dict(ex, cable=_tree_where(finite, ex["cable"], old_cable))
        status = status | step_bits | jnp.where(finite, 0, plant.STATUS_NONFINITE)
        new_state = _tree_where(finite, new_state, state)
        return (new_state, rotor_cmd, ex, status, i + 1), None

    def _cable_step(p, state, rotor_cmd, ex, t):
        """One physics step with the hybrid or elastic cable (and the ground): (state, ex, aux, status bits)."""
        cst = ex["cable"]
        if release_time is not None:  # detached from release_time on: slack, and never taut again
            lp, lv = cartesian_from_chart(p, state)
            # a taut hybrid cable's load is where the chart says; the elastic one's is always Cartesian
            newly = (t >= release_time) & ~cst.slack & (cable == "hybrid")
            cst = CableState(cst.slack | (t >= release_time), jnp.where(newly, lp, cst.load_pos),
                             jnp.where(newly, lv, cst.load_vel))
            p = attached(p, t)
        w0 = ex.get("w")
        speeds_at = ((lambda tl: motor_speed(w0, rotor_cmd, params.motor_tau, params.motor_rate_max, tl))
                     if motors else (lambda tl: rotor_cmd))
        ext_at = (lambda tl: external_at(environment, t + tl, ex["gust"])) if aero else None
        friction = cable_params.friction if ground else None
        if cable == "hybrid":
            new_state, cst, aux, events = hybrid_step(p, state, cst, speeds_at, dt, ext_at, cable_params.restitution,
                                                 friction, batch_axis=batch_axis)
        else:
            new_state, cst, aux = elastic_step(p, state, cst, speeds_at, dt, cable_params.stiffness,
                                               cable_params.damping, ext_at, friction)
            events = None
        bits = jnp.where(cst.slack, plant.STATUS_CABLE_SLACKENED, 0)
        if ground:  # the vehicle stops on the ground: a fatal event for a mission
            hit = new_state.pos[2] < 0.0
            new_state = new_state._replace(
                pos=new_state.pos.at[2].set(jnp.maximum(new_state.pos[2], 0.0)),
                vel=new_state.vel.at[2].set(jnp.where(hit, jnp.maximum(new_state.vel[2], 0.0), new_state.vel[2])))
            bits = bits | jnp.where(hit, plant.STATUS_HIT_GROUND, 0)
        # the log interval's peak tension and jerk impulse (reset by log_step)
        peak = events.peak_tension if events is not None else jnp.maximum(aux.cable_tension, 0.0)
        jerk = events.impulse if events is not None else jnp.zeros((), dtype)
        ex = dict(ex, cable=cst, tension_peak=jnp.maximum(ex["tension_peak"], peak), impulse=ex["impulse"] + jerk)
        return new_state, ex, aux, bits.astype(jnp.int32)

    def control_step(carry, _):
        state, ctrl_state, prev_vel, ex, status, i = carry
        t = i * dt
        obs = Observation(state=state, accel=(state.vel - prev_vel) / dt)
        key_i = jax.random.fold_in(key_run, i) if (observed or aero) else None
        if observed:
            if sensing:
                obs = measure(environment.sensing, obs, jax.random.fold_in(key_i, 0))
            if latency > 0:
                obs, line = delay_push(ex["line"], obs)
                ex = dict(ex, line=line)
        if aero and model.turbulence:
            tstate = turbulence_step(environment.wind, ex["turb"], jax.random.fold_in(key_i, 1), dt_ctrl)
            ex = dict(ex, turb=tstate, gust=turbulence_velocity(environment.wind, tstate))
        cmd, ctrl_state, info = controller.apply(gains, params, ctrl_state, obs, ref_fn, t, dt_ctrl, **batch_kw)
        rotor_speeds, mix_bits = _mix_status(model.mixer, params, cmd)
        status = status | mix_bits
        # Velocity one physics step before the end of this control period (for the next measurement).
        if k > 1:
            (state, _, ex, status, i), _ = jax.lax.scan(
                physics_step, (state, rotor_speeds, ex, status, i), None, length=k - 1
            )
        last_vel = state.vel
        (state, _, ex, status, i), _ = physics_step((state, rotor_speeds, ex, status, i), None)
        seen = (obs.state.pos, obs.state.euler) if observed else None
        out = (cmd, rotor_speeds, info, seen)
        return (state, ctrl_state, last_vel, ex, status, i), out

    def log_step(outer, _):
        carry, acc = outer
        state, ctrl_state, prev_vel, ex, status, i = carry
        t = i * dt
        w_now, gust_now, cable_now = ex.get("w"), ex.get("gust"), ex.get("cable")
        if cable != "rigid":
            zero = jnp.zeros((), dtype)
            carry = (state, ctrl_state, prev_vel, dict(ex, tension_peak=zero, impulse=zero), status, i)
        carry, (cmds, speeds, infos, seen) = jax.lax.scan(control_step, carry, None, length=n_ctrl_per_log)
        # Sample recorded at the start of the interval, with the control applied during it.
        # (with motors: the speed the first RK4 stage uses, i.e. the command itself when tau = 0)
        rotor_speeds = (motor_speed(w_now, speeds[0], params.motor_tau, params.motor_rate_max, jnp.zeros((), dtype))
                        if motors else speeds[0])
        p_t = plant_params(t)
        ext = external_at(environment, t, gust_now) if aero else None
        _, aux = plant.vector_field(p_t, state, rotor_speeds, ext)
        load_pos, load_vel = plant.load_position(p_t, state), plant.load_velocity(p_t, state)
        tension = aux.cable_tension
        if cable == "hybrid":
            load_pos, load_vel = cable_now.load_pos, cable_now.load_vel
            tension = jnp.where(cable_now.slack, 0.0, jnp.maximum(tension, 0.0))
        elif cable == "elastic":
            load_pos, load_vel = cable_now.load_pos, cable_now.load_vel
            tension = elastic_vector_field(attached(p_t, t), state, load_pos, load_vel, rotor_speeds,
                                           cable_params.stiffness, cable_params.damping, ext)[1].cable_tension
        ref = ref_fn(t)
        row = Log(
            t=jnp.asarray(t, dtype),
            quad_pos=state.pos,
            quad_vel=state.vel,
            euler=state.euler,
            body_rates=state.body_rates,
            cable=state.cable,
            cable_rate=state.cable_rate,
            load_pos=load_pos,
            load_vel=load_vel,
            load_mass=p_t.load_mass,
            cable_tension=tension,
            controls=aux.inputs,
            controls_cmd=cmds[0],
            rotor_speeds=rotor_speeds,
            ref_pos=ref.pos,
            ref_vel=ref.vel,
            ref_acc=ref.acc,
            desired_euler=infos["desired_euler"][0],
            status=status,
            measured_pos=seen[0][0] if observed else None,
            measured_euler=seen[1][0] if observed else None,
            wind=ext.wind if aero else None,
            cable_tension_peak=carry[3]["tension_peak"] if cable != "rigid" else None,
            cable_impulse=carry[3]["impulse"] if cable != "rigid" else None,
        )
        if episodes is not None:
            acc = online_update(acc, row, episodes, config.log_every * dt, params.cable_length, params.gravity,
                                band_deg)
        return (carry, acc), (row if keep_log else None)

    obs0 = Observation(init_state, jnp.zeros(3, dtype))
    ctrl_state = controller.init(gains, params, obs0, ref_fn, jnp.zeros((), dtype))
    ex0 = {}
    if motors:
        if init_rotor_speeds is None:
            init_rotor_speeds = jnp.minimum(plant.hover_rotor_speeds(params), params.rotor_speed_max)
        ex0["w"] = jnp.asarray(init_rotor_speeds, dtype) * jnp.ones(4, dtype)
    if latency > 0:
        ex0["line"] = delay_init(obs0, latency)
    if cable != "rigid":
        ex0["cable"] = taut_cable_state(params, init_state) if init_cable is None else init_cable
        ex0["tension_peak"] = ex0["impulse"] = jnp.zeros((), dtype)
    if aero and model.turbulence:
        tstate = turbulence_init(environment.wind, key_turb0)
        ex0["turb"] = tstate
        ex0["gust"] = turbulence_velocity(environment.wind, tstate)
    elif aero:  # still air but for the deterministic wind field: no filters (PlantModel.turbulence)
        ex0["gust"] = jnp.zeros(3, dtype)
    carry0 = (init_state, ctrl_state, init_state.vel, ex0, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    acc0 = online_init(episodes, dtype) if episodes is not None else None
    body = jax.checkpoint(log_step, prevent_cse=False) if config.checkpoint else log_step
    ((state, _, _, _, status, _), acc), log = jax.lax.scan(body, (carry0, acc0), None, length=n_log)
    metrics = online_finalize(acc, episodes, band_deg) if episodes is not None else None
    return RolloutResult(log=log, final_state=state, status=status, metrics=metrics)


def _single(params, gains, mission, init_state, controller, config: SimConfig = SimConfig(), **kwargs):
    if config.fast_min_batch > 1:  # one run: the reference path is the faster one
        config = config._replace(fast=False)
    return rollout(params, gains, mission, init_state, controller, config, **kwargs)


simulate = jax.jit(_single, static_argnames=("controller", "config", "episodes", "keep_log", "band_deg"))
simulate.__doc__ = """Jitted :func:`rollout` of one run (``controller`` and ``config`` static); it takes the fast path
only with ``config.fast_min_batch <= 1`` (one run is faster on the reference path)."""
