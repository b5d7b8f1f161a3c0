"""The PID with swing damping (``pid-antiswing``) and the load sensor it reads.

The law against a NumPy restatement of its equations at one state; its gradient through a short closed loop
against central differences (float64); the swing terms' sign on the linearised vehicle + attitude loop +
pendulum model; the load's motion capture (the true offset at the motion capture's samples, as late, with its
noise, zero noise the held true value, the vehicle's streams untouched, nothing of it in another controller's
carry); an initial swing decaying faster than under the PD; and a small realistic batch with no fatal bit and no
altitude sag."""

import math
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.controllers.laws import ScalarObservation
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.controllers.pid_antiswing import make_pid_antiswing, pid_antiswing_gains, pid_antiswing_law
from quadload_jax.controllers.registry import get_controller
from quadload_jax.missions.square import Reference, square_mission
from quadload_jax.model import draws, plant
from quadload_jax.model.dynamics import ScalarState, attitude_trig
from quadload_jax.model.environment import make_environment
from quadload_jax.model.params import make_params
from quadload_jax.model.sensing import MOCAP_POS_STD, make_sensing, mocap_sampled, sensor_suite, suite_steps
from quadload_jax.presets import build, preset
from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.simulation.records import PlantModel, SimConfig
from quadload_jax.simulation.rollout import simulate
from quadload_jax.simulation.sensors import suite_init, suite_seen, suite_step

G, L = 9.81, 0.5


# ---------------------------------------------------------------- the law at one state, restated in NumPy

def _tilt_np(a, roll, pitch, yaw, m, g, tilt_limit):
    """Eq. 13 (z up, in the desired yaw's frame): (U1, phi_d, theta_d)."""
    ax = math.cos(yaw) * a[0] + math.sin(yaw) * a[1]
    ay = -math.sin(yaw) * a[0] + math.cos(yaw) * a[1]
    u1 = max(m * (g + a[2]) / (math.cos(roll) * math.cos(pitch)), 0.1 * m * g)
    smax = math.sin(tilt_limit)
    phi = math.asin(np.clip(-m * ay / u1, -smax, smax))
    theta = math.asin(np.clip(m * ax / (u1 * math.cos(phi)), -smax, smax))
    return np.array([u1, phi, theta])


def _euler_rates_np(roll, pitch, w):
    p, q, r = w
    return np.array([p + math.sin(roll) * math.tan(pitch) * q + math.cos(roll) * math.tan(pitch) * r,
                     math.cos(roll) * q - math.sin(roll) * r,
                     (math.sin(roll) * q + math.cos(roll) * r) / math.cos(pitch)])


def _law_np(gains, params, x, ctrl, acc, ref, dref, dt):
    """The module docstring's equations, in NumPy: ``(U1..U4, new state)``."""
    g, Lc, m = params["g"], params["L"], params["m_q"]
    kp, kd, ki = (np.asarray(getattr(gains, f), float) for f in ("kp_pos", "kd_pos", "ki_pos"))
    ks, kds, (l1, l2) = (np.asarray(getattr(gains, f), float) for f in ("kp_swing", "kd_swing", "observer_gain"))
    pos, vel, eul, w, cab = x[0:3], x[3:6], x[6:9], x[9:12], x[12:14]
    integral, est = ctrl[:3], ctrl[3:]
    # swing estimate: semi-implicit Euler of r'' = -((g + a_z)/L) r - a_x - c r' + l2 nu, r' += l1 nu
    stiff = (g + acc[2]) / Lc
    nu = cab - est[:2]
    c = float(gains.observer_damping)
    dr = est[2:] + dt * (-stiff * est[:2] - acc[:2] - c * est[2:] + l2 * nu)
    r = est[:2] + dt * (dr + l1 * nu)
    ddr = -stiff * r - acc[:2] - c * dr
    e, de = ref["pos"] - pos, ref["vel"] - vel
    a = ref["acc"] + kp * e + kd * de + integral
    da = dref["acc"] + kp * (dref["pos"] - vel) + kd * (dref["vel"] - acc) + ki * e
    a[:2] += ks * (r + Lc / g * ref["acc"][:2]) + kds * (dr + Lc / g * dref["acc"][:2])
    da[:2] += ks * (dr + Lc / g * dref["acc"][:2]) + kds * ddr
    # the command's rate along the motion: d/dt of Eq. 13 by central differences in its arguments
    rates = _euler_rates_np(eul[0], eul[1], w)
    tl = float(gains.tilt_limit)
    f = lambda h: _tilt_np(a + h * da, eul[0] + h * rates[0], eul[1] + h * rates[1],  # noqa: E731
                           ref["yaw"] + h * dref["yaw"], m, g, tl)
    u1, phi_d, theta_d = f(0.0)
    cmd_rate = (f(1e-6) - f(-1e-6)) / 2e-6
    euler_d = np.array([phi_d, theta_d, ref["yaw"]])
    euler_d_rate = np.array([cmd_rate[1], cmd_rate[2], dref["yaw"]])
    ang = np.asarray(gains.kp_att) * (euler_d - eul) + np.asarray(gains.kd_att) * (euler_d_rate - rates)
    inertia, arm = params["inertia"], params["arm"]
    u = np.array([u1, inertia[0] / arm * ang[0], inertia[1] / arm * ang[1], inertia[2] * ang[2]])
    new_int = np.clip(integral + ki * e * dt, -np.asarray(gains.integral_limit), np.asarray(gains.integral_limit))
    return u, np.concatenate([new_int, r, dr])


@pytest.mark.x64
def test_the_law_is_its_equations_at_one_state():
    f64 = jnp.float64
    p = make_params(0.3, dtype=f64)
    gains = pid_antiswing_gains(dtype=f64)._replace(ki_pos=jnp.asarray([1.5, 0.7, 10.0], f64))
    x = np.array([0.02, -0.03, 1.48, 0.05, -0.02, 0.01, 0.03, -0.02, 0.1, 0.2, -0.1, 0.05, 0.012, -0.007, 0.03,
                  0.02])
    ctrl = np.array([0.1, -0.05, 2.9, 0.01, -0.006, 0.02, 0.025])
    acc = np.array([0.3, -0.2, 0.1])
    ref = {"pos": np.array([0.05, 0.0, 1.5]), "vel": np.array([0.08, 0.01, 0.0]),
           "acc": np.array([0.032, -0.01, 0.02]), "yaw": 0.15}
    dref = {"pos": ref["vel"], "vel": ref["acc"], "acc": np.array([0.4, 0.1, -0.2]), "yaw": 0.05}
    y = ScalarState(*(jnp.asarray(v, f64) for v in x))
    obs = ScalarObservation(y, tuple(jnp.asarray(v, f64) for v in acc), attitude_trig(y))
    as_ref = lambda d: Reference(*(jnp.asarray(d[k], f64) for k in ("pos", "vel", "acc", "yaw")))  # noqa: E731
    dt = 1e-3
    u, new, info = pid_antiswing_law("sensor").apply(gains, p, tuple(jnp.asarray(c, f64) for c in ctrl), obs,
                                                      as_ref(ref), as_ref(dref), dt)
    params = {"g": float(p.gravity), "L": float(p.cable_length), "m_q": float(p.quad_mass),
              "inertia": np.asarray(p.inertia), "arm": float(p.arm_length)}
    u_np, new_np = _law_np(gains, params, x, ctrl, acc, ref, dref, dt)
    np.testing.assert_allclose(np.array([float(v) for v in u]), u_np, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(np.array([float(v) for v in new]), new_np, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------- the sign of the swing terms, linearised

def _linear_model(mu, gains, swing=True):
    """Per horizontal axis, small angles, taut cable, U1 = (m_q + m_L) g: state (x, v, theta, theta', r, r', I);
    x'' = (1 + mu) g theta + mu (g/L) r, r'' = -(g/L) r - x'', the attitude loop with the command's rate."""
    kp, kd, ki = float(gains.kp_pos[0]), float(gains.kd_pos[0]), float(gains.ki_pos[0])
    ks, kds = (float(gains.kp_swing[0]), float(gains.kd_swing[0])) if swing else (0.0, 0.0)
    kpa, kda = float(gains.kp_att[1]), float(gains.kd_att[1])

    def f(s):
        x, v, th, w, r, dr, i = s
        xdd = (1 + mu) * G * th + mu * G / L * r
        rdd = -G / L * r - xdd
        a = -kp * x - kd * v + i + ks * r + kds * dr
        da = -kp * v - kd * xdd - ki * x + ks * dr + kds * rdd
        th_d, dth_d = a / ((1 + mu) * G), da / ((1 + mu) * G)
        return np.array([v, xdd, w, kpa * (th_d - th) + kda * (dth_d - w), dr, rdd, -ki * x])

    return np.stack([f(np.eye(7)[j]) for j in range(7)], axis=1)


def _swing_decay(mu, gains, swing=True):
    """The decay rate (1/s) of the oscillatory mode near the pendulum's frequency."""
    ev = np.linalg.eigvals(_linear_model(mu, gains, swing))
    return -max(e.real for e in ev if 3.0 < abs(e.imag) < 6.0)


def test_the_swing_terms_damp_the_linearised_pendulum():
    g = pid_antiswing_gains()
    for mu in (0.05, 0.3, 0.5):
        with_swing, without = _swing_decay(mu, g), _swing_decay(mu, g, swing=False)
        assert with_swing > 1.2 and with_swing > 3.0 * without, (mu, with_swing, without)
        assert np.all(np.linalg.eigvals(_linear_model(mu, g)).real < 0)
        # the opposite sign (the vehicle accelerating away from the load's displacement) undamps it
        flipped = g._replace(kp_swing=-g.kp_swing, kd_swing=-g.kd_swing)
        assert np.max(np.linalg.eigvals(_linear_model(mu, flipped)).real) > 0


# ---------------------------------------------------------------- gradient through a short closed loop

@pytest.mark.x64
def test_the_gradient_of_a_closed_loop_cost_matches_central_differences():
    f64 = jnp.float64
    p = make_params(0.3, dtype=f64)
    m = square_mission(dtype=f64)
    s0 = plant.hover_state(p, m.start, math.radians(5.0))
    ctrl, g0 = make_pid_antiswing(), pid_antiswing_gains(dtype=f64)
    cfg = SimConfig(dt=1e-3, duration=0.3, log_every=10)

    @jax.jit
    def cost(theta):  # (K_s, K_i,z, K_ds) scaled by theta
        g = g0._replace(kp_swing=g0.kp_swing * theta[0], ki_pos=g0.ki_pos.at[2].multiply(theta[1]),
                        kd_swing=g0.kd_swing * theta[2])
        r = simulate(p, g, m, s0, ctrl, cfg)
        return jnp.sum(r.log.cable ** 2) + jnp.sum((r.log.quad_pos - r.log.ref_pos) ** 2)

    x = jnp.ones(3, f64)
    direction = jnp.asarray([1.0, -0.6, 0.8], f64)  # one directional derivative: one forward-mode program
    _, slope = jax.jvp(cost, (x,), (direction,))
    h = 1e-5
    fd = (cost(x + h * direction) - cost(x - h * direction)) / (2 * h)
    np.testing.assert_allclose(float(slope), float(fd), rtol=1e-5)
    assert abs(float(slope)) > 1e-5


# ---------------------------------------------------------------- the load sensor

SUITE = sensor_suite()  # 120 Hz, 10 ms late


def _sensor_run(controller, noise_std, seed=0):
    params = make_params(0.3)
    return types.SimpleNamespace(
        model=PlantModel(sensing=noise_std is not None, sensors=SUITE), config=SimConfig(dt=1e-3),
        controller=controller, params=params,
        environment=make_environment(sensing=make_sensing(pos_std=noise_std or 0.0, euler_std=1e-3)),
        run_words=draws.key_words(jax.random.PRNGKey(seed)) if noise_std is not None else None)


def _drive(run, n_steps):
    """The sensors over a prescribed motion (the vehicle still, the load swinging in r and s): the cable the
    controller reads at every step, and the vehicle's estimate."""
    t = jnp.arange(n_steps + 1) * run.config.dt
    zero = jnp.zeros_like(t)
    cr, cs = 0.02 * jnp.sin(4.0 * t), -0.01 * jnp.cos(3.0 * t)
    ys = ScalarState(zero, zero, zero + 1.5, zero, zero, zero, zero, zero, zero, zero, zero, zero, cr, cs,
                     0.08 * jnp.cos(4.0 * t), 0.03 * jnp.sin(3.0 * t))
    at = lambda k: jax.tree_util.tree_map(lambda a: a[k], ys)  # noqa: E731
    ex0 = {"est": suite_init(run, at(0))}

    def body(ex, n):
        ex = suite_step(run, at(n), ex, n)
        seen, _ = suite_seen(run, at(n), ex)
        return ex, (jnp.stack([seen.cr, seen.cs, seen.dcr, seen.dcs]), jnp.stack(ex["est"]["x"].pos))

    _, (cable, est) = jax.jit(lambda e: jax.lax.scan(body, e, jnp.arange(1, n_steps + 1)))(ex0)
    return np.asarray(cable), np.asarray(est), np.asarray(cr), np.asarray(cs)


def _expected_held(n_steps, cr, cs):
    """The held sample at each step n = 1..N: the offset at the newest sample step k <= n - delay."""
    st = suite_steps(SUITE, 1e-3)
    steps = np.arange(0, n_steps + 1)
    sampled = np.asarray(mocap_sampled(st, jnp.asarray(steps)))
    held, last = [], 0
    for n in range(1, n_steps + 1):
        k = n - st.mocap_delay
        if k >= 0 and sampled[k]:
            last = k
        held.append(last)
    held = np.array(held)
    return held, np.stack([cr[held], cs[held]], axis=1)


def test_the_load_sensor_holds_the_true_offset_at_its_rate_and_delay():
    ctrl = make_pid_antiswing()
    assert ctrl.load_sensor
    n = 600
    cable, _, cr, cs = _drive(_sensor_run(ctrl, None), n)
    held, want = _expected_held(n, cr, cs)
    np.testing.assert_array_equal(cable[:, :2], want)  # zero noise: the held true value, 10 ms late
    assert len(np.unique(held)) in (71, 72)  # 120 Hz over 0.6 s
    # the rate: the difference of the last two delivered samples times the rate
    changed = np.nonzero(np.diff(held))[0] + 1
    j = changed[5]
    np.testing.assert_allclose(cable[j, 2], (cr[held[j]] - cr[held[j - 1]]) * 120.0, rtol=1e-5)
    # the observer variant reads no load sensor
    assert not make_pid_antiswing("observer").load_sensor and not make_pd().load_sensor


def test_the_load_sensor_noise_has_the_stated_std_and_leaves_the_other_streams_alone():
    n = 6000
    run = _sensor_run(make_pid_antiswing(), MOCAP_POS_STD, seed=3)
    cable, est, cr, cs = _drive(run, n)
    held, want = _expected_held(n, cr, cs)
    first = np.unique(held, return_index=True)[1][1:]  # one row per delivered sample
    err = cable[first, :2] - want[first]
    assert len(err) > 700
    np.testing.assert_allclose(err.std(axis=0), MOCAP_POS_STD, rtol=0.1)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * MOCAP_POS_STD / np.sqrt(len(err)))
    assert abs(np.corrcoef(err[:, 0], err[:, 1])[0, 1]) < 0.12
    # the vehicle's estimate is the one a controller without the load sensor gets, bit for bit
    _, est_pd, _, _ = _drive(_sensor_run(make_pd(), MOCAP_POS_STD, seed=3), n)
    np.testing.assert_array_equal(est, est_pd)


def test_another_controllers_carry_has_no_load_line():
    """The load sensor is compiled in only for a controller that reads it: the PD's sensor carry (and so its
    program and its results) is what it was without it."""
    y0 = plant.hover_state(make_params(0.3), (0.0, 0.0, 1.5))
    from quadload_jax.model.dynamics import to_scalars
    y0 = to_scalars(y0)
    for name in ("pd", "smc", "mpc", "pid-antiswing-observer"):
        est = suite_init(_sensor_run(get_controller(name)[0], None), y0)
        assert "load" not in est and "load_line" not in est, name
    est = suite_init(_sensor_run(make_pid_antiswing(), None), y0)
    assert "load" in est and "load_line" in est


# ---------------------------------------------------------------- closed loop

def _decay_rate(t, r):
    """The decay rate (1/s) of |r|'s envelope: a line through the log of its peaks."""
    a = np.abs(r)
    peaks = [i for i in range(1, len(a) - 1) if a[i] >= a[i - 1] and a[i] > a[i + 1] and a[i] > 1e-4 * a.max()]
    return -np.polyfit(t[peaks], np.log(a[peaks]), 1)[0]


def test_an_initial_swing_decays_faster_than_under_the_pd():
    """The paper's preset, hovering with the load released 5 deg off the vertical: the swing's decay rate."""
    p = make_params(0.3)
    m = square_mission(edge_length=0.0, hover_time=60.0)
    s0 = plant.hover_state(p, m.start, math.radians(5.0))
    cfg = SimConfig(dt=1e-3, duration=4.0, log_every=10)
    rates = {}
    for name, ctrl, gains in (("pd", make_pd(), pd_gains()), ("pid", make_pid_antiswing(), pid_antiswing_gains())):
        r = simulate(p, gains, m, s0, ctrl, cfg)
        rates[name] = _decay_rate(np.asarray(r.log.t), np.asarray(r.log.cable[:, 0]))
    assert rates["pid"] > 1.0 and rates["pid"] > 2.0 * rates["pd"], rates


@pytest.mark.parametrize("cable", ["rigid", pytest.param("hybrid", marks=pytest.mark.slow)])
def test_a_realistic_batch_flies_without_fault_or_altitude_sag(cable):
    """The realistic preset (noise, delays, motor lag, priority mixer, drag; in the default suite with the rigid
    cable, which compiles in a third of the time, and with the hybrid cable and the ground under ``-m slow``) on
    a shortened square at 0.05 and 0.5 kg: no fatal bit, and the altitude's mean error over the last 5 s of the
    hover under 5 mm (the PD sags 25 and 246 mm).  15 s: the integral's take-up of the load (~1.4 s time
    constant) is over by its last 5 s."""
    p = preset("realistic")
    model, kw, env = build(p if cable == "hybrid" else p._replace(cable="rigid", ground=False), 1e-3)
    mission = square_mission(edge_length=0.2, accel_time=0.5, cruise_time=1.0, hover_time=7.0)
    duration = 4 * 2.0 + 7.0
    pb = batch_params(make_params(**kw), load_mass=jnp.asarray([0.05, 0.5]))
    ctrl, gains = get_controller("pid-antiswing")
    out = run_batch(pb, gains, mission, hover_states(pb, mission), ctrl,
                    SimConfig(dt=1e-3, duration=duration, log_every=20, model=model), environment=env,
                    key=jax.random.split(jax.random.PRNGKey(0), 2), batch_key=True, keep_log=True)
    status = np.asarray(out.status)
    assert np.all(status & plant.STATUS_FATAL == 0), status
    t = np.asarray(out.log.t[0])
    last = t >= duration - 5.0
    z_err = np.asarray(out.log.ref_pos[:, :, 2] - out.log.quad_pos[:, :, 2])[:, last]
    assert np.all(np.abs(z_err.mean(axis=1)) < 5e-3), z_err.mean(axis=1)
    assert np.abs(z_err).max() < 0.02  # and no sag left at all (the PD's is 25-246 mm)
