"""``quadload sweep`` on the realistic plant: the preset, seed and settle time in the spec, the new grid axes
(--motor-taus, --wind-speeds, --noise-scales, --seeds), their columns, the seeds summary, a member equal to
a direct rollout, resume and the Ray task's rebuild from the spec JSON, and the refusals (exit 2, one line).

Short runs (3 s of the mission, PD, chunks of 8) that share one compiled program per plant model."""

import csv
import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.cli import main as cli_main
from quadload_jax.controllers.registry import controller_options, get_controller
from quadload_jax.simulation.metrics import METRIC_NAMES, episodes
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import STATUS_FATAL, hover_state
from quadload_jax.presets import STATE_NOISE, environment_of, model_of, params_kwargs, preset
from quadload_jax.simulation.rollout import SimConfig, simulate
from quadload_jax.model.sensing import scale_noise
from quadload_jax.sweep import SweepSpec, grid, store
from quadload_jax.sweep import ray as ray_runner
from quadload_jax.sweep.spec import MANIFEST_VERSION, columns
from quadload_jax.model.wind import with_mean_speed

SHORT = ["--controllers", "pd", "--duration", "3", "--chunk-size", "8", "--no-progress"]
# The realistic program of this file: motor lag, wind and noise axes (the environment batched), seeds.
REAL = [*SHORT, "--plant", "realistic", "--masses", "0.1,0.3", "--motor-taus", "0.02", "--wind-speeds", "2",
        "--noise-scales", "1"]
NEW_COLUMNS = ("plant", "motor_tau_s", "wind_speed_m_s", "noise_scale", "seed")


def sweep_main(argv):
    return cli_main(["sweep", *argv])


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _spec(out):
    with open(os.path.join(out, "manifest.json")) as fh:
        return SweepSpec.from_json(json.load(fh)["spec"])


@pytest.fixture(scope="module")
def real3(tmp_path_factory):
    """The realistic sweep with --seeds 3 (6 members, one chunk)."""
    out = tmp_path_factory.mktemp("real3")
    assert sweep_main([*REAL, "--seeds", "3", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def real6(real3, tmp_path_factory):
    """The same with --seeds 6 (12 members, two chunks; the same compiled program)."""
    out = tmp_path_factory.mktemp("real6")
    assert sweep_main([*REAL, "--seeds", "6", "--out", str(out)]) == 0
    return out


def tol(metric):
    """Float32 rounding of a metric between two programs of one closed loop (measured <= 1.1e-7 m and
    5e-6 deg; the times, quantised to the log samples, equal)."""
    return 2e-7 if metric.endswith("_m") else (2e-5 if metric.endswith("_deg") else 1e-6)


def _metrics(row):
    return tuple(row[m] for m in METRIC_NAMES)


def test_realistic_rows_have_the_new_columns_and_seeds_differ(real3):
    rows = _rows(real3 / "results.csv")
    assert len(rows) == 6
    cols = list(rows[0])
    assert all(c in cols for c in NEW_COLUMNS)
    assert cols.index("member_id") + 1 == cols.index("plant")  # plant, the plant columns, the axes, seed
    assert cols.index("motor_tau_s") < cols.index("wind_speed_m_s") < cols.index("noise_scale") < cols.index("seed")
    assert {r["plant"] for r in rows} == {"realistic"}
    assert {(r["motor_tau_s"], r["wind_speed_m_s"], r["noise_scale"]) for r in rows} == {("0.02", "2.0", "1.0")}
    for m in ("0.1", "0.3"):
        rs = [r for r in rows if r["load_mass_kg"] == m]
        assert [r["seed"] for r in rs] == ["0", "1", "2"]  # the last axis: consecutive member ids
        assert len({_metrics(r) for r in rs}) == 3  # every seed its own noise draws
        assert all(int(r["status"]) & STATUS_FATAL == 0 for r in rs)
    spec = _spec(real3)
    assert spec.preset() == preset("realistic") and spec.seed == 0 and spec.settle_time == 0.0


def test_the_same_seed_reproduces_its_row_bit_for_bit(real3, real6):
    rows3 = {(r["load_mass_kg"], r["seed"]): r for r in _rows(real3 / "results.csv")}
    rows6 = _rows(real6 / "results.csv")
    assert len(rows6) == 12 and len({r["seed"] for r in rows6}) == 6
    for r in rows6:
        if (r["load_mass_kg"], r["seed"]) in rows3:  # other member ids and chunks, the same bits
            assert {k: v for k, v in r.items() if k != "member_id"} == \
                   {k: v for k, v in rows3[(r["load_mass_kg"], r["seed"])].items() if k != "member_id"}


def test_seeds_summary_equals_numpy_over_the_rows(real3):
    rows = _rows(real3 / "results.csv")
    summary = _rows(real3 / "seeds_summary.csv")
    assert len(summary) == 2 and "seed" not in summary[0]
    for s in summary:
        rs = [r for r in rows if r["load_mass_kg"] == s["load_mass_kg"]]
        assert int(s["n"]) == 3 and float(s["fatal_fraction"]) == 0.0
        for m in METRIC_NAMES:
            v = np.array([float(r[m]) for r in rs])
            for stat, want in (("mean", v.mean()), ("std", v.std(ddof=1)), ("min", v.min()), ("max", v.max())):
                assert math.isclose(float(s[f"{m}_{stat}"]), want, rel_tol=1e-8, abs_tol=1e-12), (m, stat)


def test_seed_report_prints_means_and_spreads(real3, capsys):
    assert sweep_main([*REAL, "--seeds", "3", "--out", str(real3), "--resume"]) == 0  # nothing runs again
    out = capsys.readouterr().out
    assert "closed loops in" not in out
    assert "Tables 3 and 4 of the mean over 3 seeds" in out and "Table 3:" in out
    assert "Over 3 seeds: mean +- std" in out and "Theta_max deg" in out and "t_swing s" in out


@pytest.mark.slow
def test_a_member_equals_a_direct_rollout(real3):
    spec = _spec(real3)
    row = next(r for r in _rows(real3 / "results.csv") if r["load_mass_kg"] == "0.3" and r["seed"] == "1")
    p = preset("realistic")
    ctrl, gains = get_controller("pd", dtype=jnp.float32, **controller_options(
        "pd", physics_dt=1e-3, measurement_noise=(p.noise["pos_std"], p.noise["euler_std"])))
    params = make_params(0.3, **{**params_kwargs(p), "motor_tau": 0.02})
    mission = square_mission()
    env = environment_of(p, jnp.float32)
    env = env._replace(wind=with_mean_speed(env.wind, 2.0), sensing=scale_noise(env.sensing, 1.0))
    config = SimConfig(dt=1e-3, duration=3.0, log_every=spec.log_every["pd"], model=model_of(p, 1e-3))
    run = lambda seed: simulate(params, gains, mission, hover_state(params, mission.start), ctrl, config,  # noqa: E731
                                episodes=episodes(mission, 3.0), environment=env, key=jax.random.PRNGKey(seed))
    res, other = run(1), run(2)
    assert int(res.status) == int(row["status"])
    # vmap equals the loop to float32 rounding (XLA fuses the batched program differently: measured
    # <= 1.1e-7 m, 5e-6 deg; the times equal), far below what another seed's noise draws change
    for m in METRIC_NAMES:
        assert abs(float(res.metrics[m]) - float(row[m])) <= tol(m), (m, float(res.metrics[m]), row[m])
    assert any(abs(float(other.metrics[m]) - float(row[m])) > 100 * tol(m) for m in ("e_max_m", "phi_max_deg"))


def test_resume_and_the_ray_task_rebuild_the_spec(real6, tmp_path):
    # A sweep interrupted after its first chunk resumes into the same results.csv.
    part = tmp_path / "part"
    shutil.copytree(real6, part)
    man = json.loads((part / "manifest.json").read_text())
    assert man["version"] == MANIFEST_VERSION and man["spec"]["plant"]["name"] == "realistic"
    man["chunks_done"] = ["pd-000000"]
    man["complete"] = False
    (part / "manifest.json").write_text(json.dumps(man))
    for name in ("results.csv", "results.json", "seeds_summary.csv", "chunks/pd-000001.csv"):
        os.unlink(part / name)
    assert sweep_main([*REAL, "--seeds", "6", "--out", str(part), "--resume"]) == 0
    for name in ("results.csv", "seeds_summary.csv"):
        assert (part / name).read_bytes() == (real6 / name).read_bytes()
    # What a Ray worker runs: the chunk task rebuilds the runner from the spec's JSON.
    spec = _spec(real6)
    assert SweepSpec.from_json(json.loads(json.dumps(spec.to_json()))) == spec
    res = ray_runner.run_chunk_task(spec.to_json(), "pd", 1, 8, 12, 8)
    text = store.rows_text(res.rows, columns(spec), float_format=spec.metric_format())
    assert text == (real6 / "chunks" / "pd-000001.csv").read_text()


@pytest.mark.slow
def test_motor_taus_zero_on_the_paper_preset_is_the_paper_sweep(tmp_path):
    base = [*SHORT, "--masses", "0.1,0.3"]
    assert sweep_main([*base, "--out", str(tmp_path / "paper")]) == 0
    assert sweep_main([*base, "--motor-taus", "0", "--out", str(tmp_path / "tau0")]) == 0
    paper, tau0 = _rows(tmp_path / "paper" / "results.csv"), _rows(tmp_path / "tau0" / "results.csv")
    assert "plant" not in paper[0] and "motor_tau_s" not in paper[0]
    assert [r["motor_tau_s"] for r in tau0] == ["0.0", "0.0"]
    assert [{k: v for k, v in r.items() if k != "motor_tau_s"} for r in tau0] == paper
    # with motor dynamics compiled in (an axis reaching 0.03 s), tau = 0 is the ideal model to float32
    # rounding (not bitwise: XLA fuses the batched program with motors differently), 30 ms is not
    assert sweep_main([*base, "--motor-taus", "0,0.03", "--out", str(tmp_path / "taus")]) == 0
    taus = _rows(tmp_path / "taus" / "results.csv")
    assert [r["motor_tau_s"] for r in taus] == ["0.0", "0.03"] * 2
    for r0, r3, rp in zip(taus[0::2], taus[1::2], paper):
        assert r0["status"] == rp["status"] == "0"
        for m in METRIC_NAMES:
            assert abs(float(r0[m]) - float(rp[m])) <= tol(m), (m, r0[m], rp[m])
        assert abs(float(r3["e_max_m"]) - float(rp["e_max_m"])) > 1e-3 * float(rp["e_max_m"])


def test_spec_json_and_digest():
    g = grid.make_grid((0.1,), motor_taus=(0.0, 0.03), wind_speeds=(1.0,), noise_scales=(0.5, 2.0),
                       seeds=grid.seed_values(4, 10))
    assert [a.name for a in g.axes] == ["load_mass_kg", "motor_tau_s", "wind_speed_m_s", "noise_scale", "seed"]
    assert g.axis("seed").values == (10.0, 11.0, 12.0, 13.0)
    spec = SweepSpec(controllers=("pd",), controller_options={"pd": {}}, grid=g, dt=1e-3, duration=3.0,
                     log_every={"pd": 10}, plant=preset("realistic"), seed=10, settle_time=2.0)
    back = SweepSpec.from_json(json.loads(json.dumps(spec.to_json())))
    assert back == spec and back.digest() == spec.digest()
    assert back.preset().motor_rate_max == 2000.0 and back.preset().vehicle_drag == (0.2, 0.2, 0.05)
    assert spec._replace(seed=11).digest() != spec.digest()
    assert spec._replace(settle_time=0.0).digest() != spec.digest()
    paper = spec._replace(grid=grid.make_grid((0.1,)), plant=None, seed=0, settle_time=0.0)
    assert paper.digest() == paper._replace(plant=preset("paper")).digest()  # no plant is the paper's
    assert paper.noise_base() == preset("paper").noise
    # a noise-scale axis on the noiseless paper preset scales the state sensor's reference noise
    assert paper._replace(grid=grid.make_grid((0.1,), noise_scales=(1.0,))).noise_base() == STATE_NOISE
    with pytest.raises(grid.GridError):
        grid.make_grid((0.1,), motor_taus=(-0.01,))
    with pytest.raises(grid.GridError):
        grid.make_grid((0.1,), seeds=(1.5,))


@pytest.mark.parametrize("args,needle", [
    (["--motor-taus", "-1"], "--motor-taus: values must be >= 0"),
    (["--motor-taus", "0.02", "--motor-tau", "0.03"], "not both"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--seeds", "2.5"], "--seeds must be a whole number"),
    (["--noise-scales", "x"], "--noise-scales"),
    (["--noise-scales", "1,-0.5"], "--noise-scales: values must be >= 0"),
    (["--wind-speeds", "-2", "--plant", "realistic"], "--wind-speeds: values must be >= 0"),
    (["--wind-speeds", "2"], "has no drag"),
    (["--controllers", "pd,mpc", "--plant", "realistic", "--sensors", "state", "--latency", "0.005"], "whole number"),
])
def test_bad_input_exit_2_one_line(args, needle, capsys, tmp_path):
    argv = ["--controllers", "pd", "--masses", "0.1", "--out", str(tmp_path / "o"), *args]
    code = sweep_main(argv)
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert code == 2 and len(lines) == 1 and needle in lines[0], err
    assert not (tmp_path / "o").exists()
