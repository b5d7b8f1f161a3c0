"""Metric definitions on synthetic logs with known answers (float32); the online accumulation against the
full-log definitions on real closed loops (float64: the two must agree to rounding)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.metrics import Episodes, compute_metrics
from quadload_jax.rollout import Log

DEG = np.pi / 180


def synthetic_log(t, roll_deg, pitch_deg, err_xy=(0.0, 0.0), ref_acc=None):
    n = t.shape[0]
    z = np.zeros((n, 3))
    euler = np.stack([roll_deg * DEG, pitch_deg * DEG, np.zeros(n)], axis=1)
    ref_pos = np.zeros((n, 3))
    ref_pos[:, 0] += err_xy[0]
    ref_pos[:, 1] += err_xy[1]
    acc = np.zeros((n, 3)) if ref_acc is None else ref_acc
    f = lambda a: jnp.asarray(a)  # noqa: E731
    return Log(t=f(t), quad_pos=f(z), quad_vel=f(z), euler=f(euler), body_rates=f(z), cable=f(np.zeros((n, 2))),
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
    from quadload_jax.batch import sweep_load_masses
    from quadload_jax.controllers.registry import get_controller
    from quadload_jax.metrics import episodes, METRIC_NAMES
    from quadload_jax.mission import square_mission
    from quadload_jax.params import make_params
    from quadload_jax.rollout import SimConfig

    mis = square_mission(dtype=jnp.float64)
    eps = episodes(mis)
    full_log_metrics = jax.jit(compute_metrics, static_argnames=("episodes", "band_deg"))
    for name in ("pd", "smc"):
        ctrl, gains = get_controller(name, dtype=jnp.float64)
        res = sweep_load_masses([0.05, 0.3], ctrl, gains, make_params(0.3, dtype=jnp.float64), mis,
                                SimConfig(log_every=10), keep_log=True)
        for i in range(2):
            log = type(res.log)(*[x[i] for x in res.log])
            ref = full_log_metrics(log, episodes=eps, cable_length=0.5)
            for k in METRIC_NAMES:
                np.testing.assert_allclose(res.metrics[k][i], ref[k], rtol=1e-9, atol=1e-9, err_msg=f"{name} {k}")
