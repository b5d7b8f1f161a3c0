"""Any mission, scaled to a peak acceleration: ``missions.peak_acceleration``, the critical-mass surfaces of a
library mission (``critical-mass --mission``: scaled cells, the criterion relative to the mission's extent,
the rigid-body thrust bound) and the sweep axis ``--peak-accels`` (column ``peak_accel`` beside
``mission_scale``), with their refusals.  Closed loops only in the slow tests."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import critical_mass as cm
from quadload_jax.critical_mass.analytic import critical_vertical_mass
from quadload_jax.cli import build_parser, main
from quadload_jax.commands import sweep as sweep_command
from quadload_jax.io import read_csv
from quadload_jax.missions.square import square_mission
from quadload_jax.missions.spec import parse_mission
from quadload_jax.missions.library import mission_reference, motion_end, peak_acceleration, scale_mission, start_point
from quadload_jax.sweep import ChunkRunner, columns

CIRCLE = "circle:radius=0.5,period=4,laps=0,ramp=2,hover=1"  # half a circle in 4 s, rest to rest, then 1 s hover


class _Log(NamedTuple):  # what run_summary reads of a rollout's log
    t: jnp.ndarray
    ref_pos: jnp.ndarray
    quad_pos: jnp.ndarray
    quad_vel: jnp.ndarray
    ref_vel: jnp.ndarray
    ref_acc: jnp.ndarray
    controls: jnp.ndarray
    controls_cmd: jnp.ndarray


@functools.partial(jax.jit, static_argnames="crit_values")
def _judge(mission, offset, late, status, crit_values):
    """run_summary (library criterion) of a 9 s log that flies ``mission``'s reference ``late`` s late,
    ``offset`` m off it, with fixed status bits (and the collective thrust, 10 N, off any limit)."""
    t = jnp.arange(0.0, 9.0 + 1e-9, 0.05)
    ref = jax.vmap(lambda s: mission_reference(mission, s))(t)
    flown = jax.vmap(lambda s: mission_reference(mission, s))(jnp.maximum(t - late, 0.0))
    controls = jnp.zeros((t.shape[0], 4)).at[:, 0].set(10.0)
    log = _Log(t, ref.pos, flown.pos + offset, flown.vel, ref.vel, ref.acc, controls, controls)
    return cm.run_summary(log, status, mission, 0.05, cm.Criterion(*crit_values), library=True)


def test_peak_acceleration_of_the_square_an_orbit_and_a_scaled_copy():
    assert peak_acceleration(square_mission()) == pytest.approx(0.032, rel=1e-6)
    assert peak_acceleration(square_mission(edge_length=2.0)) == pytest.approx(0.064, rel=1e-6)
    c = parse_mission("circle:radius=1,period=8")
    assert peak_acceleration(c) == pytest.approx((2 * np.pi / 8) ** 2, rel=1e-5)  # R w^2 while cruising
    k = 2.0 / peak_acceleration(c)
    assert peak_acceleration(scale_mission(c, k)) == pytest.approx(2.0, rel=1e-5)


def test_library_criterion_is_relative_to_the_mission_extent():
    crit = cm.Criterion()
    for k in (0.5, 4.0):  # the same flight at two scales is judged alike, relative to the scaled size
        m = scale_mission(parse_mission(CIRCLE), k)
        extent = k  # the diameter, 2 x 0.5 m x k: also the distance of the end point from the start
        end = mission_reference(m, motion_end(m)).pos
        assert float(jnp.linalg.norm(end - start_point(m))) == pytest.approx(extent, rel=1e-5)
        tol = max(crit.e_abs, crit.e_frac * extent)
        radius = max(crit.arrive_abs, crit.arrive_frac * extent)

        def judge(offset=(0.0, 0.0, 0.0), late=0.0, status=0):
            out = _judge(m, jnp.asarray(offset), jnp.asarray(late), jnp.asarray(status), tuple(crit))
            return bool(out["pass"]), bool(out["pass_xy"]), float(out["arrival_s"])

        ok, ok_xy, arrival = judge()
        assert ok and ok_xy and arrival <= float(motion_end(m)) == 4.0
        assert judge(offset=(0.0, 0.9 * radius, 0.0))[:2] == (True, True)
        assert judge(offset=(0.0, 1.1 * radius, 0.0))[1:] == (False, np.inf)  # never arrives
        assert judge(offset=(0.0, 1.1 * tol, 0.0))[:2] == (False, False)  # beyond the tracking tolerance
        assert judge(offset=(0.0, 0.0, -0.5))[:2] == (True, True)  # a steady altitude offset within z_tol
        assert judge(offset=(0.0, 0.0, -1.5))[:2] == (False, True)  # beyond it: the altitude is not held
        # arrival at the end point, due within the window (2 s) after the reference's motion ends (4 s)
        assert 4.0 < judge(late=1.0)[2] <= 5.05
        ok, ok_xy, arrival = judge(late=3.0)
        assert 6.0 < arrival <= 7.05 and not ok_xy
        assert judge(status=8)[:2] == (False, False)  # a fatal status (non-finite state)


def test_surface_mission_cells_and_the_thrust_bound():
    sm = cm.surface_mission(parse_mission(CIRCLE), CIRCLE)
    assert not sm.vertical and sm.peak_accel >= 0.5 * (2 * np.pi / 4) ** 2
    ms = cm.cells_missions([2.0, 0.5, 2.0], 10.0, mission=sm)
    np.testing.assert_allclose(np.asarray(ms.size), 0.5 * np.array([2.0, 0.5, 2.0]) / sm.peak_accel, rtol=1e-6)
    one = jax.tree_util.tree_map(lambda x: x[1], ms)
    assert peak_acceleration(one) == pytest.approx(0.5, rel=1e-5)
    # the bound is the paper's m_cm for the horizontal edge and the vertical formula for a climb
    edge = cm.surface_mission(cm.scaled_mission(1.0, hold_time=1.0))
    u, a = np.array([[14.0], [16.0]]), np.array([0.5, 2.0])
    np.testing.assert_allclose(cm.mission_bound(u, a, edge.acc / edge.peak_accel, 1.0, 9.81),
                               cm.critical_motion_mass(u, a), rtol=1e-5)
    up = cm.surface_mission(cm.scaled_mission(1.0, hold_time=1.0, direction="up"))
    assert up.vertical
    np.testing.assert_allclose(cm.mission_bound(u, a, up.acc / up.peak_accel, 1.0, 9.81),
                               critical_vertical_mass(u, a), rtol=1e-5)
    assert np.isnan(cm.mission_bound(9.0, 1.0, edge.acc / edge.peak_accel, 1.0, 9.81))


def _cm_args(tmp_path, *extra):
    return build_parser().parse_args(["critical-mass", "--out", str(tmp_path / "o"), *extra])


@pytest.mark.parametrize("extra, needle", [
    (["--mission", "spiral"], "--mission: unknown mission"),
    (["--mission", "circle:radius=-1"], "radius"),
    (["--mission", "waypoints:/nonexistent.csv"], "cannot read"),
    (["--mission", "circle", "--hold-time", "3"], "hover=S"),
    (["--mission", "circle", "--direction", "up"], "--direction"),
])
def test_critical_mass_refuses_bad_missions_in_one_line(tmp_path, capsys, extra, needle):
    code = main(["critical-mass", "--out", str(tmp_path / "o"), "--controllers", "pd", *extra])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def _sweep_spec(tmp_path, *extra):
    args = build_parser().parse_args(["sweep", "--controllers", "pd", "--masses", "0.1,0.3", "--out",
                                      str(tmp_path / "sw"), "--no-progress", *extra])
    return sweep_command.spec_from_args(args)


def test_peak_accels_become_each_members_mission_scale(tmp_path):
    spec = _sweep_spec(tmp_path, "--mission", CIRCLE, "--peak-accels", "0.5,2")
    cols = columns(spec)
    assert cols[cols.index("mission_scale") + 1] == "peak_accel"
    assert spec.grid.axis("mission_scale") is None and spec.grid.axis("peak_accel").values == (0.5, 2.0)
    runner = ChunkRunner(spec, "pd", batch_shape=4)
    vals = runner.member_values(0, 4)
    np.testing.assert_array_equal(vals["peak_accel"], [0.5, 2.0, 0.5, 2.0])
    m = parse_mission(CIRCLE)
    np.testing.assert_allclose(vals["mission_scale"], vals["peak_accel"] / peak_acceleration(m), rtol=1e-12)
    assert peak_acceleration(scale_mission(m, vals["mission_scale"][1])) == pytest.approx(2.0, rel=1e-5)
    # without the option the spec has no such axis (a folder written before it resumes as before)
    plain = _sweep_spec(tmp_path, "--mission", CIRCLE)
    assert [a.name for a in plain.grid.axes] == ["load_mass_kg"] and "peak_accel" not in columns(plain)


@pytest.mark.parametrize("extra, needle", [
    (["--peak-accels", "1", "--mission-scales", "2"], "not both"),
    (["--peak-accels", "0,1"], "--peak-accels: values must be > 0"),
    (["--peak-accels", "-1"], "--peak-accels"),
    (["--peak-accels", "20"], "--peak-accels 20: the mission then demands"),
    (["--peak-accels", "5", "--mission", "circle:radius=1,period=8", "--max-thrusts", "11,12"], "rotors' 12 N"),
    (["--peak-accels", "1", "--scenario", "pickup", "--cable", "hybrid"], "scenario"),
    (["--mission-scales", "0.5,2000"], "--mission-scales 2000: the mission then demands"),
    (["--mission", "circle:radius=1,period=1"], "--mission demands"),
])
def test_sweep_refuses_bad_peak_accels_in_one_line(tmp_path, capsys, extra, needle):
    code = main(["sweep", "--controllers", "pd", "--masses", "0.1", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()


def test_a_mission_axis_checks_its_scaled_copies_not_the_mission_as_given(tmp_path):
    """A circle too fast for the rotors as given (39 m/s^2) is fine when the sweep flies it scaled down to
    reachable peak accelerations or sizes."""
    fast = "circle:radius=1,period=1"
    assert _sweep_spec(tmp_path, "--mission", fast, "--peak-accels", "1,2").grid.axis("peak_accel") is not None
    assert _sweep_spec(tmp_path, "--mission", fast, "--mission-scales", "0.05").grid.axis("mission_scale") is not None


@pytest.mark.slow
def test_a_peak_accel_sweep_equals_the_mission_scale_sweep_it_stands_for(tmp_path, capsys):
    m = parse_mission(CIRCLE)
    scales = [0.5 / peak_acceleration(m), 1.5 / peak_acceleration(m)]
    base = ["sweep", "--controllers", "pd", "--masses", "0.1,0.3", "--mission", CIRCLE, "--no-progress"]
    assert main(base + ["--peak-accels", "0.5,1.5", "--out", str(tmp_path / "a")]) == 0
    assert main(base + ["--mission-scales", ",".join(repr(k) for k in scales), "--out", str(tmp_path / "k")]) == 0
    a, k = read_csv(tmp_path / "a" / "results.csv"), read_csv(tmp_path / "k" / "results.csv")
    assert [r["peak_accel"] for r in a] == ["0.5", "1.5", "0.5", "1.5"]
    for ra, rk in zip(a, k):
        assert float(ra["mission_scale"]) == float(rk["mission_scale"])
        assert {c: v for c, v in ra.items() if c != "peak_accel"} == rk
    assert main(base + ["--peak-accels", "0.5,1.5", "--out", str(tmp_path / "a"), "--resume"]) == 0
    assert read_csv(tmp_path / "a" / "results.csv") == a


@pytest.mark.slow
def test_critical_mass_of_a_circle_end_to_end(tmp_path, capsys):
    out = tmp_path / "cm"
    code = main(["critical-mass", "--controllers", "pd", "--out", str(out), "--mission", CIRCLE, "--thrusts",
                 "13,16", "--accels", "0.5,2", "--probes", "3", "--iters", "2", "--no-fig12", "--no-unlimited"])
    assert code == 0, capsys.readouterr().err
    rows = read_csv(out / "critical_mass_surface.csv")
    assert tuple(rows[0]) == cm.SURFACE_COLUMNS + cm.MISSION_COLUMNS and len(rows) == 4
    assert {r["mission"] for r in rows} == {CIRCLE} and {r["direction"] for r in rows} == {"xy"}
    sim = np.array([float(r["m_cm_sim_kg"]) for r in rows]).reshape(2, 2)
    bound = np.array([float(r["m_cm_analytic_kg"]) for r in rows]).reshape(2, 2)
    assert np.all(sim > 0) and np.all(np.diff(sim, axis=0) >= 0)  # more thrust, no less mass
    assert np.all(sim <= bound + 0.05)  # the rigid-body bound, to the bisection's resolution
    m = parse_mission(CIRCLE)
    np.testing.assert_allclose([float(r["mission_scale"]) for r in rows][:2],
                               np.array([0.5, 2.0]) / peak_acceleration(m), rtol=1e-5)
