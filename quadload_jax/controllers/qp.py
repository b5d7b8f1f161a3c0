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

Exact where no bound binds (:func:`solve_box`, what the MPC uses): the unconstrained minimiser
-H^-1 f (one product with the inverse :func:`prepare` computed) is the box QP's solution whenever it lies
inside the box; only otherwise do the iterations run, and in a named batch only when some member needs
them.  In the MPC's closed loop the attitude QPs never bind and the translational ones only at the thrust
ceiling with heavy loads, so this is both exact and far cheaper than K iterations.

:func:`prepare` uses no LAPACK (:func:`jacobi_eigh`): jax's batched LAPACK kernels on the CPU re-enter the
runtime's thread pool and intermittently deadlocked a rollout that held them.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import computed_once
from ..model.integrators import batch_cond


class BoxQP(NamedTuple):
    """A prepared QP Hessian (every leaf may carry leading batch axes).

    Attributes:
      hessian: H, (n, n), the original Hessian.
      scale: s, (n,), the diagonal change of variables u = s * z (ones without preconditioning).
      hessian_scaled: Hs = diag(s) H diag(s), (n, n).
      step: 1 / lambda_max(Hs), ().
      momentum: (sqrt(kappa) - 1) / (sqrt(kappa) + 1), ().
      kappa: condition number lambda_max(Hs) / lambda_min(Hs) actually used, ().
      inverse_scaled: Hs^-1, (n, n), for the exact unconstrained minimiser (:func:`solve_unconstrained`);
        None in a BoxQP built by hand without it.
    """

    hessian: jnp.ndarray
    scale: jnp.ndarray
    hessian_scaled: jnp.ndarray
    step: jnp.ndarray
    momentum: jnp.ndarray
    kappa: jnp.ndarray
    inverse_scaled: jnp.ndarray | None = None


def condition_number(h):
    """lambda_max / lambda_min of a symmetric positive-definite matrix (..., n, n) (no gradient)."""
    w = jnp.linalg.eigvalsh(jax.lax.stop_gradient(h))
    return w[..., -1] / w[..., 0]


def jacobi_scale(h):
    """Diagonal scaling s = 1/sqrt(diag(H)), (..., n): ``diag(s) H diag(s)`` has a unit diagonal."""
    return 1.0 / jnp.sqrt(jnp.diagonal(h, axis1=-2, axis2=-1))


def jacobi_eigh(a, sweeps: int = 10):
    """Eigen-decomposition of a symmetric matrix by cyclic Jacobi rotations, in pure ``jnp`` (no LAPACK).

    ``sweeps`` passes over the n (n - 1) / 2 off-diagonal pairs (static); the method converges
    quadratically, to rounding in 6-8 sweeps for n = 25 (tested against NumPy).  Written out instead of
    ``jnp.linalg.eigh`` because jax's batched LAPACK kernels fan out into the CPU runtime's thread pool and
    can wait on it from inside it: a rollout whose program held them deadlocked intermittently (two hung
    ``syevd``/``getrf`` calls, every pool thread waiting).  Not differentiated (callers stop its gradient).

    Under ``vmap`` (any number of levels) a stack of :data:`MINOR_BATCH_MIN` or more matrices is decomposed
    with the batch as the minor axis (``_stacked_eigh``): a rotation touches rows and columns p, q of every
    matrix, which are then contiguous -- with the batch leading, each column element sat on its own cache
    line and a batch of per-member Hessians (per-member MPC weights) was memory-bound (1536 Hessians: 15.5 s
    -> 0.9 s on one core).  The same arithmetic per matrix; what the callers compute from it may round
    differently in the two layouts.

    Args:
      a: (n, n) symmetric (vmap for batches).

    Returns:
      ``(w (n,) ascending, v (n, n))`` with ``a = v diag(w) v'``, the columns of ``v`` orthonormal.
    """
    w, v = _stacked_eigh(sweeps)(a[None])
    return w[0], v[0]


#: Stacks of at least this many matrices are decomposed with the batch as the minor axis; smaller ones (a
#: controller's three axes shared by the batch: the paper's setting) keep the batch-leading form, the program
#: they always had (the same numbers bit for bit: the layouts' programs round the later products differently).
MINOR_BATCH_MIN = 16


@functools.lru_cache(maxsize=None)
def _stacked_eigh(sweeps: int):
    """``(w (k, n), v (k, n, n))`` of a stack (k, n, n); a vmap of it folds the vmapped axis into the stack."""

    @jax.custom_batching.custom_vmap
    def eigh_stack(a):
        if a.shape[0] < MINOR_BATCH_MIN:
            return jax.vmap(lambda m: _jacobi(m, sweeps))(a)
        w, v = _jacobi(jnp.moveaxis(a, 0, -1), sweeps)
        return w.T, jnp.moveaxis(v, -1, 0)

    @eigh_stack.def_vmap
    def _fold(axis_size, in_batched, a):
        if not in_batched[0]:
            return eigh_stack(a), (False, False)
        k, n = a.shape[1], a.shape[-1]  # the vmapped axis is axis 0
        w, v = eigh_stack(a.reshape((axis_size * k, n, n)))
        return (w.reshape((axis_size, k, n)), v.reshape((axis_size, k, n, n))), (True, True)

    return eigh_stack


def _jacobi(a, sweeps: int):
    """The rotations of :func:`jacobi_eigh` on a (n, n) or on K matrices stacked on a last axis, (n, n, K):
    ``(w (n,) or (n, K), v like a)``."""
    n = a.shape[0]
    pairs = np.array([(p, q) for p in range(n - 1) for q in range(p + 1, n)] * sweeps, dtype=np.int32)
    tiny = jnp.finfo(a.dtype).tiny

    def rotate(carry, pq):
        m, v = carry  # (n, n) or (n, n, K)
        p, q = pq[0], pq[1]
        # Every read of m in one buffer first (rows p, q; columns p, q), v's in another: every write then
        # depends on all the reads, so XLA updates the carried matrices in place (see below).
        rp, rq, cp, cq = computed_once(jnp.stack([m[p], m[q], m[:, p], m[:, q]]))
        vp, vq = computed_once(jnp.stack([v[:, p], v[:, q]]))
        app, aqq, apq = rp[p], rq[q], rp[q]
        skip = jnp.abs(apq) <= tiny
        theta = (aqq - app) / (2.0 * jnp.where(skip, 1.0, apq))
        t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
        t = jnp.where(skip, 0.0, jnp.where(theta == 0.0, 1.0, t))
        c = 1.0 / jnp.sqrt(t * t + 1.0)
        s = t * c
        # Rows p, q rotated, then columns p, q of the result: those are the old columns but at rows p, q.
        # Reading a column after writing the rows, or a write not depending on every read, made XLA copy
        # both carried matrices at each rotation.  The same arithmetic, the same numbers.
        new_p, new_q = c * rp - s * rq, s * rp + c * rq
        cp = cp.at[p].set(new_p[p]).at[q].set(new_q[p])
        cq = cq.at[p].set(new_p[q]).at[q].set(new_q[q])
        m = m.at[p].set(new_p).at[q].set(new_q).at[:, p].set(c * cp - s * cq).at[:, q].set(s * cp + c * cq)
        v = v.at[:, p].set(c * vp - s * vq).at[:, q].set(s * vp + c * vq)
        return (m, v), None

    eye = jnp.eye(n, dtype=a.dtype)
    eye = eye if a.ndim == 2 else jnp.broadcast_to(eye[:, :, None], a.shape)
    (m, v), _ = jax.lax.scan(rotate, (a, eye), jnp.asarray(pairs))
    if a.ndim == 2:
        w = jnp.diagonal(m)
        order = ascending_order(w)
        return w[order], v[:, order]
    w = jnp.diagonal(m, axis1=0, axis2=1).T  # (n, K)
    order = jax.vmap(ascending_order, in_axes=1, out_axes=1)(w)
    return jnp.take_along_axis(w, order, axis=0), jnp.take_along_axis(v, order[None], axis=1)


def ascending_order(w):
    """The permutation that sorts ``w`` (n,) ascending, ties in index order -- ``jnp.argsort(w)``'s, without a
    sort: each element's rank counts the smaller ones (and the equal ones before it), and position k takes the
    element of rank k.  For the small n here the (n, n) comparisons are cheap, and the program holds no sort:
    XLA's CPU runtime cannot serialize a compiled sort's comparator, and the sweeps keep their compiled
    programs on disk (``quadload_jax/simulation/executables.py``)."""
    n = w.shape[-1]
    idx = jnp.arange(n)
    before = (w[None, :] < w[:, None]) | ((w[None, :] == w[:, None]) & (idx[None, :] < idx[:, None]))
    rank = jnp.sum(before, axis=1)
    return jnp.argmax(rank[None, :] == idx[:, None], axis=1)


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
    w, vec = jax.lax.stop_gradient(jnp.vectorize(jacobi_eigh, signature="(n,n)->(n),(n,n)")(
        jax.lax.stop_gradient(hs)))
    v_max, v_min = vec[..., :, -1], vec[..., :, 0]
    lmax = jnp.einsum("...i,...ij,...j->...", v_max, hs, v_max)
    lmin = jnp.einsum("...i,...ij,...j->...", v_min, hs, v_min)
    lmin = jnp.maximum(lmin, lmax * jnp.finfo(h.dtype).eps)
    kappa = lmax / lmin
    rk = jnp.sqrt(kappa)
    # Hs^-1 from the same eigen-decomposition, then one Newton-Schulz step X (2 I - Hs X): its value is the
    # inverse to rounding (the step squares the residual) and its derivative -X dHs X is the inverse's, exact
    # (no LAPACK in the rollout's program: see jacobi_eigh)
    x0 = jax.lax.stop_gradient(jnp.einsum("...ik,...k,...jk->...ij", vec, 1.0 / w, vec))
    eye = jnp.eye(h.shape[-1], dtype=h.dtype)
    inverse = x0 @ (2.0 * eye - hs @ x0)
    return BoxQP(
        hessian=h,
        scale=s,
        hessian_scaled=hs,
        step=1.0 / lmax,
        momentum=(rk - 1.0) / (rk + 1.0),
        kappa=kappa,
        inverse_scaled=inverse,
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


def solve_unconstrained(qp: BoxQP, f):
    """The minimiser of 0.5 u' H u + f' u without bounds: u = -H^-1 f = -s * (Hs^-1 (s * f)), (n,).

    One matrix-vector product with the inverse :func:`prepare` computed once (unbatched; vmap for
    batches).  It is the box QP's exact solution whenever it lies inside the box."""
    s = qp.scale
    return -s * (qp.inverse_scaled @ (f * s))


def solve_box(qp: BoxQP, f, lo, hi, u0=None, iters: int = 60, unroll: int = 1, batch_axis=None):
    """The box QP solved exactly where no bound binds, by :func:`solve`'s iterations where one does.

    The unconstrained minimiser (:func:`solve_unconstrained`) is computed first; if it lies inside the
    box it *is* the solution (the KKT conditions hold with every multiplier zero) and is returned, exact
    to rounding -- better than any fixed number of iterations.  Otherwise the result is
    ``solve(qp, f, lo, hi, u0, iters, unroll)``, the same arithmetic as before.  With ``batch_axis`` (the
    name of an enclosing ``vmap`` over runs) the iterations run only in calls where some member of the
    batch needs them (:func:`quadload_jax.model.integrators.batch_cond`); each member's result is the one its
    own test chooses, whatever the others do.  Differentiable: the unconstrained branch's derivative is
    that of -H^-1 f, exact.

    Args:
      qp: from :func:`prepare` (with ``inverse_scaled``; unbatched, vmap for batches).
      f, lo, hi, u0, iters, unroll: as :func:`solve`.
      batch_axis: axis name of an enclosing named ``vmap`` (static), or None.

    Returns:
      u (n,), inside the box.
    """
    u_free = solve_unconstrained(qp, f)
    bound = jnp.any((u_free < lo) | (u_free > hi))
    return batch_cond(bound, lambda: solve(qp, f, lo, hi, u0, iters, unroll), lambda: u_free, batch_axis,
                      all_branch=False)


def projected_gradient_residual(h, f, lo, hi, u):
    """||u - clip(u - (H u + f), lo, hi)||_inf: zero exactly at the box-QP optimum (a KKT measure)."""
    return jnp.max(jnp.abs(u - jnp.clip(u - (h @ u + f), lo, hi)))
