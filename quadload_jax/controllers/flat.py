"""The PD and SMC cascades on scalars, with the command's rate in closed form (what the rollout runs).

The reference implementations (:mod:`~quadload_jax.controllers.pd`, :mod:`~quadload_jax.controllers.smc`) take
the rate of the Eq. 13 attitude command by ``jax.jvp`` through the whole command, per member of a batch.
Here the command's rate is written out (:func:`tilt_command_with_rate`), the reference's own rates (jerk,
yaw rate) come from one ``jax.jvp`` of the mission reference per step (shared by a batch that flies one
mission), and every quantity is a scalar leaf (see :mod:`quadload_jax.model.dynamics`).  The laws, their clips
and their derivative conventions are those of the reference implementations: ``sign`` and the clipped parts
of ``clip`` contribute zero, ``sat`` and ``tanh`` their slope inside the layer (``tests/test_fast_path.py``
compares the two on random states).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from ..numerics import arcsin, sincos
from ..numerics import computed_once
from ..model.dynamics import Inputs, Trig, euler_rates


class FlatObservation(NamedTuple):
    """What a flat controller measures: ``state`` (:class:`~quadload_jax.model.dynamics.FlatState`), ``accel``
    (ax, ay, az) m/s^2 world, ``trig`` (:class:`~quadload_jax.model.dynamics.Trig` of the state's attitude)."""

    state: Any
    accel: tuple
    trig: Trig


class FlatController(NamedTuple):
    """A controller's fast-path form (static, hashable).

    ``init(gains, params, ctrl_state) -> flat ctrl state`` converts the reference implementation's initial
    state; ``apply(gains, params, ctrl_state, obs, ref, dref, dt) -> (Inputs, ctrl_state, desired_euler)``
    with ``ref`` the mission :class:`~quadload_jax.missions.square.Reference` at the instant, ``dref`` its time
    derivative (a Reference of rates) and ``desired_euler`` a 3-tuple, rad.
    """

    init: Callable[..., Any]
    apply: Callable[..., Any]


#: ``Controller.flat`` of a controller the rollout runs through its own ``apply``, called once per control
#: instant on the state as vectors (worth it for a controller that updates every several physics steps and costs more than the
#: conversion, e.g. the MPC every 10 ms).
VIA_APPLY = FlatController(init=None, apply=None)


def tilt_command_with_rate(a, da, obs: FlatObservation, mass_model, gravity, tilt_limit, yaw, dyaw):
    """Eq. 13 (:func:`quadload_jax.controllers.common.tilt_command`) and its time derivative along the motion.

    Args:
      a, da: desired world acceleration (3-tuple, m/s^2) and its rate (m/s^3).
      yaw, dyaw: the desired yaw (rad) and its rate (rad/s).

    Returns:
      ``(u1, phi_d, theta_d), (du1, dphi_d, dtheta_d)`` N, rad and their rates.
    """
    sy, cy = sincos(yaw)
    ax = cy * a[0] + sy * a[1]
    ay = -sy * a[0] + cy * a[1]
    dax = cy * da[0] + sy * da[1] + dyaw * ay
    day = -sy * da[0] + cy * da[1] - dyaw * ax
    t = obs.trig
    droll, dpitch, _ = euler_rates(t, obs.state.wx, obs.state.wy, obs.state.wz)
    tilt = t.cf * t.ct
    u1_raw = mass_model * (gravity + a[2]) / tilt
    dtilt = -(t.sf * droll * t.ct + t.cf * t.st * dpitch)  # d(cos phi cos theta)/dt
    du1_raw = mass_model * (da[2] / tilt - (gravity + a[2]) * dtilt / tilt**2)
    floor = 0.1 * mass_model * gravity
    u1, du1 = computed_once((jnp.maximum(u1_raw, floor), jnp.where(u1_raw > floor, du1_raw, 0.0)))
    smax = jnp.sin(tilt_limit)
    v = -mass_model * ay / u1
    dv = -mass_model * (day * u1 - ay * du1) / u1**2
    vc = jnp.clip(v, -smax, smax)
    cphi = jnp.sqrt(1.0 - vc**2)  # cos(asin(vc))
    phi_d, cphi, dphi = computed_once((arcsin(vc), cphi, jnp.where(jnp.abs(v) < smax, dv / cphi, 0.0)))
    den = u1 * cphi
    w = mass_model * ax / den
    dden = du1 * cphi - u1 * vc * dphi  # d(u1 cos phi_d)/dt
    dw = mass_model * (dax * den - ax * dden) / den**2
    wc = jnp.clip(w, -smax, smax)
    theta_d = arcsin(wc)
    dtheta = jnp.where(jnp.abs(w) < smax, dw / jnp.sqrt(1.0 - wc**2), 0.0)
    theta_d, dtheta = computed_once((theta_d, dtheta))
    return (u1, phi_d, theta_d), (du1, dphi, dtheta)


def _kinematics(obs: FlatObservation, ref, dref):
    """Position and velocity errors and their rates per axis: (e, de, e_rate, de_rate), 3-tuples each."""
    y = obs.state
    pos, vel = (y.px, y.py, y.pz), (y.vx, y.vy, y.vz)
    e = tuple(ref.pos[i] - pos[i] for i in range(3))
    de = tuple(ref.vel[i] - vel[i] for i in range(3))
    e_rate = tuple(dref.pos[i] - vel[i] for i in range(3))
    de_rate = tuple(dref.vel[i] - obs.accel[i] for i in range(3))
    return e, de, e_rate, de_rate


def _attitude_errors(obs: FlatObservation, euler_d, euler_d_rate):
    y = obs.state
    rates = euler_rates(obs.trig, y.wx, y.wy, y.wz)
    euler = (y.roll, y.pitch, y.yaw)
    return rates, tuple(euler_d[i] - euler[i] for i in range(3)), tuple(euler_d_rate[i] - rates[i] for i in range(3))


def _scale(params, ang):
    """Angular accelerations -> (U2, U3, U4): (I_x/l, I_y/l, I_z) times them (Eq. 5)."""
    return (params.inertia[0] / params.arm_length * ang[0], params.inertia[1] / params.arm_length * ang[1],
            params.inertia[2] * ang[2])


def flat_pd(feedforward: bool = True, attitude_rate_ff: bool = True) -> FlatController:
    """The PD cascade of :func:`quadload_jax.controllers.pd.make_pd` on scalars."""

    def init(gains, params, ctrl_state):
        return ()

    def apply(gains, params, ctrl_state, obs: FlatObservation, ref, dref, dt):
        mass_model = params.quad_mass + gains.load_mass_estimate
        kp, kd = gains.kp_pos, gains.kd_pos
        e, de, e_rate, de_rate = _kinematics(obs, ref, dref)
        a = tuple(kp[i] * e[i] + kd[i] * de[i] + (ref.acc[i] if feedforward else 0.0) for i in range(3))
        da = tuple(kp[i] * e_rate[i] + kd[i] * de_rate[i] + (dref.acc[i] if feedforward else 0.0) for i in range(3))
        (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_command_with_rate(
            a, da, obs, mass_model, params.gravity, gains.tilt_limit, ref.yaw, dref.yaw)
        euler_d = (phi_d, theta_d, ref.yaw)
        euler_d_rate = (dphi, dtheta, dref.yaw) if attitude_rate_ff else (0.0, 0.0, 0.0)
        _, err, derr = _attitude_errors(obs, euler_d, euler_d_rate)
        kpa, kda = gains.kp_att, gains.kd_att
        u234 = _scale(params, tuple(kpa[i] * err[i] + kda[i] * derr[i] for i in range(3)))
        return Inputs(u1, *u234), ctrl_state, euler_d

    return FlatController(init, apply)


#: The SMC's switching laws (:func:`switching_function`).
SWITCHING_MODES = ("sign", "sat", "tanh")


def switching_function(mode: str):
    """``sw(S, Phi)`` for ``mode`` in ('sign', 'sat', 'tanh') (Phi ignored by 'sign'): the SMC's switching law,
    used by both its implementations (re-exported by :mod:`quadload_jax.controllers.smc`)."""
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


def flat_smc(switching: str = "sign", feedforward: bool = True) -> FlatController:
    """The SMC cascade of :func:`quadload_jax.controllers.smc.make_smc` on scalars; its state is the
    low-pass copy x_f of the commanded Euler rates, a 3-tuple rad/s."""
    sw, dsw = switching_function(switching), switching_slope(switching)

    def init(gains, params, ctrl_state):
        return tuple(ctrl_state[i] for i in range(3))

    def apply(gains, params, ctrl_state, obs: FlatObservation, ref, dref, dt):
        mass_model = params.quad_mass + gains.load_mass_estimate
        k, lam, width = gains.k, gains.lam, gains.boundary_layer
        e, de, e_rate, de_rate = _kinematics(obs, ref, dref)
        a, da = [], []
        for i in range(3):
            j = i + 3  # Table 2's order: (phi, theta, psi, x, y, z)
            s = de[i] + lam[j] * e[i]
            ds = de_rate[i] + lam[j] * e_rate[i]
            a.append(lam[j] * de[i] + k[j] * sw(s, width[j]) + (ref.acc[i] if feedforward else 0.0))
            da.append(lam[j] * de_rate[i] + k[j] * dsw(s, width[j]) * ds + (dref.acc[i] if feedforward else 0.0))
        (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_command_with_rate(
            a, da, obs, mass_model, params.gravity, gains.tilt_limit, ref.yaw, dref.yaw)
        euler_d = (phi_d, theta_d, ref.yaw)
        euler_d_rate = (dphi, dtheta, dref.yaw)
        alpha = 1.0 - jnp.exp(-dt / gains.rate_filter_tau)
        innov = tuple(euler_d_rate[i] - ctrl_state[i] for i in range(3))
        euler_d_acc = tuple(alpha * innov[i] / dt for i in range(3))
        new_state = tuple(ctrl_state[i] + alpha * innov[i] for i in range(3))
        rates, err, derr = _attitude_errors(obs, euler_d, euler_d_rate)
        ix, iy, iz = params.inertia[0], params.inertia[1], params.inertia[2]
        gyro = ((iy - iz) / ix * rates[1] * rates[2], (iz - ix) / iy * rates[0] * rates[2],
                (ix - iy) / iz * rates[0] * rates[1])
        ang = tuple(k[i] * sw(derr[i] + lam[i] * err[i], width[i]) - gyro[i] + euler_d_acc[i] + lam[i] * derr[i]
                    for i in range(3))
        return Inputs(u1, *_scale(params, ang)), new_state, euler_d

    return FlatController(init, apply)
