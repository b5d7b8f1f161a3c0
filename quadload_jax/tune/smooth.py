"""Smooth building blocks of the metric surrogates (:mod:`.surrogates`): temperature-scaled versions of
max, min, cumulative max/min, relu and the step function, each equal to its hard counterpart at ``T = 0``.

All temperatures are in the units of the quantity they smooth:

* ``soft_max(x, T) = T log sum_i exp(x_i / T)``.  Bias: ``max x <= soft_max <= max x + T log n`` for n
  samples (equality on the left only in the limit T -> 0; on the right when all x_i are equal).  In
  practice the bias is ``T log k`` with k the number of samples within a few T of the maximum.
* ``soft_min(x, T) = -soft_max(-x, T)``, hence ``min x - T log n <= soft_min <= min x``.
* cumulative versions (prefix or suffix, a scan of ``logaddexp``) with the same bounds per prefix/suffix;
  ``T = 0`` selects the hard ``cummax``/``cummin`` (continuous, piecewise differentiable).
* ``hinge(x, T) = T softplus(x / T)``: ``relu(x) <= hinge <= relu(x) + T log 2``.
* indicators ``1[x > 0] ~ sigmoid(x / T)``: a count of samples becomes a sum of sigmoids, which moves
  smoothly when a crossing moves between samples.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def soft_max(x, temperature, axis=None):
    """``T log sum exp(x / T)`` over ``axis`` (all axes if None); the hard max for ``T = 0``.

    Bias: ``max x <= soft_max(x, T) <= max x + T log n``, n the number of reduced elements.
    """
    x = jnp.asarray(x)
    if temperature == 0:
        return jnp.max(x, axis=axis)
    return temperature * jax.nn.logsumexp(x / temperature, axis=axis)


def soft_min(x, temperature, axis=None):
    """``-soft_max(-x, T)``: ``min x - T log n <= soft_min <= min x``."""
    return -soft_max(-jnp.asarray(x), temperature, axis=axis)


def soft_max2(a, b, temperature):
    """Elementwise soft maximum of two arrays: ``T logaddexp(a/T, b/T)`` (<= max + T log 2)."""
    if temperature == 0:
        return jnp.maximum(a, b)
    return temperature * jnp.logaddexp(a / temperature, b / temperature)


def cum_soft_max(x, temperature, reverse=False):
    """Prefix (or, ``reverse=True``, suffix) soft maximum along axis 0 (hard cumulative max for T = 0).

    Element j is ``soft_max(x[:j+1])`` (prefix) or ``soft_max(x[j:])`` (suffix), with the bias bound of
    :func:`soft_max` for that many elements.
    """
    # A sequential lax.scan: O(n), small to compile.  (lax.cummax/cumlogsumexp lower to an O(n^2)
    # reduce_window on CPU -- seconds per gradient step on 1250-sample windows -- and an associative scan
    # compiles slowly.)
    if temperature == 0:
        op, z = jnp.maximum, x
    else:
        op, z = jnp.logaddexp, x / temperature

    def step(c, zi):
        c = op(c, zi)
        return c, c

    if reverse:
        _, ys = jax.lax.scan(step, z[-1], z[:-1], reverse=True)
        out = jnp.concatenate([ys, z[-1:]], axis=0)
    else:
        _, ys = jax.lax.scan(step, z[0], z[1:])
        out = jnp.concatenate([z[:1], ys], axis=0)
    return out if temperature == 0 else temperature * out


def cum_soft_min(x, temperature, reverse=False):
    """Prefix (or suffix) soft minimum along axis 0 (hard ``cummin`` for T = 0)."""
    return -cum_soft_max(-x, temperature, reverse=reverse)


def hinge(x, temperature):
    """Smooth ``relu``: ``T softplus(x / T)``, with ``relu(x) <= hinge <= relu(x) + T log 2``."""
    if temperature == 0:
        return jax.nn.relu(x)
    return temperature * jax.nn.softplus(x / temperature)


def indicator(x, temperature):
    """Smooth ``1[x > 0]``: ``sigmoid(x / T)`` (the step function for T = 0)."""
    if temperature == 0:
        return (x > 0).astype(jnp.result_type(x))
    return jax.nn.sigmoid(x / temperature)
