"""Physics of the plant: equilibria, invariants, conservation, pendulum frequency, RK4 order.

Precision checks (equilibria to 1e-9, conservation to 1e-8, RK4's order) run in float64 (``x64``); the
algebraic identities and the pendulum period run in the float32 default with float32 tolerances."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.model.integrators import rk4_step
from quadload_jax.model.params import DEFAULT_TOTAL_THRUST, default_rotor_speed_max, lift_limit, make_params, max_liftable_load
from quadload_jax.model.rotors import inputs_to_rotor_forces, mix, rotor_forces_to_inputs, rotor_speeds_to_inputs

F64 = jnp.float64


def integrate(params, state, rotor_speeds, dt, n, rotor_fn=None):
    """Open-loop RK4 (rotor speeds constant or a function of t); returns the state after each step."""

    def f(t, y):
        w = rotor_speeds if rotor_fn is None else rotor_fn(t)
        return plant.vector_field(params, y, w)

    def step(carry, i):
        y = carry
        y, aux = rk4_step(f, i * dt, y, dt)
        return y, (y, aux.cable_tension)

    @jax.jit
    def run(y0):
        return jax.lax.scan(step, y0, jnp.arange(n, dtype=y0.pos.dtype))

    return run(state)


def random_state(key, length=0.5):
    ks = jax.random.split(key, 6)
    ang = jax.random.uniform(ks[0], (2,), F64, 0, 0.7)
    r, s = length * jnp.sin(ang[0]) * jnp.cos(ang[1]), length * jnp.sin(ang[0]) * jnp.sin(ang[1])
    return plant.State(
        pos=jax.random.normal(ks[1], (3,), F64),
        vel=jax.random.normal(ks[2], (3,), F64),
        euler=jax.random.uniform(ks[3], (3,), F64, -0.5, 0.5),
        body_rates=jax.random.normal(ks[4], (3,), F64),
        cable=jnp.stack([r, s]),
        cable_rate=0.5 * jax.random.normal(ks[5], (2,), F64),
    )


def test_defaults_match_table1():
    p = make_params()
    assert float(p.quad_mass) == 1.0 and float(p.cable_length) == 0.5
    np.testing.assert_allclose(p.inertia, [7.5e-3, 7.5e-3, 1.3e-2])
    # max total thrust (m_q + M_max) g = 15.696 N  ->  w_max ~ 354 rad/s
    assert DEFAULT_TOTAL_THRUST == pytest.approx(1.6 * 9.81, rel=1e-15)
    assert abs(default_rotor_speed_max() - 354.07) < 0.01
    assert lift_limit() == pytest.approx(0.6, abs=1e-12)  # float64 from the options: exactly M_max
    assert abs(float(max_liftable_load(p)) - 0.6) < 1e-6  # float32 leaves: within rounding


def test_bad_params_are_refused():
    for kw in ({"load_mass": 0.0}, {"load_mass": float("nan")}, {"cable_length": -1.0}, {"inertia": (1, 1)}):
        with pytest.raises(ValueError):
            make_params(**kw)


def test_mixer_round_trip_and_clipping():
    p = make_params()
    u = jnp.array([12.0, 0.3, -0.2, 0.01])
    np.testing.assert_allclose(rotor_forces_to_inputs(p, inputs_to_rotor_forces(p, u)), u, rtol=1e-5)
    w, sat = mix(p, u)
    assert not bool(sat)
    np.testing.assert_allclose(rotor_speeds_to_inputs(p, w), u, rtol=1e-5)
    w, sat = mix(p, jnp.array([30.0, 0.0, 0.0, 0.0]))  # beyond 15.7 N
    assert bool(sat) and np.allclose(w, float(p.rotor_speed_max))
    w, sat = mix(p, jnp.array([1.0, 5.0, 0.0, 0.0]))  # would need a negative rotor thrust
    assert bool(sat) and float(jnp.min(w)) == 0.0


def test_euler_rate_maps_are_inverse():
    e = jnp.array([0.3, -0.4, 1.2])
    w = jnp.array([0.1, -2.0, 0.7])
    np.testing.assert_allclose(plant.body_rates_from_euler_rates(e, plant.euler_rates(e, w)), w, rtol=1e-5)


def test_rotation_matrix_matches_thrust_direction():
    e = jnp.array([0.3, -0.4, 1.2])
    np.testing.assert_allclose(plant.rotation_matrix(e)[:, 2], plant.thrust_direction(e), rtol=1e-6)
    r = plant.rotation_matrix(e)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)


@pytest.mark.x64
def test_hover_equilibrium_stays_put():
    p = make_params(0.3, dtype=F64)
    s0 = plant.hover_state(p)
    d, aux = plant.vector_field(p, s0, plant.hover_rotor_speeds(p))
    for leaf in jax.tree_util.tree_leaves(d):
        np.testing.assert_allclose(leaf, 0.0, atol=1e-12)
    assert abs(float(aux.cable_tension) - 0.3 * 9.81) < 1e-12
    final, (traj, tension) = integrate(p, s0, plant.hover_rotor_speeds(p), 1e-3, 5000)
    assert float(jnp.max(jnp.abs(traj.pos - s0.pos))) < 1e-9
    assert float(jnp.max(jnp.abs(traj.cable))) < 1e-9


@pytest.mark.x64
@pytest.mark.parametrize("seed", range(5))
def test_centre_of_mass_acceleration(seed):
    """(m_q a_q + m_L a_L) / M = (thrust_world + total gravity) / M on random states; a_L from the state
    derivative by differentiating the load velocity along the flow (independent of the tension formula)."""
    p = make_params(0.37, dtype=F64)
    st = random_state(jax.random.PRNGKey(seed))
    w = jnp.array([300.0, 320.0, 290.0, 310.0], F64) + 10 * seed
    d, aux = plant.vector_field(p, st, w)
    _, load_acc = jax.jvp(lambda y: plant.load_velocity(p, y), (st,), (d,))
    total = p.quad_mass + p.load_mass
    com_acc = (p.quad_mass * d.vel + p.load_mass * load_acc) / total
    expected = (aux.thrust_world + jnp.array([0, 0, -total * p.gravity])) / total
    np.testing.assert_allclose(com_acc, expected, atol=1e-11)
    np.testing.assert_allclose(load_acc, aux.load_acc, atol=1e-11)
    # Cable force on the load is along the cable: m_L (a_L + g e_z) = -T d / L.
    dvec, _, _ = plant.cable_vector(p, st)
    np.testing.assert_allclose(
        p.load_mass * (load_acc + jnp.array([0, 0, p.gravity])), -aux.cable_tension * dvec / p.cable_length, atol=1e-11
    )


@pytest.mark.x64
@pytest.mark.parametrize("seed", range(3))
def test_chart_kinematics_and_cable_constraint(seed):
    """The (r, s) chart is the cable vector d = (r, s, -zeta): along the flow, d/dt of the load position is
    the load velocity the plant reports (the z row of d_dot), and the relative acceleration satisfies the
    constraint differentiated twice, d.(a_L - a_q) + |d_dot|^2 = 0, which only the right tension gives."""
    p = make_params(0.37, dtype=F64)
    st = random_state(jax.random.PRNGKey(100 + seed))
    w = jnp.array([300.0, 320.0, 290.0, 310.0], F64) + 10 * seed
    d, aux = plant.vector_field(p, st, w)
    _, lp_dot = jax.jvp(lambda y: plant.load_position(p, y), (st,), (d,))
    np.testing.assert_allclose(lp_dot, plant.load_velocity(p, st), atol=1e-12)
    dvec, d_dot, _ = plant.cable_vector(p, st)
    residual = jnp.dot(dvec, aux.load_acc - aux.quad_acc) + jnp.sum(d_dot**2)
    assert abs(float(residual)) < 1e-11, float(residual)
    assert abs(float(jnp.sum(d_dot**2))) > 0.01  # a moving cable: the rate term matters


@pytest.mark.x64
def test_free_swing_moves_centre_of_mass_uniformly_and_keeps_cable_taut():
    """Level vehicle, equal rotors giving (m_q + m_L) g, load released 25 deg off the vertical with a
    sideways rate (a conical swing): no net external force, so the centre of mass of vehicle and load moves
    on a straight line at its initial velocity while the vehicle itself swings about it, and the tension
    stays positive."""
    p = make_params(0.2, dtype=F64)
    s0 = plant.hover_state(p, swing_angle=math.radians(25))._replace(cable_rate=jnp.array([0.0, 0.4], F64))
    dt, n = 1e-3, 3000
    final, (traj, tension) = integrate(p, s0, plant.hover_rotor_speeds(p), dt, n)
    total = p.quad_mass + p.load_mass
    com = lambda y: (p.quad_mass * y.pos + p.load_mass * plant.load_position(p, y)) / total  # noqa: E731
    com_vel = (p.quad_mass * s0.vel + p.load_mass * plant.load_velocity(p, s0)) / total
    t = dt * jnp.arange(1, n + 1, dtype=F64)
    drift = jax.vmap(com)(traj) - (com(s0) + t[:, None] * com_vel)
    assert float(jnp.max(jnp.abs(drift))) < 1e-9
    assert float(jnp.max(jnp.abs(traj.euler))) < 1e-12  # no torque: the vehicle stays level
    assert float(jnp.ptp(traj.pos[:, 0])) > 0.02 and float(jnp.ptp(traj.pos[:, 1])) > 0.005  # it does move
    assert float(jnp.min(tension)) > 0


@pytest.mark.x64
def test_energy_conserved_with_rotors_off():
    """Rotors off: free fall + swing + tumble; relative energy drift <= 1e-8 over 10 s at 1 ms."""
    p = make_params(0.3, dtype=F64)
    s0 = plant.hover_state(p, swing_angle=math.radians(30))._replace(
        body_rates=jnp.array([0.5, -1.0, 2.0], F64), cable_rate=jnp.array([0.3, 0.4], F64),
        vel=jnp.array([0.2, 0.0, 1.0], F64))
    final, (traj, tension) = integrate(p, s0, jnp.zeros(4, F64), 1e-3, 10000)
    e = jax.vmap(lambda y: plant.total_energy(p, y))(traj)
    e0 = plant.total_energy(p, s0)
    drift = float(jnp.max(jnp.abs(e - e0)) / jnp.abs(e0))
    assert drift <= 1e-8, drift
    # the internal (swing) energy, a much smaller scale, is conserved too
    total = p.quad_mass + p.load_mass
    def internal(y):
        v_com = (p.quad_mass * y.vel + p.load_mass * plant.load_velocity(p, y)) / total
        z_com = (p.quad_mass * y.pos[2] + p.load_mass * plant.load_position(p, y)[2]) / total
        return plant.total_energy(p, y) - 0.5 * total * jnp.sum(v_com**2) - total * p.gravity * z_com
    ei = jax.vmap(internal)(traj)
    assert float(jnp.max(jnp.abs(ei - internal(s0))) / internal(s0)) <= 1e-8


def test_small_swing_pendulum_frequency():
    """Constant thrust (m_q + m_L) g, level vehicle: the swing frequency is sqrt(M/m_q g/L) within 1 %."""
    m_l = 0.3
    p = make_params(m_l)
    s0 = plant.hover_state(p, swing_angle=math.radians(0.5))
    dt, n = 1e-3, 12000
    final, (traj, _) = integrate(p, s0, plant.hover_rotor_speeds(p), dt, n)
    r = np.asarray(traj.cable[:, 0])
    t = dt * np.arange(1, n + 1)
    i = np.where((r[:-1] > 0) & (r[1:] <= 0))[0]
    crossings = t[i] + dt * r[i] / (r[i] - r[i + 1])  # linear interpolation
    period = np.mean(np.diff(crossings))
    expected = 2 * math.pi / math.sqrt((1.0 + m_l) / 1.0 * 9.81 / 0.5)
    assert abs(period - expected) / expected < 0.01, (period, expected)
    assert abs(expected - 1.244) < 1e-3  # docs/model.md, 'Equations of motion'


@pytest.mark.x64
def test_rk4_order_four():
    p = make_params(0.3, dtype=F64)
    s0 = plant.hover_state(p, swing_angle=math.radians(40))._replace(body_rates=jnp.array([0.1, -0.05, 0.3], F64))
    base = plant.hover_rotor_speeds(p)
    rotor_fn = lambda t: base * (1.0 + 0.02 * jnp.sin(3 * t) + 1e-3 * jnp.array([jnp.sin(3 * t), jnp.cos(2 * t), -jnp.sin(t), 0.0]))
    horizon = 1.0

    def final(dt):
        n = int(round(horizon / dt))
        y, _ = integrate(p, s0, None, dt, n, rotor_fn)
        return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(y)])

    ref = final(horizon / 1280)
    dts = [horizon / 20, horizon / 40, horizon / 80]
    errs = [np.linalg.norm(final(dt) - ref) for dt in dts]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.4)), (errs, orders)
