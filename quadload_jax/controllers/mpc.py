"""Cascaded linear MPC (paper Sec. 3.3, Eqs. 14-21) with a steady-state Kalman predictor (Eq. 17).

Structure (Fig. 3/4):

* **Translational MPC** every ``dt_mpc`` (dT): Eq. 14 corrected for z up: per axis a double integrator,
  inputs (theta, phi, G) with gains (+g, -g, 1) on (v_x, v_y, v_z), G = U1/m - g, where m is the mass the
  controller believes in (m_q + ``load_mass_estimate``; by default it knows only m_q).  Outputs the desired
  tilt (theta_d, phi_d) and the thrust U1 = m (g + G) / (cos phi cos theta).
* **Rotational MPC** every ``dt_att`` (a divisor of dT): Eq. 15, inputs (U2, U3, U4) with gains
  (l/I_x, l/I_y, 1/I_z) (the plant's torque is (l U2, l U3, U4)).  Its reference over its horizon is the
  translational MPC's input *plan* (the tilt it intends to apply at each future dT step), so the attitude
  loop anticipates the tilt steps instead of lagging them; yaw follows the mission's yaw.

Both are the paper's scheme: at instant k the predictor gives x(k+1|k) from y(k) and the input u(k)
applied now (computed at k-1); the QP chooses U = (u(k+1|k) ... u(k+N|k)) minimising Eq. 21

    J = 1/2 sum_{i=1..N} ||y(k+i|k) - r(k+i)||_Y^2 + ||u(k+i|k) - u(k+i-1|k)||_S^2,   u(k|k) = u(k),

with Y(k) = Lambda x(k+1|k) + Gamma U (Eqs. 19-20), subject to box bounds; u(k+1|k) is stored and applied
at k+1 (one sample of computational delay, as Eq. 21 states).  With Y and S diagonal (here: (3,) vectors)
the three axes of each subsystem decouple exactly, so each subsystem is solved as three independent
25-variable QPs (vmapped); :func:`condense` builds Eq. 20 for any (A, B, C), the per-axis blocks are its
exact sub-blocks (tested).  Per axis, Gamma = b * Gamma_1 with b the axis' input gain, so the condensed
matrices are NumPy constants built once at construction and the Hessians
H = Y b^2 Gamma_1' Gamma_1 + S D'D are built once per rollout in ``init`` (outside the scan) together with
their Jacobi scaling, step and momentum (:mod:`quadload_jax.controllers.qp`).

Bounds: |theta|, |phi| <= ``tilt_limit`` (6 deg: the small-angle range of Sec. 3.3);
G in [(thrust_min - 1) g, (1 - thrust_margin) U1_max / m - g] with U1_max = 4 b w_max^2 (the rotors'
total, :func:`quadload_jax.model.params.max_total_thrust`); the margin is kept for the differential thrust.
Torques: with U1 given, each rotor has headroom h = min(U1/4, F_max - U1/4) (rotors.py: F_1,3 =
U1/4 -+ U2/2 + U4/(4c), F_2,4 = U1/4 -+ U3/2 - U4/(4c), c = d/b), shared as |U2|, |U3| <= 2 (1 - yaw_share) h
and |U4| <= 4 c yaw_share h, so any input inside the box is realisable by the rotors.

Weights (the paper gives none).  For one axis with input gain b the Hessian is
H = S (r Gamma_0' Gamma_0 + D'D) with Gamma_0 the unit-gain Gamma for dT = 1 and the dimensionless
r = Y b^2 dT^4 / S: r alone fixes both the conditioning of H and the speed of the loop in samples.
Defaults: Y = 1 everywhere; dT = 0.05 s (horizon 1.25 s, about one pendulum period); r = 3e-4 on x, y and
3e-3 on z; attitude dT = 0.01 s with r = 1e-3 on all three angles, which keep kappa(H) in the low hundreds
after Jacobi scaling.  Change dT and you should rescale S by dT^4 (:func:`move_weight`) to keep the same r.

Offset-free estimator: W = V = 1e-4 I on the model states as in Eq. 17; the disturbance states get
``noise_w_dist`` (default 10), because with the paper's 1e-4 for them too the disturbance estimate is too
slow for the load's weight.  The plain form (the Eq. 16 state only) has no integral action.

Solver: each per-axis QP is solved exactly by its unconstrained minimiser -H^-1 f where that lies inside the
box, by K (K_att) = 60 accelerated projected-gradient iterations from the shifted warm start only where a bound
binds (:func:`quadload_jax.controllers.qp.solve_box`; per axis, and in a batch only when some member needs
them); ``unconstrained_first=False`` iterates always (the solver before).  K was chosen on QPs captured in
closed loop against an exact solver (``benchmarks/bench_mpc.py``).  The rollout runs this controller through
its own ``apply`` (``law=VIA_APPLY``).

The choices above, their measured conditioning, closed-loop comparisons and QP suboptimality are in
docs/model.md, 'Controllers'.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.params import max_total_thrust
from ..model.plant import euler_rates
from . import kalman, qp
from .common import Controller, Observation, yaw_frame
from .condensed import condense, move_matrix  # noqa: F401  (also mpc.condense, mpc.move_matrix)
from .laws import VIA_APPLY
from .mpc_axes import (AxisModel, axis_constants, axis_costs, axis_hessians, axis_linear_terms,  # noqa: F401  (also mpc.*)
                       model_mass, rot_gains, shift_plan, solve_axes, torque_bounds, trans_bounds, trans_gains)
from .mpc_weights import (DEFAULT_DT_ATT, DEFAULT_DT_MPC, DEFAULT_R_ROT, DEFAULT_R_TRANS,  # noqa: F401  (mpc.*)
                          DEFAULT_S_ROT, DEFAULT_S_TRANS, DEFAULT_Y_ROT, DEFAULT_Y_TRANS, MPCGains, move_weight,
                          mpc_gains)

DEFAULT_HORIZON = 25  # Table 2: N = M = 25
DEFAULT_ITERS = 60  # translational QP iterations (docs/model.md, 'Controllers')
DEFAULT_ITERS_ATT = 60
DEFAULT_W_DIST = 10.0  # W entry of the offset-free disturbance states (the paper's 1e-4 is too slow)


# ----------------------------------------------------------------------------------------------------
# Controller state.


class MPCState(NamedTuple):
    """Controller state carried by the rollout.

    Attributes:
      trans_qp, rot_qp: prepared per-axis QPs (:class:`~quadload_jax.controllers.qp.BoxQP`, leading axis 3),
        built in ``init`` (constant over the rollout).
      trans_xhat: x(k+1|k) per translational axis, (3, 2) or (3, 3) with the disturbance (p, v, d).
      trans_now: translational input applied now, (theta, phi, G), (3,).
      trans_plan: last solution U per axis, (3, N): ``trans_plan[:, 0]`` is applied at the next instant.
      rot_xhat: x(n+1|n) per rotational axis (angle, rate), (3, 2).
      rot_plan: last rotational solution, (3, N) ((U2, U3, U4) over the horizon).
      trans_gain: the translational predictor gain per axis, (3, 2) or (3, 3) (from the gains'
        ``disturbance_cov_scale`` with the offset-free estimator), built in ``init``.
    """

    trans_qp: qp.BoxQP
    rot_qp: qp.BoxQP
    trans_xhat: jnp.ndarray
    trans_now: jnp.ndarray
    trans_plan: jnp.ndarray
    rot_xhat: jnp.ndarray
    rot_plan: jnp.ndarray
    trans_gain: jnp.ndarray


# ----------------------------------------------------------------------------------------------------
# Factory.


def make_mpc(
    dt_mpc: float = DEFAULT_DT_MPC,
    dt_att: float = DEFAULT_DT_ATT,
    horizon: int = DEFAULT_HORIZON,
    K: int = DEFAULT_ITERS,
    K_att: int = DEFAULT_ITERS_ATT,
    estimator: str = "offset_free",
    discretization: str = "euler",
    physics_dt: float = 1e-3,
    noise_w: float = kalman.PAPER_W,
    noise_v: float = kalman.PAPER_V,
    noise_w_dist: float | None = DEFAULT_W_DIST,
    precondition: bool = True,
    debug_info: bool = False,
    unroll: int = 1,
    noise_v_att: float | None = None,
    unconstrained_first: bool = True,
) -> Controller:
    """The cascaded MPC as a :class:`Controller` (cached: equal arguments give the identical object).

    Args:
      dt_mpc: translational sample time dT, s (a multiple of ``dt_att``).
      dt_att: rotational sample time, s (a multiple of ``physics_dt``; the controller's period).
      horizon: N = M (Table 2: 25) for both subsystems.
      K, K_att: fixed numbers of accelerated projected-gradient iterations per QP.
      estimator: ``'offset_free'`` (disturbance-augmented translational predictor, default) or ``'plain'``
        (the Eq. 16 state).  The rotational predictor is always plain (the load does not act on attitude).
      discretization: ``'euler'`` (Eq. 14/15 as printed, default) or ``'zoh'`` (exact ZOH double
        integrator; with the default weights it reaches the tilt limit at 0.45-0.5 kg).
      physics_dt: the rollout's physics step the controller is built for (``SimConfig.dt``).
      noise_w, noise_v: W = noise_w I, V = noise_v I of Eq. 17 (paper: 1e-4 both); V is the translational
        (position) measurement covariance, m^2: with noisy sensing set it to the position noise variance.
      noise_v_att: V of the rotational predictor (attitude measurement covariance, rad^2); None: ``noise_v``.
      noise_w_dist: W entry of the disturbance states of the offset-free form (default 10, see the module
        docstring; ``None``: ``noise_w``, i.e. the paper's W = 1e-4 I for every state).
      precondition: Jacobi-scale the QPs (``False`` for comparison only).
      debug_info: add the QP data (f, bounds, warm start, solution) to the info dict.
      unroll: unroll factor of the QP iteration scan (speed knob).
      unconstrained_first: solve each per-axis QP exactly by its unconstrained minimiser -H^-1 f where
        that lies inside the box, and by the K iterations only where a bound binds
        (:func:`quadload_jax.controllers.qp.solve_box`; in a batch the iterations run only when some
        member needs them).  ``False``: the K iterations always (the solver before; for comparison).
    """
    return _make_mpc(float(dt_mpc), float(dt_att), int(horizon), int(K), int(K_att), str(estimator),
                     str(discretization), float(physics_dt), float(noise_w), float(noise_v),
                     None if noise_w_dist is None else float(noise_w_dist), bool(precondition),
                     bool(debug_info), int(unroll), None if noise_v_att is None else float(noise_v_att),
                     bool(unconstrained_first))


class _Design(NamedTuple):
    """What the factory's arguments fix for the controller's life (static: Python numbers, NumPy arrays)."""

    trans: AxisModel  # the translational axis, sampled every dt_mpc
    rot: AxisModel  # the rotational axis, sampled every dt_att
    offset_free: bool
    horizon: int
    dt_mpc: float
    dt_att: float
    ratio: int  # dt_mpc / dt_att
    iters: int
    iters_att: int
    unroll: int
    unconstrained_first: bool
    precondition: bool
    debug_info: bool
    noise_w: float
    noise_v: float
    w_dist: float  # W entry of the disturbance states
    steps: np.ndarray  # 1 ... N


def _sample_ratios(estimator, horizon, iters, iters_att, dt_mpc, dt_att, physics_dt):
    """``(every, ratio)``: physics steps per controller period dt_att and dt_att periods per dt_mpc, both
    ints; a ValueError for an unknown estimator, a horizon below 3, no iterations or non-multiple periods."""
    if estimator not in kalman.ESTIMATORS:
        raise ValueError(f"estimator must be one of {kalman.ESTIMATORS}, got {estimator!r}")
    if horizon < 3:
        raise ValueError(f"horizon must be >= 3, got {horizon}")
    if iters < 1 or iters_att < 1:
        raise ValueError("K and K_att must be >= 1")
    every = round(dt_att / physics_dt)
    ratio = round(dt_mpc / dt_att)
    if every < 1 or abs(every * physics_dt - dt_att) > 1e-9 * max(dt_att, 1.0):
        raise ValueError(f"dt_att ({dt_att}) must be a positive multiple of physics_dt ({physics_dt})")
    if ratio < 1 or abs(ratio * dt_att - dt_mpc) > 1e-9 * max(dt_mpc, 1.0):
        raise ValueError(f"dt_mpc ({dt_mpc}) must be a positive multiple of dt_att ({dt_att})")
    return every, ratio


def _initial_state(d: _Design, gains: MPCGains, params, obs: Observation) -> MPCState:
    """The state at the rollout's start: both subsystems' QPs prepared for the gains, the predictors on the
    measured state (zero disturbance), zero inputs and plans, the translational predictor gain."""
    st = obs.state
    dtype = st.pos.dtype
    tax, rax = d.trans, d.rot
    bt, br = trans_gains(params).astype(dtype), rot_gains(params).astype(dtype)
    h_t = axis_hessians(tax, gains.y_trans.astype(dtype), gains.s_trans.astype(dtype), bt)
    h_r = axis_hessians(rax, gains.y_rot.astype(dtype), gains.s_rot.astype(dtype), br)
    prep = jax.vmap(lambda h: qp.prepare(h, d.precondition))
    xt = jnp.stack([st.pos, st.vel] + ([jnp.zeros(3, dtype)] if d.offset_free else []), axis=1)
    xr = jnp.stack([st.euler, euler_rates(st.euler, st.body_rates)], axis=1)
    z = jnp.zeros((3, d.horizon), dtype)
    if d.offset_free and gains.trans_predictor_gain is not None:  # solved beforehand (prepare_gains)
        k_t = jnp.asarray(gains.trans_predictor_gain).astype(dtype)
    elif d.offset_free:
        w_d = jnp.asarray(d.w_dist, dtype) * gains.disturbance_cov_scale.astype(dtype)
        k_t = kalman.disturbance_gains(tax.a, tax.c, d.noise_w, d.noise_v, w_d)[0]
    else:
        k_t = jnp.broadcast_to(jnp.asarray(tax.k, dtype), (3, tax.a.shape[0]))
    return MPCState(trans_qp=prep(h_t), rot_qp=prep(h_r), trans_xhat=xt, trans_now=jnp.zeros(3, dtype),
                    trans_plan=z, rot_xhat=xr, rot_plan=z, trans_gain=k_t)


def _translational_mpc(d: _Design, gains, params, cs: MPCState, st, reference_fn, t, phase, y, s, b,
                       batch_axis):
    """Eq. 14's QP where ``phase`` (the dt_att instant's index modulo dt_mpc / dt_att) is 0: the predictor's
    x(k+1|k) from the measured position ``st.pos`` (3,) m, the reference positions at t + i dT, the plan U
    (3, N); the state is held in between.  ``y, s, b`` (3,): weights and input gains.  Returns
    ``(state, QP data)`` (zeros where held)."""
    dtype = st.pos.dtype
    tax = d.trans

    def trans_update(cs):
        u_k = cs.trans_plan[:, 0]
        xhat = kalman.predict_axes(tax.a, tax.b, tax.c, cs.trans_gain, cs.trans_xhat, b, u_k, st.pos)
        ref = jax.vmap(reference_fn)(t + d.dt_mpc * jnp.asarray(d.steps, dtype)).pos.T.astype(dtype)  # (3, N)
        f = axis_linear_terms(tax, y, s, b, xhat, ref, u_k)
        lo, hi = (v.astype(dtype) for v in trans_bounds(gains, params, d.horizon))
        u0 = shift_plan(cs.trans_plan)
        plan = solve_axes(cs.trans_qp, f, lo, hi, u0, d.iters, d.unroll, d.unconstrained_first, batch_axis)
        dbg = dict(f=f, lo=lo, hi=hi, u0=u0, u=plan, updated=jnp.ones((), bool))
        return cs._replace(trans_xhat=xhat, trans_now=u_k, trans_plan=plan), dbg

    def trans_hold(cs):
        z = jnp.zeros((3, d.horizon), dtype)
        return cs, dict(f=z, lo=z, hi=z, u0=z, u=z, updated=jnp.zeros((), bool))

    return jax.lax.cond(phase == 0, trans_update, trans_hold, cs)


def _rotational_mpc(d: _Design, gains, params, cs: MPCState, st, reference_fn, t, phase, u1, y, s, b,
                    batch_axis):
    """Eq. 15's QP (every dt_att) towards the translational schedule's tilt and the mission's yaw over the
    horizon, its torques bounded for the total thrust ``u1`` N.  ``y, s, b`` (3,): weights and input gains.
    Returns ``(torques (U2, U3, U4) applied now (3,), state, QP data)``."""
    dtype = st.pos.dtype
    rax, steps = d.rot, d.steps
    # Tilt reference over the horizon: the translational schedule (trans_now, then the plan), each
    # entry held for dt_mpc; (theta, phi) = inputs 0, 1 -> (phi, theta) = rot axes 0, 1.
    sched = jnp.concatenate([cs.trans_now[:2, None], cs.trans_plan[:2]], axis=1)  # (2, N+1)
    idx = jnp.minimum((phase + jnp.asarray(steps)) // d.ratio, d.horizon)
    tilt = sched[:, idx]  # (2, N): theta, phi
    psi_ref = jax.vmap(reference_fn)(t + d.dt_att * jnp.asarray(steps, dtype)).yaw.astype(dtype)
    # World-frame tilts (a_x = g theta, a_y = -g phi) -> the frame of the desired yaw (exact at yaw 0).
    theta_b, minus_phi_b = yaw_frame(jnp.stack([tilt[0], -tilt[1]]), psi_ref)
    ref_r = jnp.stack([-minus_phi_b, theta_b, psi_ref])  # (3, N)
    lo_u, hi_u = torque_bounds(gains, params, u1)
    u_n = jnp.clip(cs.rot_plan[:, 0], lo_u, hi_u)
    xr = kalman.predict_axes(rax.a, rax.b, rax.c, rax.k, cs.rot_xhat, b, u_n, st.euler)
    f_r = axis_linear_terms(rax, y, s, b, xr, ref_r, u_n)
    lo_r = jnp.broadcast_to(lo_u[:, None], (3, d.horizon))
    hi_r = jnp.broadcast_to(hi_u[:, None], (3, d.horizon))
    u0_r = shift_plan(cs.rot_plan)
    plan_r = solve_axes(cs.rot_qp, f_r, lo_r, hi_r, u0_r, d.iters_att, d.unroll, d.unconstrained_first, batch_axis)
    return u_n, cs._replace(rot_xhat=xr, rot_plan=plan_r), dict(f=f_r, lo=lo_r, hi=hi_r, u0=u0_r, u=plan_r)


def _apply(d: _Design, gains, params, cs: MPCState, obs: Observation, reference_fn, t, dt, batch_axis):
    """One controller period at time ``t`` s: the translational MPC where t is a multiple of dt_mpc, the
    thrust U1 from its G, the rotational MPC.  Returns ``(inputs (U1, U2, U3, U4), state, info)``."""
    if abs(dt - d.dt_att) > 1e-9 * max(d.dt_att, 1.0):
        raise ValueError(f"MPC built for a controller period of {d.dt_att} s (dt_att) but called every "
                         f"{dt} s: build it with make_mpc(physics_dt=SimConfig.dt)")
    st = obs.state
    dtype = st.pos.dtype
    t = jnp.asarray(t, dtype)
    n = jnp.round(t / d.dt_att).astype(jnp.int32)
    phase = jnp.remainder(n, d.ratio)
    bt, br = trans_gains(params).astype(dtype), rot_gains(params).astype(dtype)
    y_t, s_t = gains.y_trans.astype(dtype), gains.s_trans.astype(dtype)
    y_r, s_r = gains.y_rot.astype(dtype), gains.s_rot.astype(dtype)
    m = model_mass(gains, params)
    g = params.gravity
    cs, dbg_t = _translational_mpc(d, gains, params, cs, st, reference_fn, t, phase, y_t, s_t, bt, batch_axis)
    # Thrust from G (Eq. 13's cos compensation on the measured attitude).
    u1 = m * (g + cs.trans_now[2]) / (jnp.cos(st.euler[0]) * jnp.cos(st.euler[1]))
    u1 = jnp.clip(u1, 0.0, max_total_thrust(params))
    u_n, cs, dbg_r = _rotational_mpc(d, gains, params, cs, st, reference_fn, t, phase, u1, y_r, s_r, br, batch_axis)

    inputs = jnp.concatenate([u1[None], u_n])
    psi_d = reference_fn(t).yaw
    theta_now, minus_phi_now = yaw_frame(jnp.stack([cs.trans_now[0], -cs.trans_now[1]]), psi_d)
    info = {
        "desired_euler": jnp.stack([-minus_phi_now, theta_now, psi_d]),
        "mpc_trans_input": cs.trans_now,
        "mpc_disturbance": cs.trans_xhat[:, 2] if d.offset_free else jnp.zeros(3, dtype),
    }
    if d.debug_info:
        info.update({f"qp_trans_{k}": v for k, v in dbg_t.items()})
        info.update({f"qp_rot_{k}": v for k, v in dbg_r.items()})
    return inputs, cs, info


def _prepared_gains(d: _Design, gains: MPCGains) -> MPCGains:
    """The gains with ``trans_predictor_gain`` solved on the host (float64 SciPy, the numbers ``init``'s
    callback would give: the covariance is formed in the gains' dtype as ``init`` forms it), for any
    leading batch shape of ``disturbance_cov_scale``; unchanged for the plain estimator or when set."""
    if not d.offset_free or gains.trans_predictor_gain is not None:
        return gains
    scale = np.asarray(gains.disturbance_cov_scale)
    w_d = np.asarray(d.w_dist, scale.dtype) * scale
    k_t = kalman.predictor_gains_numpy(d.trans.a, d.trans.c, d.noise_w, d.noise_v, w_d)[0]
    return gains._replace(trans_predictor_gain=jnp.asarray(k_t))


@functools.lru_cache(maxsize=None)
def _make_mpc(dt_mpc, dt_att, horizon, iters, iters_att, estimator, discretization, physics_dt, noise_w,
              noise_v, noise_w_dist, precondition, debug_info, unroll, noise_v_att=None,
              unconstrained_first=True) -> Controller:
    every, ratio = _sample_ratios(estimator, horizon, iters, iters_att, dt_mpc, dt_att, physics_dt)
    offset_free = estimator == "offset_free"
    design = _Design(
        trans=axis_constants(dt_mpc, horizon, offset_free, discretization, noise_w, noise_v, noise_w_dist),
        rot=axis_constants(dt_att, horizon, False, discretization, noise_w,
                            noise_v if noise_v_att is None else noise_v_att),
        offset_free=offset_free, horizon=horizon, dt_mpc=dt_mpc, dt_att=dt_att, ratio=ratio, iters=iters,
        iters_att=iters_att, unroll=unroll, unconstrained_first=unconstrained_first, precondition=precondition,
        debug_info=debug_info, noise_w=noise_w, noise_v=noise_v,
        w_dist=noise_w if noise_w_dist is None else noise_w_dist, steps=np.arange(1, horizon + 1))

    def init(gains, params, obs: Observation, reference_fn, t):
        return _initial_state(design, gains, params, obs)

    def apply(gains, params, cs: MPCState, obs: Observation, reference_fn, t, dt, batch_axis=None):
        return _apply(design, gains, params, cs, obs, reference_fn, t, dt, batch_axis)

    def prepare_gains(gains: MPCGains) -> MPCGains:
        return _prepared_gains(design, gains)

    name = "mpc" if (estimator == "offset_free") else f"mpc({estimator})"
    # the rollout runs it through this apply (laws.VIA_APPLY), every dt_att
    return Controller(name=name, init=init, apply=apply, control_every=every, law=VIA_APPLY, takes_batch_axis=True,
                      prepare_gains=prepare_gains, cycle_every=every * design.ratio)
