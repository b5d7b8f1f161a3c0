"""The hybrid and elastic cables and the ground in the closed loop (rollout, batch, scenarios, CLI).

The hybrid cable's taut mode is the rigid model (float64, a run that never goes slack); a pickup with PD lifts
the load off the ground and holds it, with the steady tension m_L g; a released load falls freely until it
lands; a batch with members in different modes equals a loop; a vehicle that falls hits the ground (fatal);
the command line runs the pickup and refuses bad cable options with one line and exit code 2."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.simulation.batch import batched_rollout
from quadload_jax.model.cable import slack_cable_state, taut_cable_state
from quadload_jax.cli import main
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.missions.square import mission_duration, square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import PlantModel, SimConfig, rollout, simulate
from quadload_jax.missions.load_handling import parse_scenario, scenario_metrics, scenario_setup

G = 9.81


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


@pytest.mark.slow
@pytest.mark.x64
def test_hybrid_taut_mode_is_the_rigid_model():
    p = make_params(0.3, dtype=jnp.float64)
    mis = square_mission(dtype=jnp.float64)
    s0 = plant.hover_state(p, mis.start, math.radians(5.0), dtype=jnp.float64)
    out = {}
    for cable in ("rigid", "hybrid"):
        cfg = SimConfig(dt=1e-3, duration=1.5, log_every=10, model=PlantModel(cable=cable))
        out[cable] = _np(simulate(p, pd_gains(dtype=jnp.float64), mis, s0, make_pd(), cfg))
    a, b = out["rigid"], out["hybrid"]
    assert int(b.status) & plant.STATUS_CABLE_SLACKENED == 0  # never slack
    assert int(a.status) == int(b.status)
    for name in ("quad_pos", "quad_vel", "euler", "body_rates", "cable", "cable_rate", "load_pos", "cable_tension"):
        x, y = getattr(a.log, name), getattr(b.log, name)
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-9 * max(1.0, float(np.max(np.abs(x)))), err_msg=name)


def _scenario_run(spec, cable="hybrid", mass=0.3, duration=None):
    p = make_params(mass)
    sc = parse_scenario(spec)
    mis, s0, c0, rel = scenario_setup(sc, p)
    cfg = SimConfig(dt=1e-3, duration=duration or mission_duration(mis), log_every=10,
                    model=PlantModel(cable=cable, ground=True))
    res = simulate(p, pd_gains(), mis, s0, make_pd(), cfg, init_cable=c0, release_time=rel)
    return p, _np(res)


@pytest.mark.parametrize("cable", ["hybrid", "elastic"])
def test_pickup_with_pd_lifts_the_load_and_holds_it(cable):
    p, res = _scenario_run("pickup:rate=0.5,height=1", cable)
    m = scenario_metrics(res.log)
    status = int(res.status)
    assert status & plant.STATUS_FATAL == 0, plant.describe_status(status)
    assert status & plant.STATUS_CABLE_SLACKENED  # it started slack
    # The cable tautens when the vehicle has climbed 0.2 L = 0.1 m (after the 1 s hover): lift-off soon after.
    assert 1.2 < m["lift_off_s"] < 2.5, m
    z_q, z_l = res.log.quad_pos[-1, 2], res.log.load_pos[-1, 2]
    assert z_l > 0.5  # lifted and carried
    np.testing.assert_allclose(z_q - z_l, 0.5, atol=2e-3)  # hanging straight down on the taut cable
    # Held: the steady tension is the load's weight, the vehicle at the PD's steady offset below 1.4 m.
    np.testing.assert_allclose(res.log.cable_tension[-100:], 0.3 * G, rtol=0.02)
    np.testing.assert_allclose(z_q, 1.4 - 0.3 * G / (1.0 * pd_gains().kp_pos[2]), atol=0.01)
    assert np.all(res.log.load_pos[:, 2] >= -1e-6)  # never into the ground
    d = np.linalg.norm(res.log.load_pos - res.log.quad_pos, axis=1)
    assert np.all(d <= 0.5 * (1 + (1e-6 if cable == "hybrid" else 1e-2)))


@pytest.mark.parametrize("cable", ["hybrid", "elastic"])
def test_a_released_load_falls_freely_and_lands(cable):
    t_rel = 3.0
    _, res = _scenario_run(f"release:time={t_rel}", cable, duration=5.0)
    t, z = res.log.t, res.log.load_pos[:, 2]
    i0 = int(np.searchsorted(t, t_rel))  # first sample at or after the release
    z0, v0 = z[i0], res.log.load_vel[i0, 2]
    fall = np.flatnonzero(z[i0:] > 0.0)
    j = i0 + fall[-1]
    tt = t[i0:j] - t[i0]
    np.testing.assert_allclose(z[i0:j], z0 + v0 * tt - 0.5 * G * tt**2, atol=1e-4)
    landing = t[i0] + (v0 + math.sqrt(v0**2 + 2 * G * z0)) / G
    m = scenario_metrics(res.log)
    assert abs(m["touchdown_s"] - landing) <= 0.011, (m["touchdown_s"], landing)
    assert np.all(z[j + 2:] == 0.0)  # resting on the ground
    assert np.all(res.log.cable_tension[i0 + 1:] == 0.0)
    assert int(res.status) & plant.STATUS_FATAL == 0


@pytest.mark.slow  # CI time (54 s); vmap over members in different cable modes equals a loop: tests/test_cable.py
def test_a_batch_with_members_in_different_modes_equals_a_loop():
    sc = parse_scenario("pickup:rate=0.5,height=1")
    base = make_params(0.3)
    mis, _, _, _ = scenario_setup(sc, base)
    cfg = SimConfig(dt=1e-3, duration=3.0, log_every=10, model=PlantModel(cable="hybrid", ground=True))
    # member 0: the pickup (slack, load on the ground); member 1: a 0.2 m cable, taut, load 0.2 m up.
    runs = []
    for length, slack in ((0.5, True), (0.2, False)):
        p = make_params(0.3, cable_length=length)
        s0 = plant.hover_state(p, mis.start)
        if slack:
            s0, c0 = slack_cable_state(s0, jnp.zeros(3), jnp.zeros(3))
        else:
            c0 = taut_cable_state(p, s0)
        runs.append((p, s0, c0))
    stack = lambda i: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[r[i] for r in runs])  # noqa: E731
    out = _np(jax.jit(lambda pb, sb, cb: batched_rollout(pb, pd_gains(), mis, sb, make_pd(), cfg, init_cable=cb))(
        stack(0), stack(1), stack(2)))
    assert bool(np.any(out.log.cable_tension[0] == 0)) and bool(np.all(out.log.cable_tension[1] > 0))
    for i, (p, s0, c0) in enumerate(runs):
        one = _np(jax.jit(lambda p, s, c: rollout(p, pd_gains(), mis, s, make_pd(), cfg, init_cable=c))(p, s0, c0))
        assert int(out.status[i]) == int(one.status)
        for name in ("quad_pos", "load_pos", "cable_tension"):
            np.testing.assert_allclose(getattr(out.log, name)[i], getattr(one.log, name), rtol=1e-5, atol=1e-5)


def test_a_vehicle_that_cannot_hover_hits_the_ground():
    p = make_params(0.3, max_total_thrust=8.0)  # below m_q g: it falls
    mis = square_mission(edge_length=0.0, hover_time=3.0)
    s0 = plant.hover_state(p, mis.start)
    cfg = SimConfig(dt=1e-3, duration=3.0, log_every=10, model=PlantModel(cable="hybrid", ground=True))
    res = _np(simulate(p, pd_gains(), mis, s0, make_pd(), cfg))
    assert int(res.status) & plant.STATUS_HIT_GROUND
    assert int(res.status) & plant.STATUS_FATAL
    assert np.min(res.log.quad_pos[:, 2]) >= 0.0
    assert np.min(res.log.load_pos[:, 2]) >= -1e-6


@pytest.mark.slow
def test_pickup_from_the_command_line(tmp_path, capsys):
    out, png = tmp_path / "run.npz", tmp_path / "run.png"
    code = main(["simulate", "--controller", "pd", "--load-mass", "0.3", "--cable", "hybrid", "--scenario", "pickup",
                 "--out", str(out), "--plot", str(png), "--json"])
    assert code == 0
    text = capsys.readouterr().out
    assert '"lift_off_s"' in text and '"scenario": "pickup"' in text
    data = np.load(out)
    assert str(data["scenario"]) == "pickup" and str(data["cable_model"]) == "hybrid"
    assert data["load_pos"][0, 2] == 0.0 and data["load_pos"][-1, 2] > 0.5
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("args,needle", [
    (["--cable", "hybrid", "--restitution", "1.5"], "--restitution"),
    (["--cable", "elastic", "--cable-stiffness", "0"], "--cable-stiffness"),
    (["--cable", "elastic", "--cable-damping", "-1"], "--cable-damping"),
    (["--cable", "hybrid", "--ground-friction", "-0.1"], "--ground-friction"),
    (["--cable", "hybrid", "--scenario", "juggle"], "unknown scenario"),
    (["--cable", "hybrid", "--scenario", "pickup:rate=0"], "rate"),
    (["--cable", "hybrid", "--scenario", "pickup:speed=1"], "unknown option"),
    (["--scenario", "pickup"], "--cable hybrid"),
    (["--restitution", "0.5"], "--cable hybrid"),
    (["--cable", "taut"], "--cable"),
])
def test_bad_cable_options_exit_2_with_one_line(args, needle, capsys):
    code = main(["simulate", "--duration", "0.1", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1, err
