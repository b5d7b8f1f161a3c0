"""Critical motion mass (quadload_jax.critical_mass) and load schedules from text (quadload_jax.missions.schedules).

Analytic formulas against hand values (float64); the simulated surface on a tiny grid (monotone in the
thrust limit, never above the hover limit); the CSV format; schedule parsing; the batched drop experiment
against single runs (float64); the command's refusals.  Short horizons and float32 for the closed loops
(the file runs in well under a minute).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import critical_mass as cm
from quadload_jax.simulation.batch import slice_log
from quadload_jax.commands import critical_mass as cm_command
from quadload_jax.commands.common import CLIError, Parser
from quadload_jax.controllers.registry import get_controller
from quadload_jax.critical_mass.surface import _grid_result
from quadload_jax.io import read_csv
from quadload_jax.missions.square import SQUARE_DIRECTIONS, square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import LoadSchedule, load_mass_at, simulate
from quadload_jax.missions.schedules import initial_mass, parse_load_schedule, parse_schedule_points, schedule_masses

G = 9.81
F32 = jnp.float32


# ------------------------------------------------------------------------------------------ analytic


@pytest.mark.x64
def test_critical_motion_mass_hand_values():
    # a -> 0: m_cm is the hover limit U1_max/g - m_q: 15.696 N holds 1.6 kg in total, 0.6 kg of load
    assert float(cm.critical_motion_mass(15.696, 0.0)) == pytest.approx(0.6, abs=1e-12)
    assert float(cm.critical_motion_mass(15.696, 1e-9)) == pytest.approx(0.6, abs=1e-12)
    assert float(cm.hover_limit(15.696)) == pytest.approx(0.6, abs=1e-12)
    # a = g: cos(45 deg) = 1/sqrt(2)
    assert float(cm.critical_motion_mass(2 * G * math.sqrt(2), G)) == pytest.approx(1.0, rel=1e-12)
    # the paper's Fig. 12: m_cm = 0.5 kg at 0.032 m/s^2 needs 14.715 N (x (1 + 5.3e-6))
    u = cm.fig12_thrust()
    assert u == pytest.approx(1.5 * math.hypot(G, 0.032), rel=1e-12)
    assert u == pytest.approx(14.715, abs=1e-4) and u > 14.715
    assert float(cm.critical_motion_mass(u, 0.032)) == pytest.approx(0.5, abs=1e-12)
    # ... with which 0.55 kg cannot hover: 1.55 g = 15.2055 N > 14.715 N
    assert math.isnan(float(cm.critical_acceleration(0.55, u)))
    # vectorised with broadcasting
    out = cm.critical_motion_mass(jnp.array([[14.0], [16.0], [18.0]]), jnp.array([0.0, 1.0, 2.0, 3.0]))
    assert out.shape == (3, 4)
    assert np.all(np.diff(np.asarray(out), axis=0) > 0)  # more thrust, more mass
    assert np.all(np.diff(np.asarray(out), axis=1) < 0)  # more acceleration, less mass
    # negative -> nan: 9 N cannot even hold the 1 kg vehicle
    assert math.isnan(float(cm.critical_motion_mass(9.0, 0.0)))


@pytest.mark.x64
def test_critical_acceleration_hand_values_and_inverse():
    # 0.5 kg at 15.696 N: sqrt(15.696^2 - 14.715^2) / 1.5 = 3.6413 m/s^2
    a = float(cm.critical_acceleration(0.5, 15.696))
    assert a == pytest.approx(math.sqrt(15.696**2 - 14.715**2) / 1.5, rel=1e-12)
    assert a == pytest.approx(3.6413, abs=1e-4)
    # exactly at the hover limit: 0; beyond it: nan
    assert float(cm.critical_acceleration(0.6, 15.696)) == pytest.approx(0.0, abs=1e-6)
    vals = np.asarray(cm.critical_acceleration(jnp.array([0.3, 0.6001, 1.0]), 15.696))
    assert np.isfinite(vals[0]) and np.isnan(vals[1]) and np.isnan(vals[2])
    # the two formulas are inverses: m_cm(U, a_cm(m, U)) = m and U = (m_q + m) sqrt(g^2 + a^2)
    m = jnp.linspace(0.01, 0.55, 7)
    u = 15.696
    np.testing.assert_allclose(cm.critical_motion_mass(u, cm.critical_acceleration(m, u)), m, rtol=1e-10)
    np.testing.assert_allclose(cm.thrust_for_critical_mass(m, 2.0), (1 + m) * math.hypot(G, 2.0), rtol=1e-12)


def test_scaled_mission_keeps_timing():
    m = cm.scaled_mission(2.0, hold_time=5.0)
    from quadload_jax.missions.square import mission_duration, peak_acceleration

    assert float(peak_acceleration(m)) == pytest.approx(2.0, rel=1e-6)
    assert float(m.edge_length) == pytest.approx(62.5)
    assert mission_duration(m) == pytest.approx(20.0)
    assert float(peak_acceleration(cm.scaled_mission(cm.PAPER_ACCEL))) == pytest.approx(0.032, rel=1e-6)


def test_cells_missions_one_per_member():
    # members keep their own acceleration (the missions are built once per distinct value, then gathered)
    ms = cm.cells_missions([2.0, 0.5, 2.0, 1.0], hold_time=3.0)
    np.testing.assert_allclose(np.asarray(ms.edge_length), [62.5, 15.625, 62.5, 31.25], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ms.hover_time), 3.0)
    assert ms.directions.shape == (4, 1, 3)
    p = cm.cells_params(make_params(0.1, dtype=F32), [14.0, np.inf], [0.2, 0.3])
    np.testing.assert_allclose(4.0 * p.thrust_coeff * p.rotor_speed_max**2, [14.0, np.inf], rtol=1e-6)
    np.testing.assert_allclose(p.load_mass, [0.2, 0.3], rtol=1e-7)


def test_grid_result_logic():
    masses = np.array([0.1, 0.2, 0.3, 0.4])
    passed = np.array([[True, True, False, False], [False, True, True, False], [True, True, True, True],
                       [False, False, False, False]])
    m, up = _grid_result(passed, masses)
    np.testing.assert_allclose(m, [0.2, 0.0, 0.4, 0.0])
    np.testing.assert_allclose(up, [0.3, 0.1, np.nan, 0.1])


# ------------------------------------------------------------------------------------------ simulated


@pytest.fixture(scope="module")
def tiny_surface():
    ctrl, gains = get_controller("pd", dtype=F32)
    # three thrust limits, one (large) acceleration, 3 s of hold; with 2 probes the probe call has the
    # bisection calls' batch shape (6), so one compilation serves all 5 calls (and the test below)
    return cm.simulated_surface(ctrl, gains, [12.5, 14.0, 16.0], [1.0], name="pd", method="bisect", n_probe=2,
                                iters=4, hold_time=3.0, m_range=(0.02, 0.8), dtype=F32, unlimited=False)


def test_simulated_critical_mass_monotone_in_thrust(tiny_surface):
    s = tiny_surface
    assert s.m_cm.shape == (3, 1) and s.n_runs == 6 + 4 * 6
    assert np.all(s.m_cm > 0)
    assert np.all(np.diff(s.m_cm[:, 0]) >= 0)
    assert np.all(np.diff(s.m_cm_xy[:, 0]) >= 0)
    # brackets: the upper end is heavier, where given
    up = s.m_cm_upper[:, 0]
    assert np.all(np.isnan(up) | (up > s.m_cm[:, 0]))


def test_simulated_critical_mass_within_hover_limit(tiny_surface):
    s = tiny_surface
    # with the altitude held, no controller carries more than the rotors can hover
    assert np.all(s.m_cm[:, 0] <= s.hover + 1e-9)
    rows = cm.surface_rows([s])
    assert len(rows) == 3 and [r["u1_max_N"] for r in rows] == [12.5, 14.0, 16.0]
    assert [r["m_cm_sim_kg"] for r in rows] == pytest.approx(s.m_cm[:, 0].tolist())


def test_csv_format(tmp_path):
    # 6 significant digits for floats, inf/nan as Python writes them, CRLF line ends, missing cells empty
    rows = [{"controller": "pd", "u1_max_N": 1.0 / 3.0, "accel_mps2": 2.0, "m_cm_sim_kg": 0.0,
             "m_cm_sim_upper_kg": float("nan"), "hover_limit_kg": float("inf"), "note": "a, b"}]
    path = cm.write_table(tmp_path / "t.csv", rows, cm.SURFACE_COLUMNS)
    assert open(path, "rb").read() == (
        b"controller,u1_max_N,accel_mps2,m_cm_sim_kg,m_cm_sim_upper_kg,m_cm_xy_kg,m_cm_xy_upper_kg,"
        b"m_cm_analytic_kg,hover_limit_kg,method,note,direction,slack_share,slack_mass_max_kg,stability,"
        b"stability_mass_kg\r\n"
        b'pd,0.333333,2,0,nan,,,,inf,,"a, b",,,,,\r\n')
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]


def test_grid_method_brackets_the_bisection(tiny_surface):
    ctrl, gains = get_controller("pd", dtype=F32)
    # two masses per cell: the same batch shape (6) and config as the fixture, so no new compilation
    g = cm.simulated_surface(ctrl, gains, [12.5, 14.0, 16.0], [1.0], name="pd", method="grid", n_mass=2,
                             hold_time=3.0, m_range=(0.02, 0.8), dtype=F32, unlimited=False)
    np.testing.assert_allclose(g.m_cm[:, 0], 0.02)  # the light load passes everywhere, 0.8 kg nowhere
    np.testing.assert_allclose(g.m_cm_upper[:, 0], 0.8)
    assert np.all((tiny_surface.m_cm >= g.m_cm) & (tiny_surface.m_cm < g.m_cm_upper))
    assert np.all(np.isnan(g.m_cm_unlimited))


def test_evaluate_cells_fails_beyond_hover_limit(tiny_surface):
    ctrl, gains = get_controller("pd", dtype=F32)
    # 14 N hovers 0.427 kg: 0.3 kg meets the mission, 0.5 kg sinks (six members: the fixture's compilation)
    out = cm.evaluate_cells(ctrl, gains, [14.0] * 6, [cm.PAPER_ACCEL] * 6, [0.1, 0.2, 0.3, 0.5, 0.6, 0.7],
                            hold_time=3.0, dtype=F32)
    np.testing.assert_array_equal(out["pass"], [True, True, True, False, False, False])
    assert np.all(out["arrival_s"][:3] < 15.0 + 2.0)
    assert np.all(out["e_max_z_m"][3:] > 1.0)  # sinking
    assert np.all(out["e_max_z_m"][:3] < 0.2)  # the m_q-only PD's steady offset m_L g/(m_q K_pz)


# ------------------------------------------------------------------------------------------ schedules


@pytest.mark.parametrize(
    "text,times,masses",
    [
        ("0.3", (0.0,), (0.3,)),
        ("step:0.3@20>0.05", (0.0, 20.0, 20.0), (0.3, 0.3, 0.05)),
        (" step: 0.05 @10 > 0.35@40>0.05 ", (0.0, 10.0, 10.0, 40.0, 40.0), (0.05, 0.05, 0.35, 0.35, 0.05)),
        ("ramp:0.4@5>0.2@15", (5.0, 15.0), (0.4, 0.2)),
        ("RAMP:0.4@5>0.2@15>0.2@30>0.1@40", (5.0, 15.0, 30.0, 40.0), (0.4, 0.2, 0.2, 0.1)),
        ("points:0=0.3,20=0.3,20=0.05", (0.0, 20.0, 20.0), (0.3, 0.3, 0.05)),
    ],
)
def test_parse_schedule_forms(text, times, masses):
    t, m = parse_schedule_points(text)
    assert t == pytest.approx(times) and m == pytest.approx(masses)
    assert schedule_masses(text) == pytest.approx(masses)


def test_parse_schedule_evaluates():
    s = parse_load_schedule("step:0.3@20>0.05", dtype=F32)
    assert isinstance(s, LoadSchedule)
    assert float(load_mass_at(s, jnp.asarray(19.99))) == pytest.approx(0.3)
    assert float(load_mass_at(s, jnp.asarray(20.0))) == pytest.approx(0.05)
    r = parse_load_schedule("ramp:0.4@5>0.2@15", dtype=F32)
    assert [float(load_mass_at(r, jnp.asarray(t))) for t in (0, 5, 10, 15, 30)] == pytest.approx(
        [0.4, 0.4, 0.3, 0.2, 0.2])
    assert initial_mass("ramp:0.4@5>0.2@15") == 0.4
    assert initial_mass("points:0=0.3,0=0.1,5=0.1") == 0.1


@pytest.mark.parametrize(
    "text,needle",
    [
        ("", "empty"),
        ("heavy", "not understood"),
        ("0", "> 0 kg"),
        ("nan", "must be finite"),
        ("step:0.3", "at least one change"),
        ("step:0.3@0>0.1", "> 0 s"),
        ("step:0.3@20>0.1@10>0.2", "must increase"),
        ("step:0.3@5>0.1@9", "holds to the end"),
        ("step:x@5>0.1", "mass must be a number, got 'x'"),
        ("step:0.3@5>-0.1", "> 0 kg"),
        ("ramp:0.3@5", "two points"),
        ("ramp:0.3@5>0.2@5", "must increase"),
        ("ramp:0.3@-1>0.2@3", ">= 0 s"),
        ("points:5=0.3,1=0.2", "must not decrease"),
        ("points:0=0.3,,5=0.2", "empty point"),
        ("points:0=.3,1=.3,1=.2,1=.1", "at most two"),
        ("points:0:0.3", "TIME=MASS"),
        ("leak:0.3", "unknown form"),
    ],
)
def test_parse_schedule_rejects(text, needle):
    with pytest.raises(ValueError, match="load schedule") as e:
        parse_load_schedule(text)
    assert needle in str(e.value)


# ------------------------------------------------------------------------------------------ drops in flight


@pytest.mark.slow
@pytest.mark.x64
def test_drop_sweep_batched_equals_single_run():
    ctrl, gains = get_controller("pd", dtype=jnp.float64)
    mission = square_mission(edge_length=0.2, accel_time=1.0, cruise_time=1.0, hover_time=3.0,
                             directions=SQUARE_DIRECTIONS[:1], dtype=jnp.float64)  # 6 s
    rows, logs, meta = cm.drop_sweep({"pd": (ctrl, gains)}, change_times=(1.5, 4.0), masses=(0.3,), mission=mission,
                                     window=2.0, dtype=jnp.float64)
    assert len(rows) == 2 and meta["mass"].size == 3  # baseline + two drops
    assert np.isnan(meta["t_change"][0])
    i = 2  # the drop at 4 s
    sched = LoadSchedule(jnp.asarray([0.0, 4.0, 4.0, 4.0]), jnp.asarray([0.3, 0.3, 0.005, 0.005]))
    from quadload_jax.model import plant
    from quadload_jax.simulation.rollout import SimConfig

    p = make_params(0.3, dtype=jnp.float64)
    single = simulate(p, gains, mission, plant.hover_state(p, mission.start), ctrl,
                      SimConfig(dt=1e-3, duration=6.0, log_every=10), load_schedule=sched)
    batched = slice_log(logs["pd"], i)
    np.testing.assert_allclose(batched.quad_pos, np.asarray(single.log.quad_pos), atol=1e-12)
    np.testing.assert_allclose(batched.load_mass, np.asarray(single.log.load_mass), atol=1e-15)
    rec = cm.recovery_metrics(jax_to_np(single.log), 4.0, 2.0)
    for k in cm.RECOVERY_METRICS:
        assert rows[1][k] == pytest.approx(rec[k], abs=1e-12), k
    # the controller is not told: PD's steady offset m_L g/(m_q K_pz) shrinks after the drop, the vehicle rises
    assert rows[1]["z_jump_m"] > 0.05
    assert rows[1]["peak_err_z_m"] == pytest.approx(0.3 * G / 20.0, rel=0.05)


def jax_to_np(log):
    import jax

    return jax.tree_util.tree_map(np.asarray, log)


def test_change_schedules_validation():
    with pytest.raises(ValueError):
        cm.change_schedules([80.0], [0.3], end=75.0)
    with pytest.raises(ValueError):
        cm.change_schedules([10.0], [0.0])
    with pytest.raises(ValueError):
        cm.change_schedules([10.0], [0.3], kind="leak")
    s, meta = cm.change_schedules([10.0, 20.0], [0.3, 0.5], kind="pickup")
    assert s.times.shape == (6, 4)
    np.testing.assert_allclose(meta["initial_mass"], 0.005)
    assert float(load_mass_at(LoadSchedule(s.times[1], s.masses[1]), jnp.asarray(10.0))) == pytest.approx(0.3)


# ------------------------------------------------------------------------------------------ CLI


def _parse(argv):
    parser = Parser(prog="quadload")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    cm_command.add_parser(sub)
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--controllers", ""], "empty"),
        (["--controllers", "pd,pd"], "twice"),
        (["--controllers", "lqr"], "unknown controller"),
        (["--thrusts", "a,b"], "--thrusts"),
        (["--thrusts", "-3"], "> 0"),
        (["--accels", "0,1"], "> 0"),
        (["--mass-range", "0.5:0.1"], "--mass-range"),
        (["--dt", "0.5"], "--dt"),
        (["--iters", "-1"], "--iters"),
        (["--hold-time", "0"], "--hold-time"),
        (["--accel-ratio", "0"], "--accel-ratio"),
        (["--pinned-share", "1.5"], "--pinned-share"),
        (["--recovery", "--drop-times", "80"], "--drop-times"),
        (["--recovery", "--drop-masses", "0.9"], "lift"),
        (["--method", "newton"], "invalid choice"),
    ],
)
def test_cli_refuses_bad_input(tmp_path, extra, needle):
    with pytest.raises(CLIError, match=None) as e:
        args = _parse(["critical-mass", "--out", str(tmp_path / "o")] + extra)
        cm_command.run(args)
    assert needle in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "o").exists()


def test_cli_refuses_file_as_out(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(CLIError, match="not a directory"):
        cm_command.run(_parse(["critical-mass", "--out", str(f)]))


@pytest.mark.slow
def test_cli_end_to_end(tmp_path):
    out = tmp_path / "cm"
    args = _parse(["critical-mass", "--controllers", "pd", "--out", str(out), "--thrusts", "13,16", "--accels",
                   "0.032,2", "--probes", "3", "--iters", "1", "--hold-time", "3", "--fig12-duration", "20",
                   "--no-unlimited"])
    assert cm_command.run(args) == 0
    for name in ("critical_mass_surface.csv", "critical_mass_surface.png", "critical_mass_lines.png", "fig12.csv",
                 "fig12.png"):
        assert (out / name).stat().st_size > 100, name
    assert (out / "fig12.png").read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in out.iterdir() if ".tmp" in p.name]
    fig12 = read_csv(out / "fig12.csv")
    assert [(r["u1_max_N"], r["load_mass_kg"]) for r in fig12] == [("14.7151", "0.5"), ("14.7151", "0.55"),
                                                                  ("15.696", "0.5"), ("15.696", "0.55")]
    assert tuple(fig12[0]) == cm.FIG12_COLUMNS
    rows = read_csv(out / "critical_mass_surface.csv")
    assert len(rows) == 4  # --no-unlimited: no extra row
    verdicts = {r["stability"] for r in rows}  # PD's hover loop is stable at every load it can hover
    assert "stable" in verdicts and verdicts <= {"stable", "n/a"} and {r["stability_mass_kg"] for r in rows} == {"nan"}

