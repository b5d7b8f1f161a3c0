"""Fixed-step integrators for pytree states (pure functions, not jitted)."""

from __future__ import annotations

import jax


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(f, t, y, dt):
    """One classical Runge-Kutta-4 step of dy/dt = f(t, y) for a pytree ``y``.

    Args:
      f: ``f(t, y) -> (dy, aux)``; ``dy`` has the structure of ``y``; ``aux`` is any pytree.
      t: time at the start of the step, s.
      y: state at ``t``.
      dt: step, s.

    Returns:
      ``(y_next, aux0)`` where ``aux0`` is the ``aux`` of the first stage (evaluated at ``(t, y)``).
    """
    k1, aux0 = f(t, y)
    k2, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, y))
    k3, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, y))
    k4, _ = f(t + dt, _axpy(dt, k3, y))
    y_next = jax.tree_util.tree_map(
        lambda yi, a, b, c, d: yi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4
    )
    return y_next, aux0
