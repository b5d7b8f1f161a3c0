"""The real vehicle's parts on scalars, for the rollout (:mod:`quadload_jax.rollout`).

Each function here is the scalar form of a vector function -- the same formula, written on scalar leaves so a
vmapped batch stays a structure of contiguous (B,) arrays -- and ``tests/test_fast_realism.py`` holds it to
that function (the mixers are written once, on scalars, in :mod:`quadload_jax.model.rotors`):

- :func:`stage_inputs` -- the rate-limited first-order lag of :func:`quadload_jax.model.rotors.motor_speed`
  (:func:`~quadload_jax.model.rotors.motor_lag`, its law on one rotor) once per physics step at the three RK4 stage
  times (0, dt/2, dt), where the reference evaluates it at every stage;
- :func:`external_at` -- :func:`quadload_jax.model.environment.external_at`, the wind and pushes at an instant;
- :func:`measure` -- :func:`quadload_jax.model.sensing.measure`, the noisy measurement, and :func:`turbulence_step`
  -- :func:`quadload_jax.model.wind.turbulence_step`, with the very same draws (:mod:`quadload_jax.flat_random`:
  ``jax.random``'s threefry bit for bit, ~3x cheaper here), so a seed gives the same run on both paths;
- :func:`delay_init` / :func:`delay_swap` -- :func:`quadload_jax.model.sensing.delay_init` /
  :func:`~quadload_jax.model.sensing.delay_push`: the measurement delay line as a ring buffer (one slot read and
  written per control instant) instead of a shifted array (every slot copied).

Frames and units: world frame z up; SI (m, s, N, rad).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import flat_random as frand
from .model import wind as wind_mod
from .model.dynamics import FlatExternal, FlatState, Forces, forces_to_inputs
from .numerics import computed_once
from .model.rotors import motor_lag, speeds_from_forces


def rotor_speed(params, force):
    """One rotor's speed sqrt(F/b) rad/s for a thrust F in [0, F_max] N, with a finite derivative at F = 0
    (as :func:`quadload_jax.model.rotors.speeds_from_forces`)."""
    return speeds_from_forces(params, force)  # elementwise: one rotor's scalar as well as (..., 4)


def stage_inputs(params, w0: tuple, w_cmd: tuple, times: tuple):
    """The rotors over one physics step with motor dynamics: ``(inputs at the RK4 stage times (a 3-tuple of
    :class:`~quadload_jax.model.dynamics.Inputs`), the speeds at the last time (4 scalars, rad/s))`` from the speeds
    ``w0`` at the step's start and the held command ``w_cmd`` (4 scalars each, rad/s); ``times``: the stage
    times from the step's start, (0, dt/2, dt) s."""
    tau, rate = params.motor_tau, params.motor_rate_max
    b = params.thrust_coeff
    speeds = [computed_once(tuple(motor_lag(w0[j], w_cmd[j], tau, rate, tl) for j in range(4))) for tl in times]
    inputs = tuple(computed_once(forces_to_inputs(params, Forces(*[b * w**2 for w in ws]))) for ws in speeds)
    return inputs, speeds[2]


def external_at(env, t, gust) -> FlatExternal:
    """:func:`quadload_jax.model.environment.external_at` as a :class:`~quadload_jax.model.dynamics.FlatExternal`: the
    wind field at ``t`` s plus the held turbulence ``gust`` (3 scalars) m/s, and the push while it is on."""
    w = wind_mod.wind_at(env.wind, t)
    w = [w[j] + gust[j] for j in range(3)]
    on = (t >= env.push.start) & (t < env.push.stop)
    fq = jnp.where(on, env.push.quad_force, 0.0)
    fl = jnp.where(on, env.push.load_force, 0.0)
    return FlatExternal(tuple(w), tuple(fq[j] for j in range(3)), tuple(fl[j] for j in range(3)))


def measure(sensing, y: FlatState, accel: tuple, key: tuple):
    """The noisy measurement of the true state and acceleration (:func:`quadload_jax.model.sensing.measure`, with
    its keys and draws; ``key`` a word pair of :mod:`quadload_jax.flat_random`): ``(FlatState, accel
    3-tuple)``; white normal noise of ``sensing``'s standard deviations on position, velocity, attitude, body
    rates and acceleration; the cable is not measured."""
    k = frand.split(key, 5)

    def noisy(kk, std, xs):
        n = frand.normal(kk, 3, xs[0].dtype)
        return tuple(x + std[j] * n[j] for j, x in enumerate(xs))

    pos = noisy(k[0], sensing.pos_std, (y.px, y.py, y.pz))
    vel = noisy(k[1], sensing.vel_std, (y.vx, y.vy, y.vz))
    euler = noisy(k[2], sensing.euler_std, (y.roll, y.pitch, y.yaw))
    rates = noisy(k[3], sensing.rate_std, (y.wx, y.wy, y.wz))
    acc = noisy(k[4], sensing.accel_std, tuple(accel))
    return FlatState(*pos, *vel, *euler, *rates, y.cr, y.cs, y.dcr, y.dcs), acc


class Turbulence(NamedTuple):
    """What a run's turbulence step needs, computed once per run: the filters' ``coefficients``
    (:class:`~quadload_jax.model.wind.TurbulenceCoefficients`) and the turbulence ``frame`` (3, 3)."""

    coefficients: wind_mod.TurbulenceCoefficients
    frame: jnp.ndarray


def turbulence_constants(wind, dt: float) -> Turbulence:
    """:class:`Turbulence` of ``wind`` for a control period of ``dt`` s."""
    return Turbulence(wind_mod.turbulence_coefficients(wind, dt), wind_mod.turbulence_frame(wind))


def turbulence_step(wind, turb: Turbulence, state, key: tuple):
    """:func:`quadload_jax.model.wind.turbulence_step` and :func:`~quadload_jax.model.wind.turbulence_velocity` with the
    run's constants hoisted and the draw from a word pair (:mod:`quadload_jax.flat_random`): ``(state, gust
    velocity (3,) m/s world)``."""
    n = frand.normal(key, 5, wind.turb_sigma.dtype)
    state = computed_once(wind_mod.turbulence_advance(turb.coefficients, state, jnp.stack(n)))
    # the gust is read by every stage's wind: computed once, not once per reader (quadload_jax.numerics)
    body = wind_mod.turbulence_body(wind, state)
    f = turb.frame
    gust = tuple(f[i, 0] * body[0] + f[i, 1] * body[1] + f[i, 2] * body[2] for i in range(3))
    return state, computed_once(gust)


def delay_init(y: FlatState, accel: tuple, latency: int):
    """A delay line of ``latency`` (static, >= 1) control periods filled with the observation ``(y, accel)``:
    a tuple of 19 arrays (latency,), the state's 16 components then the acceleration's 3."""
    return tuple(jnp.broadcast_to(x, (latency,)) for x in (*y, *accel))


def delay_swap(line: tuple, y: FlatState, accel: tuple, slot):
    """Read the observation ``latency`` periods old from ``slot`` (the control instant's index modulo the
    latency, an unbatched int) and store the newest there: ``((FlatState, accel), line)``."""
    old = [jax.lax.dynamic_index_in_dim(b, slot, keepdims=False) for b in line]
    line = tuple(jax.lax.dynamic_update_index_in_dim(b, x, slot, 0) for b, x in zip(line, (*y, *accel)))
    return (FlatState(*old[:16]), tuple(old[16:])), line
