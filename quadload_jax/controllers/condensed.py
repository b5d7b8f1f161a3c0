"""Condensed prediction of the MPC's linear models (Eqs. 19-20): NumPy float64, built once per controller.

For x(k+1) = A x(k) + B u(k), y = C x, the stacked predictions over a horizon of N steps are
(y(k+1|k) ... y(k+N|k)) = Lambda x(k+1|k) + Gamma (u(k+1|k) ... u(k+N|k)), and the input moves
(u(k+1|k) - u(k), ...) = D U - E u(k).  :mod:`quadload_jax.controllers.mpc` builds its QPs from these.
"""

from __future__ import annotations

import numpy as np


def condense(a, b, c, horizon: int):
    """Eq. 20: Lambda = [C; CA; ...; CA^(N-1)] and Gamma (block lower triangular, zero diagonal blocks).

    Args:
      a: (n, n); b: (n, m) or (n,); c: (p, n) or (n,); horizon: N.

    Returns:
      ``(Lambda (N p, n), Gamma (N p, N m))`` float64 NumPy, so that the stacked predictions
      (y(k+1|k) ... y(k+N|k)) = Lambda x(k+1|k) + Gamma (u(k+1|k) ... u(k+N|k)).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c = np.asarray(c, dtype=float)
    b = b[:, None] if b.ndim == 1 else b
    c = c[None, :] if c.ndim == 1 else c
    n, m, p = a.shape[0], b.shape[1], c.shape[0]
    pw = [np.eye(n)]
    for _ in range(horizon):
        pw.append(pw[-1] @ a)
    lam = np.vstack([c @ pw[i] for i in range(horizon)])
    gam = np.zeros((horizon * p, horizon * m))
    for i in range(1, horizon):
        for j in range(i):
            gam[i * p:(i + 1) * p, j * m:(j + 1) * m] = c @ pw[i - 1 - j] @ b
    return lam, gam


def move_matrix(horizon: int, m: int = 1):
    """D with D U - E u(k) = (u(k+1|k) - u(k), u(k+2|k) - u(k+1|k), ...): (N m, N m), and E (N m, m)."""
    d = np.eye(horizon * m) - np.eye(horizon * m, k=-m)
    e = np.zeros((horizon * m, m))
    e[:m, :m] = np.eye(m)
    return d, e
