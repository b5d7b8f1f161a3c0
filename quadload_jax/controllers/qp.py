"""Box-constrained QP by a fixed number of accelerated projected-gradient iterations (pure ``jnp``).

Problem::

    minimise  0.5 u' H u + f' u   subject to  lo <= u <= hi,      H symmetric positive definite.

Method: Nesterov's constant-momentum fast gradient method for a strongly convex objective, with a
projection onto the box after every gradient step (the accelerated projected gradient; "FISTA with the
strongly convex momentum"):

    y   = z + beta (z - z_prev)
    z+  = clip(y - (Hs y + fs) / L, lo_s, hi_s)

on the diagonally scaled problem ``u = s * z`` (Jacobi preconditioning, ``s_i = 1/sqrt(H_ii)``): the box
stays a box under a diagonal change of variables, so the projection is still a ``clip``, while the
condition number kappa = L/mu of ``Hs = diag(s) H diag(s)`` is much smaller than that of ``H`` when the
variables have different units or sensitivities (MPC: tilt in rad next to thrust in m/s^2, early inputs
of the horizon acting on many more predicted outputs than late ones).  The step ``1/L`` and the momentum
``beta = (sqrt(kappa) - 1)/(sqrt(kappa) + 1)`` are computed once by :func:`prepare` (an eigen-decomposition
of ``Hs``), outside any time loop.  They are differentiable (so the gradient of a K-iteration solve is the
gradient of what was computed, K iterations and all): the extreme eigenvalues are taken as Rayleigh
quotients v'Hs v of gradient-stopped eigenvectors, whose derivative is exact for a simple eigenvalue and
finite always (differentiating ``eigh`` itself divides by eigenvalue gaps).

The number of iterations ``iters`` is a static Python int: the solve is a ``lax.scan`` of fixed length, so
it jits, vmaps (batched ``H``/``f``/bounds) and is reverse-differentiable by unrolling (the derivative of
``clip`` is 1 inside the box and 0 at an active bound, which at convergence gives the derivative of the
solution on the active set).  Convergence: for this constant-momentum method the objective gap obeys

    J(u_K) - J* <= (1 - 1/sqrt(kappa))^K (J(u_0) - J* + mu/2 ||z_0 - z*||^2),   mu = lambda_min(Hs),

(tested on random problems); a warm start (the previous MPC solution shifted by one step) makes the
initial gap small in closed loop.  Measured suboptimality of the MPC's QPs: docs/model.md, 'Controllers'.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class BoxQP(NamedTuple):
    """A prepared QP Hessian (every leaf may carry leading batch axes).

    Attributes:
      hessian: H, (n, n), the original Hessian.
      scale: s, (n,), the diagonal change of variables u = s * z (ones without preconditioning).
      hessian_scaled: Hs = diag(s) H diag(s), (n, n).
      step: 1 / lambda_max(Hs), ().
      momentum: (sqrt(kappa) - 1) / (sqrt(kappa) + 1), ().
      kappa: condition number lambda_max(Hs) / lambda_min(Hs) actually used, ().
    """

    hessian: jnp.ndarray
    scale: jnp.ndarray
    hessian_scaled: jnp.ndarray
    step: jnp.ndarray
    momentum: jnp.ndarray
    kappa: jnp.ndarray


def condition_number(h):
    """lambda_max / lambda_min of a symmetric positive-definite matrix (..., n, n) (no gradient)."""
    w = jnp.linalg.eigvalsh(jax.lax.stop_gradient(h))
    return w[..., -1] / w[..., 0]


def jacobi_scale(h):
    """Diagonal scaling s = 1/sqrt(diag(H)), (..., n): ``diag(s) H diag(s)`` has a unit diagonal."""
    return 1.0 / jnp.sqrt(jnp.diagonal(h, axis1=-2, axis2=-1))


def prepare(h, precondition: bool = True) -> BoxQP:
    """Scale H, compute the step and the momentum (once, outside the solver loop).

    Args:
      h: symmetric positive-definite Hessian (n, n).  (vmap for batches.)
      precondition: use the Jacobi scaling (``False``: s = 1, for comparison).
    """
    h = 0.5 * (h + jnp.swapaxes(h, -1, -2))
    s = jacobi_scale(h) if precondition else jnp.ones(h.shape[:-1], h.dtype)
    hs = h * s[..., :, None] * s[..., None, :]
    # Extreme eigenvalues as Rayleigh quotients of the (gradient-stopped) eigenvectors: the same values,
    # and their derivative v'dHs v is the exact derivative of a simple eigenvalue, finite even where
    # eigenvalues coincide (differentiating eigh itself would divide by their differences).
    _, vec = jnp.linalg.eigh(jax.lax.stop_gradient(hs))
    vec = jax.lax.stop_gradient(vec)
    v_max, v_min = vec[..., :, -1], vec[..., :, 0]
    lmax = jnp.einsum("...i,...ij,...j->...", v_max, hs, v_max)
    lmin = jnp.einsum("...i,...ij,...j->...", v_min, hs, v_min)
    lmin = jnp.maximum(lmin, lmax * jnp.finfo(h.dtype).eps)
    kappa = lmax / lmin
    rk = jnp.sqrt(kappa)
    return BoxQP(
        hessian=h,
        scale=s,
        hessian_scaled=hs,
        step=1.0 / lmax,
        momentum=(rk - 1.0) / (rk + 1.0),
        kappa=kappa,
    )


def objective(h, f, u):
    """0.5 u' H u + f' u (no batch axes; vmap for batches)."""
    return 0.5 * u @ (h @ u) + f @ u


def solve(qp: BoxQP, f, lo, hi, u0=None, iters: int = 60, unroll: int = 1):
    """``iters`` accelerated projected-gradient iterations from the warm start ``u0``.

    Args:
      qp: from :func:`prepare` (unbatched; vmap :func:`solve` for batches).
      f: linear term (n,).
      lo, hi: bounds (n,) (``lo <= hi``; +-inf allowed).
      u0: warm start (n,), projected onto the box first (default: the projection of 0).
      iters: number of iterations (static).
      unroll: ``lax.scan`` unroll factor (static; a speed knob only).

    Returns:
      u (n,) after ``iters`` iterations (always inside the box).
    """
    s = qp.scale
    lo_s, hi_s = lo / s, hi / s
    fs = f * s
    hs = qp.hessian_scaled
    step = qp.step
    beta = qp.momentum
    z0 = jnp.zeros_like(f) if u0 is None else u0 / s
    z0 = jnp.clip(z0, lo_s, hi_s)

    def body(carry, _):
        z, z_prev = carry
        y = z + beta * (z - z_prev)
        z_new = jnp.clip(y - step * (hs @ y + fs), lo_s, hi_s)
        return (z_new, z), None

    (z, _), _ = jax.lax.scan(body, (z0, z0), None, length=iters, unroll=unroll)
    return s * z


def projected_gradient_residual(h, f, lo, hi, u):
    """||u - clip(u - (H u + f), lo, hi)||_inf: zero exactly at the box-QP optimum (a KKT measure)."""
    return jnp.max(jnp.abs(u - jnp.clip(u - (h @ u + f), lo, hi)))
