"""One physics step of a closed-loop run: the run's record and the plant advanced over one step under held inputs.

:class:`Run` is what every step of a run reads (its arrays, the values computed once per run, its static
settings).  :func:`physics_step` advances the plant by one RK4 step of ``config.dt`` s under the held drive
(the mixer's Inputs, or with motor dynamics the commanded rotor speeds): the rigid cable's
:func:`~quadload_jax.model.dynamics.plant_rk4_step`, or with a cable that can go slack the hybrid cable's
event-locating step or the elastic cable's; with the load schedule's mass and the release at the stage
times, the motor law and the wind at the RK4 stages, and the status bits of the step.  A non-finite step is
rejected (the state kept, the bit set).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..controllers.common import Controller
from ..missions.library import mission_reference
from ..missions.schedules import load_mass_at
from ..missions.square import Mission
from ..model import plant
from ..model.cable import CableState, elastic_step
from ..model.cable_step import hybrid_physics_step, taut_load
from ..model.dynamics import Inputs, from_scalars, forces_to_speeds, plant_constants, plant_rk4_step, to_scalars
from ..model.environment import external_at, external_scalars
from ..model.params import Params
from ..model.rotors import clip_forces, motor_speed, priority_forces, stage_inputs
from ..numerics import finite_once
from .records import DETACHED_LENGTH, PlantModel, SimConfig


class Run(NamedTuple):
    """What every step of one run reads: its arrays, and the static settings it was traced with."""

    params: Params
    gains: Any
    mission: Mission
    controller: Controller
    config: SimConfig
    const: Any               # PlantConstants of ``params`` (the plant's, when they never change)
    environment: Any
    run_words: Any           # the run's key as a word pair (model.draws), or None
    turb: Any                # the turbulence constants, or None
    cable_params: Any
    load_schedule: Any
    release_time: Any
    batch_axis: Any
    dtype: Any

    @property
    def model(self) -> PlantModel:
        return self.config.model

    @property
    def observed(self) -> bool:
        return self.model.sensing or self.model.latency > 0 or self.model.sensors is not None

    @property
    def turbulence(self) -> bool:
        return self.model.aero and self.model.turbulence

    @property
    def slack_cable(self) -> bool:
        return self.model.cable != "rigid"

    def plant_params(self, t, released: bool = True):
        """The plant's parameters at ``t`` s: the scheduled load mass and (``released``) the cable detached
        from the release on."""
        p = self.params
        if self.load_schedule is not None:
            p = p._replace(load_mass=load_mass_at(self.load_schedule, t).astype(p.load_mass.dtype))
        if released and self.release_time is not None:
            p = p._replace(cable_length=jnp.where(t >= self.release_time, jnp.asarray(DETACHED_LENGTH, self.dtype),
                                                  p.cable_length))
        return p

    def constants_at(self, t):
        """The vector field's constants at ``t`` s (computed once per run where the plant never changes)."""
        if self.load_schedule is None and self.release_time is None:
            return self.const
        return plant_constants(self.plant_params(t))

    def reference(self, t):
        return mission_reference(self.mission, t)


def mix_with_status(mixer: str, params, cmd: Inputs):
    """``(rotor thrusts Forces, status bits)`` of the named mixer."""
    if mixer == "clip":
        forces, saturated = clip_forces(params, cmd)
        return forces, jnp.where(saturated, plant.STATUS_SATURATED, 0).astype(jnp.int32)
    m = priority_forces(params, cmd)
    bits = (jnp.where(m.saturated, plant.STATUS_SATURATED, 0) | jnp.where(m.thrust_given_up,
            plant.STATUS_THRUST_GIVEN_UP, 0) | jnp.where(m.torque_given_up, plant.STATUS_TORQUE_GIVEN_UP, 0))
    return m.forces, bits.astype(jnp.int32)


def _stage_times(run: Run):
    """The RK4 stages' times from the step's start: 0, dt/2, dt s."""
    dt = run.config.dt
    return jnp.zeros((), run.dtype), jnp.asarray(0.5 * dt, run.dtype), jnp.asarray(dt, run.dtype)


def _stage_drive(run: Run, drive, ex):
    """The held drive as the RK4 stages' inputs (3-tuple with motor dynamics) and the carry with the rotors'
    speeds at the step's end."""
    if not run.model.motors:
        return drive, ex
    inputs, w_next = stage_inputs(run.params, ex["w"], drive, _stage_times(run))
    return inputs, dict(ex, w=w_next)


def _vector_inputs(run: Run, drive, forces, ex, t):
    """The vector-form inputs of a cable step: rotor speeds at a local time, externals at a local time."""
    params = run.params
    if run.model.motors:
        w0 = jnp.stack(ex["w"])
        speeds_at = lambda tl: motor_speed(w0, jnp.stack(drive), params.motor_tau,  # noqa: E731
                                           params.motor_rate_max, tl, params.motor_tau_down)
    else:
        speeds_at = lambda tl: forces_to_speeds(params, forces)  # noqa: E731
    ext_at = None
    if run.model.aero:
        gust = jnp.stack(ex["gust"])
        ext_at = lambda tl: external_at(run.environment, t + tl, gust)  # noqa: E731
    return speeds_at, ext_at


def _released(run: Run, y, cst: CableState, t) -> CableState:
    """The cable state with the cable detached from the release time on (slack, and never taut again)."""
    if run.release_time is None:
        return cst
    gone = t >= run.release_time
    if run.model.cable != "hybrid":  # the elastic cable's load is always Cartesian
        return cst._replace(slack=cst.slack | gone)
    lp, lv = taut_load(run.params, y)  # a taut hybrid cable's load is where the chart says
    newly = gone & ~cst.slack
    return CableState(cst.slack | gone, jnp.where(newly, lp, cst.load_pos), jnp.where(newly, lv, cst.load_vel))


def _cable_step(run: Run, y, inputs, vector_inputs, ext, ex, t, trig):
    """One physics step with a cable that can go slack: ``(y_next, ex, finite, status bits)``;
    ``vector_inputs``: :func:`_vector_inputs` of the step."""
    p = run.plant_params(t)
    cst = _released(run, y, ex["cable"], t)
    cp, ground = run.cable_params, run.model.ground
    friction = cp.friction if ground else None
    speeds_at, ext_at = vector_inputs
    if run.model.cable == "hybrid":
        hs = hybrid_physics_step(p, run.constants_at(t), y, cst, inputs, run.config.dt, speeds_at=speeds_at,
                                 external_at=ext_at, ext=ext, trig=trig, restitution=cp.restitution,
                                 friction=friction, batch_axis=run.batch_axis)
        y_next, cst1, tension, zeta_sq = hs.state, hs.cable, hs.tension, hs.zeta_sq
        peak, impulse, cable_finite = hs.peak_tension, hs.impulse, hs.cable_finite
    else:
        s1, cst1, aux = elastic_step(p, from_scalars(y), cst, speeds_at, run.config.dt, cp.stiffness, cp.damping,
                                     ext_at, friction)
        y_next, tension, zeta_sq = to_scalars(s1), aux.cable_tension, aux.zeta_sq
        peak, impulse = jnp.maximum(tension, 0.0), jnp.zeros((), run.dtype)
        cable_finite = jnp.all(jnp.isfinite(cst1.load_pos)) & jnp.all(jnp.isfinite(cst1.load_vel))
    # the Cartesian load has no chart to leave: only the taut mode's faults count
    bits = plant.step_status(tension, zeta_sq, y.roll, y.pitch, y.pz) & ~plant.STATUS_LOAD_ABOVE
    bits = bits | jnp.where(cst1.slack, plant.STATUS_CABLE_SLACKENED, 0)
    if ground:  # the vehicle stops on the ground: a fatal event for a mission
        hit = y_next.pz < 0.0
        y_next = y_next._replace(pz=jnp.maximum(y_next.pz, 0.0), vz=jnp.where(hit, jnp.maximum(y_next.vz, 0.0),
                                                                             y_next.vz))
        bits = bits | jnp.where(hit, plant.STATUS_HIT_GROUND, 0)
    finite = finite_once(y_next) & cable_finite
    cst1 = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), cst1, ex["cable"])
    ex = dict(ex, cable=cst1, tension_peak=jnp.maximum(ex["tension_peak"], peak), impulse=ex["impulse"] + impulse)
    return y_next, ex, finite, bits


def physics_step(run: Run, y, drive, forces, ex, status, i, trig=None):
    """One RK4 step of the plant under the held ``drive`` (the Inputs, or with motors the commanded speeds,
    4 scalars) and the mixer's rotor thrusts ``forces``: ``(y, ex, status)``."""
    t = i * run.config.dt
    inputs, ex_next = _stage_drive(run, drive, ex)
    ext = None
    if run.model.aero:
        ext = tuple(external_scalars(run.environment, t + tl, ex["gust"]) for tl in _stage_times(run))
    if run.slack_cable:
        y_next, ex_next, finite, bits = _cable_step(run, y, inputs, _vector_inputs(run, drive, forces, ex, t), ext,
                                                    ex_next, t, trig)
    else:
        if run.load_schedule is None:
            const = run.const
        else:  # the load's mass at each stage's time
            const = tuple(run.constants_at(t + tl) for tl in _stage_times(run))
        y_next, aux = plant_rk4_step(const, y, inputs, run.config.dt, trig, ext)
        finite = finite_once(y_next)
        bits = plant.step_status(aux.cable_tension, aux.zeta_sq, y.roll, y.pitch, y.pz)
    bits = bits.astype(jnp.int32) | jnp.where(finite, 0, plant.STATUS_NONFINITE).astype(jnp.int32)
    y_next = type(y)(*[jnp.where(finite, a, b) for a, b in zip(y_next, y)])
    return y_next, ex_next, status | bits
