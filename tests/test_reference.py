"""The JAX plant against an independent NumPy/SciPy model (Cartesian load, Lagrange multiplier, quaternion
attitude, solve_ivp DOP853 at 1e-12) under a prescribed open-loop rotor input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.model.integrators import rk4_step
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


def _replay(ref_params, init, speeds, dt):
    """The independent model driven by rotor speeds held over each physics step (one solve_ivp per step):
    the vehicle and load states at the steps' starts."""
    from scipy.integrate import solve_ivp

    from reference_model import _rhs, euler_zyx_to_quat, quat_to_euler_zyx

    s = np.concatenate([init["quad_pos"], init["quad_vel"], euler_zyx_to_quat(*init["euler"]), init["body_rates"],
                        init["load_pos"], init["load_vel"]]).astype(float)
    out = [s]
    for k, w in enumerate(speeds[:-1]):
        sol = solve_ivp(_rhs, (k * dt, (k + 1) * dt), s, method="DOP853", rtol=1e-12, atol=1e-12,
                        args=(ref_params, lambda t, w=w: w))
        s = sol.y[:, -1]
        out.append(s)
    out = np.asarray(out)
    q = out[:, 6:10] / np.linalg.norm(out[:, 6:10], axis=1, keepdims=True)
    return dict(quad_pos=out[:, 0:3], quad_vel=out[:, 3:6], euler=quat_to_euler_zyx(q), body_rates=out[:, 10:13],
                load_pos=out[:, 13:16], load_vel=out[:, 16:19])


@pytest.mark.parametrize("name", ["pd", "mpc"])
def test_closed_loop_matches_the_independent_model_under_its_own_rotor_commands(name):
    """The one loop (scalar state, polynomial trig, the mixer's thrusts as the plant's inputs) against the
    independent model replaying the loop's rotor speeds, held over each step: the trajectories agree to 1e-6
    over 0.6 s of a swinging start (the controllers' commands are the loop's own; the plant is independent)."""
    from quadload_jax.controllers.common import prepared_gains
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.missions.square import square_mission
    from quadload_jax.simulation.rollout import SimConfig, simulate

    load_mass, dt, duration = 0.3, 1e-3, 0.6
    p = make_params(load_mass, dtype=F64)
    ctrl, gains = get_controller(name, dtype=F64)
    gains = prepared_gains(ctrl, gains)
    a = math.radians(20.0)
    s0 = plant.hover_state(p, (0.0, 0.0, 1.5), a, dtype=F64)
    s0 = s0._replace(body_rates=jnp.array([0.05, -0.04, 0.02], F64))
    res = simulate(p, gains, square_mission(dtype=F64), s0, ctrl,
                   SimConfig(dt=dt, duration=duration, log_every=ctrl.control_every))
    log = jax.tree_util.tree_map(np.asarray, res.log)
    assert np.all(np.asarray(res.status) & plant.STATUS_FATAL == 0)
    k = ctrl.control_every
    speeds = np.repeat(log.rotor_speeds, k, axis=0)  # held over the control period
    ref_params = default_params()
    ref_params["load_mass"] = load_mass
    init = dict(quad_pos=np.asarray(s0.pos), quad_vel=np.asarray(s0.vel), euler=np.asarray(s0.euler),
                body_rates=np.asarray(s0.body_rates), load_pos=np.asarray(plant.load_position(p, s0)),
                load_vel=np.asarray(plant.load_velocity(p, s0)))
    ref = _replay(ref_params, init, speeds, dt)
    idx = np.arange(0, len(speeds), k)
    for field, ours in [("quad_pos", log.quad_pos), ("quad_vel", log.quad_vel), ("euler", log.euler),
                        ("body_rates", log.body_rates), ("load_pos", log.load_pos), ("load_vel", log.load_vel)]:
        err = np.max(np.abs(ours - ref[field][idx]))
        assert err <= TOL, f"{field}: max abs difference {err:.3g}"
    assert np.ptp(ref["load_pos"][:, 0]) > 0.02 and np.ptp(log.rotor_speeds) > 1.0  # a real closed-loop motion
