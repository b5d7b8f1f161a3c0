"""Keeping XLA's CPU fusion from recomputing shared values (a performance device, exact in value).

XLA fuses elementwise producers into their consumers, and a fused kernel has one output: a cheap value
used by several kernels is copied into each of them and computed again there.  In the rollout this
recomputed the attitude's sines and cosines, the rotor inputs and every RK4 stage's derivatives many
times per step.  XLA does not duplicate an *expensive* producer, and a floating-point divide counts as
one, so dividing a value by a runtime one, ``x / (1 + 0 x)``, makes it computed once and read by its
consumers.  ``jax.lax.optimization_barrier`` does not do this (it is removed before fusion).

The divide is exact: ``1 + 0 x`` is 1 for every finite x and ``x / 1 == x`` bit for bit, so results and
derivatives (``d/dx = 1``) are those of ``x``; a non-finite ``x`` stays non-finite (NaN), which the
rollout flags as it does any non-finite state.  This depends on XLA's fusion rules, not on JAX's
semantics: ``tests/test_fusion.py`` guards it on the compiled program.
"""

from __future__ import annotations

import jax


@jax.custom_jvp
def _once(v):
    return v / (1.0 + 0.0 * v)


@_once.defjvp
def _once_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    # the tangent marked the same way (a divide by the primal's runtime one: linear in dv, so reverse mode
    # transposes it); the default rule's ``dv / y - v dy / y**2`` ends in a cheap add that XLA copied into
    # every consumer: the forward-mode program of the fast PD rollout (float64, 1.5 s) was 23.5 MB of optimised
    # HLO and compiled in 63 s, against 3.0 MB and 6.5 s with this rule
    return _once(v), dv / (1.0 + 0.0 * v)


def _once_int(v):
    return jax.lax.div(v, 1 + 0 * v)  # an integer divide: as expensive to XLA as a floating-point one


def computed_once(x):
    """``x`` (an array or a pytree of arrays), unchanged in value, marked for XLA to compute once and share
    instead of recomputing it in every fused consumer (module docstring); its tangent is marked too.  Integer
    leaves (random-key words) are marked by an integer divide by a runtime one."""
    return jax.tree_util.tree_map(
        lambda v: _once_int(v) if jax.numpy.issubdtype(jax.numpy.result_type(v), jax.numpy.integer) else _once(v), x)
