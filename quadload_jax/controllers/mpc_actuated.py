"""The actuator-aware MPC (``mpc-actuated``): a thrust-vector MPC over the cascade's own dynamics, with the
rotors' lag and an offset-free disturbance, and an attitude loop that compensates the rotors' lag.

Structure (the paper's cascade, Fig. 3, with the translational model made aware of what lies below it):

* **Outer MPC** every ``dt_mpc`` (dT, default 40 ms): three independent per-axis box QPs (x, y, z; vmapped
  data, :func:`quadload_jax.controllers.mpc_axes.solve_axes`) whose inputs are the commanded world
  accelerations a_cmd (m/s^2, gravity removed) over a horizon of N = ``horizon`` samples (default 30: 1.2 s,
  about one period of the load's swing).  The per-axis model (:mod:`quadload_jax.controllers.actuated_model`)
  is x = (p, v, d, c1, c2, c3): p' = v, v' = c1 + d, d' = 0, with c1 the *achieved* acceleration: horizontally
  the tilt under the attitude loop below with the rotors' lag (c1, c2, c3 = g times the tilt, its rate and
  the delivered angular acceleration: no instant-tilt assumption), vertically the rotors' first-order lag
  c1' = (a_cmd - c1)/tau_m, tau_m = ``params.motor_tau`` (vehicle knowledge).  Sampled exactly (zero-order
  hold) and condensed in ``init`` from the gains and the vehicle's tau_m (so that sweeps over tau_m and
  gradients through the weights see it).  The QP minimises
  1/2 sum_i Y_p (p_i - r_i)^2 + Y_v (v_i - v_ref,i)^2 + S (u_i - u_(i-1))^2 over i = 1..N; its first input is
  applied at once and held for dT.
* **Eq. 13 at every physics step** (:func:`quadload_jax.controllers.common.tilt_command_with_rate`, valid at
  any tilt): the held a_cmd gives the thrust U1 = m (g + a_z)/(cos phi cos theta) on the measured attitude and
  the desired roll and pitch, with m = m_q + ``load_mass_estimate``, and their rates along the motion.
* **Attitude loop at every physics step**: the PD law on (phi, theta, psi) with the command's rate
  (``laws.pd_law``'s inner loop), alpha_des = kp e + kd de, made aware of the rotors' lag by commanding
  alpha_c = alpha_des + tau_m d(alpha_des)/dt, d(alpha_des)/dt = kp de - kd alpha_hat (the commanded angle's
  second derivative taken as 0), where alpha_hat is the controller's model of the angular acceleration the
  rotors deliver: alpha_hat' = (alpha_c - alpha_hat)/tau_m, sampled exactly.  With a perfect rotor model the
  delivered alpha then follows alpha_des with the error decaying as exp(-t/tau_m), so the loop's poles are the
  PD's (kp = 400 1/s^2, kd = 36 1/s: w = 20 rad/s, zeta 0.9) plus -1/tau_m, whatever tau_m; the outer model
  holds the exact third-order response of this loop to a held command (the command's steps are not
  compensated: they reach the rotors with the lag).  The rotors' speed-rate limit and the mixer's priority are
  not in the model: where they bind the disturbance state takes up the difference.
* **Estimator**: per axis the steady-state Kalman *filter* of the (p, v, d) triple (the paper's offset-free
  predictor, :func:`quadload_jax.controllers.kalman.disturbance_gains`, W = diag(w, w, w_dist), V = v, measured
  position) with the chain (c1, c2, c3) propagated exactly from the inputs sent (it is driven by known inputs
  only, so its Kalman gain is zero): x(k|k) = x(k|k-1) + M (p_meas - p(k|k-1)), M = A^-1 K, the QP on x(k|k),
  x(k+1|k) = A x(k|k) + B u(k).  The disturbance d is the load's pull and everything else unmodelled.
  Measurement latency: on the realistic preset the estimator (``model/estimator.py``) already carries the
  motion capture's samples to the present.  A state read L physics steps late (the state sensor's latency,
  the factory's ``latency``) is predicted forward with the inputs already sent: the filter runs at the
  measurement's instant and its x(k|k) is carried over L dt by the model sampled over L dt with the input held
  then; the attitude and its rates by the modelled angular accelerations of the last L steps
  (:func:`predict_attitude`).

Bounds (set by the vehicle, not by a linearisation): |a_x|, |a_y| <= g tan(``tilt_limit``) (30 deg by
default, the PD's), a_z in [(thrust_min - 1) g, (1 - thrust_margin) U1_max/m - g] with U1_max = 4 b w_max^2
(:func:`quadload_jax.model.params.max_total_thrust`); Eq. 13 clips each commanded angle at ``tilt_limit``.

Defaults and why: dT = 40 ms and N = 30 (a 1.2 s horizon, about one period of the load's swing; 25 Hz is ten
times the ~2 Hz mode the paper's MPC loses to the motor lag); Y_p = 1 1/m^2, Y_v = 0.2 s^2/m^2 (damps the
vehicle's and so the load's motion), S = 2e-3 s^4/m^2 horizontally and 1e-3 vertically; attitude PD
kp = (400, 400, 20) 1/s^2, kd = (36, 36, 15) 1/s (roll, pitch: w = 20 rad/s, zeta 0.9; yaw: the PD's);
tilt limit 30 deg (the PD's); thrust margin 0.03 (0.1 leaves too little above the hover thrust of a
0.5 kg load for the 15.7 N rotors); W = V = 1e-4 and w_dist = 10 as the paper's MPC, with
``disturbance_cov_scale`` (1, 1, 100): the vertical disturbance (the unknown load's weight) is learned
faster (a 0.5 kg load on the realistic preset sags 133 mm instead of 258 mm).  Measured
(``quadload sweep --controllers mpc-actuated --masses 0.05:0.5:10 --plant realistic --seeds 2``): no fatal
run, horizontal e_max 1.3-2.0 mm; stable in the linearised loop for tau_m = 10-60 ms on the realistic preset
(also with its motion capture 20 ms late), and with the state sensor 20 ms late for tau_m = 10-60 ms when
built with ``latency=0.02`` (without it the loop loses a 2.2 Hz mode from tau_m = 45 ms).
The QP is solved exactly where no bound binds and by K = 60 accelerated projected-gradient iterations where
one does (:func:`quadload_jax.controllers.qp.solve_box`); everything is ``jnp`` and differentiable (the
weights, the attitude gains and the disturbance covariance are tunable).  The rollout runs this controller
through its own ``apply`` (``law=VIA_APPLY``) at every physics step.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import dynamics
from ..model.params import max_total_thrust
from . import actuated_model as am
from . import kalman, qp
from .common import Controller, Observation, tilt_command_with_rate
from .laws import VIA_APPLY, torque_inputs
from .mpc_axes import shift_plan, solve_axes

DEFAULT_DT_MPC = 0.04
DEFAULT_HORIZON = 30
DEFAULT_ITERS = 60
DEFAULT_W_DIST = 10.0


class ActuatedMPCGains(NamedTuple):
    """The actuator-aware MPC's weights, attitude gains, bounds and knowledge; all array leaves.

    Attributes:
      y_pos: position output weights Y_p on (x, y, z), 1/m^2, (3,).
      y_vel: velocity output weights Y_v, s^2/m^2, (3,).
      s_move: input-move weights S on (a_x, a_y, a_z), s^4/m^2, (3,).
      kp_att, kd_att: attitude PD gains on (phi, theta, psi), 1/s^2 and 1/s, (3,) (the outer model uses the
        roll's pair for both horizontal axes).
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q).
      tilt_limit: largest commanded roll and pitch, rad (30 deg).
      thrust_margin: fraction of the rotors' total thrust kept free for the torques, ().
      thrust_min: lowest thrust as a fraction of the model's hover thrust, ().
      disturbance_cov_scale: multiplier of the disturbance states' covariance w_dist per axis, (3,).
      predictor_gain: None, or the (p, v, d) predictor gains K (3, 3) solved beforehand on the host
        (``prepare_gains``; a constant of the rollout, as the paper's MPC's ``trans_predictor_gain``).
    """

    y_pos: jnp.ndarray
    y_vel: jnp.ndarray
    s_move: jnp.ndarray
    kp_att: jnp.ndarray
    kd_att: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray
    thrust_margin: jnp.ndarray
    thrust_min: jnp.ndarray
    disturbance_cov_scale: jnp.ndarray = np.ones(3)
    predictor_gain: Any = None


def mpc_actuated_gains(y_pos=(1.0, 1.0, 1.0), y_vel=(0.2, 0.2, 0.2), s_move=(2e-3, 2e-3, 1e-3),
                       kp_att=(400.0, 400.0, 20.0), kd_att=(36.0, 36.0, 15.0), load_mass_estimate=0.0,
                       tilt_limit=math.radians(30.0), thrust_margin=0.03, thrust_min=0.2,
                       disturbance_cov_scale=(1.0, 1.0, 100.0), dtype=None) -> ActuatedMPCGains:
    """The default gains (module docstring, 'Defaults and why') as a pytree."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return ActuatedMPCGains(f(y_pos), f(y_vel), f(s_move), f(kp_att), f(kd_att), f(load_mass_estimate),
                            f(tilt_limit), f(thrust_margin), f(thrust_min), f(disturbance_cov_scale))


class ActuatedMPCState(NamedTuple):
    """Controller state carried by the rollout.

    Attributes:
      model: the sampled, condensed per-axis models (:class:`~quadload_jax.controllers.actuated_model.AxesModel`),
        built in ``init`` (constant over the rollout).
      qp: the prepared per-axis QPs (:class:`~quadload_jax.controllers.qp.BoxQP`, leading axis 3), from ``init``.
      gain: the filter gain per axis on (p, v, d, c1, c2, c3), (3, 6) (zero on the chain), from ``init``.
      xhat: x(k+1|k) per axis, (3, 6).
      u_now: the commanded acceleration held now (a_x, a_y, a_z), m/s^2, (3,).
      plan: the last QP solution U per axis, (3, N) (``plan[:, 0]`` is ``u_now``).
      alpha_hat: the modelled angular acceleration the rotors deliver (Euler axes), rad/s^2, (3,).
      lag_model: with a latency of L physics steps, ``(A_L, B_L, A_R, B_R)``: the axes' models sampled over
        the latency L dt and over the rest of the period dT - L dt, (3, 6, 6) and (3, 6); None without one.
      alpha_hist: with a latency, the modelled angular accelerations of the last L steps (mean over each step,
        oldest first), (3, L); None without one.
    """

    model: am.AxesModel
    qp: qp.BoxQP
    gain: jnp.ndarray
    xhat: jnp.ndarray
    u_now: jnp.ndarray
    plan: jnp.ndarray
    alpha_hat: jnp.ndarray
    lag_model: Any = None
    alpha_hist: Any = None


class _Design(NamedTuple):
    dt_mpc: float
    horizon: int
    ratio: int  # physics steps per dT
    physics_dt: float
    iters: int
    unroll: int
    precondition: bool
    noise_w: float
    noise_v: float
    w_dist: float
    lag: int  # the measurement latency, physics steps
    a3: np.ndarray  # the (p, v, d) block of the sampled model (ZOH)
    c3: np.ndarray
    steps: np.ndarray


def make_mpc_actuated(dt_mpc: float = DEFAULT_DT_MPC, horizon: int = DEFAULT_HORIZON, K: int = DEFAULT_ITERS,
                      physics_dt: float = 1e-3, noise_w: float = kalman.PAPER_W, noise_v: float = kalman.PAPER_V,
                      noise_w_dist: float = DEFAULT_W_DIST, precondition: bool = True, unroll: int = 1,
                      latency: float = 0.0) -> Controller:
    """The actuator-aware MPC as a :class:`Controller` (cached: equal arguments give the identical object).

    Args:
      dt_mpc: the outer QP's sample time dT, s (a multiple of ``physics_dt``).
      horizon: N, samples of dT (>= 3).
      K: accelerated projected-gradient iterations where a bound binds.
      physics_dt: the rollout's physics step (``SimConfig.dt``): the attitude loop's period.
      noise_w, noise_v, noise_w_dist: the (p, v, d) filter's W = diag(w, w, w_dist) and V (position, m^2).
      precondition: Jacobi-scale the QPs.  unroll: the QP iterations' scan unroll (speed only).
      latency: how late the state the controller reads is, s (the state sensor's latency; 0 on the realistic
        preset, whose estimator carries its samples to the present): a whole number L of physics steps, at
        most dT.  The state is predicted forward over it with the inputs already sent (module docstring).
    """
    return _make(float(dt_mpc), int(horizon), int(K), float(physics_dt), float(noise_w), float(noise_v),
                 float(noise_w_dist), bool(precondition), int(unroll), float(latency))


def _initial_state(d: _Design, gains: ActuatedMPCGains, params, obs: Observation) -> ActuatedMPCState:
    """The state at the rollout's start: models condensed and QPs prepared for the gains and tau_m, the
    filter on the measured position and velocity (zero disturbance, zero chain), zero inputs."""
    st = obs.state
    dtype = st.pos.dtype
    c = lambda v: jnp.asarray(v).astype(dtype)  # noqa: E731
    model = am.axes_model(c(gains.kp_att[0]), c(gains.kd_att[0]), c(params.motor_tau), d.dt_mpc, d.horizon)
    h = am.hessians(model, c(gains.y_pos), c(gains.y_vel), c(gains.s_move))
    qp3 = jax.vmap(lambda m: qp.prepare(m, d.precondition))(h)
    if gains.predictor_gain is not None:
        k3 = c(gains.predictor_gain)
    else:
        w_d = jnp.asarray(d.w_dist, dtype) * c(gains.disturbance_cov_scale)
        k3 = kalman.disturbance_gains(d.a3, d.c3, d.noise_w, d.noise_v, w_d)[0]
    gain = jnp.concatenate([am.filter_gain(d.a3, k3), jnp.zeros((3, am.N_STATES - 3), dtype)], axis=1)
    zero3 = jnp.zeros(3, dtype)
    xhat = jnp.stack([st.pos, st.vel] + [zero3] * (am.N_STATES - 2), axis=1)
    lag_model = alpha_hist = None
    if d.lag:
        cont = am.continuous_axes(c(gains.kp_att[0]), c(gains.kd_att[0]), c(params.motor_tau))
        lag_s = d.lag * d.physics_dt
        lag_model = (*am.discretize(*cont, lag_s), *am.discretize(*cont, d.dt_mpc - lag_s))
        alpha_hist = jnp.zeros((3, d.lag), dtype)
    return ActuatedMPCState(model=model, qp=qp3, gain=gain, xhat=xhat, u_now=zero3,
                            plan=jnp.zeros((3, d.horizon), dtype), alpha_hat=zero3, lag_model=lag_model,
                            alpha_hist=alpha_hist)


def accel_bounds(gains, params, horizon: int):
    """(lo, hi) (3, N) of (a_x, a_y, a_z), m/s^2 (module docstring, 'Bounds')."""
    g = params.gravity
    m = params.quad_mass + gains.load_mass_estimate
    a_h = g * jnp.tan(gains.tilt_limit)
    a_lo = (gains.thrust_min - 1.0) * g
    a_hi = (1.0 - gains.thrust_margin) * max_total_thrust(params) / m - g
    lo, hi = jnp.stack([-a_h, -a_h, a_lo]), jnp.stack([a_h, a_h, a_hi])
    return jnp.broadcast_to(lo[:, None], (3, horizon)), jnp.broadcast_to(hi[:, None], (3, horizon))


def _outer(d: _Design, gains, params, cs: ActuatedMPCState, pos, reference_fn, t, batch_axis):
    """One outer sample at ``t``: filter on the measured position ``pos`` (3,), solve the three QPs, hold the
    first input, predict one sample ahead."""
    dtype = pos.dtype
    c = lambda v: jnp.asarray(v).astype(dtype)  # noqa: E731
    xf = cs.xhat + (pos - cs.xhat[:, 0])[:, None] * cs.gain  # x(k|k) at the measurement's instant
    mv = lambda a, x: jnp.einsum("aij,aj->ai", a, x)  # noqa: E731
    if d.lag:  # carried over the latency with the input held since the last sample
        a_l, b_l, a_r, b_r = cs.lag_model
        xf = mv(a_l, xf) + b_l * cs.u_now[:, None]
    refs = jax.vmap(reference_fn)(t + d.dt_mpc * jnp.asarray(d.steps, dtype))
    ref_p, ref_v = refs.pos.T.astype(dtype), refs.vel.T.astype(dtype)
    y_p, y_v, s = c(gains.y_pos), c(gains.y_vel), c(gains.s_move)
    f = am.linear_terms(cs.model, y_p, y_v, s, xf, ref_p, ref_v, cs.u_now)
    lo, hi = (v.astype(dtype) for v in accel_bounds(gains, params, d.horizon))
    plan = solve_axes(cs.qp, f, lo, hi, shift_plan(cs.plan), d.iters, d.unroll, True, batch_axis)
    u = plan[:, 0]
    a_next, b_next = (a_r, b_r) if d.lag else (cs.model.a, cs.model.b)
    xhat = mv(a_next, xf) + b_next * u[:, None]  # at the next measurement's instant
    return cs._replace(xhat=xhat, u_now=u, plan=plan)


def attitude_law(gains, params, euler, rates, euler_d, rate_d, alpha_hat, dt):
    """The lag-aware attitude PD on the three Euler axes: ``(torques (U2, U3, U4) (3,), alpha_c (3,),
    alpha_hat one step later (3,))`` for the attitude ``euler`` and Euler rates ``rates`` (3,), the command
    ``euler_d`` and its rate ``rate_d`` (3,), the modelled delivered angular acceleration ``alpha_hat`` (3,) and
    the period ``dt`` s: alpha_c = kp e + kd de + tau_m (kp de - kd alpha_hat)."""
    dtype = euler.dtype
    kp, kd = gains.kp_att.astype(dtype), gains.kd_att.astype(dtype)
    tau = jnp.asarray(params.motor_tau).astype(dtype)
    e, de = euler_d - euler, rate_d - rates
    alpha_c = kp * e + kd * de + tau * (kp * de - kd * alpha_hat)
    decay = jnp.exp(-dt / jnp.maximum(tau, 1e-9))
    torques = jnp.stack(torque_inputs(params, (alpha_c[0], alpha_c[1], alpha_c[2]))).astype(dtype)
    return torques, alpha_c, alpha_c + (alpha_hat - alpha_c) * decay


def predict_attitude(euler, rates, alpha_hist, dt):
    """The Euler angles and rates (3,) measured L = ``alpha_hist.shape[1]`` steps of ``dt`` s ago carried to now by
    the modelled angular accelerations of those steps (``alpha_hist`` (3, L), oldest first):
    rates + dt sum_j alpha_j and euler + L dt rates + dt^2 sum_j (L - j - 1/2) alpha_j."""
    n = alpha_hist.shape[1]
    w = jnp.asarray(n - np.arange(n) - 0.5, euler.dtype)
    return (euler + n * dt * rates + dt * dt * alpha_hist @ w, rates + dt * jnp.sum(alpha_hist, axis=1))


def _apply(d: _Design, gains, params, cs: ActuatedMPCState, obs: Observation, reference_fn, t, dt, batch_axis):
    """One physics step at ``t`` s: the outer MPC where t is a multiple of dT, Eq. 13, the attitude loop.
    Returns ``(inputs (U1, U2, U3, U4), state, info)``."""
    if abs(dt - d.physics_dt) > 1e-9 * max(d.physics_dt, 1.0):
        raise ValueError(f"mpc-actuated built for a physics step of {d.physics_dt} s but called every {dt} s: "
                         "build it with make_mpc_actuated(physics_dt=SimConfig.dt)")
    st = obs.state
    dtype = st.pos.dtype
    t = jnp.asarray(t, dtype)
    phase = jnp.remainder(jnp.round(t / d.physics_dt).astype(jnp.int32), d.ratio)
    cs = jax.lax.cond(phase == 0, lambda c: _outer(d, gains, params, c, st.pos, reference_fn, t, batch_axis),
                      lambda c: c, cs)
    ref, dref = jax.jvp(reference_fn, (t,), (jnp.ones_like(t),))
    trig = dynamics.euler_trig(st.euler[0], st.euler[1], st.euler[2])
    rates = jnp.stack(dynamics.euler_rates(trig, *dynamics.components(st.body_rates)))
    euler = st.euler
    if d.lag:  # the attitude carried over the latency by the modelled angular accelerations
        euler, rates = predict_attitude(euler, rates, cs.alpha_hist, dt)
        trig = dynamics.euler_trig(euler[0], euler[1], euler[2])
    m = params.quad_mass + gains.load_mass_estimate
    zero = jnp.zeros((), dtype)
    (u1, phi_d, theta_d), (_, dphi, dtheta) = tilt_command_with_rate(
        dynamics.components(cs.u_now), (zero, zero, zero), trig, rates[0], rates[1], m, params.gravity,
        gains.tilt_limit, ref.yaw.astype(dtype), dref.yaw.astype(dtype))
    u1 = jnp.clip(u1, 0.0, max_total_thrust(params)).astype(dtype)
    euler_d = jnp.stack([phi_d, theta_d, ref.yaw.astype(dtype)])
    rate_d = jnp.stack([dphi, dtheta, dref.yaw.astype(dtype)])
    torques, _, alpha_next = attitude_law(gains, params, euler, rates, euler_d, rate_d, cs.alpha_hat, dt)
    if d.lag:
        hist = jnp.concatenate([cs.alpha_hist[:, 1:], (0.5 * (cs.alpha_hat + alpha_next))[:, None]], axis=1)
        cs = cs._replace(alpha_hist=hist)
    cs = cs._replace(alpha_hat=alpha_next)
    info = {"desired_euler": euler_d, "mpc_trans_input": cs.u_now, "mpc_disturbance": cs.xhat[:, 2]}
    return jnp.concatenate([u1[None], torques]), cs, info


def _prepared_gains(d: _Design, gains: ActuatedMPCGains) -> ActuatedMPCGains:
    """The gains with ``predictor_gain`` solved on the host (float64 SciPy, the numbers ``init``'s callback
    gives), for any leading batch shape of ``disturbance_cov_scale``; unchanged where set."""
    if gains.predictor_gain is not None:
        return gains
    scale = np.asarray(gains.disturbance_cov_scale)
    w_d = np.asarray(d.w_dist, scale.dtype) * scale
    k3 = kalman.predictor_gains_numpy(d.a3, d.c3, d.noise_w, d.noise_v, w_d)[0]
    return gains._replace(predictor_gain=jnp.asarray(k3))


@functools.lru_cache(maxsize=None)
def _make(dt_mpc, horizon, iters, physics_dt, noise_w, noise_v, noise_w_dist, precondition, unroll,
          latency=0.0) -> Controller:
    if horizon < 3:
        raise ValueError(f"horizon must be >= 3, got {horizon}")
    if iters < 1:
        raise ValueError("K must be >= 1")
    ratio = round(dt_mpc / physics_dt)
    if ratio < 1 or abs(ratio * physics_dt - dt_mpc) > 1e-9 * max(dt_mpc, 1.0):
        raise ValueError(f"dt_mpc ({dt_mpc}) must be a positive multiple of physics_dt ({physics_dt})")
    lag = round(latency / physics_dt)
    if lag < 0 or abs(lag * physics_dt - latency) > 1e-9 * max(latency, 1.0) or lag > ratio:
        raise ValueError(f"latency ({latency}) must be a whole number of physics steps ({physics_dt}) within dt_mpc")
    a3, _, c3 = kalman.axis_model(dt_mpc, True, "zoh")
    design = _Design(dt_mpc=dt_mpc, horizon=horizon, ratio=ratio, physics_dt=physics_dt, iters=iters, unroll=unroll,
                     precondition=precondition, lag=lag, noise_w=noise_w, noise_v=noise_v, w_dist=noise_w_dist,
                     a3=a3, c3=c3,
                     steps=np.arange(1, horizon + 1))

    def init(gains, params, obs: Observation, reference_fn, t):
        return _initial_state(design, gains, params, obs)

    def apply(gains, params, cs, obs: Observation, reference_fn, t, dt, batch_axis=None):
        return _apply(design, gains, params, cs, obs, reference_fn, t, dt, batch_axis)

    def prepare_gains(gains):
        return _prepared_gains(design, gains)

    return Controller(name="mpc-actuated", init=init, apply=apply, control_every=1, law=VIA_APPLY,
                      takes_batch_axis=True, prepare_gains=prepare_gains, cycle_every=ratio)

