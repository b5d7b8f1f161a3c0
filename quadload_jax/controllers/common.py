"""Pieces shared by the cascaded controllers (Fig. 3): controller interface, Eq. 13, its time derivative
(docs/model.md, 'Controllers')."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from ..model import dynamics
from ..model.plant import State
from ..numerics import arcsin, computed_once, sincos


#: Eq. 13's floor on U1, a fraction of the model weight m g: the angles stay defined when the demand asks for free fall
THRUST_FLOOR = 0.1


class Observation(NamedTuple):
    """What a controller measures at a control instant.

    Attributes:
      state: the full plant :class:`~quadload_jax.model.plant.State` (perfect state feedback; the load's
        (r, s) is available but the cascades of the paper do not use it).
      accel: vehicle acceleration, world frame, m/s^2, (3,) (as an accelerometer plus known gravity
        gives it; the rollout takes it from the velocity over the last physics step).
    """

    state: State
    accel: jnp.ndarray


class Controller(NamedTuple):
    """A controller: static, hashable bundle of pure functions (a jit static argument).

    ``init(gains, params, obs, reference_fn, t) -> ctrl_state`` and
    ``apply(gains, params, ctrl_state, obs, reference_fn, t, dt) -> (inputs, ctrl_state, info)`` where
    ``inputs`` are the commanded (U1 N, U2 N, U3 N, U4 N m), ``reference_fn(t) ->``
    :class:`~quadload_jax.missions.square.Reference`, ``dt`` the controller's sample time (s, static) and ``info``
    a dict of arrays to log (at least ``desired_euler`` (3,) rad).  ``params`` are the plant's
    parameters: a controller may read only what it is allowed to know (m_q, inertia, l, g, the rotor
    limits), never ``load_mass`` (the uncertainty); its load-mass knowledge is ``gains.load_mass_estimate``.
    """

    name: str
    init: Callable[..., Any]
    apply: Callable[..., Any]
    control_every: int = 1  #: physics steps per controller update (zero-order hold in between)
    #: the same law on scalars (:class:`~quadload_jax.controllers.laws.ScalarController`: the command's rate in
    #: closed form), or None: the rollout calls ``apply`` on the state as vectors
    law: Any = None
    #: ``apply`` takes a keyword ``batch_axis``: the axis name of the rollout's enclosing ``vmap`` over runs
    #: (None outside one), for branches that run only when some member of the batch needs them
    #: (:func:`quadload_jax.model.integrators.batch_cond`); False: ``apply`` is called without it
    takes_batch_axis: bool = False
    #: None, or ``prepare_gains(gains) -> gains`` run on the host before a compiled call (outside jit):
    #: it solves beforehand what ``init`` would otherwise solve through a host callback (the offset-free
    #: MPC's predictor gain), the same numbers, so that the program holds no callback and the persistent
    #: compilation cache keeps it.  What it solves is then a constant of the call (not differentiated).
    prepare_gains: Any = None
    #: physics steps after which the controller's schedule repeats (a multiple of ``control_every``: the MPC's
    #: translational period); 0: ``control_every``
    cycle_every: int = 0
    #: the controller reads the load's horizontal offset (the state's ``cr, cs, dcr, dcs``) from a load sensor:
    #: with the motion capture and IMU (:class:`~quadload_jax.model.sensing.SensorSuite`) the rollout then samples
    #: the load by motion capture (:func:`quadload_jax.simulation.sensors.suite_seen`); False: the sensors carry
    #: no load line and the cable coordinates it sees are the plant's (unread by the paper's controllers)
    load_sensor: bool = False


def prepared_gains(controller: Controller, gains):
    """``controller.prepare_gains(gains)`` where the controller has one, else ``gains`` (host side)."""
    return gains if controller.prepare_gains is None else controller.prepare_gains(gains)


def yaw_frame(vec_xy, yaw):
    """World horizontal components (x, y) expressed in the frame turned by ``yaw`` (rad) about world z:
    ``(c x + s y, -s x + c y)``.  Exact identity at yaw = 0 (the paper's missions)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return c * vec_xy[0] + s * vec_xy[1], -s * vec_xy[0] + c * vec_xy[1]


def tilt_command_with_rate(a, da, trig: dynamics.Trig, roll_rate, pitch_rate, mass_model, gravity, tilt_limit,
                            yaw, dyaw):
    """Eq. 13 written for z up, and its time derivative along the motion, on scalars.

    U1 = m (g + a_z) / (cos phi cos theta), phi_d = asin(-m a_y' / U1), theta_d = asin(m a_x' / (U1 cos phi_d))
    with (a_x', a_y') the horizontal demand in the frame of the desired yaw (rad): for Z-Y-X Euler angles the
    thrust axis R e_3 = Rz(psi) (cos phi sin theta, -sin phi, cos phi cos theta), so (phi_d, theta_d, psi_d)
    point the thrust along the demand at any heading.  ``mass_model`` is the mass the controller believes
    it carries (kg); ``tilt_limit`` (rad) clips both commanded angles (a clipped angle's rate is 0).  U1 is
    floored at 0.1 m g so that the angles stay defined when the demand asks for free fall.

    Args:
      a, da: desired world acceleration (3 scalars, m/s^2) and its rate (m/s^3).
      trig: :class:`~quadload_jax.model.dynamics.Trig` of the measured attitude; roll_rate, pitch_rate: its
        Euler-angle rates, rad/s.
      yaw, dyaw: the desired yaw (rad) and its rate (rad/s).

    Returns:
      ``(u1, phi_d, theta_d), (du1, dphi_d, dtheta_d)`` N, rad and their rates.
    """
    sy, cy = sincos(yaw)
    ax = cy * a[0] + sy * a[1]
    ay = -sy * a[0] + cy * a[1]
    dax = cy * da[0] + sy * da[1] + dyaw * ay
    day = -sy * da[0] + cy * da[1] - dyaw * ax
    t = trig
    tilt = t.cf * t.ct
    u1_raw = mass_model * (gravity + a[2]) / tilt
    dtilt = -(t.sf * roll_rate * t.ct + t.cf * t.st * pitch_rate)  # d(cos phi cos theta)/dt
    du1_raw = mass_model * (da[2] / tilt - (gravity + a[2]) * dtilt / tilt**2)
    floor = THRUST_FLOOR * mass_model * gravity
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


def tilt_command(accel_des, euler, mass_model, gravity, tilt_limit, yaw=None):
    """Eq. 13 (:func:`tilt_command_with_rate`'s value) for vectors: desired world acceleration (3,) m/s^2 at
    the attitude ``euler`` (3,) rad -> (U1 N, phi_d rad, theta_d rad).  ``yaw``: the desired yaw, rad (None: 0,
    the paper's Eq. 13)."""
    zero = jnp.zeros_like(accel_des[0])
    a = dynamics.components(accel_des)
    (u1, phi_d, theta_d), _ = tilt_command_with_rate(
        a, (zero, zero, zero), dynamics.euler_trig(euler[0], euler[1], euler[2]), zero, zero, mass_model, gravity,
        tilt_limit, zero if yaw is None else yaw, zero)
    return u1, phi_d, theta_d
