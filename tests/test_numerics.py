"""quadload_jax.numerics.computed_once: exact in value and derivative, and effective on the compiled program
(XLA computes a marked value once instead of in every fused consumer; this depends on XLA's fusion rules,
so it is checked on the optimised HLO of one RK4 step of the vector field)."""

from __future__ import annotations

import re
import unittest.mock as mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import numerics
from quadload_jax.model import integrators
from quadload_jax.model import dynamics, plant
from quadload_jax.simulation.batch import batch_params
from quadload_jax.model.integrators import rk4_step
from quadload_jax.model.params import make_params


def test_computed_once_is_the_identity_in_value_and_derivative():
    x = jnp.asarray([0.0, -0.0, 1e-30, -3.5, 7e20, 1.0 / 3.0], jnp.float32)
    y = numerics.computed_once(x)
    np.testing.assert_array_equal(np.asarray(y).view(np.uint32), np.asarray(x).view(np.uint32))  # bit for bit
    g = jax.grad(lambda v: jnp.sum(numerics.computed_once(v) * jnp.arange(6.0)))(x)
    np.testing.assert_array_equal(np.asarray(g), np.arange(6.0))
    tree = {"a": x, "b": (x[:2],)}
    assert jax.tree_util.tree_structure(numerics.computed_once(tree)) == jax.tree_util.tree_structure(tree)
    assert np.isnan(float(numerics.computed_once(jnp.asarray(jnp.inf))))  # non-finite stays non-finite


def _batch():
    """64 hovering members (load masses 0.1-0.5 kg), tilted and yawed off the hover: (params, state, rotor
    speeds), batched."""
    p = batch_params(make_params(0.3), load_mass=jnp.linspace(0.1, 0.5, 64))
    s = jax.vmap(plant.hover_state)(p)
    s = s._replace(euler=s.euler + jnp.asarray([0.01, -0.02, 0.3]))
    return p, s, jax.vmap(plant.hover_rotor_speeds)(p)


def _op_counts() -> dict:
    """Counts of sine, cosine and round instructions in the compiled, vmapped RK4 step of the vector field."""
    p, s, w = _batch()

    def step(pp, ss, ww):
        return rk4_step(lambda t, y: plant.vector_field(pp, y, ww), 0.0, ss, 1e-3)[0]

    text = jax.jit(jax.vmap(step)).lower(p, s, w).compile().as_text()
    ops = re.findall(r"= \S+ (sine|cosine|round-nearest-even)\(", text)
    return {"sine": ops.count("sine"), "cosine": ops.count("cosine"), "round": ops.count("round-nearest-even")}


def test_the_attitude_trig_is_computed_once_per_rk4_stage(monkeypatch):
    """The attitude's polynomial sines and cosines (one range reduction, a ``round``, per angle and output:
    :func:`quadload_jax.numerics.sincos`) are computed once per RK4 stage and shared by their readers: at most
    8 reductions per stage in the compiled step (measured 32 for 4 stages with XLA in jax 0.10, no XLA sine or
    cosine at all), fewer than without the marks (36), so this test can fail."""
    marked = _op_counts()
    assert marked["sine"] == 0 and marked["cosine"] == 0
    assert marked["round"] <= 32
    for module in (dynamics, plant, integrators):
        monkeypatch.setattr(module, "computed_once", lambda x: x)
    unmarked = _op_counts()
    if unmarked["round"] <= marked["round"]:
        pytest.skip(f"this XLA no longer duplicates the unmarked trig ({unmarked}): the marks may be removable")
    assert unmarked["round"] > marked["round"]


def _two_rk4_steps(p, s, w):
    """Two 1 ms RK4 steps of the vector field from state ``s`` with rotor speeds ``w`` (one member)."""
    y = s
    for _ in range(2):
        y = rk4_step(lambda t, yy: plant.vector_field(p, yy, w), 0.0, y, 1e-3)[0]
    return y


def _tangent_multiplies(mark) -> int:
    """Multiply instructions in the compiled forward-mode derivative (d/d load_mass, vmapped over 64 members)
    of two RK4 steps of the vector field, with ``mark`` as the sharing device."""
    p1 = make_params(0.3)
    p, s, w = _batch()

    def steps(m, ss, ww):
        return _two_rk4_steps(p1._replace(load_mass=m), ss, ww)

    def value_and_tangent(m, ss, ww):
        return jax.jvp(lambda mm: steps(mm, ss, ww), (m,), (jnp.ones_like(m),))

    with mock.patch.object(plant, "computed_once", mark), mock.patch.object(integrators, "computed_once", mark):
        text = jax.jit(jax.vmap(value_and_tangent)).lower(p.load_mass, s, w).compile().as_text()
    return len(re.findall(r"= \S+ multiply\(", text))


@pytest.mark.slow  # CI time (29 s); the primal's guard above runs by default
def test_the_tangents_of_marked_values_are_computed_once_too():
    """Forward mode (jacfwd: tuning, the FD checks) through marked values: the tangent is marked as well. With
    the default divide rule (``dv / y - v dy / y**2``, ending in a cheap add that XLA copies into every consumer)
    the derivative program of the rollout grew ~8x (23.5 MB of HLO, a minute to compile, measured)."""
    def default_rule(x):
        return jax.tree_util.tree_map(lambda v: v / (1.0 + 0.0 * v), x)

    marked, unmarked = _tangent_multiplies(numerics.computed_once), _tangent_multiplies(default_rule)
    assert marked < 0.5 * unmarked, (marked, unmarked)


def _two_steps_jacobian(jac):
    """``jac`` (jax.jacfwd or numerics.jacfwd) of two RK4 steps of the vector field of 64 members with respect to
    (load mass, cable length) shared by the batch: (Jacobian of the final states, optimised HLO)."""
    p, s, w = _batch()

    def final(theta):
        pp = p._replace(load_mass=p.load_mass * theta[0], cable_length=p.cable_length * theta[1])
        return jax.vmap(_two_rk4_steps)(pp, s, w)

    f = jax.jit(jac(final))
    theta = jnp.ones(2, p.load_mass.dtype)
    return f(theta), f.lower(theta).compile().as_text()


def test_jacfwd_keeps_the_tangent_marks_for_a_batch_of_directions():
    """jax.jacfwd batches the tangents over its directions, the primal unbatched: XLA turns the tangent's divide
    by the broadcast primal one into a cheap multiply (the fast rollout's forward-mode gradient cost 3x what it
    does now, measured).  numerics.jacfwd keeps them divides of the tangents' own (directions, members) shape, with
    the same Jacobian; outside it the marks are the transposable ones (reverse mode works)."""
    jac_plain, text_plain = _two_steps_jacobian(jax.jacfwd)
    jac_marked, text_marked = _two_steps_jacobian(numerics.jacfwd)
    batched = r"= f\d\d\[2,64[,\]]\S* divide\("
    n_marked, n_plain = len(re.findall(batched, text_marked)), len(re.findall(batched, text_plain))
    assert n_marked >= 20, (n_marked, n_plain)  # the stage derivatives, both steps (30 measured)
    if n_plain >= n_marked // 2:
        pytest.skip(f"this XLA keeps the broadcast tangent divides ({n_plain}): numerics.jacfwd may be unneeded")
    for a, b in zip(jax.tree_util.tree_leaves(jac_plain), jax.tree_util.tree_leaves(jac_marked)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-9)
    assert not numerics._batched_tangents()  # the switch is back off after the trace
    g = jax.grad(lambda v: jnp.sum(numerics.computed_once(v) ** 2))(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(g), 2 * np.arange(3.0))
