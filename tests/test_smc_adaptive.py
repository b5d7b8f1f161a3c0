"""The adaptive sliding-mode cascade (quadload_jax.controllers.smc_adaptive): the law against a NumPy
restatement of its equations at one state (position surfaces with the integral, Eq. 13 with the estimated
mass, corrected Eq. 12, the filter, the integrals' and the estimate's update with clipping and projection),
the command's closed-form rate against ``jax.jvp`` (the integral's rate included), the closed loop's gradient
against central differences (float64), the estimate converging to the true total mass in a hover, and on the
realistic preset no fatal run and no altitude offset in the square's final hover.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.controllers.common import Controller, Observation
from quadload_jax.controllers.laws import ScalarController, ScalarObservation
from quadload_jax.controllers.registry import get_controller
from quadload_jax.controllers.smc_adaptive import (AdaptiveSMCGains, make_smc_adaptive, mass_bounds,
                                                    smc_adaptive_gains)
from quadload_jax.missions.square import mission_duration, reference, square_mission
from quadload_jax.model import plant
from quadload_jax.model.dynamics import attitude_trig, to_scalars
from quadload_jax.model.params import make_params
from quadload_jax.presets import build, preset
from quadload_jax.simulation.records import Conditions
from quadload_jax.simulation.rollout import SimConfig, simulate

f64 = jnp.float64


def _tree(tree, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), tree)


def _hover_mission(duration, dtype=None):
    """A reference that stays at (0, 0, 1.5): one edge of zero length, then hover."""
    m = square_mission(directions=((1.0, 0.0, 0.0),), hover_time=duration, dtype=dtype)
    return m._replace(edge_length=jnp.zeros_like(m.edge_length))


def _mass_probe(ctrl: Controller) -> Controller:
    """The same controller, its logged desired yaw replaced by m_hat (the log keeps only the desired Euler
    angles; the hover's yaw reference is 0 and the command is unchanged)."""
    law = ctrl.law

    def apply(g, p, c, obs, ref, dref, dt):
        u, c2, info = law.apply(g, p, c, obs, ref, dref, dt)
        d = info["desired_euler"]
        return u, c2, dict(info, desired_euler=(d[0], d[1], info["mass_estimate"]))

    return ctrl._replace(name=ctrl.name + "-mass-probe", law=ScalarController(law.init, apply))


# --------------------------------------------------------------------------------------------- API


def test_factory_registry_and_gains():
    assert make_smc_adaptive("sat") is make_smc_adaptive("sat")
    assert make_smc_adaptive("tanh") is not make_smc_adaptive("sat")
    ctrl, g = get_controller("smc-adaptive")
    assert ctrl is make_smc_adaptive() and ctrl.name == "smc-adaptive(sat)" and isinstance(g, AdaptiveSMCGains)
    assert float(g.load_mass_estimate) == 0.0 and g.lam_i.shape == (3,)
    with pytest.raises(ValueError, match="6 entries"):
        smc_adaptive_gains(k=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="integral_limit"):
        smc_adaptive_gains(integral_limit=(0.1, 0.0, 0.1))
    with pytest.raises(ValueError, match="adapt_gain"):
        smc_adaptive_gains(adapt_gain=-1.0)
    with pytest.raises(ValueError, match="switching"):
        make_smc_adaptive("signum")


# ------------------------------------------------------------------------- the law at one state


def _numpy_law(g, p, st, accel, c0, t, dt, mission, euler_d_rate):
    """The module docstring's equations restated in NumPy at one state (the command's Euler rates
    ``euler_d_rate`` come from the law: their closed form is checked against jax.jvp separately)."""
    gn = {k: np.asarray(v, float) for k, v in g._asdict().items()}
    grav, mq = float(p.gravity), float(p.quad_mass)
    ix, iy, iz = np.asarray(p.inertia, float)
    arm = float(p.arm_length)
    ref = reference(mission, t)
    pos, vel = np.asarray(st.pos), np.asarray(st.vel)
    phi, theta, _ = np.asarray(st.euler)
    xf, integ, m_hat = np.asarray(c0[:3]), np.asarray(c0[3:6]), float(c0[6])
    sat = lambda s, w: np.clip(s / w, -1.0, 1.0)  # noqa: E731
    e = np.asarray(ref.pos) - pos
    de = np.asarray(ref.vel) - vel
    s_pos = de + gn["lam"][3:] * e + gn["lam_i"] * integ
    a = np.asarray(ref.acc) + gn["lam"][3:] * de + gn["lam_i"] * e + gn["k"][3:] * sat(s_pos, gn["boundary_layer"][3:])
    u1 = max(m_hat * (grav + a[2]) / (math.cos(phi) * math.cos(theta)), 0.1 * m_hat * grav)
    smax = math.sin(float(g.tilt_limit))
    phi_d = math.asin(np.clip(-m_hat * a[1] / u1, -smax, smax))
    theta_d = math.asin(np.clip(m_hat * a[0] / (u1 * math.cos(phi_d)), -smax, smax))
    # Euler rates of the ZYX angles from the body rates
    pr, qr, rr = np.asarray(st.body_rates)
    rates = np.array([pr + math.sin(phi) * math.tan(theta) * qr + math.cos(phi) * math.tan(theta) * rr,
                      math.cos(phi) * qr - math.sin(phi) * rr,
                      (math.sin(phi) * qr + math.cos(phi) * rr) / math.cos(theta)])
    alpha = 1.0 - math.exp(-dt / float(g.rate_filter_tau))
    euler_d_acc = alpha * (euler_d_rate - xf) / dt
    err = np.array([phi_d, theta_d, 0.0]) - np.asarray(st.euler)
    derr = euler_d_rate - rates
    s_att = derr + gn["lam"][:3] * err
    gyro = np.array([(iy - iz) / ix * rates[1] * rates[2], (iz - ix) / iy * rates[0] * rates[2],
                     (ix - iy) / iz * rates[0] * rates[1]])
    ang = gn["k"][:3] * sat(s_att, gn["boundary_layer"][:3]) - gyro + euler_d_acc + gn["lam"][:3] * derr
    u = np.array([u1, ix / arm * ang[0], iy / arm * ang[1], iz * ang[2]])
    integ_new = np.clip(integ + dt * e, -gn["integral_limit"], gn["integral_limit"])
    dz = s_pos[2] - np.clip(s_pos[2], -gn["adapt_dead_zone"], gn["adapt_dead_zone"])
    m_max = 4.0 * float(p.thrust_coeff) * float(p.rotor_speed_max) ** 2 / grav
    rate = gn["adapt_gain"] * dz * (grav + a[2])
    rate = 0.0 if (rate > 0 and u1 >= m_max * grav) else rate  # no growth while the thrust is at its limit
    m_new = np.clip(m_hat + dt * rate, mq, m_max)
    state = np.concatenate([xf + alpha * (euler_d_rate - xf), integ_new, [m_new]])
    return u, state, np.concatenate([s_att, s_pos]), (phi_d, theta_d)


def _state(rng):
    return plant.State(
        pos=jnp.asarray(rng.normal(0, 0.05, 3) + [0.1, 0.0, 1.45], f64),
        vel=jnp.asarray(rng.normal(0, 0.1, 3), f64),
        euler=jnp.asarray(np.r_[rng.normal(0, 0.05, 2), 0.02], f64),
        body_rates=jnp.asarray(rng.normal(0, 0.3, 3), f64),
        cable=jnp.asarray(rng.normal(0, 0.05, 2), f64), cable_rate=jnp.asarray(rng.normal(0, 0.1, 2), f64))


@pytest.mark.x64
def test_the_law_matches_a_numpy_restatement_at_one_state():
    """Command, new state (filter, clipped integrals, projected estimate) and surfaces against NumPy, at a
    state where S_z is outside the dead zone and one integral sits at its limit, pushed outward; in the
    second case the estimate sits at its upper bound with the thrust above the rotors' limit."""
    rng = np.random.default_rng(7)
    mission = square_mission(dtype=f64)
    ctrl, g = get_controller("smc-adaptive", dtype=f64)
    g = g._replace(load_mass_estimate=jnp.asarray(0.2, f64), adapt_dead_zone=jnp.asarray(0.05, f64))
    p = _tree(make_params(0.3), f64)
    ref_fn = lambda tt: reference(mission, tt)  # noqa: E731
    t, dt = 1.3, 1e-3  # accelerating along x: the reference's acceleration is on
    st, accel = _state(rng), jnp.asarray(rng.normal(0, 0.3, 3), f64)
    _, m_max = mass_bounds(p)
    step = jax.jit(lambda c: ctrl.apply(g, p, c, Observation(st, accel), ref_fn, jnp.asarray(t, f64), dt))
    for integ, m_hat in (((0.02, -0.1, 0.05), 1.0), ((0.0, 0.01, -0.02), float(m_max))):
        c0 = jnp.asarray([0.05, -0.03, 0.0, *integ, m_hat], f64)
        cmd, c1, info = step(c0)
        u, state, surfaces, (phi_d, theta_d) = _numpy_law(g, p, st, accel, np.asarray(c0), t, dt, mission,
                                                          np.asarray(info["desired_euler_rate"]))
        assert abs(float(info["surfaces"][5])) > float(g.adapt_dead_zone)  # the estimate adapts
        np.testing.assert_allclose(np.asarray(info["desired_euler"][:2]), [phi_d, theta_d], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cmd), u, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(c1), state, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(np.asarray(info["surfaces"]), surfaces, rtol=1e-10, atol=1e-13)
        assert float(info["mass_estimate"]) == m_hat
        if m_hat < float(m_max):  # below the thrust limit: the estimate moves, the held integral does not
            assert float(c1[6]) > m_hat and float(cmd[0]) < float(m_max * p.gravity) and float(c1[4]) == -0.1
        else:  # at the bound with the thrust above the rotors' limit: held
            assert float(c1[6]) == m_hat and float(cmd[0]) > float(m_max * p.gravity)


@pytest.mark.x64
def test_the_closed_form_rate_of_the_command_equals_its_jvp():
    """The desired roll and pitch rates equal jax.jvp of the command along the motion (velocity, acceleration,
    Euler rates, time) and the integrals' rate e; the vector interface starts the state as documented."""
    rng = np.random.default_rng(3)
    mission = square_mission(dtype=f64)
    ctrl, g = get_controller("smc-adaptive", dtype=f64)
    p = _tree(make_params(0.3), f64)
    ref_fn = lambda tt: reference(mission, tt)  # noqa: E731
    law = ctrl.law

    @jax.jit
    def rates_both_ways(st, accel, c0, t):
        """(closed-form desired Euler rates, their jvp along the motion and the integrals' rate e)."""
        def desired(pos, vel, euler, integ, tt):
            y = to_scalars(st._replace(pos=pos, vel=vel, euler=euler))
            r, dr = jax.jvp(ref_fn, (tt,), (jnp.ones_like(tt),))
            obs = ScalarObservation(y, tuple(accel[i] for i in range(3)), attitude_trig(y))
            _, _, info = law.apply(g, p, law.init(g, p, c0.at[3:6].set(integ)), obs, r, dr, 1e-3)
            return jnp.stack(info["desired_euler"]), jnp.stack(info["desired_euler_rate"])

        e = reference(mission, t).pos - st.pos
        rates = plant.euler_rates(st.euler, st.body_rates)
        (_, closed_form), (jvp_rate, _) = jax.jvp(desired, (st.pos, st.vel, st.euler, c0[3:6], t),
                                                  (st.vel, accel, rates, e, jnp.ones_like(t)))
        return closed_form, jvp_rate

    for t in (1.3, 6.1, 13.9):
        st, accel = _state(rng), jnp.asarray(rng.normal(0, 0.3, 3), f64)
        t = jnp.asarray(t, f64)
        c0 = ctrl.init(g, p, Observation(st, accel), ref_fn, t)
        assert c0.shape == (7,)
        np.testing.assert_array_equal(np.asarray(c0[3:]), [0.0, 0.0, 0.0, float(p.quad_mass)])
        c0 = c0.at[3:6].set(jnp.asarray([0.01, -0.02, 0.03], f64))
        closed_form, jvp_rate = rates_both_ways(st, accel, c0, t)
        np.testing.assert_allclose(np.asarray(closed_form), np.asarray(jvp_rate), rtol=1e-8, atol=1e-10)
        assert np.max(np.abs(np.asarray(closed_form[:2]))) > 1e-4


# --------------------------------------------------------------------------------------- closed loop


@pytest.mark.x64
def test_the_closed_loop_gradient_matches_central_differences():
    """The derivative of (final z + final x + 3 final r) along a direction in (lam_i_z, adapt_gain, lam_x)
    through 1 s of the loop (paper preset, 0.3 kg, float64) against a central difference; one compiled
    jvp gives both (the difference from its primal values)."""
    ctrl, g = get_controller("smc-adaptive", dtype=f64)
    p = _tree(make_params(0.3), f64)
    mission = square_mission(dtype=f64)
    s0 = plant.hover_state(p, (0.0, 0.0, 1.5))
    cfg = SimConfig(duration=1.0)

    def objective(theta):
        gg = g._replace(lam_i=g.lam_i.at[2].set(theta[0]), adapt_gain=theta[1], lam=g.lam.at[3].set(theta[2]))
        fs = simulate(p, gg, mission, s0, ctrl, cfg, keep_log=False).final_state
        return fs.pos[2] + fs.pos[0] + 3.0 * fs.cable[0]

    both = jax.jit(lambda x, v: jax.jvp(objective, (x,), (v,)))
    x = jnp.asarray([4.0, 0.3, 2.25], f64)
    for v in (jnp.asarray([1.0, 0.0, 0.0], f64), jnp.asarray([0.3, 1.0, -0.5], f64)):
        _, deriv = both(x, v)
        h = 1e-5
        fd = (both(x + h * v, v)[0] - both(x - h * v, v)[0]) / (2 * h)
        np.testing.assert_allclose(float(deriv), float(fd), rtol=1e-5, atol=1e-10)
        assert abs(float(deriv)) > 1e-7


def test_the_mass_estimate_converges_to_the_total_mass_in_a_hover():
    """Paper preset, 0.3 kg unknown load, hover: m_hat -> m_q + m_L (to 1 g; with a 5 mm/s dead zone within
    its M K_z delta / g, ~5 g) and the altitude error -> 0."""
    ctrl = _mass_probe(make_smc_adaptive())
    _, g = get_controller("smc-adaptive")
    p = make_params(0.3)
    mission = _hover_mission(6.0)
    s0 = plant.hover_state(p, (0.0, 0.0, 1.5))
    cfg = SimConfig(duration=6.0)
    total = float(p.quad_mass + p.load_mass)
    for gains, tol in ((g, 0.001), (g._replace(adapt_dead_zone=jnp.full_like(g.adapt_dead_zone, 0.005)), 0.006)):
        res = simulate(p, gains, mission, s0, ctrl, cfg)
        assert int(res.status) == 0
        m_hat = np.asarray(res.log.desired_euler[:, 2])
        assert m_hat[0] == pytest.approx(float(p.quad_mass))
        assert abs(m_hat[-1] - total) < tol, m_hat[-1]
        last = np.asarray(res.log.t) > 4.0
        z_err = np.asarray(res.log.ref_pos[last, 2] - res.log.quad_pos[last, 2])
        assert np.max(np.abs(z_err)) < 1e-3


def test_no_fatal_run_and_no_altitude_offset_on_the_realistic_square():
    """Realistic preset (priority mixer, motor lag, late motion capture and estimator, hybrid cable, ground),
    the paper's square (75 s), 0.05 and 0.5 kg, one seed: no fatal status, |mean z error| < 5 mm over the
    last 10 s of the final hover, and the horizontal error within the PD's ~5 mm.  (One compiled run per
    mass: a compiled batch of the realistic loop takes twice as long to build.)"""
    ctrl, g = get_controller("smc-adaptive")
    model, kwargs, env = build(preset("realistic"), 1e-3)
    mission = square_mission()
    duration = mission_duration(mission)
    config = SimConfig(duration=duration, model=model, log_every=10)
    for mass in (0.05, 0.5):
        p = make_params(mass, **kwargs)
        res = simulate(p, g, mission, plant.hover_state(p, (0.0, 0.0, 1.5)), ctrl, config,
                       Conditions(environment=env, key=jax.random.PRNGKey(0)))
        assert not int(res.status) & plant.STATUS_FATAL, plant.describe_status(int(res.status))
        t = np.asarray(res.log.t)
        err = np.asarray(res.log.ref_pos - res.log.quad_pos)
        mean_z = float(np.mean(err[t >= duration - 10.0, 2]))
        assert abs(mean_z) < 5e-3, (mass, mean_z)
        e_xy = float(np.max(np.hypot(err[:, 0], err[:, 1])))
        assert e_xy < 6e-3, (mass, e_xy)
