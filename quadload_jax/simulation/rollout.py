"""The closed loop: one pure, jittable ``lax.scan`` over time for every plant, cable, controller and batch size.

Three nested scans: log samples <- controller updates (zero-order hold) <- RK4 physics steps
(:func:`quadload_jax.simulation.physics.physics_step`).  The state is a
:class:`~quadload_jax.model.dynamics.ScalarState` of 16 scalars, so a vmapped batch is a structure of contiguous
(B,) arrays and a run computes the same arithmetic alone as in a batch of any size.  The carry holds the
plant state, the controller's state, the last velocity (for the measured acceleration), a per-run status
bitmask (see :mod:`quadload_jax.model.plant`) and, for the parts of the real vehicle the static
:class:`PlantModel` compiles in, the actual rotor speeds (motor lag), the measurement delay line or the
motion capture's, IMU's and estimator's state (:mod:`quadload_jax.simulation.sensors`, run after every physics
step), the turbulence filter state and the Cartesian load of a cable that can go slack.  A run whose state turns
non-finite is frozen at its last finite state and flagged, so one diverging member of a batch never
contaminates the others and logs stay plottable.

The controller is called through its scalar form where it has one (``Controller.law``: PD and SMC, the
command's rate in closed form) and otherwise through its own ``apply`` on the state as vectors (the MPC, a
user's controller).  :func:`loop_stepper` gives the same steps one control period at a time (an environment for
learning steps through it).  A log sample is computed from the sample's state with
:func:`quadload_jax.model.plant.vector_field`, so logs and metrics mean the same for every configuration.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..controllers.common import Controller, Observation
from ..controllers.laws import VIA_APPLY, ScalarObservation
from ..missions.schedules import LoadSchedule, load_mass_at, make_load_schedule  # noqa: F401  (re-exported)
from ..missions.square import Mission
from ..model import draws, plant
from ..model.cable import CableParams, CableState, elastic_vector_field, make_cable_params, taut_cable_state
from ..model.dynamics import Inputs, attitude_trig, components, forces_to_inputs, forces_to_speeds, from_scalars, \
    plant_constants, to_scalars
from ..model.environment import Environment, external_at, run_environment_and_keys
from ..model.params import Params
from ..model.rotors import MIXERS, motor_speed, speeds_from_forces
from ..model.sensing import delay_init, delay_swap, measure_scalars, suite_steps
from ..model.wind import turbulence_constants, turbulence_gust_step, turbulence_init, turbulence_velocity
from ..numerics import computed_once, per_member
from .metrics import online_finalize, online_init, online_update
from .physics import Run, mix_with_status, physics_step
from .sensors import suite_init, suite_seen, suite_step
from .records import (CABLES, DETACHED_LENGTH, LOG_INTERVAL, Conditions, Log, Output, PlantModel,  # noqa: F401
                      RolloutResult, SimConfig, log_every_steps, loop_records)


def _check(controller, config: SimConfig, init_cable, release_time):
    model, k = config.model, controller.control_every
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
    if model.sensors is not None:
        if model.latency:
            raise ValueError("a sensor suite has its own latencies: PlantModel.latency must be 0")
        suite_steps(model.sensors, config.dt)
    if config.n_steps() // config.log_every < 1:
        raise ValueError("duration shorter than one log interval")


def _observe(run: Run, y, accel, ex, i):
    """What the controller sees at the control instant ``i`` (the state sensor's noisy, late measurement or the
    estimator's estimate) and the turbulence advanced:
    ``(seen ScalarState, seen accel 3-tuple, ex)``."""
    model, k = run.model, run.controller.control_every
    seen, seen_accel = y, accel
    key_i = draws.fold_in(run.run_words, i) if (model.sensing or run.turbulence) else None
    if model.sensors is not None:
        seen, seen_accel = suite_seen(run, y, ex)
    elif model.sensing:
        seen, seen_accel = measure_scalars(run.environment.sensing, y, accel, draws.fold_in(key_i, 0))
    if model.latency > 0:
        (seen, seen_accel), line = delay_swap(ex["line"], (seen, seen_accel), (i // k) % int(model.latency))
        ex = dict(ex, line=line)
    if run.turbulence:
        tstate, gust = turbulence_gust_step(run.environment.wind, run.turb, ex["turb"], draws.fold_in(key_i, 1))
        ex = dict(ex, turb=tstate, gust=gust)
    return seen, seen_accel, ex


def _command(run: Run, ctrl_state, seen, seen_accel, seen_trig, t):
    """The controller's command at ``t``: ``(Inputs, ctrl_state, desired Euler angles 3-tuple)``."""
    controller, dt_ctrl = run.controller, run.controller.control_every * run.config.dt
    law = controller.law
    if law is None or law == VIA_APPLY:
        batch_kw = {"batch_axis": run.batch_axis} if controller.takes_batch_axis else {}
        obs = Observation(state=from_scalars(seen), accel=jnp.stack(seen_accel))
        u, ctrl_state, info = controller.apply(run.gains, run.params, ctrl_state, obs, run.reference, t, dt_ctrl,
                                               **batch_kw)
        return Inputs(*components(u, 4)), ctrl_state, components(info["desired_euler"])
    tt = jnp.asarray(t, run.dtype)
    ref, dref = jax.jvp(run.reference, (tt,), (jnp.ones_like(tt),))
    u, ctrl_state, info = law.apply(run.gains, run.params, ctrl_state, ScalarObservation(seen, seen_accel, seen_trig),
                                     ref, dref, dt_ctrl)
    return u, ctrl_state, info["desired_euler"]


def _measure(run: Run, carry):
    """The control instant of ``carry``: ``(true Trig, ScalarObservation the controller sees, extras)``."""
    y, _, prev_vel, ex, _, i = carry
    dt = run.config.dt
    trig = attitude_trig(y)
    accel = ((y.vx - prev_vel[0]) / dt, (y.vy - prev_vel[1]) / dt, (y.vz - prev_vel[2]) / dt)
    seen, seen_accel, ex = _observe(run, y, accel, ex, i)
    seen_trig = attitude_trig(seen) if run.observed else trig
    return trig, ScalarObservation(seen, seen_accel, seen_trig), ex


def _control_step(run: Run, carry, _):
    """One control period: measure, command, mix, then hold the command over ``control_every`` physics steps."""
    y, ctrl_state, prev_vel, ex, status, i = carry
    dt, k = run.config.dt, run.controller.control_every
    t = i * dt
    trig, (seen, seen_accel, seen_trig), ex = _measure(run, carry)
    cmd, ctrl_state, euler_d = _command(run, ctrl_state, seen, seen_accel, seen_trig, t)
    forces, mix_bits = mix_with_status(run.model.mixer, run.params, cmd)
    status = status | mix_bits
    if run.model.motors:
        drive = computed_once(tuple(speeds_from_forces(run.params, f) for f in forces))
    else:
        drive = computed_once(forces_to_inputs(run.params, forces))
    suite = run.model.sensors is not None
    if k == 1:
        last_vel = (y.vx, y.vy, y.vz)
        y, ex, status = physics_step(run, y, drive, forces, ex, status, i, trig)
        if suite:
            ex = suite_step(run, y, ex, i + 1)
    else:  # the velocity one step before the period's end is the next measurement's
        def hold(c, j):
            yy, ee, ss, _ = c
            y1, e1, s1 = physics_step(run, yy, drive, forces, ee, ss, i + j)
            if suite:
                e1 = suite_step(run, y1, e1, i + j + 1)
            return (y1, e1, s1, (yy.vx, yy.vy, yy.vz)), None

        (y, ex, status, last_vel), _ = jax.lax.scan(hold, (y, ex, status, (y.vx, y.vy, y.vz)), jnp.arange(k))
    measured = (jnp.stack([seen.px, seen.py, seen.pz]), jnp.stack([seen.roll, seen.pitch, seen.yaw]))
    out = (jnp.stack(list(cmd)), forces, jnp.stack(list(euler_d)), measured if run.observed else None)
    return (y, ctrl_state, last_vel, ex, status, i + k), out


def _log_row(run: Run, y, ex, status, t, cmds, forces, desired, seen, peaks) -> Log:
    """The log sample at the start of an interval (``t`` s), with the control applied during it."""
    params, dtype, model = run.plant_params(t, released=False), run.dtype, run.model
    state = from_scalars(y)
    rotor_speeds = forces_to_speeds(run.params, jax.tree_util.tree_map(lambda f: f[0], forces))
    if model.motors:  # the speed the first RK4 stage uses
        rotor_speeds = motor_speed(jnp.stack(list(ex["w"])), rotor_speeds, run.params.motor_tau,
                                   run.params.motor_rate_max, jnp.zeros((), dtype), run.params.motor_tau_down)
    ext = external_at(run.environment, t, jnp.stack(ex["gust"])) if model.aero else None
    _, aux = plant.vector_field(params, state, rotor_speeds, ext)
    load_pos, load_vel, tension = plant.load_position(params, state), plant.load_velocity(params, state), \
        aux.cable_tension
    if model.cable == "hybrid":
        cab = ex["cable"]
        load_pos = jnp.where(cab.slack, cab.load_pos, load_pos)
        load_vel = jnp.where(cab.slack, cab.load_vel, load_vel)
        # the interval's jerks as their impulse averaged over it (a load carried by a chatter of jerks pulls)
        tension = jnp.where(cab.slack, 0.0, jnp.maximum(tension, 0.0)) + peaks[1] / (run.config.log_every *
                                                                                      run.config.dt)
    elif model.cable == "elastic":
        cp = run.cable_params
        load_pos, load_vel = ex["cable"].load_pos, ex["cable"].load_vel
        tension = elastic_vector_field(run.plant_params(t), state, load_pos, load_vel, rotor_speeds, cp.stiffness,
                                       cp.damping, ext)[1].cable_tension
    ref = run.reference(t)
    return Log(t=jnp.asarray(t, dtype), quad_pos=state.pos, quad_vel=state.vel, euler=state.euler,
               body_rates=state.body_rates, cable=state.cable, cable_rate=state.cable_rate, load_pos=load_pos,
               load_vel=load_vel, load_mass=params.load_mass, cable_tension=tension, controls=aux.inputs,
               controls_cmd=cmds[0], rotor_speeds=rotor_speeds, ref_pos=ref.pos, ref_vel=ref.vel, ref_acc=ref.acc,
               desired_euler=desired[0], status=status,
               measured_pos=seen[0][0] if run.observed else None,
               measured_euler=seen[1][0] if run.observed else None,
               wind=ext.wind if model.aero else None,
               cable_tension_peak=peaks[0] if run.slack_cable else None,
               cable_impulse=peaks[1] if run.slack_cable else None)


def _log_step(run: Run, episodes, keep_log, band_deg, outer, _):
    """One log interval: its control periods, then the sample at its start (and the online metrics)."""
    carry, acc = outer
    y, _, _, ex, status, i = carry
    t = i * run.config.dt
    if run.slack_cable:  # the log interval's peak tension and jerk impulse
        zero = jnp.zeros((), run.dtype)
        carry = (*carry[:3], dict(ex, tension_peak=zero, impulse=zero), *carry[4:])
    n_ctrl = run.config.log_every // run.controller.control_every
    carry, (cmds, forces, desired, seen) = jax.lax.scan(lambda c, x: _control_step(run, c, x), carry, None,
                                                        length=n_ctrl)
    peaks = (carry[3]["tension_peak"], carry[3]["impulse"]) if run.slack_cable else None
    row = _log_row(run, y, ex, status, t, cmds, forces, desired, seen, peaks)
    if episodes is not None:
        acc = online_update(acc, row, episodes, run.config.log_every * run.config.dt, run.params.cable_length,
                            run.params.gravity, band_deg, attached_until=run.release_time)
    return (carry, acc), (row if keep_log else None)


def _initial_extras(run: Run, init_state, y0, init_rotor_speeds, init_cable, key_turb0):
    """The carry's extras at t = 0 (present only for the features compiled in)."""
    params, dtype, model = run.params, run.dtype, run.model
    ex0 = {}
    if model.motors:
        if init_rotor_speeds is None:
            init_rotor_speeds = jnp.minimum(plant.hover_rotor_speeds(params), params.rotor_speed_max)
        w0 = jnp.asarray(init_rotor_speeds, dtype) * jnp.ones(4, dtype)
        ex0["w"] = tuple(w0[j] for j in range(4))
    if model.sensors is not None:
        ex0["est"] = suite_init(run, y0)
    if model.latency > 0:
        zero = jnp.zeros((), dtype)
        ex0["line"] = delay_init((y0, (zero, zero, zero)), int(model.latency))
    if run.slack_cable:
        ex0["cable"] = taut_cable_state(params, init_state) if init_cable is None else init_cable
        ex0["tension_peak"] = ex0["impulse"] = jnp.zeros((), dtype)
    if run.turbulence:
        tstate = turbulence_init(run.environment.wind, key_turb0)
        ex0["turb"] = tstate
        gust0 = turbulence_velocity(run.environment.wind, tstate)
        ex0["gust"] = components(gust0)
    elif model.aero:  # no filters (PlantModel.turbulence): the gust stays zero
        ex0["gust"] = tuple(jnp.zeros((), dtype) for _ in range(3))
    return ex0


def _make_run(params, gains, mission, controller, config, environment, key_run, conditions: Conditions, batch_axis,
              dtype) -> Run:
    """The run's record: its arrays, the values computed once per run, its static settings."""
    model, cable_params = config.model, conditions.cable_params
    if model.cable != "rigid" and cable_params is None:
        cable_params = make_cable_params(dtype=dtype)
    turbulence = model.aero and model.turbulence
    return Run(params=params, gains=gains, mission=mission, controller=controller, config=config,
                const=plant_constants(params), environment=environment,
                run_words=draws.key_words(key_run) if (model.sensing or turbulence) else None,
                turb=turbulence_constants(environment.wind, controller.control_every * config.dt)
                if turbulence else None,
                cable_params=cable_params, load_schedule=conditions.load_schedule,
                release_time=conditions.release_time,
                batch_axis=batch_axis, dtype=dtype)


def _initial_carry(run: Run, init_state, episodes, init_rotor_speeds, init_cable, key_turb0):
    """``(carry, metrics accumulator)`` at t = 0."""
    controller, gains, params, dtype = run.controller, run.gains, run.params, run.dtype
    ctrl0 = controller.init(gains, params, Observation(init_state, jnp.zeros(3, dtype)), run.reference,
                            jnp.zeros((), dtype))
    if controller.law is not None and controller.law != VIA_APPLY:
        ctrl0 = controller.law.init(gains, params, ctrl0)
    y0 = to_scalars(init_state)
    ex0 = _initial_extras(run, init_state, y0, init_rotor_speeds, init_cable, key_turb0)
    status0 = jnp.zeros((), jnp.int32)
    acc0 = online_init(episodes, dtype) if episodes is not None else None
    if run.batch_axis is not None:  # the carried values that start as constants vary over the batch from the start
        ex0 = dict(ex0, **{name: per_member(ex0[name], y0.px) for name in ("tension_peak", "impulse") if name in ex0})
        status0, acc0 = per_member(status0, y0.px), per_member(acc0, y0.px)
    return (y0, ctrl0, (y0.vx, y0.vy, y0.vz), ex0, status0, jnp.zeros((), jnp.int32)), acc0


def rollout(params: Params, gains, mission: Mission, init_state: plant.State, controller: Controller,
            config: SimConfig = SimConfig(), conditions: Conditions | None = None, output: Output | None = None, *,
            batch_axis: str | None = None, **options) -> RolloutResult:
    """Simulate the closed loop from ``init_state`` for ``config.duration`` seconds.

    Pure and unjitted (jit it, or use :func:`simulate`; vmap it for batches, see
    :mod:`quadload_jax.simulation.batch`).  ``params``/``gains``/``mission``/``init_state``/``conditions`` are
    pytrees of arrays; ``controller``, ``config`` and ``output`` are static.

    Args:
      conditions: :class:`Conditions`: the load schedule, environment, random key, cable parameters,
        release time and the initial load and rotor speeds (None: none of them).
      output: :class:`Output`: the episodes of the online metrics, whether to keep the log, the
        stabilisation band (None: the log, no online metrics).
      batch_axis: the axis name of an enclosing ``vmap`` over runs (:func:`~quadload_jax.simulation.batch.batched_rollout`
        gives it): the hybrid cable then runs its event machinery only in steps where a member of the
        batch needs it (same results, :func:`~quadload_jax.model.integrators.batch_cond`).  None: no named batch.
      **options: any field of :class:`Conditions` or :class:`Output` by its name (``keep_log=False``,
        ``environment=env``, ...), put into the records given.

    Returns:
      :class:`RolloutResult` with ``n_log = n_steps // config.log_every`` logged samples, the first at
      t = 0, each recorded at the start of its log interval.
    """
    cond, out = loop_records(conditions, output, options)
    _check(controller, config, cond.init_cable, cond.release_time)
    dtype = init_state.vel.dtype
    environment, key_turb0, key_run = run_environment_and_keys(config.model, cond.environment, cond.key, dtype)
    run = _make_run(params, gains, mission, controller, config, environment, key_run, cond, batch_axis, dtype)
    carry0, acc0 = _initial_carry(run, init_state, out.episodes, cond.init_rotor_speeds, cond.init_cable, key_turb0)

    def body(outer, x):
        return _log_step(run, out.episodes, out.keep_log, out.band_deg, outer, x)

    if config.checkpoint:
        body = jax.checkpoint(body, prevent_cse=False)
    ((y, _, _, _, status, _), acc), log = jax.lax.scan(body, (carry0, acc0), None,
                                                       length=config.n_steps() // config.log_every)
    metrics = online_finalize(acc, out.episodes, out.band_deg) if out.episodes is not None else None
    return RolloutResult(log=log, final_state=from_scalars(y), status=status, metrics=metrics)


def loop_stepper(params: Params, gains, mission: Mission, init_state: plant.State, controller: Controller,
                 config: SimConfig = SimConfig(), conditions: Conditions | None = None, *, periods: int = 1,
                 batch_axis: str | None = None, **options):
    """The loop as a map of its carry, for every plant and cable: ``(carry0, observe, advance)``.

    ``carry0`` is the loop's carry at t = 0, ``advance(carry)`` the carry ``periods`` control periods
    (``periods * controller.control_every`` physics steps) later -- the closed loop's own steps, those of
    :func:`rollout` -- and ``observe(carry)`` the :class:`~quadload_jax.controllers.laws.ScalarObservation` the
    controller sees at the carry's next control instant (pure, keyed by the step index: the same noisy, late
    measurement the loop computes there).  The carry is ``(ScalarState, controller state, last velocity
    3-tuple, extras dict, status bits, step index)``: the first four hold the loop's continuous state (the
    extras: rotor speeds with motor dynamics, the delay line, the sensors and estimator, the turbulence
    filters, the Cartesian load of a cable that can go slack), the status is the run's bitmask so far.  A caller
    may replace the controller state between calls (an environment writes its agent's action there).
    Arguments as :func:`rollout` (every field of :class:`Conditions`; no metrics, no log)."""
    cond, _ = loop_records(conditions, None, options)
    _check(controller, config, cond.init_cable, cond.release_time)
    dtype = init_state.vel.dtype
    environment, key_turb0, key_run = run_environment_and_keys(config.model, cond.environment, cond.key, dtype)
    run = _make_run(params, gains, mission, controller, config, environment, key_run, cond, batch_axis, dtype)
    carry0, _ = _initial_carry(run, init_state, None, cond.init_rotor_speeds, cond.init_cable, key_turb0)

    def observe(carry):
        return _measure(run, carry)[1]

    def advance(carry):
        carry, _ = jax.lax.scan(lambda c, x: _control_step(run, c, x), carry, None, length=periods)
        return carry

    return carry0, observe, advance


def control_periods(params: Params, gains, mission: Mission, init_state: plant.State, controller: Controller,
                    config: SimConfig = SimConfig(), conditions: Conditions | None = None, *, periods: int = 1,
                    **options):
    """``(carry0, advance)`` of :func:`loop_stepper` for a taut trim, for linearising the sampled closed loop
    (:mod:`quadload_jax.stability`): a rigid cable only (``config.model.cable``), no load schedule and no
    release; arguments as :func:`rollout` (of :class:`Conditions`: the environment, the key and the initial
    rotor speeds)."""
    if config.model.cable != "rigid":
        raise ValueError("control_periods takes a rigid cable (a taut trim)")
    cond, _ = loop_records(conditions, None, options)
    if cond.load_schedule is not None or cond.release_time is not None:
        raise ValueError("control_periods takes no load schedule and no release")
    carry0, _, advance = loop_stepper(params, gains, mission, init_state, controller, config, cond, periods=periods)
    return carry0, advance

simulate = jax.jit(rollout, static_argnames=("controller", "config", "output", "episodes", "keep_log", "band_deg"))
simulate.__doc__ = """Jitted :func:`rollout` of one run (``controller``, ``config`` and ``output`` static)."""
