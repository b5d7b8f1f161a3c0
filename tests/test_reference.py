"""The JAX plant against an independent NumPy/SciPy model (Cartesian load, Lagrange multiplier, quaternion
attitude, solve_ivp DOP853 at 1e-12) under a prescribed open-loop rotor input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.integrators import rk4_step
from quadload_jax.model.params import make_params

from reference_model import default_params, simulate_reference

pytestmark = pytest.mark.x64  # agreement to 1e-6 with a float64 reference needs float64

TOL = 1e-6
F64 = jnp.float64


@pytest.mark.parametrize("load_mass,swing_deg", [(0.3, 15.0), (0.05, -30.0), (0.5, 5.0)])
def test_plant_matches_lagrange_multiplier_reference(load_mass, swing_deg):
    p = make_params(load_mass, dtype=F64)
    ref_params = default_params()
    ref_params["load_mass"] = load_mass
    hover = float(plant.hover_rotor_speeds(p)[0])

    def rotor_speeds(t, xp=np):
        return hover * (1.0 + 0.03 * xp.sin(2.0 * t) + 2e-4 * xp.stack(
            [xp.sin(3 * t), xp.cos(2 * t), -xp.sin(1.5 * t), 0.5 * xp.cos(t)]))

    a = math.radians(swing_deg)
    euler0 = np.array([0.05, -0.03, 0.2])
    rates0 = np.array([0.02, 0.03, -0.1])
    cable0 = np.array([0.5 * math.sin(a) * 0.8, 0.5 * math.sin(a) * 0.6])
    cable_rate0 = np.array([0.05, -0.1])
    s0 = plant.State(pos=jnp.array([0.1, -0.2, 1.5]), vel=jnp.array([0.2, 0.1, -0.1]), euler=jnp.array(euler0),
                     body_rates=jnp.array(rates0), cable=jnp.array(cable0), cable_rate=jnp.array(cable_rate0))
    init = dict(quad_pos=np.asarray(s0.pos), quad_vel=np.asarray(s0.vel), euler=euler0, body_rates=rates0,
                load_pos=np.asarray(plant.load_position(p, s0)), load_vel=np.asarray(plant.load_velocity(p, s0)))

    dt, horizon = 1e-3, 3.0
    n = int(round(horizon / dt))
    every = 100

    def f(t, y):
        return plant.vector_field(p, y, rotor_speeds(t, jnp))

    @jax.jit
    def run(y0):
        def step(y, i):
            y_next, aux = rk4_step(f, i * dt, y, dt)
            return y_next, (y, aux.cable_tension)
        return jax.lax.scan(step, y0, jnp.arange(n + 1, dtype=F64))

    _, (traj, tension) = run(s0)
    idx = np.arange(0, n + 1, every)
    t_eval = idx * dt
    ref = simulate_reference(ref_params, init, rotor_speeds, t_eval)
    sel = lambda x: np.asarray(x)[idx]  # noqa: E731
    lp = jax.vmap(lambda y: plant.load_position(p, y))(traj)
    lv = jax.vmap(lambda y: plant.load_velocity(p, y))(traj)
    assert np.max(np.abs(ref["constraint_error"])) < 1e-9
    for name, ours, theirs in [
        ("quad_pos", sel(traj.pos), ref["quad_pos"]),
        ("quad_vel", sel(traj.vel), ref["quad_vel"]),
        ("euler", sel(traj.euler), ref["euler"]),
        ("body_rates", sel(traj.body_rates), ref["body_rates"]),
        ("load_pos", sel(lp), ref["load_pos"]),
        ("load_vel", sel(lv), ref["load_vel"]),
        ("cable_tension", sel(tension), ref["cable_tension"]),
    ]:
        err = np.max(np.abs(ours - theirs))
        assert err <= TOL, f"{name}: max abs difference {err:.3g}"
    # the motion is not trivial
    assert np.ptp(ref["load_pos"][:, 0]) > 0.05
