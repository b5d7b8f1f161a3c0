"""Tuner: gradients against central finite differences (float64), a short run decreases the objective,
reproducibility for a fixed seed (float32, as notebook users run it), the bounded parametrisation read from
the controller registry, gains files (round trip, validation, through ``quadload simulate --gains``), and
``quadload tune`` end to end (float64, its CSV bytes) and on bad input.

The default-run problem (PD, two masses, 3 s horizon, default spec) compiles its value and forward-mode
gradient once (the jits are keyed by the static problem); the full mission and reverse mode are ``slow``.
"""

import csv
import json
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.model import plant
from quadload_jax import tune as T
from quadload_jax.commands import tune as tune_cmd
from quadload_jax.commands.common import CLIError, Parser
from quadload_jax.controllers import registry
from quadload_jax.controllers.registry import TunableParameter, get_controller
from quadload_jax.controllers.gains_io import load_gains, save_gains
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.simulation.rollout import SimConfig, simulate

FD_REL_SHORT = 1e-4  # relative error of the gradient vs central differences, short horizon
FD_REL_FULL = 1e-3  # ... on the full mission
H = 1e-5  # central-difference step in theta (log-gain units)
MASSES = (0.05, 0.5)
HORIZON = 3.0  # covers the first pitch peak (0.9 s) and its re-entry into the band (~1.2 s)


def _problem(controller="pd", masses=MASSES, horizon=HORIZON, **spec):
    return T.Problem(T.TuneSpec(controller=controller, **spec), masses, make_params(0.3), square_mission(),
                     SimConfig(duration=horizon))


def _fd_check(prob, theta, refs, tol):
    J, g, aux = prob.value_and_grad(theta, refs, "forward")
    g = np.asarray(g)
    f = lambda th: float(prob.value(th, refs)[0])  # noqa: E731
    fd = np.array([(f(theta + H * e) - f(theta - H * e)) / (2 * H) for e in np.eye(prob.n_theta)])
    rel = np.linalg.norm(g - fd) / np.linalg.norm(fd)
    assert np.all(np.isfinite(g)) and np.linalg.norm(fd) > 1e-3, (g, fd)
    assert rel <= tol, (rel, g, fd)
    assert abs(float(J) - f(theta)) <= 1e-12 * max(1.0, abs(float(J)))
    return g, aux


@pytest.fixture
def pd_problem():
    """The default PD problem in the test's precision (built after the x64 marker applies; its compiled
    code is shared by every test with equal settings)."""
    prob = _problem()
    return prob, prob.references()


@pytest.mark.x64
def test_forward_gradient_matches_central_differences(pd_problem):
    prob, refs = pd_problem
    assert prob.dtype == jnp.float64
    theta = jnp.asarray(np.random.default_rng(0).normal(size=prob.n_theta) * 0.2)
    g, aux = _fd_check(prob, theta, refs, FD_REL_SHORT)
    # Every tuned gain matters on this horizon (no dead parameter), and the objective sees t_smax.
    assert np.all(np.abs(g) > 1e-6), g
    assert np.all(np.asarray(aux["sur"]["t_smax"]) > 0.5)


@pytest.mark.x64
def test_references_normalise_the_objective(pd_problem):
    prob, refs = pd_problem
    J, aux = prob.value(jnp.zeros(prob.n_theta), refs)
    # At Table 2 every normalised term is ~1 (soft worst case vs hard max: bias <= T log n), J ~ sum of weights.
    for name in prob.spec.objectives:
        assert 1.0 - 1e-9 <= float(aux["terms"][name]) <= 1.0 + prob.spec.robust_temperature * math.log(len(MASSES))
    assert abs(float(J) - sum(prob.spec.weights)) < 0.05


@pytest.mark.x64
def test_the_problem_flies_the_closed_loop_the_evaluation_flies(pd_problem):
    """The tuner's batched runs (log kept, metrics afterwards) and the before/after evaluation (the sweep's
    batch, metrics online) see the same closed loop: same true metrics and status per mass."""
    prob, refs = pd_problem
    _, aux = prob.value(jnp.zeros(prob.n_theta), refs)
    ev = T.evaluate_gains("pd", prob.base_gains, MASSES, make_params(0.3), square_mission(), prob.config)
    for k in T.BEFORE_AFTER_METRICS:
        np.testing.assert_allclose(np.asarray(aux["true"][k]), ev[k], rtol=1e-9, atol=1e-12, err_msg=k)
    np.testing.assert_array_equal(np.asarray(aux["status"]), ev["status"])


@pytest.mark.x64
def test_short_tuning_run_decreases_the_objective(pd_problem):
    res = T.tune("pd", masses=MASSES, steps=4, horizon=HORIZON, lr=0.05, progress=None)
    J = [r["J"] for r in res.history]
    assert len(J) == 5 and all(math.isfinite(j) for j in J)
    assert J[-1] < J[0] - 0.05 and J[res.best_step] == min(J), J
    assert all(J[k + 1] < J[k] for k in range(4)), J  # monotone on this small, smooth problem
    # The true metrics of the tuning horizon are reported per step, and improve with it.
    assert res.history[-1]["e_max_m_worst"] < res.history[0]["e_max_m_worst"]
    assert res.history[0]["t_smax_s_worst"] > 0.5
    # The gains moved, and stayed positive and within the bounds.
    base, tuned = res.base_gains, res.gains
    ratio = np.concatenate([np.asarray(tuned.kp_pos / base.kp_pos), np.asarray(tuned.kd_att / base.kd_att)])
    assert np.any(np.abs(ratio - 1) > 0.05) and np.all(ratio > 0.1) and np.all(ratio < 10)
    # Without an 'e_z' objective the altitude loop is left at Table 2 (default_params).
    assert res.params == ("kp_xy", "kd_xy", "kp_att", "kd_att")
    assert float(tuned.kp_pos[2]) == float(base.kp_pos[2]) and float(tuned.kd_pos[2]) == float(base.kd_pos[2])


@pytest.mark.slow  # CI time (~40 s each)
def test_tuning_is_reproducible_for_a_fixed_seed():
    # float32, the JAX default (what the notebook runs): the library takes its precision from its inputs.
    kw = dict(masses=MASSES, steps=2, horizon=HORIZON, init_scale=0.1, progress=None)
    a = T.tune("pd", seed=3, **kw)
    b = T.tune("pd", seed=3, **kw)
    c = T.tune("pd", seed=4, **kw)
    assert a.base_gains.kp_pos.dtype == jnp.float32 and a.gains.kp_pos.dtype == jnp.float32
    cols = [k for k in a.history[0] if k != "time_s"]
    assert [[r[k] for k in cols] for r in a.history] == [[r[k] for k in cols] for r in b.history]
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.history[0]["x_kp_xy"] != c.history[0]["x_kp_xy"]  # the seed draws theta_0
    assert a.history[0]["J"] != c.history[0]["J"]
    assert all(r["finite"] == 1 for r in a.history) and a.history[-1]["J"] < a.history[0]["J"]


@pytest.mark.x64
def test_a_non_finite_step_is_not_applied(pd_problem, monkeypatch):
    """A diverging evaluation (NaN objective or gradient) sends theta back to the best iterate and halves lr."""
    real = T.Problem.value_and_grad
    calls = []

    def flaky(self, theta, refs, mode="forward"):
        J, g, aux = real(self, theta, refs, mode)
        calls.append(np.asarray(theta))
        if len(calls) == 2:
            return J * np.nan, g, aux
        return J, g, aux

    monkeypatch.setattr(T.Problem, "value_and_grad", flaky)
    res = T.tune("pd", masses=MASSES, steps=3, horizon=HORIZON, schedule="constant", progress=None)
    assert [r["finite"] for r in res.history] == [1, 0, 1, 1]
    np.testing.assert_array_equal(calls[2], calls[0])  # back to the best iterate (step 0)
    assert [r["lr"] for r in res.history] == [0.05, 0.05, 0.025, 0.025]
    assert res.best_step != 1 and math.isfinite(res.history[res.best_step]["J"])


def test_parametrisation_is_bounded_positive_and_identity_at_zero():
    _, base = get_controller("smc")
    n = len(T.parameter_names("smc"))
    same = T.gains_from_theta("smc", base, jnp.zeros(n), 10.0)
    for a, b in zip(same, base):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for big in (1e3, -1e3):
        g = T.gains_from_theta("smc", base, jnp.full(n, big), 10.0)
        r = np.asarray(g.k / base.k)
        np.testing.assert_allclose(r[[0, 1, 3, 4, 5]], 10.0 ** np.sign(big), rtol=1e-6)
        assert r[2] == 1.0  # yaw is not tuned
        np.testing.assert_array_equal(np.asarray(g.boundary_layer), np.asarray(base.boundary_layer))
    jac = jax.jacfwd(lambda th: T.gains_from_theta("smc", base, th, 10.0).lam)(jnp.zeros(n))
    assert np.all(np.isfinite(np.asarray(jac))) and float(jnp.abs(jac).sum()) > 0
    th = np.array([0.3, -2.0, 5.0, 0.0, -0.1, 40.0])
    m = T.multipliers("smc", th, 10.0)
    g = T.gains_from_theta("smc", base, jnp.asarray(th, base.k.dtype), 10.0)
    np.testing.assert_allclose(np.asarray(g.k / base.k)[[0, 3, 5]], [m["k_att"], m["k_xy"], m["k_z"]], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.lam / base.lam)[[1, 4, 5]], [m["lam_att"], m["lam_xy"], m["lam_z"]],
                               rtol=1e-6)


def test_default_parameters():
    assert T.default_params("pd", ("t_smax", "e_max")) == ("kp_xy", "kd_xy", "kp_att", "kd_att")
    # SMC: the surface slopes only (the switching gains k set the chattering of the deployed 'sign' law).
    assert T.default_params("smc", ("t_smax",)) == ("lam_att", "lam_xy")
    assert T.default_params("smc", ("t_smax", "e_z")) == ("lam_att", "lam_xy", "lam_z")
    assert T.default_params("pd", ("t_smax", "e_z")) == T.parameter_names("pd")[:6]
    assert T.default_params("mpc", ("e_max",)) == ("s_tilt", "s_att", "w_dist_xy")
    assert T.default_params("mpc", ("e_rms",)) == ("s_tilt", "s_thrust", "s_att", "w_dist_xy", "w_dist_z")
    _, base = get_controller("pd")
    g = T.gains_from_theta("pd", base, jnp.asarray([1.0, -1.0]), 10.0, names=("kd_z", "kp_att"))
    up = math.exp(math.log(10) * math.tanh(1 / math.log(10)))
    np.testing.assert_allclose(np.asarray(g.kd_pos / base.kd_pos), [1, 1, up], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.kp_att / base.kp_att), [1 / up, 1 / up, 1], rtol=1e-6)
    with pytest.raises(ValueError, match="unknown pd parameter"):
        T.gains_from_theta("pd", base, jnp.zeros(1), 10.0, names=("k_att",))
    with pytest.raises(ValueError, match="tuning supports the controllers pd, smc, mpc, mpc-actuated, smc-adaptive, pid-antiswing, not 'lqr'"):
        T.parameter_names("lqr")


def test_the_tuner_reads_its_coordinates_from_the_registry(monkeypatch):
    """A coordinate added to a controller's registry entry (and nothing else) is tunable, tuned by default
    per its flags, and scales the entries it names."""
    pd_entry = registry.REGISTRY["pd"]
    extra = (TunableParameter("kd_psi", "kd_att", (2,)), TunableParameter("kp_psi", "kp_att", (2,), default=False))
    monkeypatch.setitem(registry.REGISTRY, "pd", pd_entry._replace(tunable=pd_entry.tunable + extra))
    assert T.parameter_names("pd")[-2:] == ("kd_psi", "kp_psi")
    assert T.default_params("pd", ("t_smax",)) == ("kp_xy", "kd_xy", "kp_att", "kd_att", "kd_psi")
    _, base = get_controller("pd")
    g = T.gains_from_theta("pd", base, jnp.asarray([1.0]), 10.0, names=("kd_psi",))
    r = np.asarray(g.kd_att / base.kd_att)
    assert r[0] == r[1] == 1.0 and r[2] > 1.5
    assert T.TuneSpec(controller="pd", params=("kp_psi",)).tuned() == ("kp_psi",)
    monkeypatch.setitem(registry.REGISTRY, "mpc", registry.REGISTRY["mpc"]._replace(tunable=extra))
    assert "mpc" in registry.tunable_families() and T.parameter_names("mpc") == ("kd_psi", "kp_psi")


def test_invalid_specs_are_refused():
    with pytest.raises(ValueError, match="unknown objective"):
        _problem(objectives=("t_smax", "bogus"), weights=(1.0, 1.0))
    with pytest.raises(ValueError, match="weight"):
        _problem(objectives=("t_smax",), weights=(1.0, 2.0))
    with pytest.raises(ValueError, match="zero gradient"):
        _problem(controller="smc", switching="sign")
    with pytest.raises(ValueError, match="kp_xy and kp_x scale the same gain"):
        _problem(params=("kp_xy", "kp_x"))
    with pytest.raises(ValueError, match="kp_xy and kp_x scale the same gain"):
        _problem(params=("kp_xy", "full"))
    with pytest.raises(ValueError, match="parameters repeat"):
        _problem(params=("kp_xy", "kp_xy"))
    with pytest.raises(ValueError, match="steps"):
        T.tune("pd", steps=-1, progress=None)
    with pytest.raises(ValueError, match="gradient mode"):
        _problem().value_and_grad(jnp.zeros(4), np.ones(2), "sideways")


# ---------------------------------------------------------------------------------------------------
# Gains files
# ---------------------------------------------------------------------------------------------------


@pytest.mark.x64
@pytest.mark.parametrize("name", ["pd", "smc", "mpc"])
def test_gains_file_round_trip(tmp_path, name):
    _, base = get_controller(name, dtype=jnp.float64)
    gains = T.gains_from_theta(name, base, jnp.asarray(np.linspace(-0.7, 0.9, len(T.coordinate_names(name)))), 10.0)
    path = save_gains(tmp_path / "g.json", name, gains, meta={"note": "test"})
    got_name, got = load_gains(path, expected_controller=name, dtype=jnp.float64)
    assert got_name == name and type(got) is type(gains)
    for a, b in zip(got, gains):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # exact (repr precision)
    assert json.loads((tmp_path / "g.json").read_text())["meta"] == {"note": "test"}


def _write(tmp_path, doc):
    p = tmp_path / "bad.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def test_load_gains_refuses_bad_files(tmp_path):
    _, base = get_controller("pd")
    good = json.loads(open(save_gains(tmp_path / "ok.json", "pd", base)).read())
    cases = []
    cases.append((dict(good, controller="smc"), "missing field"))  # pd fields under the smc name
    cases.append((dict(good, gains={k: v for k, v in good["gains"].items() if k != "kd_att"}), "kd_att"))
    cases.append((dict(good, gains=dict(good["gains"], extra=1.0)), "unknown field"))
    cases.append((dict(good, gains=dict(good["gains"], kp_pos=[10.0, -1.0, 20.0])), "positive"))
    cases.append((dict(good, gains=dict(good["gains"], kp_pos=[10.0, 10.0])), "shape"))
    cases.append((dict(good, gains=dict(good["gains"], kd_pos=[8.0, "x", 15.0])), "numbers"))
    cases.append((dict(good, format="other"), "not a quadload gains file"))
    cases.append((dict(good, version=99), "version"))
    cases.append((dict(good, controller="lqr"), "support"))
    cases.append((dict(good, controller="mpc"), "missing field"))  # pd fields under the mpc name
    cases.append(("{not json", "not a valid JSON"))
    for doc, needle in cases:
        with pytest.raises(ValueError, match=needle):
            load_gains(_write(tmp_path, doc))
    # Non-finite values (JSON NaN/Infinity tokens, as Python's json writes them).
    text = json.dumps(good).replace("[50.0, 50.0, 20.0]", "[NaN, 50.0, 20.0]")
    with pytest.raises(ValueError, match="finite"):
        load_gains(_write(tmp_path, text))
    with pytest.raises(ValueError, match="holds gains for controller 'pd', not 'smc'"):
        load_gains(tmp_path / "ok.json", expected_controller="smc")
    with pytest.raises(ValueError, match="cannot read"):
        load_gains(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="positive"):
        save_gains(tmp_path / "x.json", "pd", base._replace(kp_att=-base.kp_att))
    # load_mass_estimate may be 0 (the default) but not negative.
    with pytest.raises(ValueError, match=">= 0"):
        load_gains(_write(tmp_path, dict(good, gains=dict(good["gains"], load_mass_estimate=-0.1))))


@pytest.mark.slow  # CI time (37 s); a gains file driving simulate and sweep: tests/test_cli.py, by default
@pytest.mark.x64
def test_tuned_gains_drive_simulate(tmp_path):
    """A gains file reproduces the run of the gains it holds: through load_gains + simulate, and through
    ``quadload simulate --gains``."""
    p, m = make_params(0.3, dtype=jnp.float64), square_mission(dtype=jnp.float64)
    ctrl, base = get_controller("pd", dtype=jnp.float64)
    gains = T.gains_from_theta("pd", base, jnp.asarray([0.5, -0.2, 0.4, 0.1, 0.3, -0.3]), 10.0)
    path = save_gains(tmp_path / "gains.json", "pd", gains)
    _, loaded = load_gains(path, "pd", dtype=jnp.float64)
    cfg = SimConfig(duration=2.0)
    s0 = plant.hover_state(p, m.start, 0.0)
    a = simulate(p, gains, m, s0, ctrl, cfg).log
    b = simulate(p, loaded, m, s0, ctrl, cfg).log
    c = simulate(p, base, m, s0, ctrl, cfg).log
    np.testing.assert_array_equal(np.asarray(a.quad_pos), np.asarray(b.quad_pos))
    assert float(jnp.abs(a.quad_pos - c.quad_pos).max()) > 1e-6  # the file's gains, not Table 2's

    import contextlib
    import io

    from quadload_jax import cli

    outs = {}
    for tag, extra in (("file", ["--gains", str(path)]), ("table2", [])):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = cli.main(["simulate", "--controller", "pd", "--load-mass", "0.3", "--duration", "2", "--x64",
                           "--json"] + extra)
        assert rc == 0
        outs[tag] = json.loads(buf.getvalue().strip().splitlines()[-1])
    ours = T.evaluate_gains("pd", gains, [0.3], p, m, cfg)
    assert abs(outs["file"]["e_max_m"] - float(ours["e_max_m"][0])) < 1e-9
    assert abs(outs["file"]["e_max_m"] - outs["table2"]["e_max_m"]) > 1e-6
    assert rc == 0 and cli.main(["simulate", "--controller", "smc", "--gains", str(path), "--duration", "1"]) == 2


# ---------------------------------------------------------------------------------------------------
# quadload tune
# ---------------------------------------------------------------------------------------------------


def _parse(argv):
    parser = Parser(prog="quadload")
    sub = parser.add_subparsers(dest="command", parser_class=Parser)
    tune_cmd.add_parser(sub)
    return parser.parse_args(["tune"] + argv)


def test_cmd_tune_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    args = _parse(["--controller", "pd", "--masses", "0.05,0.5", "--objective", "t_smax,e_max", "--steps", "2",
                   "--horizon", str(HORIZON), "--out", str(out)])
    assert tune_cmd.run(args) == 0
    text = capsys.readouterr().out
    assert "2/2" in text and "t_smax" in text and "Table 2" in text
    name, gains = load_gains(out / "gains.json", "pd", dtype=jnp.float64)
    assert name == "pd"
    meta = json.loads((out / "gains.json").read_text())["meta"]
    assert meta["objectives"] == ["t_smax", "e_max"] and meta["masses_kg"] == [0.05, 0.5]
    assert meta["horizon_s"] == HORIZON and meta["tuned_parameters"] == ["kp_xy", "kd_xy", "kp_att", "kd_att"]
    # The tables are CSV with CRLF line ends and floats written at full (repr) precision.
    for f in ("history.csv", "before_after.csv"):
        raw = (out / f).read_bytes()
        assert raw.endswith(b"\r\n") and raw.count(b"\n") == raw.count(b"\r\n")
    hist = list(csv.DictReader(open(out / "history.csv", newline="")))
    assert [int(r["step"]) for r in hist] == [0, 1, 2] and float(hist[-1]["J"]) < float(hist[0]["J"])
    best = hist[meta["best_step"]]
    assert {k: float(best["x_" + k]) for k in meta["multipliers"]} == meta["multipliers"]
    assert float(best["J"]) == meta["objective_best"]
    # The command tunes in float64 whatever the process default: J is not a float32 number.
    assert any(float(np.float32(float(r["J"]))) != float(r["J"]) for r in hist)
    # before_after.csv judges, on the full mission, the gains gains.json holds.
    ba = list(csv.DictReader(open(out / "before_after.csv", newline="")))
    assert [float(r["load_mass_kg"]) for r in ba] == [0.05, 0.5] and {r["switching"] for r in ba} == {"-"}
    params, mission = make_params(0.05, dtype=jnp.float64), square_mission(dtype=jnp.float64)
    tuned = T.evaluate_gains("pd", gains, [0.05, 0.5], params, mission)
    assert [float(r["e_max_m_tuned"]) for r in ba] == list(tuned["e_max_m"])
    assert [float(r["t_smax_s_tuned"]) for r in ba] == list(tuned["t_smax_s"])
    assert all(float(r["e_max_m_tuned"]) != float(r["e_max_m_table2"]) for r in ba)


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--controller", "mpc-plain"], "--controller"),
        (["--params", "kp_xy,kp_x"], "scale the same gain"),
        (["--randomise", "mass=0.1"], "unknown parameter"),
        (["--randomise", "cable_length=1.5"], r"in \[0, 1\)"),
        (["--randomise", "motor_tau=0.2"], "motor dynamics"),
        (["--draws", "0"], "--draws"),
        (["--draws", "2"], "identical copies"),
        (["--objective", "t_smax,foo"], "unknown objective"),
        (["--objective", "t_smax,t_smax"], "repeats"),
        (["--weights", "1,2,3"], "--weights has 3"),
        (["--weights", "0,0"], "not all 0"),
        (["--weights", "1,x"], "numbers"),
        (["--steps", "-1"], "--steps"),
        (["--lr", "0"], "--lr"),
        (["--bound", "1"], "--bound"),
        (["--horizon", "0.001"], "shorter than one log interval"),
        (["--masses", "0.1,abc"], "--masses"),
        (["--masses", "0.1,0.9"], "beyond what the rotors can lift"),
        (["--robust", "median"], "invalid choice"),
        (["--params", "kp_xy,bogus"], "unknown pd parameter"),
        (["--params", "kp_xy,kp_xy"], "repeats"),
        (["--controller", "smc", "--params", "kp_xy"], "unknown smc parameter"),
        (["--lr", "nan"], "finite"),
        (["--reject-ratio", "0.5"], "--reject-ratio"),
    ],
)
def test_cmd_tune_refuses_bad_input(tmp_path, argv, needle):
    with pytest.raises(CLIError, match=needle):
        tune_cmd.run(_parse(["--out", str(tmp_path / "o"), "--steps", "0"] + argv))
    assert not (tmp_path / "o").exists()


def test_cmd_tune_refuses_a_file_as_out(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(CLIError, match="not a directory"):
        tune_cmd.run(_parse(["--out", str(f)]))


def test_python_m_quadload_jax_tune_is_the_command(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "quadload_jax.tune", "--controller", "lqr", "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "quadload: error: --controller must be one of pd, smc, mpc, mpc-actuated, smc-adaptive, pid-antiswing for tuning, "
        "got 'lqr'"]


# ---------------------------------------------------------------------------------------------------
# SMC (boundary layer); slow: reverse mode, the full mission
# ---------------------------------------------------------------------------------------------------


@pytest.mark.slow  # CI time (50 s); the default run checks the forward gradient against differences for PD
@pytest.mark.x64
def test_smc_sat_gradient_matches_central_differences():
    prob = _problem("smc")
    theta = jnp.asarray(np.random.default_rng(1).normal(size=prob.n_theta) * 0.2)
    _fd_check(prob, theta, prob.references(), FD_REL_SHORT)


@pytest.mark.slow
@pytest.mark.x64
def test_reverse_mode_equals_forward_mode():
    prob = _problem(masses=(0.3,), horizon=2.0)
    refs = prob.references()
    theta = jnp.asarray(np.random.default_rng(2).normal(size=prob.n_theta) * 0.2)
    _, gf, _ = prob.value_and_grad(theta, refs, "forward")
    for mode in ("reverse", "checkpoint"):
        _, gr, _ = prob.value_and_grad(theta, refs, mode)
        np.testing.assert_allclose(np.asarray(gr), np.asarray(gf), rtol=1e-9, atol=1e-12, err_msg=mode)


@pytest.mark.slow
@pytest.mark.x64
@pytest.mark.parametrize("controller", ["pd", "smc"])
def test_full_mission_gradient_matches_central_differences(controller):
    prob = _problem(controller, masses=(0.3,), horizon=75.0,
                    objectives=("t_smax", "e_max", "t_settle_rel"), weights=(1.0, 1.0, 1.0))
    theta = jnp.asarray(np.random.default_rng(3).normal(size=prob.n_theta) * 0.1)
    _fd_check(prob, theta, prob.references(), FD_REL_FULL)
