"""Tuning beyond PD/SMC on the square: the MPC's weights through its QPs and its predictor gain (gradients
against central differences in float64), the estimator gain's implicit derivative, PD's 12 gains, the
smooth objectives against the metrics, randomised plants (draws reproducible, held-out draws disjoint) and
robust tuning that improves the held-out objective; slow: ``quadload tune --controller mpc`` end to end and
the DiffTune benchmark's small mode."""

import csv
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import tune as T
from quadload_jax.simulation.batch import batch_params, batched_rollout, hover_states
from quadload_jax.controllers import kalman
from quadload_jax.controllers.registry import get_controller
from quadload_jax.simulation.metrics import compute_metrics, episodes as mission_episodes
from quadload_jax.missions.square import square_mission
from quadload_jax.missions.library import orbit
from quadload_jax.model.params import make_params
from quadload_jax.model.plant import hover_state
from quadload_jax.tune.surrogates import rotor_forces_cmd
from quadload_jax.simulation.rollout import SimConfig, simulate
from quadload_jax import presets
from quadload_jax.tune import objectives, robust

F64 = jnp.float64
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------------------------------------------
# The predictor gain as a differentiable function of the disturbance covariance
# ---------------------------------------------------------------------------------------------------


@pytest.mark.x64
def test_disturbance_gains_equal_scipy_and_their_derivative_is_exact():
    a, _, c = kalman.axis_model(0.05, disturbance=True)
    w = jnp.asarray([0.1, 10.0, 300.0], F64)
    k, p = kalman.disturbance_gains(a, c, 1e-4, 1e-4, w)
    for j, wd in enumerate([0.1, 10.0, 300.0]):
        g = kalman.predictor_gain(a, c, np.array([1e-4, 1e-4, wd]), 1e-4)
        np.testing.assert_array_equal(np.asarray(k[j]), g.K[:, 0])  # SciPy's numbers, bit for bit
        np.testing.assert_array_equal(np.asarray(p[j]), g.P)

    def f(x):
        return kalman.disturbance_gains(a, c, 1e-4, 1e-4, x)[0]

    tangent = jnp.asarray([1.0, -0.5, 2.0], F64)
    _, jv = jax.jvp(f, (w,), (w * tangent,))  # relative direction
    h = 1e-5
    fd = (f(w * (1 + h * tangent)) - f(w * (1 - h * tangent))) / (2 * h)
    np.testing.assert_allclose(np.asarray(jv), np.asarray(fd), rtol=1e-6, atol=1e-12)
    rev = jax.grad(lambda x: jnp.sum(f(x) * jnp.arange(1.0, 4.0)))(w)  # reverse mode through the custom rule
    fwd = jax.jacfwd(lambda x: jnp.sum(f(x) * jnp.arange(1.0, 4.0)))(w)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-12)
    batched = jax.jit(jax.vmap(f))(jnp.stack([w, 2 * w]))  # vmap of the host callback = a loop
    np.testing.assert_array_equal(np.asarray(batched[1]), np.asarray(f(2 * w)))


@pytest.mark.slow
def test_default_mpc_gains_fly_the_constant_gain():
    """disturbance_cov_scale = 1 gives the gain the factory solved (the default runs unchanged)."""
    ctrl, g = get_controller("mpc")
    p = make_params(0.3)
    m = square_mission()
    s0 = hover_states(batch_params(p, load_mass=jnp.asarray([0.3])), m)
    cfg = SimConfig(duration=0.2)
    res = batched_rollout(batch_params(p, load_mass=jnp.asarray([0.3])), g, m, s0, ctrl, cfg)
    scaled = g._replace(disturbance_cov_scale=jnp.asarray([1.0, 1.0, 4.0]))
    res2 = batched_rollout(batch_params(p, load_mass=jnp.asarray([0.3])), scaled, m, s0, ctrl, cfg)
    assert np.all(np.isfinite(np.asarray(res.log.quad_pos)))
    # a larger z disturbance covariance: a faster estimate of the load's weight, another altitude response
    assert not np.array_equal(np.asarray(res.log.quad_pos[..., 2]), np.asarray(res2.log.quad_pos[..., 2]))


# ---------------------------------------------------------------------------------------------------
# MPC weights through the closed loop
# ---------------------------------------------------------------------------------------------------


@pytest.mark.x64
def test_mpc_weight_gradient_matches_central_differences():
    """d J / d (QP move weights, disturbance covariance) through 800 steps of the MPC closed loop (its
    unrolled fast-gradient QPs and the predictor's implicit derivative) = central differences along two
    random directions of the five parameters (the whole gradient, not one coordinate), <= 1e-4."""
    mission = orbit("circle", size=0.3, period=3.0, laps=1, ramp_time=0.5, hover_time=0.5, dtype=F64)
    names = ("s_tilt", "s_thrust", "s_att", "w_dist_xy", "w_dist_z")
    spec = T.TuneSpec(controller="mpc", objectives=("e_rms", "e_max"), weights=(1.0, 1.0), robust="mean",
                      params=names)
    prob = T.Problem(spec, (0.2,), make_params(0.2, dtype=F64), mission, SimConfig(duration=0.8))
    refs = np.array([1e-3, 1e-3])
    theta = jnp.asarray([0.2, -0.3, 0.1, 0.4, -0.2], F64)
    J, g, _ = prob.value_and_grad(theta, refs, "forward")
    g = np.asarray(g)
    assert np.all(np.isfinite(g)) and np.all(np.abs(g) > 0), g
    h = 1e-5
    f = lambda th: float(prob.value_and_grad(th, refs, "forward")[0])  # noqa: E731  (one compiled program)
    for v in np.random.default_rng(0).normal(size=(2, len(names))):
        v = v / np.linalg.norm(v)
        fd = (f(theta + h * v) - f(theta - h * v)) / (2 * h)
        assert abs(float(g @ v) - fd) <= 1e-4 * np.linalg.norm(g), (float(g @ v), fd, g)
    assert abs(float(J) - f(theta)) <= 1e-12 * abs(float(J))


@pytest.mark.slow
def test_a_checkpointed_rollout_gives_the_same_values_and_reverse_gradient():
    """SimConfig(checkpoint=True) recomputes each log interval in the backward pass: the run is the same
    to the bit and the reverse-mode gradient (w.r.t. the load mass and a gain) the same to rounding."""
    params = make_params(0.3)
    mission = orbit("circle", size=0.5, period=4.0, ramp_time=0.1)
    ctrl, gains = get_controller("pd")
    s0 = hover_state(params, mission.start)
    plain = SimConfig(duration=0.3, log_every=10)
    ckpt = plain._replace(checkpoint=True)

    def loss(x, config):
        p = params._replace(load_mass=x[0])
        g = gains._replace(kp_pos=gains.kp_pos * x[1])
        log = simulate(p, g, mission, s0, ctrl, config).log
        return jnp.sum((log.quad_pos - log.ref_pos) ** 2) + jnp.sum(log.cable ** 2)

    x = jnp.asarray([0.3, 1.2])
    (v_plain, g_plain), (v_ckpt, g_ckpt) = (jax.value_and_grad(loss)(x, c) for c in (plain, ckpt))
    assert float(v_ckpt) == float(v_plain)
    assert np.all(np.isfinite(np.asarray(g_plain))) and np.all(np.asarray(g_plain) != 0)
    np.testing.assert_allclose(np.asarray(g_ckpt), np.asarray(g_plain), rtol=1e-5)


# ---------------------------------------------------------------------------------------------------
# PD's 12 gains, objectives
# ---------------------------------------------------------------------------------------------------


def test_pd_full_set_moves_every_gain_on_its_own():
    spec = T.TuneSpec(controller="pd", params=("full",))
    names = spec.tuned()
    assert len(names) == 12 and T.expand_params("pd", ("full",)) == names
    _, base = get_controller("pd")
    theta = jnp.linspace(-1.0, 1.0, 12)
    g = T.gains_from_theta("pd", base, theta, 10.0, names)
    ratios = np.concatenate([np.asarray(getattr(g, f) / getattr(base, f)) for f in ("kp_pos", "kd_pos", "kp_att",
                                                                                      "kd_att")])
    order = [names.index(n) for n in ("kp_x", "kp_y", "kp_z", "kd_x", "kd_y", "kd_z", "kp_roll", "kp_pitch",
                                      "kp_yaw", "kd_roll", "kd_pitch", "kd_yaw")]
    b = np.log(10.0)
    np.testing.assert_allclose(ratios, np.exp(b * np.tanh(np.asarray(theta)[order] / b)), rtol=1e-6)
    mult = T.multipliers("pd", theta, 10.0, names)
    again = T.gains_from_multipliers("pd", base, mult)
    for f in ("kp_pos", "kd_pos", "kp_att", "kd_att"):
        np.testing.assert_allclose(np.asarray(getattr(again, f)), np.asarray(getattr(g, f)), rtol=1e-6)


def test_smooth_objectives_equal_the_metrics():
    p = make_params(0.3)
    m = orbit("circle", size=0.5, period=4.0, laps=0.5, ramp_time=1.0, hover_time=0.5, settle_time=0.5)
    ctrl, g = get_controller("pd")
    cfg = SimConfig(duration=3.0)
    log = simulate(p, g, m, hover_state(p, m.start, 0.0), ctrl, cfg).log
    ep = mission_episodes(m, cfg.duration)
    start = int(np.ceil(ep.start / (cfg.dt * cfg.log_every) - 1e-9))
    assert start == 50
    true = compute_metrics(log, ep, p.cable_length, p.gravity)
    got = objectives.smooth_objectives(log, p, start)
    np.testing.assert_allclose(float(got["e_rms"]), float(np.hypot(true["rms_xy_m"], true["rms_z_m"])), rtol=1e-5)
    np.testing.assert_allclose(float(got["swing_rms"]), float(true["swing_rms_deg"]), rtol=1e-4)
    forces = np.asarray(rotor_forces_cmd(log, p))[start:]
    f_h = (float(p.quad_mass) + 0.3) * float(p.gravity) / 4
    np.testing.assert_allclose(float(got["effort"]), np.mean(((forces - f_h) / f_h) ** 2), rtol=1e-5)
    assert float(got["effort"]) > 0


# ---------------------------------------------------------------------------------------------------
# Randomised plants
# ---------------------------------------------------------------------------------------------------


def test_plant_draws_are_reproducible_bounded_and_held_out_draws_differ():
    assert robust.parse_randomise("cable_length=0.2, inertia=0.1") == {"cable_length": 0.2, "inertia": 0.1}
    assert robust.parse_randomise(None) == {}
    for bad, needle in [("mass=0.1", "unknown"), ("inertia=1", r"\[0, 1\)"), ("inertia=x", "number"),
                        ("inertia=0.1,inertia=0.2", "twice")]:
        with pytest.raises(ValueError, match=needle):
            robust.parse_randomise(bad)
    p = make_params(0.3)
    spreads = {"cable_length": 0.2, "inertia": 0.1}
    tr = robust.member_overrides(p, spreads, robust.tuning_sequences(T.tuning_seeds(0, 8)))
    tr2 = robust.member_overrides(p, spreads, robust.tuning_sequences(T.tuning_seeds(0, 8)))
    va = robust.member_overrides(p, spreads, robust.validation_sequences([0.1, 0.2], T.validation_seeds(0, 4)))
    for name in spreads:
        np.testing.assert_array_equal(tr[name], tr2[name])
        rel = tr[name] / np.asarray(getattr(p, name))
        assert np.all(np.abs(rel - 1) <= spreads[name]) and np.std(rel) > 0.02
        assert not np.any(np.isin(va[name], tr[name]))
    assert tr["inertia"].shape == (8, 3) and va["cable_length"].shape == (8,)
    # adding a spread leaves the other parameters' draws where they were
    more = robust.member_overrides(p, {**spreads, "load_drag": 0.5}, robust.tuning_sequences(T.tuning_seeds(0, 8)))
    np.testing.assert_array_equal(more["cable_length"], tr["cable_length"])


def test_the_tuner_builds_a_noisy_plants_estimator_as_simulate_does():
    """On a plant with noisy sensors the tuned MPC's estimator takes their covariances (as simulate and
    sweep build it); a controller without an estimator stays one object whatever the noise."""
    noise = presets.measurement_stds(presets.preset("realistic"))
    expected, _ = get_controller("mpc", noise_v=noise[0] ** 2, noise_v_att=noise[1] ** 2)
    assert T.cached_controller("mpc", "sat", noise) is expected
    assert T.cached_controller("mpc") is not expected
    assert T.cached_controller("pd", "sat", noise) is T.cached_controller("pd")
    spec = T.TuneSpec(controller="mpc", objectives=("e_rms",), weights=(1.0,), measurement_noise=noise)
    prob = T.Problem(spec, (0.1,), make_params(0.1), square_mission(), SimConfig(duration=0.2))
    assert prob.controller is expected


@pytest.mark.x64
@pytest.mark.slow  # CI time (63 s); the default run checks the draws and that a tuning run improves its objective
def test_robust_tuning_improves_the_held_out_objective():
    """Tuned over 2 masses x 2 randomised plants, judged on 3 new draws per mass: the held-out RMS error
    falls (the unknown load sags the altitude loop; the tuner stiffens it)."""
    mission = square_mission(dtype=F64)
    spreads = {"cable_length": 0.3, "inertia": 0.2}
    masses = (0.1, 0.4)
    params = make_params(0.1, dtype=F64)
    res = T.tune("pd", masses=masses, objectives=("e_rms",), weights=(1.0,), steps=2, lr=0.2, horizon=2.0,
                 base_params=params, mission=mission, randomise=spreads, draws=2, progress=None)
    assert res.draws == 2 and len(res.seeds) == 4 and res.history[res.best_step]["J"] < res.history[0]["J"]
    seeds = T.validation_seeds(0, 3)
    cfg = SimConfig(duration=4.0)
    before = T.evaluate_gains("pd", res.base_gains, masses, params, mission, cfg, seeds=seeds, randomise=spreads)
    after = T.evaluate_gains("pd", res.gains, masses, params, mission, cfg, seeds=seeds, randomise=spreads)
    assert before["e_rms_m"].shape == (2, 3)
    assert np.mean(after["e_rms_m"]) < 0.9 * np.mean(before["e_rms_m"]), (before["e_rms_m"], after["e_rms_m"])
    assert np.max(after["e_rms_m"]) < np.max(before["e_rms_m"])


# ---------------------------------------------------------------------------------------------------
# slow: the command for the MPC, the benchmark
# ---------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cmd_tune_mpc_writes_weights_simulate_and_sweep_use(tmp_path):
    from quadload_jax.controllers.gains_io import load_gains

    out = tmp_path / "t"
    cmd = [sys.executable, "-m", "quadload_jax.cli", "tune", "--controller", "mpc", "--masses", "0.2",
           "--mission", "circle:radius=0.3,period=3,laps=0.5,ramp=0.5,hover=0.5", "--horizon", "0.6",
           "--steps", "1", "--objective", "e_rms", "--quiet", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    name, gains = load_gains(out / "gains.json", "mpc")
    assert name == "mpc" and float(gains.disturbance_cov_scale[2]) != 1.0
    rows = list(csv.DictReader(open(out / "before_after.csv")))
    assert rows and "e_rms_m_tuned" in rows[0]
    sim = subprocess.run([sys.executable, "-m", "quadload_jax.cli", "simulate", "--controller", "mpc", "--gains",
                          str(out / "gains.json"), "--load-mass", "0.2", "--duration", "1", "--out",
                          str(tmp_path / "run.npz")], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert sim.returncode == 0, sim.stderr
    sw = subprocess.run([sys.executable, "-m", "quadload_jax.cli", "sweep", "--controllers", "mpc", "--gains",
                         str(out / "gains.json"), "--masses", "0.1,0.2", "--duration", "1", "--out",
                         str(tmp_path / "sw")], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert sw.returncode == 0, sw.stderr


@pytest.mark.slow
def test_difftune_benchmark_small_mode(tmp_path):
    """The benchmark's CI size: every method's rows, the gradient at equal evaluations against the baselines,
    the k-step lines from k-step runs, a failed held-out run counted (never dropped)."""
    env = dict(os.environ, QUADLOAD_SMALL="1")
    proc = subprocess.run([sys.executable, "sweeps/difftune_benchmark.py", "--controllers", "pd", "--starts",
                           "table2", "--quiet", "--out", str(tmp_path / "b")], capture_output=True, text=True,
                          timeout=900, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "reduction after 1 steps:" in proc.stdout and "reduction after 2 steps:" in proc.stdout
    assert "gradient vs best baseline at equal evaluations:" in proc.stdout
    assert "wall time per step at B = 4" in proc.stdout
    rows = list(csv.DictReader(open(tmp_path / "b" / "summary.csv")))
    assert len(rows) == 2 and float(rows[1]["reduction"]) > 1.0
    table = list(csv.DictReader(open(tmp_path / "b" / "benchmark.csv")))
    methods = {r["method"] for r in table}
    assert {"table 2", "single factor", "start table2", "gradient", "random", "compass", "cma"} <= methods
    for r in table:
        if r["method"] in ("random", "compass", "cma") and r["basis"] == "evals":
            grad = next(g for g in table if g["method"] == "gradient" and g["steps"] == r["steps"])
            assert int(r["evals"]) <= int(grad["evals"])  # equal budgets: never more evaluations than the gradient
        share = float(r["plant_fatal_share"])
        assert 0.0 <= share <= 1.0 and (share == 0.0 or float(r["plant_worst_rms_m"]) == float("inf"))
    # the saved gain sets judged again give the run's own held-out numbers
    proc = subprocess.run([sys.executable, "sweeps/difftune_benchmark.py", "--controllers", "pd", "--rejudge",
                           str(tmp_path / "b")], capture_output=True, text=True, timeout=900, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stderr
    again = list(csv.DictReader(open(tmp_path / "b" / "rejudge.csv")))
    assert {r["method"] for r in again} >= {"table 2", "gradient_table2", "cma_table2"}
    for r in again:
        if r["method"] == "table 2" or r["method"].endswith("_table2"):
            name = r["method"].removesuffix("_table2")
            first = next(t for t in table if t["method"] == name and t["steps"] == r["steps"] and t["basis"] == "evals")
            assert float(r["heldout_worst_rms_m"]) == pytest.approx(float(first["heldout_worst_rms_m"]), rel=1e-9)


def test_a_step_that_blows_up_the_objective_is_undone(monkeypatch):
    """reject_ratio: a step whose J exceeds 2x the best so far sends the tuner back to the best iterate with
    half the learning rate and a fresh Adam state (scripted objective values, no rollouts)."""
    script = iter([1.0, 0.8, 2.0, 0.7, 0.75])
    seen = []

    def aux(J):
        true = {k: np.zeros(1) for k in T.REPORTED}
        return {"J": J, "terms": {"e_rms": J}, "true": true, "status": np.zeros(1, np.int32)}

    def value_and_grad(self, theta, refs, mode="forward"):
        seen.append(np.asarray(theta))
        J = next(script)
        return J, jnp.ones_like(theta), aux(J)

    def value(self, theta, refs):
        seen.append(np.asarray(theta))
        J = next(script)
        return J, aux(J)

    monkeypatch.setattr(T.Problem, "references", lambda self, aux=None: np.ones(1))
    monkeypatch.setattr(T.Problem, "value_and_grad", value_and_grad)
    monkeypatch.setattr(T.Problem, "value", value)
    res = T.tune("pd", masses=[0.1], objectives=("e_rms",), weights=(1.0,), steps=4, horizon=0.1,
                 schedule="constant", lr=0.1, progress=None)
    assert [r["rejected"] for r in res.history] == [0, 0, 1, 0, 0]
    np.testing.assert_array_equal(seen[3], seen[1])  # step 3 restarts from step 1, the best before step 2
    assert [r["lr"] for r in res.history] == pytest.approx([0.1, 0.1, 0.1, 0.05, 0.05])
    assert res.best_step == 3
    off = iter([1.0, 0.8, 2.0, 0.7, 0.75])
    script = off
    seen.clear()
    res = T.tune("pd", masses=[0.1], objectives=("e_rms",), weights=(1.0,), steps=4, horizon=0.1,
                 schedule="constant", lr=0.1, progress=None, reject_ratio=0)
    assert [r["rejected"] for r in res.history] == [0] * 5 and not np.array_equal(seen[3], seen[1])
