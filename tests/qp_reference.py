"""Test-only exact solver for box-constrained QPs (NumPy/SciPy, float64; shares no code with qp.py).

    minimise 0.5 u' H u + f' u  subject to  lo <= u <= hi,   H symmetric positive definite.

Method: L-BFGS-B at tight tolerance gives a near-optimal point and, from it, the active set; the
equality-constrained QP on the free variables is then solved *exactly* (a linear solve), and the result
is accepted when it satisfies the KKT conditions (primal feasibility and correctly signed multipliers),
otherwise the active set is corrected (a primal-dual active-set iteration) a few times.  The returned
point carries its KKT residual so that a test can assert it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import minimize


class ExactSolution(NamedTuple):
    u: np.ndarray
    obj: float
    kkt: float  # ||u - clip(u - (H u + f), lo, hi)||_inf / max(1, ||f||_inf)
    polished: bool  # True when the active-set step gave the exact KKT point


def objective(h, f, u):
    return float(0.5 * u @ h @ u + f @ u)


def kkt_residual(h, f, lo, hi, u):
    g = h @ u + f
    return float(np.max(np.abs(u - np.clip(u - g, lo, hi))) / max(1.0, float(np.max(np.abs(f)))))


def _active_set_solve(h, f, lo, hi, at_lo, at_hi):
    u = np.zeros_like(f)
    u[at_lo] = lo[at_lo]
    u[at_hi] = hi[at_hi]
    free = ~(at_lo | at_hi)
    if np.any(free):
        fixed = ~free
        rhs = -(f[free] + h[np.ix_(free, fixed)] @ u[fixed])
        u[free] = np.linalg.solve(h[np.ix_(free, free)], rhs)
    return u


def solve_box_qp(h, f, lo, hi, tol=1e-11) -> ExactSolution:
    """Exact (to rounding) solution of the box QP; see the module docstring."""
    h = np.asarray(h, dtype=float)
    h = 0.5 * (h + h.T)
    f = np.asarray(f, dtype=float)
    lo = np.asarray(lo, dtype=float)
    hi = np.asarray(hi, dtype=float)
    x0 = np.clip(np.zeros_like(f), lo, hi)

    def fun(u):
        g = h @ u + f
        return 0.5 * u @ (g + f), g

    res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                   options=dict(maxiter=50000, maxcor=50, ftol=1e-16, gtol=1e-14))
    u = np.clip(res.x, lo, hi)
    best = u
    polished = False
    span = np.maximum(hi - lo, 1e-300)
    for _ in range(30):
        g = h @ u + f
        at_lo = (u - lo <= 1e-9 * span) & (g > 0)
        at_hi = (hi - u <= 1e-9 * span) & (g < 0)
        cand = _active_set_solve(h, f, lo, hi, at_lo, at_hi)
        g2 = h @ cand + f
        feas = np.all(cand >= lo - 1e-12 * span) and np.all(cand <= hi + 1e-12 * span)
        dual_ok = np.all(g2[at_lo] >= -1e-12 * max(1.0, np.max(np.abs(f)))) and np.all(
            g2[at_hi] <= 1e-12 * max(1.0, np.max(np.abs(f))))
        if feas and dual_ok:
            best = np.clip(cand, lo, hi)
            polished = True
            break
        # primal-dual correction: release wrongly signed bounds, add violated ones
        u = np.clip(cand, lo, hi)
    if not polished and objective(h, f, u) < objective(h, f, best):
        best = u
    kkt = kkt_residual(h, f, lo, hi, best)
    if kkt > tol and not polished:
        raise RuntimeError(f"reference QP solver did not converge (KKT residual {kkt:.2e})")
    return ExactSolution(u=best, obj=objective(h, f, best), kkt=kkt, polished=polished)


def random_box_qp(rng, n, kappa, active_fraction=0.3):
    """Random SPD H with log-uniform spectrum in [1, kappa] (exactly kappa), f, and a box that cuts the
    unconstrained minimiser so that roughly ``active_fraction`` of the bounds are active."""
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eig = np.exp(rng.uniform(0.0, np.log(kappa), n))
    eig[0], eig[-1] = 1.0, kappa
    h = (q * eig) @ q.T
    h = 0.5 * (h + h.T)
    f = rng.standard_normal(n) * np.sqrt(kappa)
    u_free = np.linalg.solve(h, -f)
    width = np.quantile(np.abs(u_free), 1.0 - active_fraction)
    centre = rng.uniform(-0.1, 0.1, n) * width
    return h, f, centre - width, centre + width
