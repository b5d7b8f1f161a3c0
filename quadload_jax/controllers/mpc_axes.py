"""The cascaded MPC's per-axis prediction model and QP data (:mod:`quadload_jax.controllers.mpc`, Eqs. 14-21).

Each subsystem (translational: (x, y, z) with inputs (theta, phi, G); rotational: (phi, theta, psi) with
inputs (U2, U3, U4)) is three identical decoupled axes that differ only by their input gain b.  An axis'
model, predictor gain and condensed matrices (Eq. 20) for a unit gain are NumPy float64 constants
(:class:`AxisModel`, built once per controller); the functions below scale them by the gains b (3,) and
the diagonal weights Y, S (3,) and give each axis' Hessian, linear term, cost and box bounds, with a
leading axis 3 (one row per axis) and the horizon N last.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model.params import max_total_thrust
from . import kalman, qp
from .condensed import condense, move_matrix


class AxisModel(NamedTuple):
    """Offline constants of one subsystem's (identical) per-axis model (NumPy float64).

    Attributes:
      a: transition A, (n, n) (n = 2 states (p, v), or 3 with the disturbance d).
      b: input column B for a unit input gain, (n,).
      c: output row C (the position or angle), (n,).
      k: steady-state predictor gain of Eq. 17, (n,).
      lam: Lambda of Eq. 20, (N, n).
      gam: Gamma of Eq. 20 for a unit input gain, (N, N).
      gtg: Gamma' Gamma, (N, N).
      gtl: Gamma' Lambda, (N, n).
      dtd: D' D of the input moves, (N, N).
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    k: np.ndarray
    lam: np.ndarray
    gam: np.ndarray
    gtg: np.ndarray
    gtl: np.ndarray
    dtd: np.ndarray


def axis_constants(dt, horizon, disturbance, discretization, w, v, w_dist=None) -> AxisModel:
    """:class:`AxisModel` of one axis sampled every ``dt`` s over ``horizon`` steps.

    ``disturbance`` adds the offset-free disturbance state; ``discretization`` is ``'euler'`` or ``'zoh'``
    (:func:`quadload_jax.controllers.kalman.axis_model`); the predictor gain is that of Eq. 17 with
    W = diag(w, w, w_dist) (``w_dist`` None: w) and V = v."""
    a, b, c = kalman.axis_model(dt, disturbance, discretization)
    wd = w if w_dist is None else w_dist
    gain = kalman.predictor_gain(a, c, np.array([w, w, wd][: a.shape[0]]), v)
    lam, gam = condense(a, b, c, horizon)
    d, _ = move_matrix(horizon)
    return AxisModel(a=a, b=b, c=c, k=gain.K[:, 0], lam=lam, gam=gam, gtg=gam.T @ gam, gtl=gam.T @ lam,
                     dtd=d.T @ d)


def model_mass(gains, params):
    """Mass the controller believes in: m_q plus its ``load_mass_estimate``, kg, ()."""
    return params.quad_mass + gains.load_mass_estimate


def trans_gains(params):
    """Per-axis input gains of Eq. 14 (z up): (+g, -g, 1)."""
    g = params.gravity
    return jnp.stack([g, -g, jnp.ones_like(g)])


def rot_gains(params):
    """Per-axis input gains of Eq. 15 with the arm length: (l/I_x, l/I_y, 1/I_z)."""
    l, inertia = params.arm_length, params.inertia
    return jnp.stack([l / inertia[0], l / inertia[1], 1.0 / inertia[2]])


def axis_hessians(ax: AxisModel, y, s, b):
    """H_j = Y_j b_j^2 Gamma_1' Gamma_1 + S_j D'D, (3, N, N)."""
    gtg = jnp.asarray(ax.gtg, y.dtype)
    dtd = jnp.asarray(ax.dtd, y.dtype)
    return (y * b**2)[:, None, None] * gtg[None] + s[:, None, None] * dtd[None]


def axis_linear_terms(ax: AxisModel, y, s, b, xhat, ref, u_prev):
    """f_j = Y_j b_j Gamma_1' (Lambda x_j - R_j) - S_j u_prev_j e_1, (3, N).  ``ref`` (3, N)."""
    dtype = xhat.dtype
    gtl = jnp.asarray(ax.gtl, dtype)
    gt = jnp.asarray(ax.gam.T, dtype)
    f = (y * b)[:, None] * (xhat @ gtl.T - ref @ gt.T)
    return f.at[:, 0].add(-s * u_prev)


def axis_costs(ax: AxisModel, y, s, b, xhat, ref, u_prev, plan):
    """Eq. 21 per axis for a plan (3, N) (with its constant terms), (3,)."""
    dtype = xhat.dtype
    lam = jnp.asarray(ax.lam, dtype)
    gam = jnp.asarray(ax.gam, dtype)
    pred = xhat @ lam.T + b[:, None] * (plan @ gam.T)
    moves = jnp.diff(jnp.concatenate([u_prev[:, None], plan], axis=1), axis=1)
    return 0.5 * (y * jnp.sum((pred - ref) ** 2, axis=1) + s * jnp.sum(moves**2, axis=1))


def trans_bounds(gains, params, horizon):
    """(lo, hi) (3, N) for (theta, phi, G) (see :mod:`quadload_jax.controllers.mpc`)."""
    m = model_mass(gains, params)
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


def shift_plan(plan):
    """The warm start of the next QP: a plan (3, N) moved one sample ahead, its last input repeated."""
    return jnp.concatenate([plan[:, 1:], plan[:, -1:]], axis=1)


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
