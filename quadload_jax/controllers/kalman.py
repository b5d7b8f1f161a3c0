"""Steady-state Kalman predictor of Eq. 17 for the MPC's linear models (Eqs. 14-16).

Eq. 17 is the one-step *predictor* form

    x(k+1|k) = A x(k|k-1) + B u(k) + K (y(k) - C x(k|k-1)),
    K = (A P C' + Z)(C P C' + V)^-1,
    P = W + A P A' - (A P C' + Z)(C P C' + V)^-1 (C P A' + Z'),

whose P is the solution of the filtering DARE, i.e. of the control DARE for the dual pair (A', C'):
``P = scipy.linalg.solve_discrete_are(A.T, C.T, W, V, s=Z)``.  The gain depends only on (A, C, W, V, Z),
never on B, so it is solved in float64 with SciPy, outside the closed loop, which only applies the
constant gain (pure ``jnp``); where the disturbance covariance is a (tunable) array leaf,
:func:`disturbance_gains` solves it on the host once per rollout and differentiates it implicitly.  Paper defaults: W = V = 1e-4 I, Z = 0.

Two model forms (z up; docs/model.md, 'Controllers'):

* ``plain``: the Eq. 16 state; per translational axis (p, v), measured y = p.
* ``offset_free``: each translational axis gets a constant disturbance state d (an unmodelled
  acceleration, m/s^2: the load's force on the vehicle divided by the mass the controller believes in,
  chiefly the load's weight -m_L g / m_q on z), v(k+1) = v(k) + dT (b u(k) + d(k)), d(k+1) = d(k).  The
  augmented pair is observable from p, and an MPC predicting with the estimated d has no steady offset
  under a constant disturbance (Muske & Badgwell 2002; Pannocchia & Rawlings 2003).

Discretisation: ``'euler'`` is Eq. 14/15 as printed (p(k+1) = p(k) + dT v(k), the input enters only the
velocity); ``'zoh'`` is the exact zero-order-hold discretisation of the double integrator (adds
dT^2/2 b u to the position).  Eqs. 14/15 are three decoupled double integrators each, so the per-axis
models below are exact blocks of the 6-state models (:func:`translational_model`,
:func:`rotational_model`), and the per-axis Kalman gain is the corresponding block of the full gain when
W and V are diagonal (tested).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

PAPER_W = 1e-4  #: Eq. 17: state-noise covariance W = 1e-4 I
PAPER_V = 1e-4  #: Eq. 17: measurement-noise covariance V = 1e-4 I
DISCRETISATIONS = ("euler", "zoh")
ESTIMATORS = ("plain", "offset_free")


def _check_disc(discretization: str) -> None:
    if discretization not in DISCRETISATIONS:
        raise ValueError(f"discretization must be one of {DISCRETISATIONS}, got {discretization!r}")


def axis_model(dt: float, disturbance: bool = False, discretization: str = "euler"):
    """One decoupled axis of Eq. 14/15 for a unit input gain (float64 NumPy).

    State (p, v) or, with ``disturbance``, (p, v, d); input u with the axis gain b applied outside:
    x(k+1) = A x(k) + b * B u(k); output y = C x = p.

    Returns:
      ``(A, B, C)``: (n, n), (n,), (n,) with n = 2 or 3.
    """
    _check_disc(discretization)
    h = float(dt)
    bp = 0.5 * h * h if discretization == "zoh" else 0.0
    if disturbance:
        a = np.array([[1.0, h, bp], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
        b = np.array([bp, h, 0.0])
        c = np.array([1.0, 0.0, 0.0])
    else:
        a = np.array([[1.0, h], [0.0, 1.0]])
        b = np.array([bp, h])
        c = np.array([1.0, 0.0])
    return a, b, c


def _six_state(dt, gains, discretization):
    """Block-diagonal 6-state model with per-axis input gains (states p1, v1, p2, v2, p3, v3)."""
    a1, b1, c1 = axis_model(dt, False, discretization)
    a = np.zeros((6, 6))
    b = np.zeros((6, 3))
    c = np.zeros((3, 6))
    for j in range(3):
        a[2 * j:2 * j + 2, 2 * j:2 * j + 2] = a1
        b[2 * j:2 * j + 2, j] = gains[j] * b1
        c[j, 2 * j:2 * j + 2] = c1
    return a, b, c


def translational_model(dt: float, gravity: float = 9.81, discretization: str = "euler"):
    """Eq. 14 in our z-up convention: state (x, vx, y, vy, z, vz), input (theta, phi, G), y = (x, y, z).

    B has +g dT (theta -> v_x), -g dT (phi -> v_y) and +dT (G -> v_z) with G = U1/m_q - g (the paper's
    printed signs are for z down; docs/model.md, 'Controllers').  Float64 NumPy ``(A, B, C)``.
    """
    return _six_state(dt, (gravity, -gravity, 1.0), discretization)


def rotational_model(dt: float, inertia, arm_length: float, discretization: str = "euler"):
    """Eq. 15: state (phi, v_phi, theta, v_theta, psi, v_psi), input (U2, U3, U4), y = (phi, theta, psi).

    The plant's torque is (l U2, l U3, U4) (rotors.py), so the gains are l/I_x, l/I_y, 1/I_z (Eq. 15
    prints dT I^-1 and leaves l out).  Float64 NumPy ``(A, B, C)``.
    """
    ix, iy, iz = (float(v) for v in np.asarray(inertia, dtype=float))
    l = float(arm_length)
    return _six_state(dt, (l / ix, l / iy, 1.0 / iz), discretization)


def augment_disturbance(a, b, c, dt: float, axes=(0, 1, 2), discretization: str = "euler"):
    """Add one constant acceleration disturbance per listed axis of a 6-state model (offset-free form).

    Returns ``(A_aug, B_aug, C_aug)`` with the disturbances appended as the last states.
    """
    _check_disc(discretization)
    n, m = b.shape
    nd = len(axes)
    h = float(dt)
    bp = 0.5 * h * h if discretization == "zoh" else 0.0
    aa = np.zeros((n + nd, n + nd))
    aa[:n, :n] = a
    aa[n:, n:] = np.eye(nd)
    for k, j in enumerate(axes):
        aa[2 * j, n + k] = bp
        aa[2 * j + 1, n + k] = h
    ba = np.vstack([b, np.zeros((nd, m))])
    ca = np.hstack([c, np.zeros((c.shape[0], nd))])
    return aa, ba, ca


class PredictorGain(NamedTuple):
    """Steady-state predictor (float64 NumPy): gain K (n, p), DARE solution P (n, n), and the model."""

    K: np.ndarray
    P: np.ndarray
    A: np.ndarray
    C: np.ndarray
    W: np.ndarray
    V: np.ndarray
    Z: np.ndarray


def _as_cov(x, n):
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return float(x) * np.eye(n)
    if x.ndim == 1:
        return np.diag(x)
    return x


def predictor_gain(a, c, w=PAPER_W, v=PAPER_V, z=None) -> PredictorGain:
    """Solve the Eq. 17 DARE once (float64, SciPy) and return the predictor gain.

    Args:
      a: (n, n); c: (p, n) or (n,) for one output.
      w: state-noise covariance: scalar (times I), (n,) diagonal or (n, n).
      v: measurement-noise covariance: scalar, (p,) or (p, p).
      z: cross-covariance (n, p), default 0.

    Returns:
      :class:`PredictorGain` with K = (A P C' + Z)(C P C' + V)^-1.
    """
    a = np.asarray(a, dtype=float)
    c = np.atleast_2d(np.asarray(c, dtype=float))
    n, p = a.shape[0], c.shape[0]
    w = _as_cov(w, n)
    v = _as_cov(v, p)
    z = np.zeros((n, p)) if z is None else np.asarray(z, dtype=float).reshape(n, p)
    import scipy.linalg  # here, not at import: only an MPC's gain needs it (~0.1 s of every command's start)

    pm = scipy.linalg.solve_discrete_are(a.T, c.T, w, v, s=z)
    pm = 0.5 * (pm + pm.T)
    k = (a @ pm @ c.T + z) @ np.linalg.inv(c @ pm @ c.T + v)
    return PredictorGain(K=k, P=pm, A=a, C=c, W=w, V=v, Z=z)


def riccati_residual(g: PredictorGain) -> float:
    """max |W + A P A' - (A P C' + Z)(C P C' + V)^-1 (C P A' + Z') - P| / max|P| (should be ~1e-15)."""
    a, c, pm, w, v, z = g.A, g.C, g.P, g.W, g.V, g.Z
    apc = a @ pm @ c.T + z
    rhs = w + a @ pm @ a.T - apc @ np.linalg.solve(c @ pm @ c.T + v, apc.T)
    return float(np.max(np.abs(rhs - pm)) / np.max(np.abs(pm)))


def predictor_gains_numpy(a, c, w, v, w_dist):
    """Host side of :func:`disturbance_gains`: SciPy DAREs for every distinct disturbance covariance."""
    wd = np.asarray(w_dist, dtype=np.float64)
    n = a.shape[0]
    uniq, inv = np.unique(wd.reshape(-1), return_inverse=True)
    ks = np.empty((uniq.size, n))
    ps = np.empty((uniq.size, n, n))
    for j, x in enumerate(uniq):
        g = predictor_gain(a, c, np.array([w] * (n - 1) + [x]), v)
        ks[j], ps[j] = g.K[:, 0], g.P
    dtype = np.asarray(w_dist).dtype
    return (ks[inv].reshape(wd.shape + (n,)).astype(dtype), ps[inv].reshape(wd.shape + (n, n)).astype(dtype))


def disturbance_gains(a, c, w: float, v: float, w_dist):
    """Steady-state predictor gains of the offset-free axis model as a differentiable function of the
    disturbance state's covariance (``jnp``; jit, vmap, forward and reverse mode).

    The model states are (p, v, d) (:func:`axis_model` with ``disturbance=True``); W = diag(w, w, w_dist),
    V = v.  The DARE is solved in float64 by SciPy on the host (``jax.pure_callback``, once per distinct
    value: the same numbers as :func:`predictor_gain`, so a constant covariance gives the constant gain
    bit for bit), and the derivative comes from the implicit function theorem: differentiating

        P = A P A' + W - A P c (c'P c + v)^-1 c'P A'

    gives the discrete Lyapunov equation dP = A_cl dP A_cl' + dW with A_cl = A - K c', and
    dK = A_cl dP c / (c'P c + v); it is solved as a (n^2, n^2) linear system.

    Args:
      a: (n, n) and c: (n,) NumPy, the axis model (disturbance state last).  w, v: the model states' and the
        measurement's covariances (floats).  w_dist: (...) the disturbance states' covariance, (m/s^2)^2
        per step, > 0 (one entry per axis, any leading shape).

    Returns:
      ``(K (..., n), P (..., n, n))`` in the dtype of ``w_dist``.
    """
    a = np.asarray(a, dtype=float)
    c = np.asarray(c, dtype=float)
    n = a.shape[0]

    @jax.custom_jvp
    def solve(wd):
        shapes = (jax.ShapeDtypeStruct(wd.shape + (n,), wd.dtype), jax.ShapeDtypeStruct(wd.shape + (n, n), wd.dtype))
        return jax.pure_callback(lambda x: predictor_gains_numpy(a, c, w, v, x), shapes, wd, vmap_method="broadcast_all")

    @solve.defjvp
    def solve_jvp(primals, tangents):
        (wd,), (dwd,) = primals, tangents
        k, pm = solve(wd)
        dtype = wd.dtype
        aj, cj = jnp.asarray(a, dtype), jnp.asarray(c, dtype)
        acl = aj - k[..., :, None] * cj[None, :]  # (..., n, n)
        kron = jnp.einsum("...ij,...kl->...ikjl", acl, acl).reshape(wd.shape + (n * n, n * n))
        rhs = jnp.zeros(wd.shape + (n, n), dtype).at[..., n - 1, n - 1].set(dwd).reshape(wd.shape + (n * n,))
        dp = jnp.linalg.solve(jnp.eye(n * n, dtype=dtype) - kron, rhs[..., None])[..., 0].reshape(wd.shape + (n, n))
        s = jnp.einsum("i,...ij,j->...", cj, pm, cj) + v
        dk = jnp.einsum("...ij,...jk,k->...i", acl, dp, cj) / s[..., None]
        return (k, pm), (dk, dp)

    return solve(jnp.asarray(w_dist))


def predict_axes(a, b, c, k, xhat, gain, u, y):
    """One Eq. 17 step for several identical decoupled axes at once (``jnp``).

    Args:
      a (n, n), b (n,), c (n,): the per-axis model (NumPy constants); k: the predictor gain, (n,) shared by
        the axes or (n_axes, n) one per axis (e.g. from :func:`disturbance_gains`).
      xhat: (n_axes, n) x(k|k-1); gain: (n_axes,) input gains b_j; u: (n_axes,) inputs; y: (n_axes,).

    Returns:
      x(k+1|k), (n_axes, n).
    """
    dtype = xhat.dtype
    a, b, c, k = (jnp.asarray(m, dtype) for m in (a, b, c, k))
    innov = y - xhat @ c
    k = k if k.ndim == 2 else k[None, :]
    return xhat @ a.T + (gain * u)[:, None] * b[None, :] + innov[:, None] * k


def predict(a, b, c, k, xhat, u, y):
    """One Eq. 17 step of a general model (``jnp``): A x + B u + K (y - C x)."""
    return a @ xhat + b @ u + k @ (y - c @ xhat)
