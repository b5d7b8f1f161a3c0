"""Metric definitions on synthetic logs with known answers (float32); the online accumulation against the
full-log definitions on real closed loops (float64: the two must agree to rounding); the load-swing metrics
and the settle hover before the mission."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.simulation.metrics import Episodes, compute_metrics
from quadload_jax.simulation.rollout import Log

DEG = np.pi / 180
L_CABLE = 0.5


def synthetic_log(t, roll_deg, pitch_deg, err_xy=(0.0, 0.0), ref_acc=None, cable=None):
    n = t.shape[0]
    z = np.zeros((n, 3))
    euler = np.stack([roll_deg * DEG, pitch_deg * DEG, np.zeros(n)], axis=1)
    ref_pos = np.zeros((n, 3))
    ref_pos[:, 0] += err_xy[0]
    ref_pos[:, 1] += err_xy[1]
    acc = np.zeros((n, 3)) if ref_acc is None else ref_acc
    f = lambda a: jnp.asarray(a)  # noqa: E731
    cable = np.zeros((n, 2)) if cable is None else cable
    return Log(t=f(t), quad_pos=f(z), quad_vel=f(z), euler=f(euler), body_rates=f(z), cable=f(cable),
               cable_rate=f(np.zeros((n, 2))), load_pos=f(z), load_vel=f(z), load_mass=f(np.ones(n)), cable_tension=f(np.ones(n)),
               controls=f(np.zeros((n, 4))), controls_cmd=f(np.zeros((n, 4))), rotor_speeds=f(np.zeros((n, 4))),
               ref_pos=f(ref_pos), ref_vel=f(z), ref_acc=f(acc), desired_euler=f(z), status=f(np.zeros(n, int)))


def test_paper_stabilisation_time_first_entry_after_peak():
    t = np.arange(0, 20, 0.01)
    # roll episode from 5 s: rises to 1 deg at 6 s, back inside 0.2 deg at 8 s, ripples out again at 9 s
    roll = np.where((t >= 5) & (t < 6), (t - 5), 0.0)
    roll = np.where((t >= 6) & (t < 8), 1.0 - 0.45 * (t - 6), roll)
    roll = np.where((t >= 8) & (t < 20), 0.1, roll)
    roll = np.where((t >= 9) & (t < 9.5), 0.3, roll)
    eps = Episodes(roll=((5.0, 20.0),), pitch=(), roll_rel=((5.0, 20.0),), pitch_rel=())
    m = compute_metrics(synthetic_log(t, roll, np.zeros_like(t), (0.03, 0.04)), eps, 0.5)
    # first entry after the peak: 1 - 0.45 (t - 6) <= 0.2  ->  t = 7.78 (next sample on the 10 ms grid)
    assert abs(float(m["t_smax_roll_s"]) - (7.78 - 5.0)) < 0.011
    # last exit: leaves at 9.5 s
    assert abs(float(m["t_settle_exit_s"]) - 4.5) < 0.011
    assert abs(float(m["phi_max_deg"]) - 1.0) < 0.01
    assert abs(float(m["e_max_m"]) - 0.05) < 1e-7
    assert abs(float(m["e_max_x_m"]) - 0.03) < 1e-7


def test_episode_that_never_leaves_the_band_is_zero_and_censoring():
    t = np.arange(0, 10, 0.01)
    roll = 0.1 * np.sin(t)
    pitch = np.where(t >= 2, 1.0, 0.0)  # never comes back: censored at the window length
    eps = Episodes(roll=((0.0, 10.0),), pitch=((2.0, 10.0),), roll_rel=(), pitch_rel=())
    m = compute_metrics(synthetic_log(t, roll, pitch), eps, 0.5)
    assert float(m["t_smax_roll_s"]) == 0.0
    assert abs(float(m["t_smax_pitch_s"]) - 8.0) < 1e-6


def test_relative_settling_uses_quasi_static_tilt():
    t = np.arange(0, 10, 0.01)
    a = np.where((t >= 1) & (t < 6), 0.5, 0.0)  # x acceleration demand
    theta_ref = np.degrees(np.arctan(a / 9.81))
    pitch = theta_ref + np.where((t >= 1) & (t < 3), 1.0 * np.exp(-(t - 1) * 3), 0.0)
    acc = np.zeros((t.size, 3))
    acc[:, 0] = a
    eps = Episodes(roll=(), pitch=(), roll_rel=(), pitch_rel=((1.0, 6.0), (6.0, 10.0)))
    m = compute_metrics(synthetic_log(t, np.zeros_like(t), pitch, ref_acc=acc), eps, 0.5)
    expected = np.log(1 / 0.2) / 3  # exp(-3 s) = 0.2
    assert abs(float(m["t_settle_rel_s"]) - expected) < 0.02
    # plain pitch would count the 2.9 deg quasi-static tilt as unsettled
    assert float(m["theta_max_deg"]) > 2.8


@pytest.mark.x64
def test_online_metrics_equal_full_log_metrics():
    """The metrics accumulated in the scan's carry equal those computed from the full log (PD and the
    chattering sign-SMC, whose ripples exercise every episode rule), over the whole mission."""
    from quadload_jax.simulation.batch import sweep_load_masses
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.simulation.metrics import episodes, METRIC_NAMES
    from quadload_jax.missions.square import square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig

    mis = square_mission(dtype=jnp.float64)
    eps = episodes(mis)
    full_log_metrics = jax.jit(compute_metrics, static_argnames=("episodes", "band_deg"))
    for name in ("pd", "smc"):
        ctrl, gains = get_controller(name, dtype=jnp.float64)
        res = sweep_load_masses([0.05, 0.3], ctrl, gains, make_params(0.3, dtype=jnp.float64), mis,
                                SimConfig(log_every=10), keep_log=True)
        for i in range(2):
            log = jax.tree_util.tree_map(lambda x: x[i], res.log)
            ref = full_log_metrics(log, episodes=eps, cable_length=0.5)
            for k in METRIC_NAMES:
                np.testing.assert_allclose(res.metrics[k][i], ref[k], rtol=1e-9, atol=1e-9, err_msg=f"{name} {k}")


def _conical_swing(t, angle_deg, omega=4.4):
    """Cable offsets (r, s) of a load circling at the swing angle ``angle_deg`` (its envelope, exactly)."""
    rho = L_CABLE * np.sin(np.radians(angle_deg))
    return np.stack([rho * np.cos(omega * t), rho * np.sin(omega * t)], axis=1)


def test_swing_settling_follows_the_envelope():
    """A swing decaying as A exp(-lam (t - t0)) after each change settles ln(A / band) / lam after it (last
    exit, within one sample); the RMS is the angle's; the maximum over windows is taken."""
    t = np.arange(0, 12, 0.01)
    lam, band = 0.8, 0.2
    angle = np.where(t >= 1.0, 3.0 * np.exp(-lam * (t - 1.0)), 0.0)  # window 1: from 3 deg at 1 s
    angle = np.where(t >= 6.0, 1.0 * np.exp(-lam * (t - 6.0)), angle)  # window 2: 1 deg at 6 s (shorter)
    log = synthetic_log(t, 0 * t, 0 * t, cable=_conical_swing(t, angle))
    eps = Episodes(roll=(), pitch=(), roll_rel=(), pitch_rel=(), swing=((1.0, 6.0), (6.0, 12.0)), swing_band_deg=band)
    m = compute_metrics(log, eps, L_CABLE)
    assert abs(float(m["t_swing_settle_s"]) - np.log(3.0 / band) / lam) <= 0.0101
    assert abs(float(m["swing_rms_deg"]) - np.sqrt(np.mean(angle**2))) < 1e-4
    assert abs(float(m["swing_max_deg"]) - 3.0) < 1e-3
    # the second window alone: ln(1 / 0.2) / 0.8 = 2.01 s
    m2 = compute_metrics(log, eps._replace(swing=((6.0, 12.0),)), L_CABLE)
    assert abs(float(m2["t_swing_settle_s"]) - np.log(1.0 / band) / lam) <= 0.0101
    # a wider band settles sooner; a swing that never leaves the band settles at once
    m3 = compute_metrics(log, eps._replace(swing_band_deg=0.5), L_CABLE)
    assert abs(float(m3["t_swing_settle_s"]) - np.log(3.0 / 0.5) / lam) <= 0.0101
    m4 = compute_metrics(log, eps._replace(swing_band_deg=5.0), L_CABLE)
    assert float(m4["t_swing_settle_s"]) == 0.0


def _steady_flight(params, a_h):
    """Vehicle attitude, thrust and cable offset of steady horizontal acceleration a_h (m/s^2), the cable at
    the quasi-static offset of :func:`quadload_jax.missions.square.quasi_static_swing`."""
    from quadload_jax.model import plant
    from quadload_jax.missions.square import quasi_static_swing

    g = float(params.gravity)
    total = float(params.quad_mass + params.load_mass)
    f = total * np.array([a_h[0], a_h[1], g])  # thrust vector: M (a + g e_z)
    n = f / np.linalg.norm(f)
    phi = np.arcsin(-n[1])
    theta = np.arcsin(n[0] / np.cos(phi))
    cable = quasi_static_swing(np.array([a_h[0], a_h[1], 0.0]), float(params.cable_length), g)
    state = plant.State(pos=jnp.array([0.0, 0.0, 1.5]), vel=jnp.zeros(3), euler=jnp.array([phi, theta, 0.0]),
                        body_rates=jnp.zeros(3), cable=jnp.asarray(cable), cable_rate=jnp.zeros(2))
    w = np.sqrt(np.linalg.norm(f) / (4.0 * float(params.thrust_coeff)))  # equal speeds: no torque
    return state, jnp.full(4, w), cable


@pytest.mark.x64
def test_quasi_static_swing_is_the_plants_steady_state():
    """With the vehicle accelerating steadily at a_h and the cable at (r, s)_qs, the plant's cable stays put
    (r'' = s'' = 0) while the vehicle accelerates at a_h: the offset is the equilibrium of the model; the load
    trails the acceleration by atan(|a_h| / g)."""
    from quadload_jax.model import plant
    from quadload_jax.model.params import make_params

    params = make_params(0.3, dtype=jnp.float64)
    for a_h in ((0.5, 0.0), (0.0, -0.8), (1.2, 0.7)):
        state, speeds, cable = _steady_flight(params, a_h)
        d, _ = plant.vector_field(params, state, speeds)
        np.testing.assert_allclose(d.cable_rate, 0.0, atol=1e-12)
        np.testing.assert_allclose(d.vel, [a_h[0], a_h[1], 0.0], atol=1e-12)
        angle = np.degrees(np.arcsin(np.linalg.norm(cable) / 0.5))
        assert abs(angle - np.degrees(np.arctan(np.hypot(*a_h) / 9.81))) < 1e-9
        assert np.dot(cable, a_h) < 0  # behind the acceleration


def test_steady_acceleration_has_no_swing_deviation():
    """A load hanging at its quasi-static offset while the reference accelerates (and straight down when it
    does not) deviates by 0: t_swing_settle = 0, though the swing angle itself is 2.9 deg."""
    from quadload_jax.missions.square import quasi_static_swing

    t = np.arange(0, 10, 0.01)
    acc = np.zeros((t.size, 3))
    on = (t >= 2) & (t < 7)
    acc[on, 0], acc[on, 1] = 0.4, -0.3
    cable = quasi_static_swing(acc, L_CABLE)
    eps = Episodes(roll=(), pitch=(), roll_rel=(), pitch_rel=(), swing=((0.0, 2.0), (2.0, 7.0), (7.0, 10.0)))
    m = compute_metrics(synthetic_log(t, 0 * t, 0 * t, ref_acc=acc, cable=cable), eps, L_CABLE)
    assert float(m["t_swing_settle_s"]) == 0.0
    assert abs(float(m["swing_max_deg"]) - np.degrees(np.arctan(0.5 / 9.81))) < 1e-3
    # the same offsets read against the wrong (zero) demand deviate by 2.9 deg for the whole window
    m0 = compute_metrics(synthetic_log(t, 0 * t, 0 * t, cable=cable), eps, L_CABLE)
    assert abs(float(m0["t_swing_settle_s"]) - 5.0) < 0.011


def _old_formulas(log, cable_length):
    """The metrics that do not depend on episodes, written as before the settle option existed."""
    err = log.ref_pos - log.quad_pos
    e_h = jnp.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)
    deg = 180.0 / jnp.pi
    rs = jnp.sqrt(jnp.sum(log.cable**2, axis=-1))
    return {
        "e_max_m": jnp.max(e_h), "e_max_x_m": jnp.max(jnp.abs(err[:, 0])), "e_max_y_m": jnp.max(jnp.abs(err[:, 1])),
        "e_max_z_m": jnp.max(jnp.abs(err[:, 2])), "rms_xy_m": jnp.sqrt(jnp.mean(e_h**2)),
        "rms_z_m": jnp.sqrt(jnp.mean(err[:, 2] ** 2)), "phi_max_deg": jnp.max(jnp.abs(log.euler[:, 0]) * deg),
        "theta_max_deg": jnp.max(jnp.abs(log.euler[:, 1]) * deg),
        "swing_max_deg": jnp.max(jnp.arcsin(jnp.clip(rs / cable_length, 0.0, 1.0)) * deg),
    }


@pytest.fixture(scope="module")
def settle_runs():
    """PD at 0.3 kg (float64) on the square with a 5 s settle hover (80 s) and without (75 s), logs kept."""
    from quadload_jax.simulation.batch import sweep_load_masses
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.simulation.metrics import episodes
    from quadload_jax.missions.square import mission_duration, square_mission
    from quadload_jax.model.params import make_params
    from quadload_jax.simulation.rollout import SimConfig

    with jax.enable_x64(True):
        ctrl, gains = get_controller("pd", dtype=jnp.float64)
        out = {}
        for settle in (0.0, 5.0):
            mis = square_mission(settle_time=settle, dtype=jnp.float64)
            cfg = SimConfig(duration=mission_duration(mis))
            res = sweep_load_masses([0.3], ctrl, gains, make_params(0.3, dtype=jnp.float64), mis, cfg, keep_log=True)
            log = jax.tree_util.tree_map(lambda x: np.asarray(x[0]) if x is not None else None, res.log)
            out[settle] = (mis, episodes(mis, cfg.duration), log, {k: float(v[0]) for k, v in res.metrics.items()})
    return out


@pytest.mark.x64
def test_settle_hover_is_excluded_from_every_metric(settle_runs):
    """With a 5 s hover first (80 s run): the reference hovers at the start until 5 s; the online metrics,
    the full-log metrics and the metrics of the log cut at 5 s agree (so no sample of the hover counts);
    the take-up transient would have changed them."""
    from quadload_jax.simulation.metrics import METRIC_NAMES

    mis, eps, log, online = settle_runs[5.0]
    assert eps.start == 5.0 and eps.pitch[0][0] == 5.0 and eps.roll[0][0] == 20.0 and eps.swing[-1][1] == 80.0
    before = log.t < 5.0
    np.testing.assert_array_equal(log.ref_pos[before], np.broadcast_to(np.asarray(mis.start), (before.sum(), 3)))
    assert np.all(log.ref_vel[before] == 0.0) and np.all(log.ref_acc[before] == 0.0)
    assert log.ref_acc[~before][0, 0] > 0.0  # the first edge accelerates from 5 s on
    metrics = jax.jit(compute_metrics, static_argnames=("episodes",))
    jlog = jax.tree_util.tree_map(jnp.asarray, log)
    full = metrics(jlog, eps, 0.5)
    sliced = metrics(jax.tree_util.tree_map(lambda x: x[~before], jlog), eps._replace(start=0.0), 0.5)
    for k in METRIC_NAMES:
        np.testing.assert_allclose(online[k], full[k], rtol=1e-9, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(full[k], sliced[k], rtol=1e-12, atol=1e-15, err_msg=k)
    unmasked = metrics(jlog, eps._replace(start=0.0), 0.5)
    assert float(unmasked["rms_z_m"]) != float(full["rms_z_m"])


@pytest.mark.x64
def test_settle_hover_shifts_the_mission(settle_runs):
    """After the hover the closed loop flies the same mission: the tracking errors 5 s later match those of
    the run without hover once the take-up transient has died out (the last edge and the final hover)."""
    _, _, log0, m0 = settle_runs[0.0]
    _, _, log5, m5 = settle_runs[5.0]
    late0 = log0.t >= 50.0
    late5 = log5.t >= 55.0
    e0 = log0.ref_pos[late0] - log0.quad_pos[late0]
    e5 = log5.ref_pos[late5] - log5.quad_pos[late5]
    np.testing.assert_allclose(e5, e0, atol=2e-5)
    assert abs(m5["e_max_m"] - m0["e_max_m"]) < 0.1 * m0["e_max_m"]


@pytest.mark.x64
def test_no_settle_hover_keeps_the_metrics_bit_for_bit(settle_runs):
    """settle_time = 0: no sample is masked and the metrics are the unmodified formulas, to the bit."""
    _, eps, log, online = settle_runs[0.0]
    assert eps.start == 0.0
    jlog = jax.tree_util.tree_map(jnp.asarray, log)
    new = jax.jit(compute_metrics, static_argnames=("episodes",))(jlog, eps, 0.5)
    for k, v in jax.jit(_old_formulas, static_argnums=1)(jlog, 0.5).items():
        assert float(new[k]) == float(v), k
