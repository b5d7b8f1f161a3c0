"""The actuator-aware MPC's per-axis prediction model, its condensed form and its QP data
(:mod:`quadload_jax.controllers.mpc_actuated`), in ``jnp`` from traced gains and vehicle parameters.

Per world axis j in (x, y, z) the state is x = (p, v, d, c1, c2, c3) (m, m/s, m/s^2, m/s^2, m/s^3, m/s^4) and
the input u the commanded world acceleration a_cmd (m/s^2, the thrust's share, gravity removed):

    p' = v,   v' = c1 + d,   d' = 0,

with c1 the achieved acceleration and d the offset-free disturbance (the load's pull, drag, model error), and
the chain (c1, c2, c3) the cascade below the MPC:

* horizontal (x, y): c1 = g theta, c2 = g theta', c3 = g alpha (tilt, its rate and the angular acceleration the
  rotors deliver, in acceleration units) under the lag-aware attitude PD of
  :func:`quadload_jax.controllers.mpc_actuated.attitude_law` (a held command, the delivered alpha in the place
  of its model) and rotors lagging by tau_m:
  c1' = c2, c2' = c3, tau_m c3' = kp (u - c1) - (kd + tau_m kp) c2 - (1 + tau_m kd) c3
  (for tau_m -> 0: the PD's kp / (s^2 + kd s + kp));
* vertical (z): the rotors' lag on the thrust, c1' = (u - c1)/tau_m (c2, c3 unused: c' = -c/tau_m).

tau_m is floored at :data:`TAU_FLOOR`.  Sampled with a zero-order hold every dT: x(k+1) = A x(k) + B u(k), by
the matrix exponential of the augmented generator [[A_c, B_c], [0, 0]] dT (:func:`expm_taylor`: Taylor series
with squaring, pure matrix products, differentiable; no LAPACK in the rollout's program, see
:mod:`quadload_jax.controllers.qp`).

Condensed from the filtered state x(k|k) and the inputs U = (u(k) ... u(k+N-1)) applied from now on:

    (y(k+1) ... y(k+N)) = Lambda x(k|k) + Gamma U,   Lambda_i = C A^i,  Gamma_ij = C A^(i-1-j) B (j < i),

for the outputs y = p and y = v (rows 0 and 1 of the state).  The QP per axis (weights Y_p, Y_v, S):

    J = 1/2 (Y_p |Lambda_p x + Gamma_p U - R_p|^2 + Y_v |Lambda_v x + Gamma_v U - R_v|^2 + S |D U - e_1 u(k-1)|^2),
    H = Y_p Gamma_p' Gamma_p + Y_v Gamma_v' Gamma_v + S D'D,  f = Y_p Gamma_p'(Lambda_p x - R_p) + ... - S u(k-1) e_1.

Everything here has a leading axis 3 (x, y, z) and the horizon N last.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .condensed import move_matrix

N_STATES = 6  #: (p, v, d, c1, c2, c3)
TAU_FLOOR = 1e-3  #: s: the smallest motor time constant the vertical model uses (the paper's rotors have 0)


class AxesModel(NamedTuple):
    """The sampled per-axis models and their condensed QP data (leading axis 3: x, y, z).

    Attributes:
      a: A, (3, 6, 6).  b: B, (3, 6).
      lam_p, lam_v: Lambda of the position and velocity outputs, (3, N, 6).
      gam_p, gam_v: Gamma of the position and velocity outputs, (3, N, N) (lower triangular, diagonal included).
    """

    a: jnp.ndarray
    b: jnp.ndarray
    lam_p: jnp.ndarray
    lam_v: jnp.ndarray
    gam_p: jnp.ndarray
    gam_v: jnp.ndarray


def expm_taylor(m, squarings: int = 10, order: int = 12):
    """exp(m) of a small square matrix (..., n, n): the Taylor polynomial of ``order`` terms of m / 2^s squared
    ``s = squarings`` times (both static).  Accurate to rounding for ||m|| up to ~2^s (the models here:
    ||A_c dT|| up to ~dT / TAU_FLOOR = 40 at dT = 40 ms).  Pure matrix products: differentiable, vmappable, no
    LAPACK."""
    n = m.shape[-1]
    s = m / (2.0 ** squarings)
    eye = jnp.broadcast_to(jnp.eye(n, dtype=m.dtype), m.shape)
    term, acc = eye, eye
    for k in range(1, order + 1):
        term = term @ s / k
        acc = acc + term
    for _ in range(squarings):
        acc = acc @ acc
    return acc


def continuous_axes(kp_att, kd_att, motor_tau):
    """(A_c (3, 6, 6), B_c (3, 6)) of the x, y, z axes for the attitude gains ``kp_att``, ``kd_att`` (scalars,
    1/s^2, 1/s: the roll/pitch loop) and the motor time constant ``motor_tau`` s (floored at :data:`TAU_FLOOR`)."""
    dtype = jnp.result_type(kp_att, kd_att, motor_tau)
    z = jnp.zeros((), dtype)
    tau = jnp.maximum(motor_tau, TAU_FLOOR)
    base = jnp.zeros((N_STATES, N_STATES), dtype).at[0, 1].set(1.0).at[1, 2].set(1.0).at[1, 3].set(1.0)
    a_h = (base.at[3, 4].set(1.0).at[4, 5].set(1.0).at[5, 3].set(-kp_att / tau)
           .at[5, 4].set(-(kd_att + tau * kp_att) / tau).at[5, 5].set(-(1.0 + tau * kd_att) / tau))
    b_h = jnp.stack([z, z, z, z, z, kp_att / tau])
    a_v = base.at[3, 3].set(-1.0 / tau).at[4, 4].set(-1.0 / tau).at[5, 5].set(-1.0 / tau)  # c2, c3 unused
    b_v = jnp.stack([z, z, z, 1.0 / tau, z, z])
    return jnp.stack([a_h, a_h, a_v]), jnp.stack([b_h, b_h, b_v])


def discretize(a_c, b_c, dt: float):
    """Zero-order-hold sampling every ``dt`` s: ``(A (..., n, n), B (..., n))`` from exp([[A_c, B_c], [0, 0]] dt)."""
    n = a_c.shape[-1]
    top = jnp.concatenate([a_c, b_c[..., :, None]], axis=-1)
    gen = jnp.concatenate([top, jnp.zeros(top.shape[:-2] + (1, n + 1), a_c.dtype)], axis=-2)
    e = expm_taylor(gen * dt)
    return e[..., :n, :n], e[..., :n, n]


def condense_outputs(a, b, horizon: int):
    """``(Lambda (N, n, n), Gamma (N, N, n))`` for the full state of one axis (no batch; vmap it): row i of
    Lambda is A^(i+1), Gamma[i, j] = A^(i-j) B for j <= i (zero above), so that
    x(k+i+1) = Lambda[i] x(k) + sum_j Gamma[i, j] u(k+j)."""
    n = a.shape[-1]
    powers = [jnp.eye(n, dtype=a.dtype)]
    for _ in range(horizon):
        powers.append(powers[-1] @ a)
    lam = jnp.stack(powers[1:])
    markov = jnp.stack([powers[k] @ b for k in range(horizon)])  # (N, n): A^k B
    idx = np.arange(horizon)[:, None] - np.arange(horizon)[None, :]
    gam = jnp.where(jnp.asarray(idx >= 0)[..., None], markov[np.clip(idx, 0, None)], 0.0)
    return lam, gam


def axes_model(kp_att, kd_att, motor_tau, dt: float, horizon: int) -> AxesModel:
    """:class:`AxesModel` of the three axes sampled every ``dt`` over ``horizon`` steps."""
    a, b = discretize(*continuous_axes(kp_att, kd_att, motor_tau), dt)
    lam, gam = jax.vmap(lambda a1, b1: condense_outputs(a1, b1, horizon))(a, b)
    return AxesModel(a=a, b=b, lam_p=lam[:, :, 0, :], lam_v=lam[:, :, 1, :], gam_p=gam[..., 0], gam_v=gam[..., 1])


def hessians(m: AxesModel, y_pos, y_vel, s_move):
    """H_j = Y_p Gamma_p' Gamma_p + Y_v Gamma_v' Gamma_v + S D'D, (3, N, N); weights (3,)."""
    horizon = m.gam_p.shape[-1]
    d, _ = move_matrix(horizon)
    dtd = jnp.asarray(d.T @ d, m.a.dtype)
    gtg_p = jnp.einsum("aij,aik->ajk", m.gam_p, m.gam_p)
    gtg_v = jnp.einsum("aij,aik->ajk", m.gam_v, m.gam_v)
    return (y_pos[:, None, None] * gtg_p + y_vel[:, None, None] * gtg_v + s_move[:, None, None] * dtd[None])


def linear_terms(m: AxesModel, y_pos, y_vel, s_move, x, ref_p, ref_v, u_prev):
    """f_j (3, N) for the filtered states ``x`` (3, 6), the reference positions and velocities (3, N) and the
    input applied before, ``u_prev`` (3,)."""
    err_p = jnp.einsum("aij,aj->ai", m.lam_p, x) - ref_p
    err_v = jnp.einsum("aij,aj->ai", m.lam_v, x) - ref_v
    f = (y_pos[:, None] * jnp.einsum("aij,ai->aj", m.gam_p, err_p)
         + y_vel[:, None] * jnp.einsum("aij,ai->aj", m.gam_v, err_v))
    return f.at[:, 0].add(-s_move * u_prev)


def costs(m: AxesModel, y_pos, y_vel, s_move, x, ref_p, ref_v, u_prev, plan):
    """J per axis (3,) of a plan (3, N) (with its constant terms): the QP's objective plus a constant."""
    pred_p = jnp.einsum("aij,aj->ai", m.lam_p, x) + jnp.einsum("aij,aj->ai", m.gam_p, plan)
    pred_v = jnp.einsum("aij,aj->ai", m.lam_v, x) + jnp.einsum("aij,aj->ai", m.gam_v, plan)
    moves = jnp.diff(jnp.concatenate([u_prev[:, None], plan], axis=1), axis=1)
    return 0.5 * (y_pos * jnp.sum((pred_p - ref_p) ** 2, axis=1) + y_vel * jnp.sum((pred_v - ref_v) ** 2, axis=1)
                  + s_move * jnp.sum(moves ** 2, axis=1))


def filter_gain(a3, k_pred):
    """The filter gain M = A^-1 K (3, 3) of the (p, v, d) predictor gains K (3, 3) (rows per axis; A: the
    (p, v, d) block of the sampled model, shared by the axes), so that x(k|k) = x(k|k-1) + M (y - p)."""
    return jnp.einsum("ij,aj->ai", jnp.asarray(np.linalg.inv(np.asarray(a3, float)), k_pred.dtype), k_pred)
