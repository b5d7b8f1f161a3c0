"""Studies with a cable that can go slack: the batch-level branch of the hybrid cable, the log's interval
peak tension and jerk impulse, the realistic preset's cable, scenario sweeps, releases in the drop sweep
and the critical-mass search in a descent with the slack region beside it."""

from __future__ import annotations

import collections
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax.cli import main
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.controllers.registry import controller_options, get_controller
from quadload_jax.critical_mass.analytic import critical_vertical_mass
from quadload_jax.critical_mass.drops import drop_sweep
from quadload_jax.critical_mass.evaluate import evaluate_cells, scaled_mission
from quadload_jax.critical_mass.surface import simulated_surface, surface_rows
from quadload_jax.model.integrators import batch_cond
from quadload_jax.missions.square import mission_duration, reference
from quadload_jax.model.params import make_params
from quadload_jax.presets import model_of, preset
from quadload_jax.simulation.rollout import PlantModel, SimConfig, simulate
from quadload_jax.missions.load_handling import parse_scenario, scenario_metrics, scenario_setup
from quadload_jax.sweep.scenarios import ScenarioSweep, chunk_file, run_scenario_sweep
from quadload_jax.sweep.spec import plant_from_json, plant_to_json
from quadload_jax.sweep.store import SweepError

G = 9.81


# ----------------------------------------------------------------------------------------------------------
# batch_cond: a branch inside a named vmap


def _branchy(x, axis_name):
    return batch_cond(x > 0, lambda: jnp.sin(x) * 3.0, lambda: x**2, axis_name)


@pytest.mark.parametrize("xs", [[1.0, 2.0, 3.0], [-1.0, -2.0, -3.0], [1.0, -2.0, 3.0]])
def test_batch_cond_equals_lax_cond_per_member_values_and_gradients(xs):
    x = jnp.asarray(xs)
    want = jax.vmap(lambda v: _branchy(v, None))(x)
    got = jax.vmap(lambda v: _branchy(v, "b"), axis_name="b")(x)
    np.testing.assert_array_equal(got, want)
    g_want = jax.grad(lambda v: jnp.sum(jax.vmap(lambda u: _branchy(u, None))(v)))(x)
    g_got = jax.grad(lambda v: jnp.sum(jax.vmap(lambda u: _branchy(u, "b"), axis_name="b")(v)))(x)
    np.testing.assert_array_equal(g_got, g_want)


def test_batch_cond_stays_a_conditional_in_the_compiled_batch():
    """Under a named vmap the branch is a real conditional (not a select of both branches)."""
    x = jnp.arange(4.0)
    named = jax.jit(jax.vmap(lambda v: _branchy(v, "b"), axis_name="b")).lower(x).as_text()
    plain = jax.jit(jax.vmap(lambda v: _branchy(v, None))).lower(x).as_text()
    assert "case" in named or "conditional" in named
    assert not ("case" in plain or "conditional" in plain)


def test_nested_batch_conds_trace_each_branch_once():
    """A branch function is traced once, though the mixed branch evaluates it again: nested batch_conds (the
    hybrid cable's step holds four levels) cost linear tracing, not 2x per level.  The values stay
    lax.cond's."""
    calls = collections.Counter()

    def inner(x, name):
        def t():
            calls["inner_true"] += 1
            return jnp.sin(x)

        def f():
            calls["inner_false"] += 1
            return x**2
        return batch_cond(x > 1, t, f, name)

    def outer(x, name):
        def t():
            calls["outer_true"] += 1
            return inner(x, name) * 3.0

        def f():
            calls["outer_false"] += 1
            return inner(-x, name)
        return batch_cond(x > 0, t, f, name)

    x = jnp.array([-2.0, 0.5, 1.5, 3.0])
    got = jax.vmap(lambda v: outer(v, "b"), axis_name="b")(x)
    assert calls == {"outer_true": 1, "outer_false": 1, "inner_true": 2, "inner_false": 2}
    np.testing.assert_array_equal(got, jax.vmap(lambda v: outer(v, None))(x))


# ----------------------------------------------------------------------------------------------------------
# the log's interval peak tension and jerk impulse


def test_pickup_log_peak_tension_and_jerk_impulse():
    p = make_params(0.3)
    mis, s0, c0, _ = scenario_setup(parse_scenario("pickup:rate=0.5,height=1"), p)
    cfg = SimConfig(dt=1e-3, duration=4.0, log_every=10, model=PlantModel(cable="hybrid", ground=True))
    log = jax.tree_util.tree_map(np.asarray, simulate(p, pd_gains(), mis, s0, make_pd(), cfg, init_cable=c0).log)
    # the sampled tension (the logged one less the interval's jerks averaged over it) is at most the peak
    sampled = log.cable_tension - log.cable_impulse / 0.01
    assert np.all(log.cable_tension_peak >= sampled - 1e-5)
    jerks = np.flatnonzero(log.cable_impulse > 0)
    assert jerks.size >= 1
    k = jerks[0]
    assert log.cable_tension[k] >= log.cable_impulse[k] / 0.01 > 0  # the interval of the jerk is not slack
    # the plastic jerk gives the resting load the common velocity along the cable: J = m_L v_z(after), the
    # load's momentum one log interval later less what gravity and the tension added in between (small)
    v_after = log.load_vel[k + 1, 2]
    np.testing.assert_allclose(log.cable_impulse[k], 0.3 * v_after, rtol=0.1)
    m = scenario_metrics(log)
    assert float(m["peak_impulse_ns"]) == pytest.approx(float(log.cable_impulse.max()))
    assert float(m["peak_tension_n"]) == pytest.approx(float(log.cable_tension_peak.max()))  # a jerk is no tension
    # traceable: the jitted metrics equal the eager ones
    mj = jax.jit(scenario_metrics)(jax.tree_util.tree_map(jnp.asarray, log))
    for key in m:
        np.testing.assert_allclose(np.asarray(mj[key]), np.asarray(m[key]), rtol=1e-6, equal_nan=True)


# ----------------------------------------------------------------------------------------------------------
# presets


def test_realistic_preset_has_the_hybrid_cable_and_the_ground_and_the_paper_keeps_the_rod():
    real, paper = preset("realistic"), preset("paper")
    assert (real.cable, real.ground) == ("hybrid", True)
    assert (paper.cable, paper.ground) == ("rigid", False)
    m = model_of(real, 0.001)
    assert (m.cable, m.ground) == ("hybrid", True)
    assert model_of(paper, 0.001) == PlantModel()
    assert plant_from_json(plant_to_json(real)) == real
    old = plant_to_json(real)
    del old["cable"], old["ground"]  # a sweep folder written before the cable existed
    assert (plant_from_json(old).cable, plant_from_json(old).ground) == ("rigid", False)


def _cli(capsys, *args):
    code = main(list(args))
    return code, capsys.readouterr()


@pytest.mark.parametrize("args, needle", [
    (("simulate", "--ground", "--duration", "1"), "--ground needs"),
    (("sweep", "--climb-rates", "1", "--out", "OUT"), "--climb-rates needs --scenario"),
    (("sweep", "--scenario", "pickup", "--masses", "0.1", "--out", "OUT"), "needs a cable that can go slack"),
    (("sweep", "--scenario", "release", "--cable", "hybrid", "--climb-rates", "1", "--out", "OUT"),
     "--climb-rates applies to pickup"),
    (("sweep", "--scenario", "pickup:rate=0", "--cable", "hybrid", "--out", "OUT"), "--scenario"),
    (("sweep", "--scenario", "pickup", "--cable", "hybrid", "--climb-rates", "5", "--out", "OUT"),
     "--climb-rates"),
    (("critical-mass", "--recovery", "--drop-kind", "release", "--out", "OUT"), "--drop-kind release needs"),
    (("critical-mass", "--direction", "sideways", "--out", "OUT"), "--direction"),
])
def test_bad_slack_study_options_get_one_line_and_exit_2(tmp_path, capsys, args, needle):
    code, out = _cli(capsys, *[str(tmp_path / "o") if a == "OUT" else a for a in args])
    assert code == 2, out.err
    assert needle in out.err
    assert out.err.count("\n") == 1, out.err


# ----------------------------------------------------------------------------------------------------------
# scenario sweeps


def _pickup_sweep(**kw):
    return ScenarioSweep("pickup", {"height": 1.0}, ("pd",), (0.3,), (0.5, 1.0), (0.5,), (0,),
                         preset("paper")._replace(cable="hybrid", ground=True), **kw)


@pytest.mark.slow
def test_scenario_sweep_rows_equal_single_runs_and_resume_loses_nothing(tmp_path):
    sweep = _pickup_sweep()
    out = str(tmp_path / "sw")
    rows = run_scenario_sweep(sweep, out, chunk_size=1, progress=False)
    assert len(rows) == 2 and [r["member_id"] for r in rows] == [0, 1]
    for r in rows:
        p = make_params(r["load_mass_kg"], cable_length=r["cable_length_m"])
        mis, s0, c0, _ = scenario_setup(parse_scenario(f"pickup:rate={r['climb_rate_m_s']},height=1"), p)
        cfg = SimConfig(dt=1e-3, duration=mission_duration(scenario_setup(
            parse_scenario("pickup:rate=0.5,height=1"), p)[0]), log_every=10,
            model=PlantModel(cable="hybrid", ground=True))
        res = simulate(p, pd_gains(), mis, s0, make_pd(), cfg, init_cable=c0)
        m = scenario_metrics(jax.tree_util.tree_map(np.asarray, res.log))
        assert r["status"] == int(res.status)
        assert r["lift_off_s"] == pytest.approx(float(m["lift_off_s"]), abs=1e-6)
        assert r["peak_tension_n"] == pytest.approx(float(m["peak_tension_n"]), rel=1e-4)
        assert r["tension_ratio"] == pytest.approx(r["peak_tension_n"] / (r["load_mass_kg"] * G), rel=1e-6)
        assert 1.0 < r["lift_off_s"] < 3.0 and r["peak_impulse_ns"] > 0
    # a faster climb jerks harder: the impulse grows with the climb rate at each mass
    j = {r["climb_rate_m_s"]: r["peak_impulse_ns"] for r in rows}
    assert j[1.0] > j[0.5]
    # interrupted after the first chunk: resume runs only the missing one and gives the same rows
    os.remove(chunk_file(out, "pd", 1))
    again = run_scenario_sweep(sweep, out, chunk_size=1, resume=True, progress=False)
    assert [r["member_id"] for r in again] == [0, 1]
    for a, b in zip(rows, again):
        for k, v in a.items():
            assert (v == b[k]) or (isinstance(v, float) and math.isnan(v) and math.isnan(b[k])), k
    with pytest.raises(SweepError, match="already"):
        run_scenario_sweep(sweep, out, chunk_size=1, progress=False)
    with pytest.raises(SweepError, match="another"):
        run_scenario_sweep(sweep._replace(masses=(0.2,)), out, chunk_size=1, resume=True, progress=False)


@pytest.mark.slow
def test_scenario_sweep_command_writes_the_columns(tmp_path, capsys):
    out = tmp_path / "cli"
    code, printed = _cli(capsys, "sweep", "--scenario", "setdown:height=0.5", "--controllers", "pd", "--masses", "0.2",
             "--climb-rates", "0.3,0.5", "--cable-lengths", "0.5", "--cable", "hybrid", "--out", str(out),
             "--no-progress")
    assert code == 0, printed.err
    import csv

    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2
    for key in ("peak_tension_n", "peak_swing_deg", "touchdown_s", "climb_rate_m_s", "cable_length_m",
                "tension_ratio", "status_text"):
        assert key in rows[0]
    for row in rows:  # the load is set down: it touches the ground and the cable slackens
        assert math.isfinite(float(row["touchdown_s"])) and abs(float(row["load_height_end_m"])) < 2e-3
        assert int(row["status"]) & plant.STATUS_FATAL == 0


# ----------------------------------------------------------------------------------------------------------
# releases in the drop sweep


@pytest.mark.slow
def test_release_in_the_drop_sweep_needs_a_slack_cable_and_lets_the_load_fall():
    ctrls = {"pd": get_controller("pd", **controller_options("pd", physics_dt=1e-3))}
    with pytest.raises(ValueError, match="release needs"):
        drop_sweep(ctrls, change_times=(7.5,), masses=(0.3,), kind="release")
    rows, logs, meta = drop_sweep(ctrls, change_times=(7.5,), masses=(0.3,), kind="release", log_dt=0.05,
                                  plant=preset("paper")._replace(cable="hybrid", ground=True))
    assert len(rows) == 1 and rows[0]["status"] & plant.STATUS_FATAL == 0
    log = logs["pd"]
    i = int(np.flatnonzero(~np.isnan(meta["t_change"]))[0])
    assert np.all(log.cable_tension[i, 160:] == 0.0)  # 8 s on: released, no tension
    assert log.load_pos[i, -1, 2] == pytest.approx(0.0, abs=1e-6)  # on the ground
    assert log.load_pos[1 - i, -1, 2] > 0.5  # the baseline still carries it
    # without the load the PD (which knows only m_q) climbs back by m_L g / (m_q K_pz)
    assert rows[0]["z_jump_m"] == pytest.approx(0.3 * G / pd_gains().kp_pos[2], rel=0.05)


# ----------------------------------------------------------------------------------------------------------
# the critical mass in a descent, the slack region


def test_descent_mission_and_the_vertical_formula():
    m = scaled_mission(4.0, direction="down")
    d = 4.0 * 2.5 * 12.5
    np.testing.assert_allclose(np.asarray(m.start), [0.0, 0.0, 1.5 + d])
    end = reference(m, 15.0)
    np.testing.assert_allclose(np.asarray(end.pos), [0.0, 0.0, 1.5], atol=1e-4)
    assert float(reference(m, 1.0).acc[2]) == pytest.approx(-4.0)
    assert float(reference(m, 14.0).acc[2]) == pytest.approx(4.0)  # braking the descent: upward
    u1, a, mq = 20.0, 4.0, 1.0
    mcm = float(critical_vertical_mass(u1, a, mq, G))
    assert (mq + mcm) * (G + a) == pytest.approx(u1)
    assert math.isnan(float(critical_vertical_mass(5.0, 4.0, mq, G)))


@pytest.mark.slow
def test_realistic_descent_slackens_light_loads_rigid_flags_them_hybrid_flies_them():
    """Load drag in a fast descent lifts a light load towards the vehicle: the cable goes slack.  The rigid
    rod flags the run fatal (its model no longer holds); the hybrid cable flies it and meets the mission."""
    ctrl, gains = get_controller("pd", **controller_options("pd", physics_dt=1e-3))
    real = preset("realistic")
    # 0.2 kg: below the vertical thrust bound 20 N/(g + 6 m/s^2) - m_q = 0.265 kg, which braking needs
    th, ac, ms = np.full(2, 20.0), np.full(2, 6.0), np.array([0.05, 0.2])
    hyb = evaluate_cells(ctrl, gains, th, ac, ms, plant=real, direction="down")
    assert list(hyb["slack"]) == [True, False]
    assert list(hyb["pass"]) == [True, True]
    rig = evaluate_cells(ctrl, gains, th, ac, ms, plant=real._replace(cable="rigid", ground=False),
                         direction="down")
    assert rig["status"][0] & plant.STATUS_SLACK and not rig["pass"][0]
    assert rig["pass"][1]
    # the surface's slack map: the grid's two masses, the lighter one slack
    s = simulated_surface(ctrl, gains, [20.0], [6.0], method="grid", n_mass=2, m_range=(0.05, 0.2),
                          plant=real, direction="down", unlimited=False)
    assert s.slack_share[0, 0] == pytest.approx(0.5) and s.slack_mass[0, 0] == pytest.approx(0.05)  # <= m_cm
    assert s.m_cm[0, 0] == pytest.approx(0.2)
    row = surface_rows([s])[0]
    assert row["direction"] == "down" and row["slack_share"] == pytest.approx(0.5)
    assert row["m_cm_analytic_kg"] == pytest.approx(float(critical_vertical_mass(20.0, 6.0, 1.0, G)), rel=1e-5)
