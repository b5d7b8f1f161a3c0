"""Closed-loop rollout: batching, status bits, fault isolation, knowledge settings, decimation, jit reuse, and
the PD loop's steady state against its closed-loop equations.  All in the float32 default; batched runs
must equal single runs to float32 rounding."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.batch import batch_params, hover_states, run_batch, sweep_load_masses
from quadload_jax.simulation.metrics import episodes
from quadload_jax.missions.square import quasi_static_tilt
from quadload_jax.paper import PAPER_MASSES
from quadload_jax.missions.schedules import LoadSchedule, load_mass_at, make_load_schedule
from quadload_jax.simulation.rollout import Conditions, Output, SimConfig, loop_records, simulate

SHORT = SimConfig(dt=1e-3, duration=6.0, log_every=10)
ATOL = 1e-5  # m: batched against single runs, float32


def test_vmap_over_masses_equals_python_loop():
    masses = [0.005, 0.2, 0.5]
    base = make_params(0.3)
    mis = square_mission()
    ctrl, gains = make_pd(), pd_gains()
    batched = sweep_load_masses(masses, ctrl, gains, base, mis, SHORT)
    for i, m in enumerate(masses):
        p = make_params(m)
        single = simulate(p, gains, mis, plant.hover_state(p, mis.start), ctrl, SHORT)
        np.testing.assert_allclose(batched.log.quad_pos[i], single.log.quad_pos, rtol=0, atol=ATOL)
        np.testing.assert_allclose(batched.log.cable[i], single.log.cable, rtol=0, atol=ATOL)
        assert int(batched.status[i]) == int(single.status)


def test_pd_holds_the_whole_mission_for_every_paper_mass():
    base = make_params(0.3)
    res = sweep_load_masses(PAPER_MASSES, make_pd(), pd_gains(), base, square_mission(), SimConfig(), keep_log=False)
    assert np.all(np.asarray(res.status) == 0), res.status
    e = np.asarray(res.metrics["e_max_m"])
    assert np.all(e < 0.01)
    # the altitude error of a controller that knows only m_q is the load's weight over K_pz: m_L g / (m_q K_pz)
    np.testing.assert_allclose(res.metrics["e_max_z_m"], np.array(PAPER_MASSES) * 9.81 / 20.0, rtol=0.02)


@pytest.mark.parametrize("feedforward", [True, False])
def test_pd_steady_acceleration_matches_closed_loop_equations(feedforward):
    """A 20 s constant-acceleration edge (0.1 m/s^2): once the transient has died out, the PD cascade that
    knows only m_q must sit where its closed-loop equations put it.  Vertically m_q (g + K_pz e_z) = M g, so
    e_z = m_L g / (m_q K_pz); horizontally its tilt produces m_q a_x of the M a the pair needs, so the lag is
    e_x = (M a / m_q - a_ff) / K_px (a_ff = a with feed-forward, 0 without); the vehicle pitches by the
    quasi-static tilt atan(a / g) and the cable trails at the same angle.  Means over the last two pendulum
    periods."""
    masses = np.array([0.1, 0.3, 0.5])
    a, ta, g = 0.1, 20.0, 9.81
    mis = square_mission(edge_length=a * ta**2, accel_time=ta, cruise_time=0.0, hover_time=0.0,
                         directions=((1.0, 0.0, 0.0),))
    res = sweep_load_masses(masses, make_pd(feedforward=feedforward), pd_gains(), make_params(0.3), mis,
                            SimConfig(duration=ta))
    assert np.all(np.asarray(res.status) == 0)
    t = np.asarray(res.log.t[0])
    tilt = float(quasi_static_tilt(np.array([a, 0.0, 0.0]), g)[1])
    assert tilt == pytest.approx(math.atan(a / g))
    for i, m_l in enumerate(masses):
        period = 2 * math.pi * math.sqrt(1.0 * 0.5 / ((1.0 + m_l) * g))
        w = (t >= ta - 2 * period) & (t < ta)
        err = np.asarray(res.log.ref_pos[i] - res.log.quad_pos[i])[w]
        lag = ((1.0 + m_l) * a - (a if feedforward else 0.0)) / 10.0
        assert err[:, 0].mean() == pytest.approx(lag, rel=0.02), m_l
        assert err[:, 2].mean() == pytest.approx(m_l * g / 20.0, rel=0.01), m_l
        assert np.asarray(res.log.euler[i, :, 1])[w].mean() == pytest.approx(tilt, rel=0.01), m_l
        r = np.asarray(res.log.cable[i, :, 0])[w]
        assert np.arcsin(-r.mean() / 0.5) == pytest.approx(tilt, rel=0.02), m_l


def test_attitude_error_rate_matters():
    """With the body rate alone as the D term (no rate of the commanded angle) the loop is lightly damped
    (docs/model.md, 'Controllers'); in our model the swing grows over the mission for 0.2 kg and beyond
    6 deg from 0.3 kg."""
    base = make_params(0.3)
    mis = square_mission()
    masses = [0.2, 0.3, 0.5]
    good = sweep_load_masses(masses, make_pd(), pd_gains(), base, mis, SimConfig(), keep_log=False)
    naive = sweep_load_masses(masses, make_pd(attitude_rate_ff=False), pd_gains(), base, mis, SimConfig(), keep_log=False)
    phi_good = np.asarray(good.metrics["phi_max_deg"])
    phi_naive = np.asarray(naive.metrics["phi_max_deg"])
    assert np.all(phi_good < 0.5) and np.all(np.asarray(good.status) == 0)
    assert phi_naive[0] > 3 * phi_good[0]
    assert np.all(phi_naive[1:] > 6.0)
    assert np.all(np.asarray(naive.status)[1:] & plant.STATUS_TILT)


def test_load_estimate_removes_altitude_offset():
    base = make_params(0.3)
    mis = square_mission()
    res = sweep_load_masses([0.3], make_pd(), pd_gains(), base, mis, SimConfig(duration=20.0), estimate_load=True)
    assert float(res.metrics["e_max_z_m"][0]) < 2e-3


def test_diverging_member_is_flagged_and_isolated():
    base = make_params(0.3)
    mis = square_mission()
    params_b = batch_params(base, load_mass=jnp.array([0.1, 0.3, 0.5]))
    s0 = hover_states(params_b, mis)
    g = pd_gains()
    gains_b = jax.tree_util.tree_map(lambda x: jnp.stack([x, x, x]), g)
    gains_b = gains_b._replace(kd_att=gains_b.kd_att.at[1].set(-40.0))  # member 1: negative damping
    res = run_batch(params_b, gains_b, mis, s0, make_pd(), SHORT, episodes=episodes(mis, SHORT.duration),
                    keep_log=True, batch_gains=True)
    status = np.asarray(res.status)
    assert status[1] & plant.STATUS_FATAL, status
    assert status[0] == 0 and status[2] == 0
    assert np.all(np.isfinite(np.asarray(res.log.quad_pos)))  # frozen, not NaN
    for i in (0, 2):
        p = jax.tree_util.tree_map(lambda x: x[i], params_b)
        single = simulate(p, g, mis, plant.hover_state(p, mis.start), make_pd(), SHORT)
        np.testing.assert_allclose(res.log.quad_pos[i], single.log.quad_pos, atol=ATOL)


def test_slack_cable_is_flagged():
    """Load swung 60 deg to +x, vehicle pitched 40 deg towards it: the thrust has a component along the
    cable (T = m_q m_L/(M L) (|dv|^2 - F.d/m_q) < 0), so the cable is slack at once."""
    p = make_params(0.3)
    mis = square_mission()
    s0 = plant.hover_state(p, mis.start, swing_angle=math.radians(60))._replace(
        euler=jnp.array([0.0, math.radians(40), 0.0]))
    _, aux = plant.vector_field(p, s0, plant.hover_rotor_speeds(p))
    assert float(aux.cable_tension) < 0
    res = simulate(p, pd_gains(), mis, s0, make_pd(), SimConfig(duration=0.1))
    assert int(res.status) & plant.STATUS_SLACK
    assert int(res.status) & plant.STATUS_TILT
    hover = simulate(p, pd_gains(), mis, plant.hover_state(p, mis.start), make_pd(), SimConfig(duration=0.1))
    assert int(hover.status) == 0


def test_float32_default_and_no_recompilation():
    f32 = jnp.float32
    p = make_params(0.3, dtype=f32)
    mis = square_mission(dtype=f32)
    assert p.load_mass.dtype == jnp.float32
    ctrl, g = make_pd(), pd_gains(dtype=f32)
    cfg = SimConfig(duration=1.0)
    simulate(p, g, mis, plant.hover_state(p, mis.start), ctrl, cfg)
    n = simulate._cache_size()
    p2 = make_params(0.45, cable_length=0.7, dtype=f32)
    res = simulate(p2, g._replace(kp_pos=g.kp_pos * 1.1), mis, plant.hover_state(p2, mis.start), ctrl, cfg)
    assert simulate._cache_size() == n
    assert res.log.quad_pos.dtype == jnp.float32


def test_zero_order_hold_and_decimation():
    p = make_params(0.3)
    mis = square_mission()
    g = pd_gains()
    s0 = plant.hover_state(p, mis.start)
    fine = simulate(p, g, mis, s0, make_pd(), SimConfig(duration=4.0, log_every=1))
    coarse = simulate(p, g, mis, s0, make_pd(), SimConfig(duration=4.0, log_every=20))
    np.testing.assert_allclose(coarse.log.quad_pos, fine.log.quad_pos[::20], atol=ATOL)
    np.testing.assert_allclose(coarse.log.t, fine.log.t[::20], atol=1e-6)
    # a controller updated every 5 ms holds its command in between
    held = simulate(p, g, mis, s0, make_pd()._replace(control_every=5), SimConfig(duration=4.0, log_every=5))
    u = np.asarray(held.log.controls_cmd)
    assert np.all(np.isfinite(u)) and int(held.status) == 0
    assert float(np.max(np.abs(held.log.quad_pos - fine.log.quad_pos[::5]))) < 1e-3


def test_initial_swing_is_damped():
    p = make_params(0.3)
    s0 = plant.hover_state(p, (0.0, 0.0, 1.5), swing_angle=math.radians(10))
    # hold position: an edge of zero length
    mis = square_mission(edge_length=0.0, directions=[(1, 0, 0)], hover_time=10.0)
    res = simulate(p, pd_gains(), mis, s0, make_pd(), SimConfig(duration=20.0))
    swing = np.degrees(np.arcsin(np.hypot(*np.asarray(res.log.cable).T) / 0.5))
    assert swing[0] == pytest.approx(10, abs=1e-4)
    assert swing[-200:].max() < swing[:200].max()


def test_load_schedule_drop_and_batching():
    sched = make_load_schedule([0.0, 10.0, 10.0, 75.0], [0.3, 0.3, 0.05, 0.05])
    assert float(load_mass_at(sched, jnp.asarray(9.999))) == pytest.approx(0.3)
    assert float(load_mass_at(sched, jnp.asarray(10.0))) == pytest.approx(0.05)
    ramp = make_load_schedule([5.0, 15.0], [0.4, 0.2])
    assert float(load_mass_at(ramp, jnp.asarray(10.0))) == pytest.approx(0.3)
    assert float(load_mass_at(ramp, jnp.asarray(0.0))) == pytest.approx(0.4)
    with pytest.raises(ValueError):
        make_load_schedule([0.0, 5.0], [0.3, 0.0])
    with pytest.raises(ValueError):
        make_load_schedule([5.0, 1.0], [0.3, 0.2])

    p = make_params(0.3)
    mis = square_mission(edge_length=0.0, hover_time=25.0)
    g = pd_gains()
    s0 = plant.hover_state(p, mis.start)
    cfg = SimConfig(duration=25.0)
    res = simulate(p, g, mis, s0, make_pd(), cfg, load_schedule=sched)
    t = np.asarray(res.log.t)
    z_err = np.asarray(res.log.ref_pos[:, 2] - res.log.quad_pos[:, 2])
    # PD knows only m_q: steady altitude offset m_L g / (m_q K_pz) before and after the drop
    assert z_err[(t > 8) & (t < 10)].mean() == pytest.approx(0.3 * 9.81 / 20, rel=0.02)
    assert z_err[t > 23].mean() == pytest.approx(0.05 * 9.81 / 20, rel=0.02)
    np.testing.assert_allclose(np.asarray(res.log.load_mass)[t >= 10], 0.05, rtol=1e-6)
    # a constant schedule is the same as none
    const = simulate(p, g, mis, s0, make_pd(), SimConfig(duration=3.0), load_schedule=make_load_schedule([0.0], [0.3]))
    plain = simulate(p, g, mis, s0, make_pd(), SimConfig(duration=3.0))
    np.testing.assert_allclose(const.log.quad_pos, plain.log.quad_pos, atol=ATOL)
    # batched schedules (drop time x mass) in one vmapped call equal single runs
    drops = jnp.array([5.0, 12.0])
    scheds = jax.vmap(lambda td: LoadSchedule(jnp.stack([0.0, td, td, 75.0]), jnp.array([0.3, 0.3, 0.05, 0.05])))(drops)
    params_b = batch_params(p, load_mass=jnp.array([0.3, 0.3]))
    out = run_batch(params_b, g, mis, hover_states(params_b, mis), make_pd(), cfg, episodes=episodes(mis, cfg.duration),
                    keep_log=True, batch_gains=False, band_deg=0.2, load_schedule=scheds, batch_schedule=True)
    single = simulate(p, g, mis, s0, make_pd(), cfg, load_schedule=LoadSchedule(scheds.times[1], scheds.masses[1]))
    np.testing.assert_allclose(out.log.quad_pos[1], single.log.quad_pos, atol=ATOL)
    # ... and the other member dropped at its own time
    z_b = np.asarray(out.log.ref_pos[0, :, 2] - out.log.quad_pos[0, :, 2])
    assert z_b[(t > 10) & (t < 12)].mean() == pytest.approx(0.05 * 9.81 / 20, rel=0.05)
    # the loop's options as records: the keywords above are their fields, put into the records by name
    cond, out_rec = loop_records(None, Output(band_deg=0.5), {"load_schedule": scheds, "keep_log": False})
    assert cond == Conditions(load_schedule=scheds) and out_rec == Output(None, False, 0.5)
    with pytest.raises(TypeError, match="load_shedule"):
        simulate(p, g, mis, s0, make_pd(), cfg, load_shedule=sched)
    with pytest.raises(ValueError, match="batched names"):
        run_batch(params_b, g, mis, hover_states(params_b, mis), make_pd(), cfg, batched=("params",))
