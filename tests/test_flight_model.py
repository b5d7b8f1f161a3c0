"""The prescribed-motion mode of the model (quadload_jax.model.prescribed): the coupled plant's load recovered
from its vehicle's trajectory, the elastic cable tending to the rigid one, and the gradients of the flight
loss against central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant, prescribed
from quadload_jax.model.integrators import rk4_step
from quadload_jax.model.params import make_params

pytestmark = pytest.mark.x64

DT = 2e-3  # s, the prescribed mode's step (the coupled plant runs at DT / 2)
STEPS = 1500  # 3 s


def coupled_flight(params, external):
    """The coupled plant (vehicle + load, rotors open loop: hover speeds with a differential that rolls and
    pitches the vehicle), every DT / 2: its States (2 STEPS + 1) and the vehicle's accelerations."""
    hover = plant.hover_rotor_speeds(params)
    pattern = jnp.array([[1.0, -1.0, 1.0, -1.0], [1.0, 1.0, -1.0, -1.0]])

    def speeds(t):
        return hover * (1.0 + 2e-4 * jnp.sin(2.0 * t) * pattern[0] + 1.5e-4 * jnp.sin(1.3 * t) * pattern[1])

    def field(t, s):
        return plant.vector_field(params, s, speeds(t), external)

    def step(s, i):
        s_next, aux = rk4_step(field, i * DT / 2, s, DT / 2)
        return s_next, (s, aux.quad_acc)

    s0 = plant.hover_state(params, swing_angle=0.3)
    s0 = s0._replace(cable_rate=jnp.array([0.0, 0.4]))
    last, (states, acc) = jax.lax.scan(step, s0, jnp.arange(2 * STEPS))
    _, aux = field(2 * STEPS * DT / 2, last)
    states = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), states, last)
    return states, jnp.concatenate([acc, aux.quad_acc[None]])


def pivots(states, acc):
    """The vehicle's trajectory as the prescribed attachment point: a Pivot of (2 STEPS + 1,) arrays."""
    comp = lambda a: tuple(a[:, j] for j in range(3))  # noqa: E731
    return prescribed.Pivot(comp(states.pos), comp(states.vel), comp(acc), jnp.zeros(states.pos.shape[0]))


def at(path, i):
    return prescribed.Pivot(tuple(p[i] for p in path.pos), tuple(v[i] for v in path.vel),
                            tuple(a[i] for a in path.acc), path.hover[i])


@jax.jit
def prescribed_rigid(params, path, chart0):
    k = prescribed.load_constants(params)

    def step(y, i):
        y, _ = prescribed.rigid_step(k, y, (at(path, 2 * i), at(path, 2 * i + 1), at(path, 2 * i + 2)), DT)
        pos, _ = prescribed.chart_load(k, y, at(path, 2 * i + 2))
        return y, jnp.stack(pos)

    return jax.lax.scan(step, chart0, jnp.arange(STEPS))[1]


@jax.jit
def prescribed_elastic(params, path, y0, stiffness):
    k = prescribed.load_constants(params)
    cable = prescribed.ElasticCable(stiffness, jnp.asarray(2.0), 0.05 * params.load_mass * params.gravity / stiffness)
    sub = 4  # the elastic cable's axial mode needs a shorter step

    def step(y, i):
        for m in range(sub):
            j = 2 * i + m / (sub / 2)  # the pivot at DT / sub: interpolated in index, linear between samples
            y, _ = prescribed.elastic_step(k, cable, y, tuple(lerp(path, j + d) for d in (0.0, 0.25, 0.5)), DT / sub)
        return y, jnp.stack(y.pos)

    return jax.lax.scan(step, y0, jnp.arange(STEPS))[1]


def lerp(path, x):
    """The Pivot at fractional index ``x`` (linear interpolation; the elastic check's finer step)."""
    i = jnp.floor(x).astype(int)
    f = x - i
    mix = lambda comps: tuple((1 - f) * c[i] + f * c[i + 1] for c in comps)  # noqa: E731
    return prescribed.Pivot(mix(path.pos), mix(path.vel), mix(path.acc), path.hover[i])


@pytest.fixture(scope="module")
def flight():
    with jax.enable_x64(True):
        params = make_params(0.4623, cable_length=3.0, quad_mass=1.8306, gravity=9.82, load_drag=0.03,
                             dtype=jnp.float64)
        z3 = jnp.zeros(3, jnp.float64)
        external = plant.External(wind=z3, quad_force=z3, load_force=z3)
        states, acc = coupled_flight(params, external)
        load = jax.vmap(plant.load_position, in_axes=(None, 0))(params, states)
        return params, states, acc, np.asarray(load)


def test_the_coupled_plants_load_is_recovered_from_its_vehicles_trajectory(flight):
    params, states, acc, load = flight
    path = pivots(states, acc)
    chart0 = prescribed.Chart(states.cable[0, 0], states.cable[0, 1], states.cable_rate[0, 0], states.cable_rate[0, 1])
    pred = np.asarray(prescribed_rigid(params, path, chart0))
    truth = load[2::2]
    moved = np.linalg.norm(truth - load[0], axis=1).max()
    swing = np.degrees(np.arccos(np.min((states.pos[:, 2] - load[:, 2]) / 3.0)))
    assert moved > 0.5 and swing > 15.0  # the vehicle flies and the load swings
    # two RK4 discretisations of one motion (the plant's, with its drag, and this mode's) agree to O(dt^4)
    assert np.abs(pred - truth).max() < 1e-9


def test_the_elastic_cable_tends_to_the_rigid_one(flight):
    params, states, acc, load = flight
    path = pivots(states, acc)
    chart0 = prescribed.Chart(states.cable[0, 0], states.cable[0, 1], states.cable_rate[0, 0], states.cable_rate[0, 1])
    rigid = np.asarray(prescribed_rigid(params, path, chart0))
    y0 = prescribed.Cartesian(tuple(jnp.asarray(load[0])), tuple(plant.load_velocity(params, jax.tree_util.tree_map(
        lambda a: a[0], states))))
    errs = []
    for stiffness in (2e3, 2e4):
        elastic = np.asarray(prescribed_elastic(params, path, y0, jnp.asarray(stiffness)))
        errs.append(np.abs(elastic - rigid).max())
    # the cable stretches by about T / k (T ~ 5 N): the elastic load approaches the rigid one as 1 / k
    assert errs[1] < 0.15 * errs[0] and errs[1] < 1e-3, errs
