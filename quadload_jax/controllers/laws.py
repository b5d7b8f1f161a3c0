"""The PD and SMC cascades, written once, on scalars, with the command's rate in closed form.

The Eq. 13 attitude command's rate is written out (:func:`~quadload_jax.controllers.common.tilt_command_with_rate`),
the reference's own rates (jerk, yaw rate) come from one ``jax.jvp`` of the mission reference per step (shared
by a batch that flies one mission), and every quantity is a scalar leaf (see :mod:`quadload_jax.model.dynamics`).
Derivative conventions: ``sign`` and the clipped parts of ``clip`` contribute zero, ``sat`` and ``tanh`` their
slope inside the layer (``tests/test_loop.py`` holds the closed-form rate to ``jax.jvp`` of the command).
:func:`vector_controller` gives each law the :class:`~quadload_jax.controllers.common.Controller` interface on
vectors (:func:`quadload_jax.controllers.pd.make_pd`, :func:`quadload_jax.controllers.smc.make_smc`).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..model.dynamics import Inputs, Trig, attitude_trig, components, euler_rates, to_scalars
from .common import Observation, tilt_command_with_rate


class ScalarObservation(NamedTuple):
    """What a law on scalars measures: ``state`` (:class:`~quadload_jax.model.dynamics.ScalarState`), ``accel``
    (ax, ay, az) m/s^2 world, ``trig`` (:class:`~quadload_jax.model.dynamics.Trig` of the state's attitude)."""

    state: Any
    accel: tuple
    trig: Trig


class ScalarController(NamedTuple):
    """A controller's law on scalars (static, hashable).

    ``init(gains, params, ctrl_state) -> scalar ctrl state`` converts the vector interface's initial state;
    ``apply(gains, params, ctrl_state, obs, ref, dref, dt) -> (Inputs, ctrl_state, info)`` with ``ref`` the
    mission :class:`~quadload_jax.missions.square.Reference` at the instant, ``dref`` its time derivative (a
    Reference of rates) and ``info`` a dict of tuples of scalars, at least ``desired_euler`` (3, rad) and
    ``desired_euler_rate`` (3, rad/s).
    """

    init: Callable[..., Any]
    apply: Callable[..., Any]


#: ``Controller.law`` of a controller the rollout runs through its own ``apply``, called once per control
#: instant on the state as vectors (worth it for a controller that updates every several physics steps and costs more than the
#: conversion, e.g. the MPC every 10 ms).
VIA_APPLY = ScalarController(init=None, apply=None)


def tilt_at_observation(obs: ScalarObservation, a, da, mass_model, params, gains, ref, dref):
    """Eq. 13 and its rate at the observation (:func:`~quadload_jax.controllers.common.tilt_command_with_rate`)."""
    y = obs.state
    droll, dpitch, _ = euler_rates(obs.trig, y.wx, y.wy, y.wz)
    return tilt_command_with_rate(a, da, obs.trig, droll, dpitch, mass_model, params.gravity, gains.tilt_limit,
                                  ref.yaw, dref.yaw)


def tracking_errors(obs: ScalarObservation, ref, dref):
    """Position and velocity errors and their rates per axis: (e, de, e_rate, de_rate), 3-tuples each."""
    y = obs.state
    pos, vel = (y.px, y.py, y.pz), (y.vx, y.vy, y.vz)
    e = tuple(ref.pos[i] - pos[i] for i in range(3))
    de = tuple(ref.vel[i] - vel[i] for i in range(3))
    e_rate = tuple(dref.pos[i] - vel[i] for i in range(3))
    de_rate = tuple(dref.vel[i] - obs.accel[i] for i in range(3))
    return e, de, e_rate, de_rate


def attitude_errors(obs: ScalarObservation, euler_d, euler_d_rate):
    """``(Euler rates, e, de)`` at the observation: the measured Euler-angle rates (rad/s) and the attitude errors
    ``euler_d - euler`` (rad) and their rates ``euler_d_rate - rates`` (rad/s), 3-tuples each."""
    y = obs.state
    rates = euler_rates(obs.trig, y.wx, y.wy, y.wz)
    euler = (y.roll, y.pitch, y.yaw)
    return rates, tuple(euler_d[i] - euler[i] for i in range(3)), tuple(euler_d_rate[i] - rates[i] for i in range(3))


def torque_inputs(params, ang):
    """Angular accelerations -> (U2, U3, U4): (I_x/l, I_y/l, I_z) times them (Eq. 5)."""
    return (params.inertia[0] / params.arm_length * ang[0], params.inertia[1] / params.arm_length * ang[1],
            params.inertia[2] * ang[2])


def pd_law(feedforward: bool = True, attitude_rate_ff: bool = True) -> ScalarController:
    """The PD cascade of :func:`quadload_jax.controllers.pd.make_pd` on scalars."""

    def init(gains, params, ctrl_state):
        return ()

    def apply(gains, params, ctrl_state, obs: ScalarObservation, ref, dref, dt):
        mass_model = params.quad_mass + gains.load_mass_estimate
        kp, kd = gains.kp_pos, gains.kd_pos
        e, de, e_rate, de_rate = tracking_errors(obs, ref, dref)
        a = tuple(kp[i] * e[i] + kd[i] * de[i] + (ref.acc[i] if feedforward else 0.0) for i in range(3))
        da = tuple(kp[i] * e_rate[i] + kd[i] * de_rate[i] + (dref.acc[i] if feedforward else 0.0) for i in range(3))
        (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_at_observation(obs, a, da, mass_model, params, gains, ref, dref)
        euler_d = (phi_d, theta_d, ref.yaw)
        euler_d_rate = (dphi, dtheta, dref.yaw)
        ff_rate = euler_d_rate if attitude_rate_ff else (0.0, 0.0, 0.0)
        _, err, derr = attitude_errors(obs, euler_d, ff_rate)
        kpa, kda = gains.kp_att, gains.kd_att
        u234 = torque_inputs(params, tuple(kpa[i] * err[i] + kda[i] * derr[i] for i in range(3)))
        return Inputs(u1, *u234), ctrl_state, {"desired_euler": euler_d, "desired_euler_rate": euler_d_rate}

    return ScalarController(init, apply)


def gyroscopic(inertia, rates):
    """Eq. 5's coupling in Euler-rate form, rad/s^2 (3 scalars): ((I_y-I_z)/I_x thd psd, (I_z-I_x)/I_y phd psd,
    (I_x-I_y)/I_z phd thd) -- the angular acceleration the plant adds on its own."""
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    return ((iy - iz) / ix * rates[1] * rates[2], (iz - ix) / iy * rates[0] * rates[2],
            (ix - iy) / iz * rates[0] * rates[1])


def smc_attitude(params, gains, sw, err, derr, rates, euler_d_acc):
    """Corrected Eq. 12 on scalars: ``((U2 N, U3 N, U4 N m), attitude surfaces S (3, rad/s))`` from the
    attitude errors ``err``, their rates ``derr``, the Euler rates and the commanded Euler accelerations;
    each input uses its own surface S = de + lam e."""
    k, lam, width = gains.k, gains.lam, gains.boundary_layer
    gyro = gyroscopic(params.inertia, rates)
    s = tuple(derr[i] + lam[i] * err[i] for i in range(3))
    ang = tuple(k[i] * sw(s[i], width[i]) - gyro[i] + euler_d_acc[i] + lam[i] * derr[i] for i in range(3))
    return torque_inputs(params, ang), s


#: The SMC's switching laws (:func:`switching_function`).
SWITCHING_MODES = ("sign", "sat", "tanh")


def switching_function(mode: str):
    """``sw(S, Phi)`` for ``mode`` in ('sign', 'sat', 'tanh') (Phi ignored by 'sign'): the SMC's switching law
    (re-exported by :mod:`quadload_jax.controllers.smc`)."""
    if mode == "sign":
        return lambda s, width: jnp.sign(s)
    if mode == "sat":
        return lambda s, width: jnp.clip(s / width, -1.0, 1.0)
    if mode == "tanh":
        return lambda s, width: jnp.tanh(s / width)
    raise ValueError(f"switching must be one of {SWITCHING_MODES}, got {mode!r}")


def switching_slope(mode: str):
    """``d sw / dS`` of :func:`switching_function` as ``jax.jvp`` takes it: 0 for 'sign' and outside the
    'sat' layer, ``1/Phi`` inside it, ``(1 - tanh^2(S/Phi))/Phi`` for 'tanh'."""
    if mode == "sign":
        return lambda s, width: jnp.zeros_like(s)
    if mode == "sat":
        return lambda s, width: jnp.where(jnp.abs(s / width) < 1.0, 1.0 / width, 0.0)
    if mode == "tanh":
        return lambda s, width: (1.0 - jnp.tanh(s / width) ** 2) / width
    raise ValueError(f"switching must be one of {SWITCHING_MODES}, got {mode!r}")


def filtered_derivative(rate, x_f, dt, tau):
    """The commanded Euler accelerations as a first-order filtered derivative of the command's analytic rate,
    the exact ZOH discretisation of s/(tau s + 1): alpha = 1 - exp(-dt/tau), acc = alpha (rate - x_f)/dt,
    x_f <- x_f + alpha (rate - x_f).  ``rate``, ``x_f``: 3-tuples, rad/s; ``dt``, ``tau``: s.  Returns
    ``(acc 3-tuple rad/s^2, new x_f 3-tuple)``."""
    alpha = 1.0 - jnp.exp(-dt / tau)
    innov = tuple(rate[i] - x_f[i] for i in range(3))
    return tuple(alpha * innov[i] / dt for i in range(3)), tuple(x_f[i] + alpha * innov[i] for i in range(3))


def smc_inner_loop(obs: ScalarObservation, a, da, mass_model, x_f, params, gains, sw, ref, dref, dt):
    """The SMC cascade below its position level: Eq. 13 on the desired world acceleration ``a`` (m/s^2) and its
    rate ``da`` for the mass ``mass_model`` (kg), the commanded Euler accelerations by
    :func:`filtered_derivative` of the command's rate (filter state ``x_f``), and the corrected Eq. 12
    (:func:`smc_attitude`).  Returns ``(Inputs, attitude surfaces 3-tuple, new x_f, info)`` with ``info`` the
    ``desired_euler``, ``desired_euler_rate`` and ``desired_euler_acc`` 3-tuples."""
    (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_at_observation(obs, a, da, mass_model, params, gains, ref, dref)
    euler_d = (phi_d, theta_d, ref.yaw)
    euler_d_rate = (dphi, dtheta, dref.yaw)
    euler_d_acc, new_xf = filtered_derivative(euler_d_rate, x_f, dt, gains.rate_filter_tau)
    rates, err, derr = attitude_errors(obs, euler_d, euler_d_rate)
    u234, s_att = smc_attitude(params, gains, sw, err, derr, rates, euler_d_acc)
    info = {"desired_euler": euler_d, "desired_euler_rate": euler_d_rate, "desired_euler_acc": euler_d_acc}
    return Inputs(u1, *u234), s_att, new_xf, info


def smc_law(switching: str = "sign", feedforward: bool = True) -> ScalarController:
    """The SMC cascade of :func:`quadload_jax.controllers.smc.make_smc` on scalars; its state is the
    low-pass copy x_f of the commanded Euler rates, a 3-tuple rad/s."""
    sw, dsw = switching_function(switching), switching_slope(switching)

    def init(gains, params, ctrl_state):
        return tuple(ctrl_state[i] for i in range(3))

    def apply(gains, params, ctrl_state, obs: ScalarObservation, ref, dref, dt):
        mass_model = params.quad_mass + gains.load_mass_estimate
        k, lam, width = gains.k, gains.lam, gains.boundary_layer
        e, de, e_rate, de_rate = tracking_errors(obs, ref, dref)
        a, da, s_pos = [], [], []
        for i in range(3):
            j = i + 3  # Table 2's order: (phi, theta, psi, x, y, z)
            s = de[i] + lam[j] * e[i]
            ds = de_rate[i] + lam[j] * e_rate[i]
            s_pos.append(s)
            a.append(lam[j] * de[i] + k[j] * sw(s, width[j]) + (ref.acc[i] if feedforward else 0.0))
            da.append(lam[j] * de_rate[i] + k[j] * dsw(s, width[j]) * ds + (dref.acc[i] if feedforward else 0.0))
        u, s_att, new_state, info = smc_inner_loop(obs, a, da, mass_model, ctrl_state, params, gains, sw, ref, dref,
                                                   dt)
        return u, new_state, dict(info, surfaces=(*s_att, *s_pos))

    return ScalarController(init, apply)


def scalar_observation(obs: Observation) -> ScalarObservation:
    """An :class:`~quadload_jax.controllers.common.Observation` of vectors as the laws' scalars."""
    y = to_scalars(obs.state)
    return ScalarObservation(y, components(obs.accel), attitude_trig(y))


def _as_vectors(tree):
    """A scalar law's state or info: tuples of scalars stacked into arrays (``()`` stays ``()``)."""
    if isinstance(tree, dict):
        return {k: _as_vectors(v) for k, v in tree.items()}
    return jnp.stack(tree) if isinstance(tree, tuple) and tree else tree


def vector_controller(law: ScalarController, initial_state):
    """``(init, apply)`` of the :class:`~quadload_jax.controllers.common.Controller` interface on vectors for a
    law on scalars: the observation flattened, the mission reference's rate by one ``jax.jvp``, the result
    stacked.  ``initial_state(info) -> scalar ctrl state`` gives the state at t = 0 from the law's ``info``
    evaluated there (the PD: ``()``; the SMC: its filter state at the command's rate)."""

    def evaluate(gains, params, ctrl_state, obs, reference_fn, t, dt):
        tt = jnp.asarray(t, obs.state.vel.dtype)
        ref, dref = jax.jvp(reference_fn, (tt,), (jnp.ones_like(tt),))
        return law.apply(gains, params, ctrl_state, scalar_observation(obs), ref, dref, dt)

    def init(gains, params, obs: Observation, reference_fn, t):
        zero = jnp.zeros((), obs.state.vel.dtype)
        _, _, info = evaluate(gains, params, (zero, zero, zero), obs, reference_fn, t, 1.0)
        return _as_vectors(initial_state(info))

    def apply(gains, params, ctrl_state, obs: Observation, reference_fn, t, dt):
        u, new_state, info = evaluate(gains, params, law.init(gains, params, ctrl_state), obs, reference_fn, t, dt)
        return jnp.stack(u), _as_vectors(new_state), _as_vectors(info)

    return init, apply
