"""The numerical devices of the model: exact in value, chosen for how XLA compiles them.

**Values computed once** (:func:`computed_once`, :func:`jacfwd`, :func:`forward_mode_marks`).

XLA fuses elementwise producers into their consumers, and a fused kernel has one output: a cheap value
used by several kernels is copied into each of them and computed again there.  In the rollout this
recomputed the attitude's sines and cosines, the rotor inputs and every RK4 stage's derivatives many
times per step.  XLA does not duplicate an *expensive* producer, and a floating-point divide counts as
one, so dividing a value by a runtime one, ``x / (1 + 0 x)``, makes it computed once and read by its
consumers.  ``jax.lax.optimization_barrier`` does not do this (it is removed before fusion).

The divide is exact: ``1 + 0 x`` is 1 for every finite x and ``x / 1 == x`` bit for bit, so results and
derivatives (``d/dx = 1``) are those of ``x``; a non-finite ``x`` stays non-finite (NaN), which the
rollout flags as it does any non-finite state.  This depends on XLA's fusion rules, not on JAX's
semantics: ``tests/test_numerics.py`` guards it on the compiled program.

Tangents are marked too (a value's tangent is shared like the value).  ``jax.jacfwd`` batches the tangents
over its directions while the primal stays unbatched, and XLA turns a divide by a broadcast into a multiply
by a reciprocal -- cheap again, so the tangents would be recomputed in every consumer (a forward-mode
gradient of the rollout twice as costly).  :func:`jacfwd` traces under :func:`forward_mode_marks`,
which marks tangents with a divisor of their own (batched) shape.

**Polynomial trigonometry** (:func:`sincos`, :func:`arcsin`).

XLA's CPU ``sin`` and ``cos`` handle every finite argument and cost about 2.2 and 2.4 ns per element on a
2-core AVX-512 machine; the closed loop evaluates the attitude's three angles in every RK4 stage and in the
controller.  :func:`sincos` computes both from one range reduction and two short polynomials, elementwise
operations that XLA fuses and vectorises with the rest of the step.

Method (Cody-Waite reduction, the minimax polynomials of Cephes' ``sinf``/``sin``): ``n = round(x 2/pi)``,
``r = x - n pi/2`` with pi/2 split in three parts (exact products for ``|n| < 2^16``), ``sin r`` and
``cos r`` on ``|r| <= pi/4`` as polynomials in ``r^2`` (float32: degrees 7 and 8; float64: 13 and 14),
then the quadrant ``n mod 4`` swaps and signs them.

Accuracy for ``|x| <= 1e4`` rad: absolute error below 1e-7 in float32 (about 1.5 ulp of 1) and 2.3e-16 in
float64 (2 ulp), ``tests/test_loop.py``; beyond that the reduction loses digits gradually (an attitude
of 1e4 rad is a diverged run, flagged by its status anyway).  Derivatives are those of the polynomials: ``d sin/dx`` equals
``cos`` to the same accuracy.  A non-finite ``x`` gives NaN.

:func:`arcsin` (float32: Cephes' ``asinf``, a degree-9 odd polynomial on ``|x| <= 1/2`` and
``pi/2 - 2 asin(sqrt((1 - |x|)/2))`` above; float64: ``jnp.arcsin``) costs a tenth of XLA's float32 ``asin``
(12 ns per element here) with an absolute error below 2e-7 on [-1, 1].
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jnp


# --------------------------------------------------------------------------------------------------------
# Values computed once.

def _marker(divisor_of):
    """A marking identity ``v / (1 + 0 v)`` whose tangent ``dv`` is marked as ``dv / (1 + 0 divisor_of(v, dv))``."""

    @jax.custom_jvp
    def once(v):
        return v / (1.0 + 0.0 * v)

    @once.defjvp
    def _jvp(primals, tangents):
        (v,), (dv,) = primals, tangents
        return once(v), dv / (1.0 + 0.0 * divisor_of(v, dv))

    return once


# the tangent marked by a divide by the primal's runtime one: linear in dv, so reverse mode transposes it.  (The
# default rule's ``dv / y - v dy / y**2`` ends in a cheap add that XLA copied into every consumer: the
# forward-mode program of the fast PD rollout (float64, 1.5 s) was 23.5 MB of optimised HLO and compiled in 63 s,
# against 3.0 MB and 6.5 s with this rule.)
_once = _marker(lambda v, dv: v)
# under jacfwd the tangent carries a batch axis (the directions) the primal lacks, so ``1 + 0 v`` is broadcast,
# and XLA rewrites ``dv / broadcast(y)`` into ``dv * broadcast(1 / y)``: a cheap multiply, copied into every
# consumer again.  A divisor built from the tangent itself has the tangent's batched shape, so the divide
# survives; it is not linear in dv, hence forward mode only (forward_mode_marks)
_once_fwd = _marker(lambda v, dv: dv)

#: trace-time switch of :func:`forward_mode_marks` (read while a JVP rule of :func:`computed_once` is traced);
#: per thread, so a reverse-mode trace in another thread keeps the transposable marks
_SWITCH = threading.local()


def _batched_tangents() -> bool:
    return getattr(_SWITCH, "on", False)


@contextlib.contextmanager
def forward_mode_marks():
    """Within this context (while a function is *traced*), :func:`computed_once` marks tangents so that the
    marks survive ``jax.jacfwd``'s batch of directions; the program it traces supports forward mode only
    (reverse mode cannot transpose the mark).  Use :func:`jacfwd`, which sets it around its trace."""
    prev = _batched_tangents()
    _SWITCH.on = True
    try:
        yield
    finally:
        _SWITCH.on = prev


def jacfwd(fun, **kwargs):
    """``jax.jacfwd(fun, **kwargs)`` traced under :func:`forward_mode_marks`: the forward-mode Jacobian of a
    function of marked values (the fast rollout) without the recomputation of its tangents (module docstring)."""
    jac = jax.jacfwd(fun, **kwargs)

    @functools.wraps(jac)
    def wrapped(*args, **kw):
        with forward_mode_marks():
            return jac(*args, **kw)

    return wrapped


def _once_int(v):
    return jax.lax.div(v, 1 + 0 * v)  # an integer divide: as expensive to XLA as a floating-point one


def computed_once(x):
    """``x`` (an array or a pytree of arrays), unchanged in value, marked for XLA to compute once and share
    instead of recomputing it in every fused consumer (module docstring); its tangent is marked too.  Integer
    leaves (random-key words) are marked by an integer divide by a runtime one.  Under :func:`forward_mode_marks`
    (:func:`jacfwd`) the tangents are marked for a batch of directions."""
    mark = _once_fwd if _batched_tangents() else _once
    return jax.tree_util.tree_map(
        lambda v: _once_int(v) if jax.numpy.issubdtype(jax.numpy.result_type(v), jax.numpy.integer) else mark(v), x)


def finite_once(y) -> jnp.ndarray:
    """Whether every leaf of ``y`` (a tuple of arrays of one shape, e.g. a scalar state) is finite, as one value
    computed once (``0 x`` summed over the leaves is NaN iff one of them is +-inf or NaN)."""
    probe = 0.0 * y[0]
    for v in y[1:]:
        probe = probe + 0.0 * v
    return ~jnp.isnan(computed_once(probe))


def per_member(tree, member_value):
    """``tree`` with every leaf made to vary over the enclosing vmap's batch like ``member_value`` (the same
    values: a select on a per-member predicate that is always true).  A scan carry that starts shared (zeros)
    and turns per-member after a step makes vmap batch the loop body once more to find that out, and the
    nested scans multiply those passes."""
    same = member_value == member_value  # True (False only for NaN, where the select still keeps the leaf)
    return jax.tree_util.tree_map(lambda x: jnp.where(same | ~same, x, x), tree)


# --------------------------------------------------------------------------------------------------------
# Polynomial sine, cosine and arcsine.

# pi/2 = _P1 + _P2 + _P3 (float32-exact leading parts: n * _P1 is exact for |n| < 2^16)
_P1, _P2, _P3 = 1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8
# float64: fdlibm's 33-bit split (n * _D1 exact for |n| < 2^20)
_D1, _D2 = 1.57079632673412561417e+00, 6.07710050650619224932e-11

_SIN32 = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS32 = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)
_SIN64 = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
          -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS64 = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
          2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)


_ASIN32 = (4.2163199048e-2, 2.4181311049e-2, 4.5470025998e-2, 7.4953002686e-2, 1.6666752422e-1)


def _horner(coeffs, z):
    acc = coeffs[0]
    for c in coeffs[1:]:
        acc = acc * z + c
    return acc


def sincos(x):
    """``(sin x, cos x)`` of an array of angles x rad, any shape; float32 or float64 (module docstring)."""
    x = jnp.asarray(x)
    wide = x.dtype == jnp.float64
    n = jnp.round(x * (2.0 / jnp.pi))
    if wide:
        r = (x - n * _D1) - n * _D2
        sin_c, cos_c = _SIN64, _COS64
    else:
        r = ((x - n * _P1) - n * _P2) - n * _P3
        sin_c, cos_c = _SIN32, _COS32
    z = r * r
    s = r + r * z * _horner(sin_c, z)
    c = 1.0 - 0.5 * z + z * z * _horner(cos_c, z)
    q = n.astype(jnp.int32)
    swap = (q & 1) == 1
    sin_x = jnp.where(swap, c, s)
    cos_x = jnp.where(swap, s, c)
    sin_x = jnp.where((q & 2) == 2, -sin_x, sin_x)
    cos_x = jnp.where(((q + 1) & 2) == 2, -cos_x, cos_x)
    return sin_x, cos_x


def arcsin(x):
    """``asin x`` rad of an array x in [-1, 1] (module docstring); outside it NaN, as ``jnp.arcsin``."""
    x = jnp.asarray(x)
    if x.dtype == jnp.float64:
        return jnp.arcsin(x)
    a = jnp.abs(x)
    big = a > 0.5
    z = jnp.where(big, 0.5 * (1.0 - a), a * a)
    r = jnp.where(big, jnp.sqrt(z), a)
    p = r + r * z * _horner(_ASIN32, z)
    out = jnp.where(big, (jnp.pi / 2) - 2.0 * p, p)
    out = jnp.where(a > 1.0, jnp.nan, out)
    return jnp.where(x < 0, -out, out)
