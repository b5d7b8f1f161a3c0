"""PID cascade with load-swing damping (``pid-antiswing``): the slung-load practice of integral action against
the unknown load's weight and feedback of the cable's swing.

Outer loop, per world axis i (x, y, z), at every physics step of ``dt`` s:

    a_i = a_ref,i + K_p,i e_i + K_d,i de_i + I_i + [i in x, y] (K_s,i (r_i - r_ref,i) + K_ds,i (dr_i - dr_ref,i))

with e = p_ref - p, de = v_ref - v, the integral action I_i (m/s^2, the controller's state) and the load's
horizontal offset r = (r, s) from below the attachment point (world frame, m) and its rate, both from the
swing estimate below.  ``r_ref = -beta (L/g) a_ref`` (its rate ``-beta (L/g) j_ref``, beta =
``swing_reference``, 1) is the offset at which the load hangs, to first order, under the reference's own
acceleration: the swing term acts on the deviation from it, so a planned acceleration is not fought.  Then
Eq. 13 gives U1 and the desired roll and pitch, and the inner loop is the PD's,
U2 = (I_x/l)(K_pphi e_phi + K_dphi de_phi), ... with the command's rate feed-forward
(:func:`quadload_jax.controllers.laws.pd_law`): the rate of the demand is
``da_i = j_ref,i + K_p,i de_i + K_d,i (a_ref,i - a_i,measured) + K_i,i e_i + K_s,i (dr_i - dr_ref,i) + K_ds,i ddr_i``
with ``ddr_i`` the pendulum model's acceleration below.

Integral action with anti-windup: ``I_i <- clip(I_i + K_i,i e_i dt, -I_max,i, I_max,i)``, the update skipped
(conditional integration) while the command saturates: for z while U1 is at the rotors' total thrust
``4 b w_max^2`` with e_z > 0 or at Eq. 13's floor with e_z < 0, for x and y while a commanded tilt is at
``tilt_limit``.  So the weight of a load the controller does not know is carried by I_z = (m_L/m_q) g in the
steady state, with no altitude sag.

Swing damping, its sign.  Linearised (small angles, taut cable, the inner loop fast), the load relative to the
vehicle is a pendulum driven by the vehicle's acceleration, r'' = -(g/L) r - x'', and the vehicle under the
load's pull x'' = a_x + (m_L/m_q)(g/L) r.  The feedback a_x += K_s r + K_ds dr (K_s, K_ds > 0: the vehicle
accelerates towards the load's displacement and its motion) enters through the position loop: at the swing
frequency w ~ sqrt(g/L) the loop's response x''/a_x = s^2/(s^2 + K_d s + K_p) leads by
``180 deg - atan2(K_d w, K_p - w^2)`` (~75 deg for the defaults), so the vehicle's acceleration has a part
in phase with dr, and r'' = -(g/L) r - c dr with c > 0: damping (the opposite sign undamps).  The linearised
vehicle + attitude loop + pendulum + PID model (``tests/test_pid_antiswing.py``) puts the swing mode's decay
rate at 1.4-2.4 1/s at 0.05-0.5 kg with the defaults, against 0.06-0.67 1/s without the swing terms (the PD).

Where the swing comes from (static, factory option ``swing``): the controller's state holds an estimate
(r, s, dr, ds) from the pendulum model driven by the measured vehicle acceleration a (3 scalars, world),

    ddr = -((g + a_z)/L) r - a_x - c dr + l2 nu,   dr <- dr + dt ddr,   r <- r + dt (dr + l1 nu)

(semi-implicit Euler per axis, L the cable length: rig knowledge, as the vehicle's mass is), with

* ``swing='sensor'`` (the default, ``pid-antiswing``): the innovation ``nu = r_measured - r`` of the load
  sensor (``Controller.load_sensor``: with the motion capture the load's marker, sampled at its rate, as
  late, with its noise; on the state sensor the true offset), ``l1`` (1/s) and ``l2`` (1/s^2) the
  ``observer_gain`` -- a filtered derivative of the samples that uses the model between them (error dynamics
  e'' + (l1 + c) e' + (g/L + l2 + c l1) e = c dr, the right side the damping's bias; defaults 30, 205, c = 1:
  poles near -15 1/s);
* ``swing='observer'`` (``pid-antiswing-observer``): nu = 0, the vehicle's own motion only (no load sensor;
  the estimate starts at rest, so a swing already present at t = 0 is not seen).  It is an open-loop
  prediction: its error is driven by the acceleration's measurement error and forgotten only at c/2 1/s, and
  the lighter the load the less the vehicle's motion tells of it (the load's pull on the vehicle is
  (m_L/m_q)(g/L) r).  Close to the sensor's on the paper's preset; with the realistic preset's IMU it damps
  the swing little at 0.05 kg, hence the load sensor as the default.

Gains in (m/s^2)/m, (m/s^2)/(m/s), (m/s^2)/(m s), (rad/s^2)/rad, (rad/s^2)/(rad/s); K_s, K_ds per metre and
metre per second of the load's offset (times L for an angle: K_s L (m/s^2)/rad).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp

from ..model.dynamics import Inputs
from ..model.params import max_total_thrust
from .common import THRUST_FLOOR, Controller
from .laws import ScalarController, ScalarObservation, attitude_errors, tilt_at_observation, torque_inputs, \
    tracking_errors, vector_controller

#: The swing estimates (:func:`make_pid_antiswing`'s ``swing``).
SWING_SOURCES = ("sensor", "observer")


class PIDAntiSwingGains(NamedTuple):
    """Gains of the PID with swing damping and the controller's knowledge; all array leaves.

    Attributes:
      kp_pos: (K_px, K_py, K_pz) = (10, 10, 20) 1/s^2 (the PD's, Table 2).
      kd_pos: (K_dx, K_dy, K_dz) = (8, 8, 15) 1/s (the PD's).
      ki_pos: (K_ix, K_iy, K_iz) = (1, 1, 10) 1/s^3: z's puts the third pole pair of s^3 + 15 s^2 + 20 s + 10
        at -0.71 +- 0.48j 1/s (the load's weight taken up in ~5 s), x/y's only trims the drag's small offsets.
      integral_limit: |I| bound per axis, m/s^2 = (2, 2, 6): z's carries a load of 0.6 m_q (the payload limit).
      kp_att, kd_att: the inner loop, the PD's (50, 50, 20) 1/s^2 and (20, 20, 15) 1/s.
      kp_swing: (K_s for r, for s) = (15, 15) 1/s^2 per metre of offset.
      kd_swing: (K_ds) = (0.5, 0.5) 1/s per m/s of the offset's rate.  K_s = 15 is where the realistic preset's
        swing at 0.05 kg settles within a second (at 8 it takes 10 s); the rate term adds little damping at
        these gains (more only with delays) and passes the rate estimate's noise, hence its small value.
      observer_gain: (l1 1/s, l2 1/s^2) = (30, 205), the swing estimate's correction by the load sensor.
      observer_damping: c = 1 1/s, the swing estimate's own damping: without it the vehicle-motion-only
        estimate's error (the accelerometer's noise integrated) is an undamped oscillator that grows as
        sqrt(t) (~3 mm rms after the square's 75 s on the realistic preset, and the swing term then excites
        the load it means to damp); with it the error's spread settles at q / sqrt(2 c g/L) ~ 0.3 mm
        (q = 2e-3 m/s^2/sqrt(Hz)), at the price of an estimate that forgets a free swing at c/2 1/s.
      swing_reference: beta = 1, the fraction of the quasi-static offset ``-(L/g) a_ref`` the swing term
        measures the offset from (0: the swing term opposes the reference's accelerations; on the paper preset
        at 0.5 kg the square's e_max is 4.8 mm at beta = 0, 3.7 mm at 1, the least of 0-2).
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q, the default).
      tilt_limit: bound on the commanded roll and pitch, rad (30 deg).
    """

    kp_pos: jnp.ndarray
    kd_pos: jnp.ndarray
    ki_pos: jnp.ndarray
    integral_limit: jnp.ndarray
    kp_att: jnp.ndarray
    kd_att: jnp.ndarray
    kp_swing: jnp.ndarray
    kd_swing: jnp.ndarray
    observer_gain: jnp.ndarray
    observer_damping: jnp.ndarray
    swing_reference: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray


def pid_antiswing_gains(
    kp_pos=(10.0, 10.0, 20.0),
    kd_pos=(8.0, 8.0, 15.0),
    ki_pos=(1.0, 1.0, 10.0),
    integral_limit=(2.0, 2.0, 6.0),
    kp_att=(50.0, 50.0, 20.0),
    kd_att=(20.0, 20.0, 15.0),
    kp_swing=(15.0, 15.0),
    kd_swing=(0.5, 0.5),
    observer_gain=(30.0, 205.0),
    observer_damping=1.0,
    swing_reference=1.0,
    load_mass_estimate=0.0,
    tilt_limit=math.radians(30.0),
    dtype=None,
) -> PIDAntiSwingGains:
    """The documented defaults (:class:`PIDAntiSwingGains`) as a pytree."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return PIDAntiSwingGains(f(kp_pos), f(kd_pos), f(ki_pos), f(integral_limit), f(kp_att), f(kd_att),
                             f(kp_swing), f(kd_swing), f(observer_gain), f(observer_damping), f(swing_reference),
                             f(load_mass_estimate), f(tilt_limit))


def swing_estimate(gains, params, est, measured, accel, dt, corrected: bool):
    """One step of the swing estimate: ``est = (r, s, dr, ds)`` (m, m/s) -> the same ``dt`` s later and its
    model accelerations ``(ddr, dds)`` (m/s^2, without the correction), from the measured vehicle acceleration
    ``accel`` (3 scalars, world) and, where ``corrected``, the measured offset ``measured = (r, s)``."""
    length = params.cable_length
    stiff = (params.gravity + accel[2]) / length
    l1, l2, c = gains.observer_gain[0], gains.observer_gain[1], gains.observer_damping
    pos, vel = [], []
    for j in range(2):
        nu = measured[j] - est[j] if corrected else 0.0
        dr = est[2 + j] + dt * (-stiff * est[j] - accel[j] - c * est[2 + j] + l2 * nu)
        pos.append(est[j] + dt * (dr + l1 * nu))
        vel.append(dr)
    model_acc = tuple(-stiff * pos[j] - accel[j] - c * vel[j] for j in range(2))
    return (*pos, *vel), model_acc


def integrate(gains, params, integral, e, u1, angles, mass_model, dt):
    """The integral action one step later: ``I + K_i e dt`` clipped to ``integral_limit``, held (conditional
    integration) for z while U1 saturates in the error's direction, for x and y while a tilt is clipped."""
    u1_max = max_total_thrust(params)
    floor = THRUST_FLOOR * mass_model * params.gravity
    hold_z = ((u1 >= u1_max) & (e[2] > 0.0)) | ((u1 <= floor * (1.0 + 1e-6)) & (e[2] < 0.0))
    lim = gains.tilt_limit * (1.0 - 1e-6)
    hold_xy = (jnp.abs(angles[0]) >= lim) | (jnp.abs(angles[1]) >= lim)
    out = []
    for i in range(3):
        hold = hold_z if i == 2 else hold_xy
        step = jnp.where(hold, 0.0, gains.ki_pos[i] * e[i] * dt)
        out.append(jnp.clip(integral[i] + step, -gains.integral_limit[i], gains.integral_limit[i]))
    return tuple(out)


def pid_antiswing_law(swing: str = "sensor") -> ScalarController:
    """The cascade of this module on scalars; its state is ``(I_x, I_y, I_z, r, s, dr, ds)`` (m/s^2, m, m/s)."""
    if swing not in SWING_SOURCES:
        raise ValueError(f"swing must be one of {SWING_SOURCES}, got {swing!r}")
    corrected = swing == "sensor"

    def init(gains, params, ctrl_state):
        return tuple(ctrl_state[i] for i in range(7))

    def apply(gains, params, ctrl_state, obs: ScalarObservation, ref, dref, dt):
        mass_model = params.quad_mass + gains.load_mass_estimate
        y, acc = obs.state, obs.accel
        integral = ctrl_state[:3]
        est, model_acc = swing_estimate(gains, params, ctrl_state[3:], (y.cr, y.cs), acc, dt, corrected)
        e, de, e_rate, de_rate = tracking_errors(obs, ref, dref)
        kp, kd, ki = gains.kp_pos, gains.kd_pos, gains.ki_pos
        lg = gains.swing_reference * params.cable_length / params.gravity
        a, da = [], []
        for i in range(3):
            ai = ref.acc[i] + kp[i] * e[i] + kd[i] * de[i] + integral[i]
            dai = dref.acc[i] + kp[i] * e_rate[i] + kd[i] * de_rate[i] + ki[i] * e[i]
            if i < 2:
                ai = ai + gains.kp_swing[i] * (est[i] + lg * ref.acc[i]) + gains.kd_swing[i] * (est[2 + i] + lg *
                                                                                               dref.acc[i])
                dai = dai + gains.kp_swing[i] * (est[2 + i] + lg * dref.acc[i]) + gains.kd_swing[i] * model_acc[i]
            a.append(ai)
            da.append(dai)
        (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_at_observation(obs, a, da, mass_model, params, gains, ref, dref)
        euler_d = (phi_d, theta_d, ref.yaw)
        euler_d_rate = (dphi, dtheta, dref.yaw)
        _, err, derr = attitude_errors(obs, euler_d, euler_d_rate)
        kpa, kda = gains.kp_att, gains.kd_att
        u234 = torque_inputs(params, tuple(kpa[i] * err[i] + kda[i] * derr[i] for i in range(3)))
        integral = integrate(gains, params, integral, e, u1, (phi_d, theta_d), mass_model, dt)
        info = {"desired_euler": euler_d, "desired_euler_rate": euler_d_rate, "integral": integral,
                "swing": est}
        return Inputs(u1, *u234), (*integral, *est), info

    return ScalarController(init, apply)


@functools.lru_cache(maxsize=None)
def make_pid_antiswing(swing: str = "sensor") -> Controller:
    """The PID with swing damping as a :class:`Controller` (runs every physics step; the law:
    :func:`pid_antiswing_law`).  ``swing``: ``'sensor'`` (reads the load sensor, ``load_sensor=True``) or
    ``'observer'`` (the vehicle's own motion only).  The integral starts at 0, the swing estimate at the
    observed offset (``'sensor'``) or at rest (``'observer'``).  Cached: the same options give the same object."""
    law = pid_antiswing_law(swing)
    _, apply = vector_controller(law, lambda info: ())
    corrected = swing == "sensor"

    def init(gains, params, obs, reference_fn, t):
        zero = jnp.zeros((), obs.state.vel.dtype)
        cable = (obs.state.cable[0], obs.state.cable[1], obs.state.cable_rate[0], obs.state.cable_rate[1])
        est = cable if corrected else (zero,) * 4
        return jnp.stack([zero, zero, zero, *(jnp.asarray(c, zero.dtype) for c in est)])

    name = "pid-antiswing" if corrected else "pid-antiswing-observer"
    return Controller(name=name, init=init, apply=apply, control_every=1, law=law, load_sensor=corrected)
