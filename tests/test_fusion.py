"""quadload_jax.fusion.computed_once: exact in value and derivative, and effective on the compiled program
(XLA computes a marked value once instead of in every fused consumer; this depends on XLA's fusion rules,
so it is checked on the optimised HLO of one RK4 step of the vector field)."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import fusion, integrators, plant
from quadload_jax.batch import batch_params
from quadload_jax.integrators import rk4_step
from quadload_jax.params import make_params


def test_computed_once_is_the_identity_in_value_and_derivative():
    x = jnp.asarray([0.0, -0.0, 1e-30, -3.5, 7e20, 1.0 / 3.0], jnp.float32)
    y = fusion.computed_once(x)
    np.testing.assert_array_equal(np.asarray(y).view(np.uint32), np.asarray(x).view(np.uint32))  # bit for bit
    g = jax.grad(lambda v: jnp.sum(fusion.computed_once(v) * jnp.arange(6.0)))(x)
    np.testing.assert_array_equal(np.asarray(g), np.arange(6.0))
    tree = {"a": x, "b": (x[:2],)}
    assert jax.tree_util.tree_structure(fusion.computed_once(tree)) == jax.tree_util.tree_structure(tree)
    assert np.isnan(float(fusion.computed_once(jnp.asarray(jnp.inf))))  # non-finite stays non-finite


def _op_counts() -> dict:
    """Counts of sine and cosine instructions in the compiled, vmapped RK4 step of the vector field."""
    p = batch_params(make_params(0.3), load_mass=jnp.linspace(0.1, 0.5, 64))
    s = jax.vmap(plant.hover_state)(p)
    s = s._replace(euler=s.euler + jnp.asarray([0.01, -0.02, 0.3]))
    w = jax.vmap(plant.hover_rotor_speeds)(p)

    def step(pp, ss, ww):
        return rk4_step(lambda t, y: plant.vector_field(pp, y, ww), 0.0, ss, 1e-3)[0]

    text = jax.jit(jax.vmap(step)).lower(p, s, w).compile().as_text()
    ops = re.findall(r"= \S+ (sine|cosine)\(", text)
    return {k: ops.count(k) for k in ("sine", "cosine")}


def test_the_attitude_trig_is_computed_once_per_rk4_stage(monkeypatch):
    """One sine and one cosine instruction per RK4 stage (each over the three angles); without the marks XLA
    copies them into their consumers (12 each measured with XLA in jax 0.10), so this test can fail."""
    assert _op_counts() == {"sine": 4, "cosine": 4}
    monkeypatch.setattr(plant, "computed_once", lambda x: x)
    monkeypatch.setattr(integrators, "computed_once", lambda x: x)
    unmarked = _op_counts()
    if unmarked["sine"] <= 4:
        pytest.skip(f"this XLA no longer duplicates the unmarked trig ({unmarked}): the marks may be removable")
    assert unmarked["sine"] > 4 and unmarked["cosine"] > 4
