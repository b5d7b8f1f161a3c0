"""``quadload stability``: the sampled closed loop linearised about its hover trim predicts how a small
disturbance of the loop itself grows or decays, and finds where the MPC's motor lag destabilises it."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax import simulate
from quadload_jax.cli import main
from quadload_jax.controllers.registry import controller_options, get_controller
from quadload_jax.missions.square import square_mission
from quadload_jax.model import plant
from quadload_jax.model.params import make_params
from quadload_jax.presets import environment_of, measurement_stds, model_of, params_kwargs, preset
from quadload_jax.simulation.records import PlantModel, SimConfig
from quadload_jax.stability import critical_value, cycle_map, linearisable, stability, trim

pytestmark = pytest.mark.x64


def _measured_growth(cmap, z_star, jacobian, cycles, window, eps):
    """Growth of the dominant mode per ``window`` cycles, measured by iterating the loop's own (nonlinear)
    cycle from the trim disturbed by ``eps`` along the mode: the modal coordinate (the left eigenvector's
    projection) after ``cycles`` cycles against ``cycles - window`` cycles."""
    lam, right = np.linalg.eig(np.asarray(jacobian))
    lam_l, left = np.linalg.eig(np.asarray(jacobian).T)
    k = int(np.argmax(np.abs(lam)))
    w = left[:, int(np.argmin(np.abs(lam_l - lam[k])))]
    v = np.real(right[:, k])
    z = z_star + eps * jnp.asarray(v / np.max(np.abs(v)))
    q = []
    for _ in range(cycles + 1):
        q.append(abs(np.dot(w, np.asarray(z - z_star))))
        z = cmap.evaluate(z)[0]
    return q[cycles] / q[cycles - window], abs(lam[k])


def _simulated_growth(params, gains, ctrl, config, environment=None, windows=(1.0, 3.5), span=1.0):
    """Growth per 50 ms of the pitch oscillation in a plain :func:`simulate` run from hover with the vehicle
    nudged (1 mm/s along x): the ratio of its amplitude (max |theta - mean| over ``span`` s) in the window
    starting at ``windows[1]`` to the one at ``windows[0]``, per 50 ms."""
    mission = square_mission(edge_length=0.0, start=(0.0, 0.0, 1.5), dtype=jnp.float64)
    s0 = plant.hover_state(params, (0.0, 0.0, 1.5))
    r = simulate(params, gains, mission, s0._replace(vel=s0.vel.at[0].add(1e-3)), ctrl, config,
                 environment=environment)
    t, theta = np.asarray(r.log.t), np.asarray(r.log.euler[:, 1])

    def amplitude(a):
        m = (t >= a) & (t < a + span)
        return np.max(np.abs(theta[m] - np.mean(theta[m])))
    a, b = windows
    return (amplitude(b) / amplitude(a)) ** (0.05 / (b - a))


@pytest.mark.slow
def test_the_latency_mode_of_the_realistic_pd_grows_in_a_plain_simulation_as_predicted(capsys):
    """The preset's vehicle (priority mixer, 30 ms rotor lag, drag) with the state sensor 30 ms late: the
    linearisation (the delay line's samples among its states) predicts a ~3 Hz mode growing per 50 ms as a plain
    run, noise-free, grows."""
    assert main(["stability", "--controller", "pd", "--plant", "realistic", "--sensors", "state", "--latency", "0.03",
                 "--json", "--compile-cache", "off"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["spectral_radius"] > 1.0 and 2.5 < out["dominant_hz"] < 3.5 and out["cycle_s"] == pytest.approx(1e-3)
    realistic = preset("realistic")._replace(noise={k: 0.0 for k in preset("realistic").noise}, latency=0.03,
                                             sensors="state")
    ctrl, gains = get_controller("pd", dtype=jnp.float64)
    params = make_params(0.3, dtype=jnp.float64, **params_kwargs(realistic))
    config = SimConfig(duration=5.0, log_every=1, model=PlantModel(mixer="priority", motors=True, aero=True,
                                                                   latency=30, turbulence=False))
    measured = _simulated_growth(params, gains, ctrl, config, environment_of(realistic, jnp.float64))
    assert measured == pytest.approx(out["spectral_radius"] ** 50, rel=0.01)


def test_pd_trim_is_stable_and_its_predicted_decay_is_the_loops():
    ctrl, gains = get_controller("pd", dtype=jnp.float64)
    params = make_params(0.3, dtype=jnp.float64)
    cmap = cycle_map(params, gains, ctrl, SimConfig())
    z, jac, res = trim(cmap)
    assert res < 1e-9
    # the trim is the PD's steady altitude sag, m_L g / (m_q kp_z) below the 1.5 m reference
    sag = 0.3 * 9.81 / (float(make_params().quad_mass) * float(gains.kp_pos[2]))
    np.testing.assert_allclose(1.5 - float(z[2]), sag, rtol=1e-3)
    s = stability(params, gains, ctrl, SimConfig())
    assert s.cycle_s == pytest.approx(1e-3) and s.spectral_radius < 1.0
    measured, rho = _measured_growth(cmap, z, jac, cycles=250, window=50, eps=1e-5)
    assert rho == pytest.approx(s.spectral_radius)
    assert measured == pytest.approx(rho ** 50, rel=0.01)  # decay per 50 ms, predicted vs measured


def test_the_cli_refuses_the_sign_smc_and_bad_sweeps(capsys):
    assert main(["stability", "--controller", "smc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "smc-sat" in err[0]
    for bad in ("load=0.1", "motor-tau=-1,0.1", "motor-tau=x", "load-mass=0,0.1", "latency=0,2",
                "latency=0,0.0015"):
        assert main(["stability", "--controller", "pd", "--sweep", bad]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    for bad in (["--cable", "elastic"], ["--wind", "step:1,2,0,0"], ["--plant", "realistic", "--cable-length", "1.6"],
                ["--latency", "0.0015"]):  # no taut trim, no steady loop, a load on the ground, no whole period
        assert main(["stability", "--controller", "pd", *bad]) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    for command in ("stability", "simulate"):  # an MPC whose periods are no multiple of --dt: one line, no traceback
        assert main([command, "--controller", "mpc", "--dt", "0.003"]) == 2
        assert "multiple of physics_dt" in capsys.readouterr().err.strip()


def test_the_cli_json_of_a_sweep_that_never_crosses(capsys):
    assert main(["stability", "--controller", "pd", "--sweep", "load-mass=0.1,0.3", "--json",
                 "--compile-cache", "off"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["critical_value"] is None and len(out["spectral_radius"]) == 2
    assert all(0.99 < r < 1.0 for r in out["spectral_radius"]) and out["cycle_s"] == pytest.approx(1e-3)


@pytest.mark.slow
def test_a_latency_sweep_is_the_loop_built_with_each_latency(capsys):
    """``--sweep latency``: one loop per latency (its delay line's samples are states), each radius that of the
    loop built with that latency directly."""
    assert main(["stability", "--controller", "pd", "--sweep", "latency=0.002", "--json",
                 "--compile-cache", "off"]) == 0
    out = json.loads(capsys.readouterr().out)
    ctrl, gains = get_controller("pd", dtype=jnp.float64)
    direct = stability(make_params(0.3, dtype=jnp.float64), gains, ctrl, SimConfig(model=PlantModel(latency=2)))
    assert out["values"] == [0.002] and out["spectral_radius"][0] == pytest.approx(direct.spectral_radius, rel=1e-9)


def test_critical_value_interpolates_the_first_crossing():
    assert critical_value([0.0, 1.0, 2.0], [0.9, 0.95, 1.05]) == pytest.approx(1.5)
    assert critical_value([0.0, 1.0], [0.9, 0.95]) is None
    assert critical_value([0.0, 1.0, 2.0], [1.2, 0.8, 1.2]) == pytest.approx(0.5)


def test_mpc_motor_lag_mode_and_its_growth_match_the_loop():
    ctrl, gains = get_controller("mpc", dtype=jnp.float64)
    config = SimConfig(model=PlantModel(motors=True))
    base = make_params(0.3, dtype=jnp.float64)
    radii = [stability(base._replace(motor_tau=jnp.float64(t)), gains, ctrl, config).spectral_radius
             for t in (0.0, 0.01, 0.02, 0.03)]
    assert radii[0] < 1.0 and radii[1] < 1.0 and radii[2] > 1.0 and radii[3] > radii[2]
    crit = critical_value([0.0, 0.01, 0.02, 0.03], radii)
    assert 0.01 < crit < 0.02  # ~16 ms at 0.3 kg
    params = base._replace(motor_tau=jnp.float64(0.03))
    s = stability(params, gains, ctrl, config)
    assert s.cycle_s == pytest.approx(0.05) and 1.5 < s.dominant_hz < 2.5  # the cascade's ~2 Hz mode
    cmap = cycle_map(params, gains, ctrl, config)
    z, jac, _ = trim(cmap)
    measured, rho = _measured_growth(cmap, z, jac, cycles=40, window=1, eps=1e-6)
    assert measured == pytest.approx(rho, rel=0.01)  # growth per 50 ms, predicted vs measured
    # and as a plain run from hover grows (the first seconds: the mode still small)
    run = SimConfig(duration=5.0, log_every=10, model=config.model)
    assert _simulated_growth(params, gains, ctrl, run) == pytest.approx(s.spectral_radius, rel=0.01)


@pytest.mark.slow
def test_the_linearised_loop_with_the_estimator_grows_as_a_plain_simulation():
    """The realistic preset's MPC at 0.3 kg, its motion capture and IMU noise-free: the linearisation carries the
    estimator, the newest IMU sample and the three delay lines among its states over the 450 steps after which
    the 120 Hz sampling repeats, and predicts the growth per 50 ms of a plain run of that loop (to 1 %)."""
    real = preset("realistic")
    real = real._replace(noise={k: 0.0 for k in real.noise})
    model = model_of(real, 0.01)._replace(turbulence=False)
    assert model.sensors is not None
    ctrl, gains = get_controller("mpc", dtype=jnp.float64, **controller_options(
        "mpc", measurement_noise=measurement_stds(preset("realistic"))))  # as simulate --plant realistic flies it
    params = make_params(0.3, dtype=jnp.float64, **params_kwargs(real))
    env = environment_of(real, jnp.float64)
    config, env_lin = linearisable(SimConfig(model=model), env)
    s = stability(params, gains, ctrl, config, environment=env_lin)
    assert s.spectral_radius > 1.0 and 1.5 < s.dominant_hz < 2.5 and s.cycle_s == pytest.approx(0.05)
    run = SimConfig(duration=5.0, log_every=10, model=config.model)
    assert _simulated_growth(params, gains, ctrl, run, env_lin) == pytest.approx(s.spectral_radius, rel=0.01)


@pytest.mark.slow
def test_the_mpc_hover_loop_loses_stability_near_0_58_kg_and_the_cells_say_so():
    """Instant rotors, no thrust limit: the MPC's hover loop is unstable from about 0.58 kg of unknown load (a
    cascade mode); a critical-mass cell whose first failing mass lies above that is marked unstable, one below it
    stable, one with no failing mass or a load beyond its hover limit n/a."""
    from quadload_jax.stability.limits import cell_verdicts, stability_mass

    ctrl, gains = get_controller("mpc", dtype=jnp.float64)
    m_st = stability_mass(ctrl, gains, None, 1e-3, (0.3, 0.8), n_scan=3, refine=3)
    assert 0.55 < m_st < 0.62
    sign, _ = get_controller("smc")
    assert np.isnan(stability_mass(sign, None, None, 1e-3, (0.3, 0.8)))  # no linearisation of the sign law
    got = cell_verdicts(np.array([[0.7, 0.4, np.nan, 1.2]]), np.array([[1.0]]), m_st, False)
    assert got.tolist() == [["unstable", "stable", "n/a", "n/a"]]


def test_a_cell_is_unstable_from_the_stability_mass_on_and_n_a_where_nothing_is_known():
    """The critical-mass ``stability`` column: a cell whose lightest failing mass lies at or above the controller's
    stability mass is unstable, below it stable; no failing mass, a load beyond the hover limit, no stability mass
    (nan: the loop never turns unstable) or a law without a linearisation give what they should."""
    from quadload_jax.stability.limits import cell_verdicts

    fail = np.array([[0.7, 0.4, np.nan, 1.2], [0.58, 0.579, 0.9, 0.3]])
    limit = np.array([[1.0], [0.8]])
    assert cell_verdicts(fail, limit, 0.58, False).tolist() == [["unstable", "stable", "n/a", "n/a"],
                                                                  ["unstable", "stable", "n/a", "stable"]]
    assert cell_verdicts(fail, limit, np.nan, False).tolist() == [["stable", "stable", "n/a", "n/a"],
                                                                    ["stable", "stable", "n/a", "stable"]]
    assert cell_verdicts(np.array([0.7]), np.inf, 0.58, True).tolist() == ["n/a"]
