"""Sliding-mode cascade (quadload_jax.controllers.smc): Eqs. 11-13 with Eq. 12 corrected (docs/model.md,
'Controllers'), checked against the plant's own dynamics.

Short horizons throughout, all in the float32 default (the gradient check's central difference too: its
step is large enough for float32).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.controllers.common import Observation
from quadload_jax.controllers.smc import (
    SMCGains,
    attitude_inputs,
    gyroscopic_terms,
    make_smc,
    smc_gains,
    switching_function,
)
from quadload_jax.missions.square import reference, square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import SimConfig, simulate
from quadload_jax.model.rotors import mix

TOL = 1e-5  # float32 agreement for algebraic identities


def _hover_mission(duration=30.0):
    """A reference that stays exactly at (0, 0, 1.5): one edge of zero length (the constructor asks for a
    positive length, so it is replaced afterwards), then hover."""
    m = square_mission(directions=((1.0, 0.0, 0.0),), hover_time=duration)
    return m._replace(edge_length=jnp.zeros_like(m.edge_length))


def _euler_acc(euler, body_rates, body_acc):
    """Second time derivative of the ZYX Euler angles given body rates and their derivative."""
    rates = plant.euler_rates(euler, body_rates)
    _, acc = jax.jvp(plant.euler_rates, (euler, body_rates), (rates, body_acc.astype(body_rates.dtype)))
    return acc


def _plant_body_acc(params, euler, body_rates, u234, u1):
    """Body angular acceleration the plant produces for commanded (U1, U2..U4) (no rotor limit)."""
    speeds, saturated = mix(params, jnp.concatenate([jnp.asarray(u1)[None], u234]))
    assert not bool(saturated)
    st = plant.hover_state(params)._replace(euler=euler, body_rates=body_rates)
    d, _ = plant.vector_field(params, st, speeds)
    return d.body_rates


# --------------------------------------------------------------------------------------------- API


def test_make_smc_is_cached_and_validates():
    assert make_smc("sat") is make_smc("sat")
    assert make_smc("sign", feedforward=False) is make_smc("sign", feedforward=False)
    assert make_smc("sign") is not make_smc("sat")
    with pytest.raises(ValueError, match="switching"):
        make_smc("signum")


def test_gains_defaults_and_validation():
    g = smc_gains()
    assert isinstance(g, SMCGains)
    np.testing.assert_allclose(g.k, [0.4, 0.4, 0.4, 0.6, 0.6, 0.4])
    np.testing.assert_allclose(g.lam, [0.5, 0.5, 0.5, 2.25, 2.25, 5.0])
    assert float(g.load_mass_estimate) == 0.0
    assert g.boundary_layer.shape == (6,)
    with pytest.raises(ValueError, match="6 entries"):
        smc_gains(k=(0.4, 0.4, 0.4))
    with pytest.raises(ValueError, match="boundary_layer"):
        smc_gains(boundary_layer=(0.02, 0.02, 0.0, 0.1, 0.1, 0.05))
    with pytest.raises(ValueError, match="load_mass_estimate"):
        smc_gains(load_mass_estimate=-0.1)


def test_switching_functions():
    s = jnp.array([-1.0, -0.01, 0.0, 0.005, 2.0])
    np.testing.assert_allclose(switching_function("sign")(s, 0.02), [-1, -1, 0, 1, 1])
    np.testing.assert_allclose(switching_function("sat")(s, 0.02), [-1, -0.5, 0, 0.25, 1])
    np.testing.assert_allclose(switching_function("tanh")(s, 0.02), np.tanh(np.asarray(s) / 0.02), rtol=1e-6)


# ------------------------------------------------------------------------ Eq. 12 corrections (unit)


def test_switching_term_pushes_surface_to_zero_sign_convention():
    """e = desired - actual, S = de + lam e: S > 0 needs a positive angular acceleration (+k sign(S))."""
    params = make_params(0.3)
    g = smc_gains()
    z3 = jnp.zeros(3)
    for mode in ("sign", "sat"):
        sw = switching_function(mode)
        for axis in range(3):
            e = jnp.zeros(3).at[axis].set(0.01)  # desired 0.01 rad above actual: S = lam e > 0
            u, s = attitude_inputs(params, g, sw, e, z3, z3, z3, z3)
            assert float(s[axis]) > 0
            scale = [params.inertia[0] / params.arm_length, params.inertia[1] / params.arm_length,
                     params.inertia[2]][axis]
            expected = scale * (g.k[axis] * sw(s, g.boundary_layer[:3])[axis])
            np.testing.assert_allclose(float(u[axis]), float(expected), rtol=1e-6)
            assert float(u[axis]) > 0
            others = [i for i in range(3) if i != axis]
            np.testing.assert_array_equal(np.asarray(u)[others], 0.0)


def test_each_input_uses_its_own_surface():
    """Perturbing theta only changes U3 (the paper's Eq. 12 reuses S_phi in U3 and U4)."""
    params = make_params(0.3)
    g = smc_gains()
    sw = switching_function("sat")
    z3 = jnp.zeros(3)
    base, _ = attitude_inputs(params, g, sw, z3, z3, z3, jnp.array([0.001, 0.0, 0.0]), z3)
    for axis in (1, 2):
        euler = jnp.array([0.001, 0.0, 0.0]).at[axis].set(0.003)
        u, s = attitude_inputs(params, g, sw, z3, z3, z3, euler, z3)
        changed = np.nonzero(np.asarray(u) != np.asarray(base))[0].tolist()
        assert changed == [axis], (axis, np.asarray(u), np.asarray(base))
        assert float(u[0]) == float(base[0])  # U2 unchanged


def test_gyroscopic_products_are_the_plants_torque_free_acceleration():
    """At level attitude Euler rates are body rates, so the products the SMC compensates must be exactly the
    angular acceleration the plant's Euler equations I w' = -w x (I w) give with no torque (equal rotors),
    for an asymmetric inertia (all three products non-zero)."""
    params = make_params(0.3, inertia=(7.5e-3, 8.0e-3, 1.3e-2))
    rates = jnp.array([1.0, -2.0, 3.0])
    got = gyroscopic_terms(params.inertia, rates)
    w_dot = _plant_body_acc(params, jnp.zeros(3), rates, jnp.zeros(3), 12.0)
    np.testing.assert_allclose(got, w_dot, rtol=1e-5)
    assert np.all(np.abs(np.asarray(got)) > 0.05)  # every product matters


def test_gyroscopic_compensation_cancels_plant_at_level_attitude():
    """At zero attitude body rates equal Euler rates, so the plant's I w' = -w x Iw + tau must give
    exactly w' = k sw(S) + lam de + acc_d: the -(I_y - I_z)/I_x thetadot psidot term cancels the plant's."""
    params = make_params(0.3, rotor_speed_max=math.inf)
    g = smc_gains()
    sw = switching_function("sat")
    rates = jnp.array([0.8, -1.5, 2.0])  # large products: a wrong sign would be off by ~2 rad/s^2
    euler_d = jnp.array([0.01, -0.004, 0.002])
    rate_d = jnp.array([0.7, -1.45, 2.01])
    acc_d = jnp.array([0.3, -0.2, 0.1])
    u, s = attitude_inputs(params, g, sw, euler_d, rate_d, acc_d, jnp.zeros(3), rates)
    w_dot = _plant_body_acc(params, jnp.zeros(3), rates, u, 13.0)
    want = g.k[:3] * sw(s, g.boundary_layer[:3]) + g.lam[:3] * (rate_d - rates) + acc_d
    np.testing.assert_allclose(w_dot, want, atol=2e-4)
    # The same check with the paper's printed (uncompensated-sign) products fails by a wide margin.
    gyro = gyroscopic_terms(params.inertia, rates)
    assert float(jnp.max(jnp.abs(want + 2 * gyro - w_dot))) > 1.0


def test_sliding_condition_single_axis_against_plant():
    """S dS/dt < 0 off the surface, with dS/dt from the plant's own attitude dynamics ('sign' mode).

    The desired attitude is a trajectory with constant acceleration acc_d.  Euler kinematics differ from
    Eq. 5 by products of rates (|rates| <= 0.3 rad/s here), so dS/dt = -k sign(S) up to a small residual.
    With the paper's printed -k sign(S) the same states repel.
    """
    params = make_params(0.3, rotor_speed_max=math.inf)
    g = smc_gains()
    sw = switching_function("sign")
    rng = np.random.default_rng(0)
    lam, k = g.lam[:3], g.k[:3]
    n_checked = 0
    for _ in range(40):
        euler = jnp.asarray(rng.uniform(-0.05, 0.05, 3), jnp.float32)
        body = jnp.asarray(rng.uniform(-0.3, 0.3, 3), jnp.float32)
        euler_d = euler + jnp.asarray(rng.uniform(-0.02, 0.02, 3), jnp.float32)
        rate_d = jnp.asarray(rng.uniform(-0.3, 0.3, 3), jnp.float32)
        acc_d = jnp.asarray(rng.uniform(-0.5, 0.5, 3), jnp.float32)
        rates = plant.euler_rates(euler, body)
        for sign_k in (1.0, -1.0):
            gg = g._replace(k=g.k * jnp.array([sign_k] * 3 + [1.0] * 3))
            u, s = attitude_inputs(params, gg, sw, euler_d, rate_d, acc_d, euler, rates)
            w_dot = _plant_body_acc(params, euler, body, u, 12.0)
            s_dot = acc_d - _euler_acc(euler, body, w_dot) + lam * (rate_d - rates)
            if sign_k > 0:
                assert np.all(np.asarray(s * s_dot) < 0), (s, s_dot)
                np.testing.assert_allclose(s_dot, -k * jnp.sign(s), atol=0.1)
            else:  # the paper's sign: every surface repels
                assert np.all(np.asarray(s * s_dot) > 0), (s, s_dot)
        n_checked += 1
    assert n_checked == 40


def test_hover_thrust_compensates_gravity_z_up():
    """With zero errors U1 = m g (+g compensated, z up) and the tilt command is level."""
    params = make_params(0.3)
    mission = _hover_mission()
    ref_fn = lambda t: reference(mission, t)  # noqa: E731
    st = plant.hover_state(params)
    obs = Observation(st, jnp.zeros(3))
    for est in (0.0, 0.3):
        g = smc_gains(load_mass_estimate=est)
        ctrl = make_smc("sign")
        cs = ctrl.init(g, params, obs, ref_fn, 0.0)
        u, _, info = ctrl.apply(g, params, cs, obs, ref_fn, 0.0, 1e-3)
        np.testing.assert_allclose(float(u[0]), (1.0 + est) * 9.81, rtol=1e-6)
        np.testing.assert_allclose(u[1:], 0.0, atol=1e-9)
        np.testing.assert_allclose(info["desired_euler"], 0.0, atol=1e-6)
        assert info["surfaces"].shape == (6,)


def test_filtered_command_acceleration():
    """phidd_d = alpha (phidot_d - x_f)/dt with alpha = 1 - exp(-dt/tau); x_f moves by alpha of the gap;
    tau = 0 gives the raw backward difference."""
    params = make_params(0.3)
    mission = square_mission()
    ref_fn = lambda t: reference(mission, t)  # noqa: E731
    st = plant.hover_state(params)._replace(vel=jnp.array([0.02, -0.01, 0.0]),
                                           body_rates=jnp.array([0.01, 0.02, 0.0]))
    obs = Observation(st, jnp.array([0.1, 0.05, 0.0]))
    ctrl = make_smc("sat")
    dt = 1e-3
    for tau in (0.02, 0.0):
        g = smc_gains(rate_filter_tau=tau)
        rate = ctrl.init(g, params, obs, ref_fn, 1.0)  # the analytic rate at this instant
        x_f = rate - jnp.array([0.05, -0.02, 0.0])
        _, new_state, info = ctrl.apply(g, params, x_f, obs, ref_fn, 1.0, dt)
        np.testing.assert_allclose(info["desired_euler_rate"], rate, atol=1e-7)
        alpha = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
        np.testing.assert_allclose(info["desired_euler_acc"], alpha * (rate - x_f) / dt, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(new_state, x_f + alpha * (rate - x_f), atol=1e-7)
        assert float(jnp.abs(rate[0])) > 1e-3  # a non-trivial rate
        if tau > 0:  # a step D of the rate gives a spike of at most D/tau, not the raw D/dt
            gap = np.abs(np.asarray(rate - x_f))
            assert np.all(np.abs(np.asarray(info["desired_euler_acc"])) <= gap / tau * (1 + 1e-5))
            assert float(jnp.abs(info["desired_euler_acc"][0])) < 0.1 * gap[0] / dt


# ------------------------------------------------------------------------------------- closed loop


def test_altitude_surface_reached_in_finite_time():
    """Closed-loop reaching: start 5 cm low (S_z = lam_z e_z = 0.25 m/s); S_z is driven to zero at
    about k_z per second (relative degree one from U1 to S_z) and then stays there."""
    params = make_params(0.3)
    g = smc_gains(load_mass_estimate=0.3)
    st0 = plant.hover_state(params, pos=(0.0, 0.0, 1.45))
    r = simulate(params, g, _hover_mission(), st0, make_smc("sign"), SimConfig(duration=1.5, log_every=1))
    log = r.log
    s_z = np.asarray((log.ref_vel[:, 2] - log.quad_vel[:, 2]) + g.lam[5] * (log.ref_pos[:, 2] - log.quad_pos[:, 2]))
    t = np.asarray(log.t)
    s0 = s_z[0]
    assert s0 == pytest.approx(0.25, rel=1e-3)
    k_z = float(g.k[5])
    # Lyapunov decrease: |S| falls at (nearly) the rate k_z until it reaches the surface.
    reach = s0 / k_z
    before = t < 0.9 * reach
    np.testing.assert_allclose(s_z[before], s0 - k_z * t[before], atol=0.02)
    assert np.all(np.diff(np.abs(s_z[before])) < 0)
    # ... and stays in a chattering band of a few k_z dt around S = 0 afterwards.
    assert np.max(np.abs(s_z[t > 1.2 * reach])) < 5e-3


@pytest.mark.parametrize("mode, pos_tol, tilt_tol", [("sat", 1e-5, 1e-5), ("sign", 5e-3, 1e-2)])
def test_hover_with_load_mass_estimate_stays_put(mode, pos_tol, tilt_tol):
    """Knowing the load mass, hover is an equilibrium.  'sat' holds it to round-off; under 'sign' the
    round-off is enough to start the zero-order-hold limit cycle (it grows to ~1 cm / 0.4 deg over
    ~30 s), so 'sign' gets a looser band over these 5 s."""
    params = make_params(0.3)
    g = smc_gains(load_mass_estimate=0.3)
    st0 = plant.hover_state(params)
    r = simulate(params, g, _hover_mission(), st0, make_smc(mode), SimConfig(duration=5.0))
    assert int(r.status) & plant.STATUS_FATAL == 0
    drift = np.max(np.abs(np.asarray(r.log.quad_pos) - np.array([0.0, 0.0, 1.5])))
    assert drift < pos_tol
    assert np.max(np.abs(np.asarray(r.log.euler))) < tilt_tol


def test_without_estimate_table2_kz_sinks_at_predicted_rate():
    """k_z = 0.4 m/s^2 < m_L g / m_q, so only lam_z de_z supplies the rest: a steady sink at
    (m_L g/m_q - k_z)/lam_z (0.51 m/s at 0.3 kg); a k_z above the weight holds altitude."""
    params = make_params(0.3)
    st0 = plant.hover_state(params)
    r = simulate(params, smc_gains(), _hover_mission(), st0, make_smc("sat"), SimConfig(duration=4.0))
    vz = float(r.final_state.vel[2])
    predicted = (0.3 * 9.81 / 1.0 - 0.4) / 5.0
    assert vz == pytest.approx(-predicted, rel=0.03)
    g_big = smc_gains(k=(0.4, 0.4, 0.4, 0.6, 0.6, 6.5))
    r = simulate(params, g_big, _hover_mission(), st0, make_smc("sat"), SimConfig(duration=4.0))
    assert abs(float(r.final_state.pos[2]) - 1.5) < 0.01


def test_sign_closed_loop_stable_on_mission_piece():
    """The paper's 'sign' law at 0.3 kg on the first 20 s of the square (an x edge and the start of y)."""
    params = make_params(0.3)
    mission = square_mission()
    for est in (0.0, 0.3):
        g = smc_gains(load_mass_estimate=est)
        r = simulate(params, g, mission, plant.hover_state(params), make_smc("sign"), SimConfig(duration=20.0))
        assert int(r.status) & plant.STATUS_FATAL == 0, plant.describe_status(r.status)
        log = r.log
        e_h = np.max(np.linalg.norm(np.asarray(log.ref_pos[:, :2] - log.quad_pos[:, :2]), axis=1))
        assert e_h < 0.1
        assert np.degrees(np.max(np.abs(np.asarray(log.euler[:, :2])))) < 3.0
        assert bool(jnp.all(jnp.isfinite(log.controls_cmd)))


def test_command_rate_is_exact_and_ignores_sign_jumps():
    """phidot_d is the analytic rate of the Eq. 13 command: in 'sat' mode it matches a finite
    difference of phi_d; in 'sign' mode phi_d jumps every step but the rate (and the filtered phidd_d)
    stay bounded."""
    params = make_params(0.3)
    mission = square_mission()
    st0 = plant.hover_state(params)
    ctrl = make_smc("sat")
    g = smc_gains(load_mass_estimate=0.3)
    ref_fn = lambda t: reference(mission, t)  # noqa: E731

    # Replay the controller on a logged 'sat' trajectory and compare its rate with a central difference.
    cfg = SimConfig(duration=3.0, log_every=1)
    log = simulate(params, g, mission, st0, ctrl, cfg).log
    idx = np.arange(500, 2900, 97)

    def info_at(i):
        st = plant.State(log.quad_pos[i], log.quad_vel[i], log.euler[i], log.body_rates[i], log.cable[i],
                         log.cable_rate[i])
        acc = (log.quad_vel[i] - log.quad_vel[i - 1]) / cfg.dt
        obs = Observation(st, acc)
        cs = ctrl.init(g, params, obs, ref_fn, log.t[i])
        return ctrl.apply(g, params, cs, obs, ref_fn, log.t[i], cfg.dt)[2]

    info_at = jax.jit(jax.vmap(info_at))
    rate = np.asarray(info_at(idx)["desired_euler_rate"])[:, :2]
    de = np.asarray(log.desired_euler)[:, :2]
    fd = (de[idx + 1] - de[idx - 1]) / (2 * cfg.dt)
    np.testing.assert_allclose(rate, fd, atol=2e-3 + 0.02 * np.max(np.abs(fd)))
    assert np.max(np.abs(fd)) > 1e-3  # the command does move

    # 'sign': raw differences of phi_d are huge, the analytic rate is not.
    sign = make_smc("sign")
    cfg = SimConfig(duration=2.0, log_every=1)
    log = simulate(params, g, mission, st0, sign, cfg).log
    raw = np.max(np.abs(np.diff(np.asarray(log.desired_euler)[:, :2], axis=0))) / cfg.dt
    assert raw > 20.0  # rad/s: zero-order-hold chattering of the command
    ref_fn = lambda t: reference(mission, t)  # noqa: E731

    def info_sign(i):
        st = plant.State(log.quad_pos[i], log.quad_vel[i], log.euler[i], log.body_rates[i], log.cable[i],
                         log.cable_rate[i])
        obs = Observation(st, (log.quad_vel[i] - log.quad_vel[i - 1]) / cfg.dt)
        cs = sign.init(g, params, obs, ref_fn, log.t[i])
        return sign.apply(g, params, cs, obs, ref_fn, log.t[i], cfg.dt)[2]

    rates = np.asarray(jax.jit(jax.vmap(info_sign))(np.arange(1, 1999, 13))["desired_euler_rate"])
    assert np.max(np.abs(rates)) < 0.5


@pytest.mark.slow  # the default run checks sat's gradient against differences (tests/test_tune.py)
def test_sat_mode_gradient_wrt_switching_gains_is_finite():
    params = make_params(0.3)
    mission = square_mission()
    st0 = plant.hover_state(params)
    cfg = SimConfig(duration=1.0, log_every=10)
    ctrl = make_smc("sat")

    def cost(k):
        g = smc_gains()._replace(k=k)
        log = simulate(params, g, mission, st0, ctrl, cfg).log
        err = log.ref_pos - log.quad_pos
        return jnp.mean(jnp.sum(err**2, axis=-1)) + 1e-2 * jnp.mean(jnp.sum(log.euler[:, :2] ** 2, axis=-1))

    k0 = smc_gains().k
    val, grad = jax.value_and_grad(cost)(k0)
    grad = np.asarray(grad)
    assert np.isfinite(float(val)) and np.all(np.isfinite(grad))
    # k_z: the unknown 0.3 kg load saturates S_z, so more k_z means less sinking: d cost / d k_z < 0.
    assert grad[5] < 0
    h = 0.02
    fd = (cost(k0.at[5].add(h)) - cost(k0.at[5].add(-h))) / (2 * h)
    assert grad[5] == pytest.approx(float(fd), rel=0.05)
