"""The mission library (quadload_jax.missions): derivatives of every reference, minimum snap through
waypoints, the square unchanged through the new interface, batches of missions, spec and CSV refusals."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.simulation.batch import batch_params, hover_states, run_batch
from quadload_jax.cli import main
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.missions.square import reference, square_mission
from quadload_jax.missions.spec import parse_mission, read_mission_csv
from quadload_jax.missions.library import (min_snap, mission_reference, orbit, polynomial_mission, snap_optimal, start_point,
                                   total_duration)
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import STATUS_FATAL, hover_state
from quadload_jax.simulation.rollout import SimConfig, simulate

WP = np.array([[0.0, 0.0, 1.5], [1.0, 0.0, 2.0], [1.0, 1.0, 1.5], [0.0, 1.0, 1.0]])


def _missions():
    return {
        "circle": orbit("circle", size=1.2, period=6.0, laps=1.5, ramp_time=4.0, settle_time=1.0, dtype=jnp.float64),
        "lemniscate": orbit("lemniscate", size=1.0, period=7.0, laps=1.0, settle_time=0.5, dtype=jnp.float64),
        "snap": polynomial_mission(WP, [3.0, 2.0, 3.0], settle_time=1.0, dtype=jnp.float64),
        "climb": parse_mission("climb:height=-1,speed=0.5", dtype=jnp.float64),
    }


@pytest.mark.x64
@pytest.mark.parametrize("name", ["circle", "lemniscate", "snap", "climb"])
def test_velocity_and_acceleration_are_the_derivatives_of_the_position(name):
    m = _missions()[name]
    ts = jnp.asarray(np.linspace(0.0, total_duration(m), 97)[1:-1] + 1e-3)

    @jax.jit
    @jax.vmap
    def check(t):
        ref = mission_reference(m, t)
        _, dpos = jax.jvp(lambda s: mission_reference(m, s).pos, (t,), (jnp.ones(()),))
        _, dvel = jax.jvp(lambda s: mission_reference(m, s).vel, (t,), (jnp.ones(()),))
        h = 1e-5  # and central differences, independent of autodiff
        fd = (mission_reference(m, t + h).pos - mission_reference(m, t - h).pos) / (2 * h)
        return ref.vel, ref.acc, dpos, dvel, fd

    vel, acc, dpos, dvel, fd = check(ts)
    np.testing.assert_allclose(dpos, vel, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(dvel, acc, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fd, vel, rtol=1e-6, atol=1e-7)
    # rest at the start and the end, hover at the start point
    for t in (0.0, total_duration(m)):
        r = mission_reference(m, jnp.asarray(t))
        np.testing.assert_allclose(r.vel, 0.0, atol=1e-12)
        np.testing.assert_allclose(r.acc, 0.0, atol=1e-12)
    np.testing.assert_allclose(mission_reference(m, jnp.asarray(0.0)).pos, start_point(m), atol=1e-12)


@pytest.mark.x64
def test_min_snap_passes_through_the_waypoints_smoothly_and_is_the_least_snap_path():
    T = np.array([3.0, 2.0, 3.0])
    c = min_snap(WP, T)

    def deriv(seg, k, tau):
        return np.array([np.polyval(np.polyder(c[seg, ax, ::-1], k) if k else c[seg, ax, ::-1], tau)
                         for ax in range(3)])

    for s in range(3):
        np.testing.assert_allclose(deriv(s, 0, 0.0), WP[s], atol=1e-10)
        np.testing.assert_allclose(deriv(s, 0, T[s]), WP[s + 1], atol=1e-10)
    for s in range(2):  # continuous to the 6th derivative at the interior waypoints
        for k in range(1, 7):
            np.testing.assert_allclose(deriv(s, k, T[s]), deriv(s + 1, k, 0.0), atol=1e-7 * 10**k)
    for k in (1, 2, 3):  # rest to rest
        np.testing.assert_allclose(deriv(0, k, 0.0), 0.0, atol=1e-10)
        np.testing.assert_allclose(deriv(2, k, T[2]), 0.0, atol=1e-9)
    # the snap-optimal path among C^3 pieces (the quadratic programme) is this one: minimum snap
    np.testing.assert_allclose(snap_optimal(WP, T, continuity=3), c, atol=1e-8)


def test_the_square_through_the_new_interface_is_bit_identical():
    sq = square_mission()
    ts = jnp.asarray(np.linspace(0.0, 75.0, 301), jnp.float32)
    a = jax.jit(jax.vmap(lambda t: mission_reference(sq, t)))(ts)
    b = jax.jit(jax.vmap(lambda t: reference(sq, t)))(ts)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_batch_of_missions_equals_a_loop():
    base = make_params(0.3)
    ms = [orbit("circle", size=r, period=6.0, laps=0.5, ramp_time=3.0, hover_time=1.0) for r in (0.5, 1.0, 1.5)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ms)
    cfg = SimConfig(dt=1e-3, duration=6.0, log_every=10)
    p_b = batch_params(base, load_mass=np.full(3, 0.3))
    res = run_batch(p_b, pd_gains(), batch, hover_states(p_b, batch, batch_mission=True), make_pd(), cfg,
                    batch_mission=True)
    for i, m in enumerate(ms):
        one = simulate(base, pd_gains(), m, hover_state(base, start_point(m)), make_pd(), cfg)
        np.testing.assert_allclose(np.asarray(res.log.quad_pos[i]), np.asarray(one.log.quad_pos), rtol=0,
                                   atol=2e-6)
        assert int(res.status[i]) == int(one.status)


@pytest.mark.x64
def test_scaling_a_mission_scales_its_displacements_velocities_and_accelerations():
    from quadload_jax.missions.library import scale_mission

    ms = {**_missions(), "square": square_mission(dtype=jnp.float64)}
    for name, m in ms.items():
        k = 2.5
        sm = scale_mission(m, k)
        p0 = np.asarray(start_point(m))
        np.testing.assert_allclose(start_point(sm), p0, atol=1e-12)
        for t in np.linspace(0.0, total_duration(m), 23):
            a, b = mission_reference(m, jnp.asarray(t)), mission_reference(sm, jnp.asarray(t))
            np.testing.assert_allclose(b.pos - p0, k * (np.asarray(a.pos) - p0), atol=1e-9, err_msg=name)
            np.testing.assert_allclose(b.vel, k * np.asarray(a.vel), atol=1e-9, err_msg=name)
            np.testing.assert_allclose(b.acc, k * np.asarray(a.acc), atol=1e-9, err_msg=name)


def test_mission_csv_files(tmp_path):
    wp = tmp_path / "wp.csv"
    wp.write_text("x,y,z\n" + "\n".join(",".join(map(str, r)) for r in WP) + "\n")
    m = read_mission_csv(str(wp), speed=0.5)
    knots = np.asarray(m.knots)
    for k, w in enumerate(WP):
        np.testing.assert_allclose(mission_reference(m, jnp.asarray(knots[k])).pos, w, atol=1e-4)
    ts = np.linspace(0, 4, 9)
    rows = ["t,x,y,z,vx,vy,vz,ax,ay,az"] + [f"{t},{0.1 * t},0,1.5,0.1,0,0,0,0,0" for t in ts]
    sp = tmp_path / "s.csv"
    sp.write_text("\n".join(rows) + "\n")
    s = read_mission_csv(str(sp))
    r = mission_reference(s, jnp.asarray(2.5))
    np.testing.assert_allclose(r.pos, [0.25, 0.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(r.vel, [0.1, 0.0, 0.0], atol=1e-7)


@pytest.mark.parametrize("spec, needle", [
    ("spiral", "unknown mission"),
    ("circle:radius=abc", "must be a number"),
    ("circle:radius=-1", "radius"),
    ("circle:diameter=1", "unknown option"),
    ("waypoints:/nonexistent/w.csv", "cannot read"),
    ("waypoints:UNSORTED", "increase"),
    ("waypoints:", "needs a file"),
    ("circle:radius=3,period=2", "demands"),
    ("climb:height=1,yaw=heading", "needs horizontal motion"),
    ("circle:yaw=north", "must be a number"),
    ("waypoints:VERTICAL,yaw=heading", "needs horizontal motion"),
])
def test_bad_missions_get_one_line_and_exit_2(tmp_path, capsys, spec, needle):
    bad = tmp_path / "u.csv"
    bad.write_text("t,x,y,z\n0,0,0,1.5\n2,1,0,1.5\n1,2,0,1.5\n")
    up = tmp_path / "up.csv"  # waypoints straight up: no heading to follow
    up.write_text("x,y,z\n0,0,1.5\n0,0,2.5\n")
    spec = spec.replace("UNSORTED", str(bad)).replace("VERTICAL", str(up))
    code = main(["simulate", "--duration", "0.1", "--mission", spec])
    err = capsys.readouterr().err
    assert code == 2 and needle in err, err
    assert err.count("\n") == 1, err


def test_simulate_flies_a_figure_8(tmp_path, capsys):
    out = tmp_path / "f8.npz"
    code = main(["simulate", "--controller", "pd", "--mission", "lemniscate:size=1,period=8,laps=1,hover=2",
                 "--out", str(out), "--json"])
    assert code == 0
    log = np.load(out)
    xy = log["quad_pos"][:, :2]
    assert xy[:, 0].max() > 0.9 and xy[:, 0].min() < -0.9  # both lobes
    assert xy[:, 1].max() > 0.4 and xy[:, 1].min() < -0.4
    err = np.linalg.norm(log["ref_pos"][:, :2] - xy, axis=1)
    assert err.max() < 0.05


@pytest.mark.slow
def test_sweep_flies_a_library_mission_and_square_specs_keep_their_digest(tmp_path, capsys):
    from quadload_jax.sweep import SweepSpec
    from quadload_jax.sweep.grid import make_grid

    out = tmp_path / "sw"
    spec = "circle:radius=0.5,period=6,laps=0.5,ramp=3,hover=1"
    code = main(["sweep", "--controllers", "pd", "--masses", "0.3", "--mission", spec, "--mission-scales", "1,2",
                 "--out", str(out), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    import csv

    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [float(r["mission_scale"]) for r in rows] == [1.0, 2.0]
    assert all(int(r["status"]) & STATUS_FATAL == 0 for r in rows)
    # the unscaled member is the single run of the mission; twice the size (and acceleration), about twice
    # the error of this near-linear loop
    m = parse_mission(spec)
    base = make_params(0.3)
    cfg = SimConfig(dt=1e-3, duration=total_duration(m), log_every=10)
    from quadload_jax.simulation.metrics import episodes

    one = simulate(base, pd_gains(), m, hover_state(base, start_point(m)), make_pd(), cfg,
                   episodes=episodes(m, cfg.duration))
    assert float(rows[0]["e_max_m"]) == pytest.approx(float(one.metrics["e_max_m"]), rel=1e-5)
    assert float(rows[1]["e_max_m"]) / float(rows[0]["e_max_m"]) == pytest.approx(2.0, rel=0.05)
    # the square's spec has no mission key: folders written before the option resume unchanged
    spec = SweepSpec(controllers=("pd",), controller_options={}, grid=make_grid((0.1,)), dt=1e-3, duration=75.0,
                     log_every={"pd": 10})
    assert "mission" not in spec.to_json()
    assert SweepSpec.from_json(spec.to_json()) == spec
    circ = spec._replace(mission="circle:radius=1")
    assert SweepSpec.from_json(circ.to_json()) == circ and circ.digest() != spec.digest()


@pytest.mark.slow
def test_tune_on_a_figure_8_writes_gains(tmp_path, capsys):
    out = tmp_path / "t"
    code = main(["tune", "--controller", "pd", "--masses", "0.1,0.3", "--mission",
                 "lemniscate:size=1,period=8,laps=1,hover=2", "--steps", "2", "--horizon", "6", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert (out / "gains.json").exists() and (out / "before_after.csv").exists()
