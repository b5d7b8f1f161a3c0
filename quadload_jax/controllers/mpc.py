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
its own ``apply`` (``flat=VIA_APPLY``).

The choices above, their measured conditioning, closed-loop comparisons and QP suboptimality are in
docs/model.md, 'Controllers'.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.params import GRAVITY, SMALL_ANGLE_LIMIT, TABLE1, max_total_thrust
from ..model.plant import euler_rates
from . import kalman, qp
from .common import Controller, Observation, yaw_frame
from .condensed import condense, move_matrix  # noqa: F401  (also mpc.condense, mpc.move_matrix)
from .laws import VIA_APPLY

DEFAULT_DT_MPC = 0.05
DEFAULT_DT_ATT = 0.01
DEFAULT_HORIZON = 25  # Table 2: N = M = 25
DEFAULT_ITERS = 60  # translational QP iterations (docs/model.md, 'Controllers')
DEFAULT_ITERS_ATT = 60
DEFAULT_W_DIST = 10.0  # W entry of the offset-free disturbance states (the paper's 1e-4 is too slow)


class _Axis(NamedTuple):
    """Offline constants of one subsystem's (identical) per-axis model (NumPy float64)."""

    a: np.ndarray  # (n, n)
    b: np.ndarray  # (n,), unit input gain
    c: np.ndarray  # (n,)
    k: np.ndarray  # (n,) predictor gain
    lam: np.ndarray  # (N, n)
    gam: np.ndarray  # (N, N), unit input gain
    gtg: np.ndarray  # Gamma' Gamma (N, N)
    gtl: np.ndarray  # Gamma' Lambda (N, n)
    dtd: np.ndarray  # D' D (N, N)


def _axis_constants(dt, horizon, disturbance, discretization, w, v, w_dist=None) -> _Axis:
    a, b, c = kalman.axis_model(dt, disturbance, discretization)
    wd = w if w_dist is None else w_dist
    gain = kalman.predictor_gain(a, c, np.array([w, w, wd][: a.shape[0]]), v)
    lam, gam = condense(a, b, c, horizon)
    d, _ = move_matrix(horizon)
    return _Axis(a=a, b=b, c=c, k=gain.K[:, 0], lam=lam, gam=gam, gtg=gam.T @ gam, gtl=gam.T @ lam,
                 dtd=d.T @ d)


# ----------------------------------------------------------------------------------------------------
# Gains.


class MPCGains(NamedTuple):
    """MPC weights, bounds and knowledge; all array leaves (batchable, differentiable).

    Attributes:
      y_trans: output weights Y (diagonal) on (x, y, z), 1/m^2, (3,).
      s_trans: input-move weights S (diagonal) on (theta, phi, G), 1/rad^2, 1/rad^2, s^4/m^2, (3,).
      y_rot: output weights on (phi, theta, psi), 1/rad^2, (3,).
      s_rot: input-move weights on (U2, U3, U4), 1/N^2, 1/N^2, 1/(N m)^2, (3,).
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q, the default).
      tilt_limit: bound on the commanded roll and pitch, rad (6 deg).
      thrust_margin: fraction of the rotors' total thrust kept free for the torques, ().
      thrust_min: lowest thrust as a fraction of the model's hover thrust m g, ().
      yaw_share: fraction of each rotor's headroom given to the yaw torque U4, ().
      disturbance_cov_scale: multiplier of the offset-free estimator's disturbance covariance W_d
        (``make_mpc(noise_w_dist=...)``) per translational axis (x, y, z), (3,) (1: the factory's value).
        The predictor gain is solved from it once per rollout and differentiated implicitly
        (:func:`quadload_jax.controllers.kalman.disturbance_gains`); unused by the plain estimator.
      trans_predictor_gain: None (the default), or that predictor gain solved beforehand on the host,
        (3, n) per translational axis (n = 3 states (p, v, d)), in the gains' dtype: what the controller's
        ``prepare_gains`` sets at a command's boundary so that the compiled closed loop holds no host
        callback (the persistent compilation cache then keeps it); the same numbers bit for bit.  It is a
        constant of the rollout: derivatives with respect to ``disturbance_cov_scale`` need it None.
    """

    y_trans: jnp.ndarray
    s_trans: jnp.ndarray
    y_rot: jnp.ndarray
    s_rot: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray
    thrust_margin: jnp.ndarray
    thrust_min: jnp.ndarray
    yaw_share: jnp.ndarray
    disturbance_cov_scale: jnp.ndarray = np.ones(3)  # NumPy: importing the module starts no JAX backend
    trans_predictor_gain: Any = None


def move_weight(ratio: float, gain: float, dt: float, y: float = 1.0) -> float:
    """The move weight S giving the dimensionless r = Y b^2 dT^4 / S = ``ratio`` for output weight ``y``."""
    return y * gain**2 * dt**4 / ratio


_G = GRAVITY
_B_ROT = (TABLE1["arm_length"] / TABLE1["inertia"][0], TABLE1["arm_length"] / TABLE1["inertia"][1],
          1.0 / TABLE1["inertia"][2])
#: Default translational weights: Y = 1/m^2; r = 3e-4 on x, y and 3e-3 on z at dT = 0.05 s.
DEFAULT_Y_TRANS = (1.0, 1.0, 1.0)
DEFAULT_R_TRANS = (3e-4, 3e-4, 3e-3)
DEFAULT_S_TRANS = tuple(move_weight(r, b, DEFAULT_DT_MPC) for r, b in zip(DEFAULT_R_TRANS, (_G, -_G, 1.0)))
#: Default rotational weights: Y = 1/rad^2 and r = 1e-3 on every axis at dT = 0.01 s.
DEFAULT_Y_ROT = (1.0, 1.0, 1.0)
DEFAULT_R_ROT = (1e-3, 1e-3, 1e-3)
DEFAULT_S_ROT = tuple(move_weight(r, b, DEFAULT_DT_ATT) for r, b in zip(DEFAULT_R_ROT, _B_ROT))


def mpc_gains(
    y_trans=DEFAULT_Y_TRANS,
    s_trans=DEFAULT_S_TRANS,
    y_rot=DEFAULT_Y_ROT,
    s_rot=DEFAULT_S_ROT,
    load_mass_estimate=0.0,
    tilt_limit=SMALL_ANGLE_LIMIT,
    thrust_margin=0.03,
    thrust_min=0.2,
    yaw_share=0.2,
    disturbance_cov_scale=(1.0, 1.0, 1.0),
    dtype=None,
) -> MPCGains:
    """Default MPC gains as a pytree (tuned for dT = 0.05 s and dT_att = 0.01 s; see module docstring)."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return MPCGains(f(y_trans), f(s_trans), f(y_rot), f(s_rot), f(load_mass_estimate), f(tilt_limit),
                    f(thrust_margin), f(thrust_min), f(yaw_share), f(disturbance_cov_scale))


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


def _model_mass(gains, params):
    return params.quad_mass + gains.load_mass_estimate


def trans_gains(params):
    """Per-axis input gains of Eq. 14 (z up): (+g, -g, 1)."""
    g = params.gravity
    return jnp.stack([g, -g, jnp.ones_like(g)])


def rot_gains(params):
    """Per-axis input gains of Eq. 15 with the arm length: (l/I_x, l/I_y, 1/I_z)."""
    l, inertia = params.arm_length, params.inertia
    return jnp.stack([l / inertia[0], l / inertia[1], 1.0 / inertia[2]])


def axis_hessians(ax: _Axis, y, s, b):
    """H_j = Y_j b_j^2 Gamma_1' Gamma_1 + S_j D'D, (3, N, N)."""
    gtg = jnp.asarray(ax.gtg, y.dtype)
    dtd = jnp.asarray(ax.dtd, y.dtype)
    return (y * b**2)[:, None, None] * gtg[None] + s[:, None, None] * dtd[None]


def axis_linear_terms(ax: _Axis, y, s, b, xhat, ref, u_prev):
    """f_j = Y_j b_j Gamma_1' (Lambda x_j - R_j) - S_j u_prev_j e_1, (3, N).  ``ref`` (3, N)."""
    dtype = xhat.dtype
    gtl = jnp.asarray(ax.gtl, dtype)
    gt = jnp.asarray(ax.gam.T, dtype)
    f = (y * b)[:, None] * (xhat @ gtl.T - ref @ gt.T)
    return f.at[:, 0].add(-s * u_prev)


def axis_costs(ax: _Axis, y, s, b, xhat, ref, u_prev, plan):
    """Eq. 21 per axis for a plan (3, N) (with its constant terms), (3,)."""
    dtype = xhat.dtype
    lam = jnp.asarray(ax.lam, dtype)
    gam = jnp.asarray(ax.gam, dtype)
    pred = xhat @ lam.T + b[:, None] * (plan @ gam.T)
    moves = jnp.diff(jnp.concatenate([u_prev[:, None], plan], axis=1), axis=1)
    return 0.5 * (y * jnp.sum((pred - ref) ** 2, axis=1) + s * jnp.sum(moves**2, axis=1))


def trans_bounds(gains, params, horizon):
    """(lo, hi) (3, N) for (theta, phi, G) (see module docstring)."""
    m = _model_mass(gains, params)
    g = params.gravity
    tl = gains.tilt_limit
    g_lo = (gains.thrust_min - 1.0) * g
    g_hi = (1.0 - gains.thrust_margin) * max_total_thrust(params) / m - g
    lo = jnp.stack([-tl, -tl, g_lo])
    hi = jnp.stack([tl, tl, g_hi])
    return (jnp.broadcast_to(lo[:, None], (3, horizon)), jnp.broadcast_to(hi[:, None], (3, horizon)))


def torque_bounds(gains, params, u1):
    """(lo, hi) (3,) for (U2, U3, U4) realisable by the rotors at total thrust ``u1``."""
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    head = jnp.maximum(jnp.minimum(0.25 * u1, f_max - 0.25 * u1), 0.0)
    c = params.drag_coeff / params.thrust_coeff
    ys = gains.yaw_share
    hi = jnp.stack([2.0 * (1.0 - ys) * head, 2.0 * (1.0 - ys) * head, 4.0 * c * ys * head])
    return -hi, hi


def _shift(plan):
    return jnp.concatenate([plan[:, 1:], plan[:, -1:]], axis=1)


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


def solve_axes(qp3: qp.BoxQP, f, lo, hi, u0, iters: int, unroll: int = 1, unconstrained_first: bool = True,
               batch_axis=None):
    """The three per-axis box QPs of one subsystem (every argument with a leading axis 3), (3, N).

    With ``unconstrained_first`` each axis is :func:`~quadload_jax.controllers.qp.solve_box` on its own:
    one axis whose bound binds (the altitude axis at the thrust ceiling) iterates without making the
    others do so.  Otherwise the three :func:`~quadload_jax.controllers.qp.solve` run vmapped."""
    if not unconstrained_first:
        return jax.vmap(lambda q, f, lo, hi, u0: qp.solve(q, f, lo, hi, u0, iters, unroll))(qp3, f, lo, hi, u0)
    return jnp.stack([qp.solve_box(jax.tree_util.tree_map(lambda x: x[j], qp3), f[j], lo[j], hi[j], u0[j], iters,
                                   unroll, batch_axis) for j in range(3)])


@functools.lru_cache(maxsize=None)
def _make_mpc(dt_mpc, dt_att, horizon, iters, iters_att, estimator, discretization, physics_dt, noise_w,
              noise_v, noise_w_dist, precondition, debug_info, unroll, noise_v_att=None,
              unconstrained_first=True) -> Controller:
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

    offset_free = estimator == "offset_free"
    tax = _axis_constants(dt_mpc, horizon, offset_free, discretization, noise_w, noise_v, noise_w_dist)
    rax = _axis_constants(dt_att, horizon, False, discretization, noise_w,
                          noise_v if noise_v_att is None else noise_v_att)
    n_t = tax.a.shape[0]
    w_dist = noise_w if noise_w_dist is None else noise_w_dist
    steps = np.arange(1, horizon + 1)

    def init(gains, params, obs: Observation, reference_fn, t):
        st = obs.state
        dtype = st.pos.dtype
        bt, br = trans_gains(params).astype(dtype), rot_gains(params).astype(dtype)
        h_t = axis_hessians(tax, gains.y_trans.astype(dtype), gains.s_trans.astype(dtype), bt)
        h_r = axis_hessians(rax, gains.y_rot.astype(dtype), gains.s_rot.astype(dtype), br)
        prep = jax.vmap(lambda h: qp.prepare(h, precondition))
        xt = jnp.stack([st.pos, st.vel] + ([jnp.zeros(3, dtype)] if offset_free else []), axis=1)
        xr = jnp.stack([st.euler, euler_rates(st.euler, st.body_rates)], axis=1)
        z = jnp.zeros((3, horizon), dtype)
        if offset_free and gains.trans_predictor_gain is not None:  # solved beforehand (prepare_gains)
            k_t = jnp.asarray(gains.trans_predictor_gain).astype(dtype)
        elif offset_free:
            w_d = jnp.asarray(w_dist, dtype) * gains.disturbance_cov_scale.astype(dtype)
            k_t = kalman.disturbance_gains(tax.a, tax.c, noise_w, noise_v, w_d)[0]
        else:
            k_t = jnp.broadcast_to(jnp.asarray(tax.k, dtype), (3, n_t))
        return MPCState(trans_qp=prep(h_t), rot_qp=prep(h_r), trans_xhat=xt, trans_now=jnp.zeros(3, dtype),
                        trans_plan=z, rot_xhat=xr, rot_plan=z, trans_gain=k_t)

    def apply(gains, params, cs: MPCState, obs: Observation, reference_fn, t, dt, batch_axis=None):
        if abs(dt - dt_att) > 1e-9 * max(dt_att, 1.0):
            raise ValueError(f"MPC built for a controller period of {dt_att} s (dt_att) but called every "
                             f"{dt} s: build it with make_mpc(physics_dt=SimConfig.dt)")
        st = obs.state
        dtype = st.pos.dtype
        t = jnp.asarray(t, dtype)
        n = jnp.round(t / dt_att).astype(jnp.int32)
        phase = jnp.remainder(n, ratio)
        bt, br = trans_gains(params).astype(dtype), rot_gains(params).astype(dtype)
        y_t, s_t = gains.y_trans.astype(dtype), gains.s_trans.astype(dtype)
        y_r, s_r = gains.y_rot.astype(dtype), gains.s_rot.astype(dtype)
        m = _model_mass(gains, params)
        g = params.gravity

        # --- translational MPC (every dt_mpc) --------------------------------------------------------
        def trans_update(cs):
            u_k = cs.trans_plan[:, 0]
            xhat = kalman.predict_axes(tax.a, tax.b, tax.c, cs.trans_gain, cs.trans_xhat, bt, u_k, st.pos)
            ref = jax.vmap(reference_fn)(t + dt_mpc * jnp.asarray(steps, dtype)).pos.T.astype(dtype)  # (3, N)
            f = axis_linear_terms(tax, y_t, s_t, bt, xhat, ref, u_k)
            lo, hi = (v.astype(dtype) for v in trans_bounds(gains, params, horizon))
            u0 = _shift(cs.trans_plan)
            plan = solve_axes(cs.trans_qp, f, lo, hi, u0, iters, unroll, unconstrained_first, batch_axis)
            dbg = dict(f=f, lo=lo, hi=hi, u0=u0, u=plan, updated=jnp.ones((), bool))
            return cs._replace(trans_xhat=xhat, trans_now=u_k, trans_plan=plan), dbg

        def trans_hold(cs):
            z = jnp.zeros((3, horizon), dtype)
            return cs, dict(f=z, lo=z, hi=z, u0=z, u=z, updated=jnp.zeros((), bool))

        cs, dbg_t = jax.lax.cond(phase == 0, trans_update, trans_hold, cs)

        # Thrust from G (Eq. 13's cos compensation on the measured attitude).
        u1 = m * (g + cs.trans_now[2]) / (jnp.cos(st.euler[0]) * jnp.cos(st.euler[1]))
        u1 = jnp.clip(u1, 0.0, max_total_thrust(params))

        # --- rotational MPC (every dt_att) -----------------------------------------------------------
        # Tilt reference over the horizon: the translational schedule (trans_now, then the plan), each
        # entry held for dt_mpc; (theta, phi) = inputs 0, 1 -> (phi, theta) = rot axes 0, 1.
        sched = jnp.concatenate([cs.trans_now[:2, None], cs.trans_plan[:2]], axis=1)  # (2, N+1)
        idx = jnp.minimum((phase + jnp.asarray(steps)) // ratio, horizon)
        tilt = sched[:, idx]  # (2, N): theta, phi
        psi_ref = jax.vmap(reference_fn)(t + dt_att * jnp.asarray(steps, dtype)).yaw.astype(dtype)
        # World-frame tilts (a_x = g theta, a_y = -g phi) -> the frame of the desired yaw (exact at yaw 0).
        theta_b, minus_phi_b = yaw_frame(jnp.stack([tilt[0], -tilt[1]]), psi_ref)
        ref_r = jnp.stack([-minus_phi_b, theta_b, psi_ref])  # (3, N)
        lo_u, hi_u = torque_bounds(gains, params, u1)
        u_n = jnp.clip(cs.rot_plan[:, 0], lo_u, hi_u)
        xr = kalman.predict_axes(rax.a, rax.b, rax.c, rax.k, cs.rot_xhat, br, u_n, st.euler)
        f_r = axis_linear_terms(rax, y_r, s_r, br, xr, ref_r, u_n)
        lo_r = jnp.broadcast_to(lo_u[:, None], (3, horizon))
        hi_r = jnp.broadcast_to(hi_u[:, None], (3, horizon))
        u0_r = _shift(cs.rot_plan)
        plan_r = solve_axes(cs.rot_qp, f_r, lo_r, hi_r, u0_r, iters_att, unroll, unconstrained_first, batch_axis)
        cs = cs._replace(rot_xhat=xr, rot_plan=plan_r)

        inputs = jnp.concatenate([u1[None], u_n])
        psi_d = reference_fn(t).yaw
        theta_now, minus_phi_now = yaw_frame(jnp.stack([cs.trans_now[0], -cs.trans_now[1]]), psi_d)
        info = {
            "desired_euler": jnp.stack([-minus_phi_now, theta_now, psi_d]),
            "mpc_trans_input": cs.trans_now,
            "mpc_disturbance": cs.trans_xhat[:, 2] if offset_free else jnp.zeros(3, dtype),
        }
        if debug_info:
            info.update({f"qp_trans_{k}": v for k, v in dbg_t.items()})
            info.update(qp_rot_f=f_r, qp_rot_lo=lo_r, qp_rot_hi=hi_r, qp_rot_u0=u0_r, qp_rot_u=plan_r)
        return inputs, cs, info

    def prepare_gains(gains: MPCGains) -> MPCGains:
        """The gains with ``trans_predictor_gain`` solved on the host (float64 SciPy, the numbers ``init``'s
        callback would give: the covariance is formed in the gains' dtype as ``init`` forms it), for any
        leading batch shape of ``disturbance_cov_scale``; unchanged for the plain estimator or when set."""
        if not offset_free or gains.trans_predictor_gain is not None:
            return gains
        scale = np.asarray(gains.disturbance_cov_scale)
        w_d = np.asarray(w_dist, scale.dtype) * scale
        k_t = kalman.predictor_gains_numpy(tax.a, tax.c, noise_w, noise_v, w_d)[0]
        return gains._replace(trans_predictor_gain=jnp.asarray(k_t))

    name = "mpc" if (estimator == "offset_free") else f"mpc({estimator})"
    # the rollout runs it through this apply (flat.VIA_APPLY), every dt_att
    return Controller(name=name, init=init, apply=apply, control_every=every, flat=VIA_APPLY, takes_batch_axis=True,
                      prepare_gains=prepare_gains)
