"""Fixed-step integrators for pytree states (pure functions, not jitted)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..numerics import computed_once


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def tree_where(cond, a, b):
    """Leafwise ``jnp.where(cond, a, b)`` of two pytrees of the same structure (``cond`` broadcasts)."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def batch_cond(pred, true_fn, false_fn, axis_name=None, all_branch=True):
    """``lax.cond(pred, true_fn, false_fn)`` that stays a branch inside a batch.

    Under ``jax.vmap`` a ``lax.cond`` on a batched predicate becomes a select: both branches run for
    every member, every step.  With ``axis_name`` (the name the enclosing ``vmap`` was given, e.g.
    :data:`quadload_jax.simulation.batch.BATCH_AXIS`) the members' predicates are counted over the batch
    (``lax.psum``, an unbatched scalar) and one of three branches really runs: ``false_fn`` only when no
    member needs ``true_fn``, ``true_fn`` only when all do, and both, selected per member, when the batch
    is mixed (``all_branch=False``: no separate all-true branch, the mixed one serves; a smaller program
    for a ``true_fn`` that is rarely taken by the whole batch at once).  Each member's result is the one its own ``pred`` chooses, exactly as ``lax.cond`` (the
    same arithmetic per member).  ``axis_name=None``: plain ``lax.cond`` (no enclosing named vmap).
    Both functions take no arguments and return pytrees of one structure; jits, vmaps and differentiates
    like ``lax.cond``.

    Each function is traced once: it is wrapped in ``jax.jit`` (one traced program, called from its own
    branch and from the mixed one, which JAX then batches and lowers once), where calling it twice would
    trace it twice, and nested batch_conds would multiply that per level (the hybrid cable's step nests
    four: tracing its fast batched step took 16.9 s, now 4.9 s; the compiled program, inlined by XLA,
    is the same arithmetic, bit for bit).
    """
    if axis_name is None:
        return jax.lax.cond(pred, true_fn, false_fn)
    n_true = jax.lax.psum(jnp.asarray(pred, jnp.int32), axis_name)
    n_all = jax.lax.psum(1, axis_name)
    true_fn, false_fn = jax.jit(true_fn), jax.jit(false_fn)  # traced once each (docstring)
    mixed = lambda: tree_where(pred, true_fn(), false_fn())  # noqa: E731
    if not all_branch:
        return jax.lax.cond(n_true > 0, mixed, false_fn)
    index = jnp.where(n_true == 0, 0, jnp.where(n_true == n_all, 1, 2))
    return jax.lax.switch(index, [false_fn, true_fn, mixed])


def rk4_stages(f, t, y, dt, mark=computed_once):
    """One classical Runge-Kutta-4 step of dy/dt = f(t, y) for a pytree ``y``, with every stage's aux.

    Args:
      f: ``f(t, y) -> (dy, aux)``; ``dy`` has the structure of ``y``; ``aux`` is any pytree.  Or a 3-tuple
        ``(f_start, f_mid, f_end)`` of such functions for the stage times t, t + dt/2 (both middle stages)
        and t + dt (inputs or parameters known at those times only).
      t: time at the start of the step, s.
      y: state at ``t``.
      dt: step, s.
      mark: applied to each stage's derivative, read by the next stage and by the RK4 sum (default
        :func:`~quadload_jax.numerics.computed_once` on all of it).

    Returns:
      ``(y_next, (aux1, aux2, aux3, aux4))``, the ``aux`` of the four stages (times t, t + dt/2, t + dt/2,
      t + dt).
    """
    f_start, f_mid, f_end = (f, f, f) if callable(f) else f

    def stage(fj, tt, yy):
        k, aux = fj(tt, yy)
        return mark(k), aux

    k1, a1 = stage(f_start, t, y)
    k2, a2 = stage(f_mid, t + 0.5 * dt, _axpy(0.5 * dt, k1, y))
    k3, a3 = stage(f_mid, t + 0.5 * dt, _axpy(0.5 * dt, k2, y))
    k4, a4 = stage(f_end, t + dt, _axpy(dt, k3, y))
    y_next = jax.tree_util.tree_map(
        lambda yi, a, b, c, d: yi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4
    )
    return y_next, (a1, a2, a3, a4)


def rk4_step(f, t, y, dt):
    """One classical Runge-Kutta-4 step (:func:`rk4_stages`): ``(y_next, aux0)``, ``aux0`` the ``aux`` of
    the first stage (evaluated at ``(t, y)``); the other stages' aux are not computed in a jitted program."""
    y_next, auxes = rk4_stages(f, t, y, dt)
    return y_next, auxes[0]


def rk4_rolled(f, y, h):
    """:func:`rk4_stages` from local time 0 with the four stages in a ``lax.scan`` (one traced copy of f:
    smaller programs, faster compilation, the same arithmetic); the stages' aux are stacked on a leading
    axis of 4."""
    cs = jnp.array([0.0, 0.5, 0.5, 1.0], jnp.asarray(h).dtype)

    def stage(k_prev, c):
        k, aux = f(c * h, jax.tree_util.tree_map(lambda yi, ki: yi + (c * h) * ki, y, k_prev))
        return k, (k, aux)

    _, (ks, auxes) = jax.lax.scan(stage, jax.tree_util.tree_map(jnp.zeros_like, y), cs)
    y_next = jax.tree_util.tree_map(lambda yi, k: yi + (h / 6.0) * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3]), y, ks)
    return y_next, auxes
