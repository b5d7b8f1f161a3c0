"""Vehicle presets (``--vehicle``): each number against its source, restated here so that a typo fails; each
vehicle's default load within its lift; each flying the paper's square with the PD on the ideal and on the
realistic plant; the asymmetric motor lag against its closed form; the paper vehicle bit for bit today's
model; the command line's refusals and defaults (docs/vehicles.md)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadload_jax.cli import build_parser, main
from quadload_jax.commands.plant_options import plant_preset, vehicle_of
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.controllers.registry import get_controller, scaled_to_vehicle
from quadload_jax.missions.square import square_mission
from quadload_jax.model import plant
from quadload_jax.model.cable import make_cable_params
from quadload_jax.model.params import DEFAULT_TOTAL_THRUST, GRAVITY, SAME_TAU, TABLE1, make_params, \
    max_total_thrust
from quadload_jax.model.rotors import motor_speed
from quadload_jax.model.vehicles import VEHICLES, max_thrust, params_kwargs as vehicle_kwargs, vehicle
from quadload_jax.presets import environment_of, model_of, params_kwargs, preset
from quadload_jax.simulation.metrics import episodes
from quadload_jax.simulation.rollout import SimConfig, simulate
from quadload_jax.sweep.spec import plant_from_json, plant_to_json

RPM = 2 * math.pi / 60

# ---- the sources' numbers, restated (docs/vehicles.md) --------------------------------------------------
# gym-pybullet-drones cf2x.urdf: m 0.027, I 1.4e-5/1.4e-5/2.17e-5, arm 0.0397, kf 3.16e-10 N/RPM^2,
# km 7.94e-12 N m/RPM^2, thrust2weight 2.25 with G = 9.8, drag 9.1785e-7 (xy) and 10.311e-7 (z) kg/rad x sum(w)
CF = dict(m=0.027, inertia=(1.4e-5, 1.4e-5, 2.17e-5), arm=0.0397, kf=3.16e-10, km=7.94e-12, t2w=2.25, g=9.8,
          kxy=9.1785e-7, kz=10.311e-7, up=0.0125, down=0.025)
# PX4-gazebo-models x500: base 2.0 kg, 0.02166666666666667 / 0.04000000000000001 kg m^2, 4 rotor links of
# 0.016076923076923075 kg at (+-0.174, +-0.174, 0.06), motorConstant 8.54858e-06, momentConstant 0.016,
# maxRotVelocity 1000, timeConstantUp 0.0125, timeConstantDown 0.025, rotorDragCoefficient 8.06428e-05
X5 = dict(base=2.0, ixx=0.02166666666666667, izz=0.04000000000000001, rotor=0.016076923076923075, xy=0.174, z=0.06,
          r_ixx=3.8464910483993325e-07, r_iyy=2.6115851691700804e-05, r_izz=2.649858234714004e-05,
          b=8.54858e-06, moment=0.016, w_max=1000.0, up=0.0125, down=0.025, rotor_drag=8.06428e-05)


def test_the_paper_vehicle_is_table_1_and_the_realistic_preset():
    v = vehicle("paper")
    assert (v.quad_mass, v.inertia, v.arm_length, v.thrust_coeff, v.drag_coeff) == (
        1.0, (7.5e-3, 7.5e-3, 1.3e-2), 0.25, 3.13e-5, 7.5e-7)
    assert max_thrust(v) == DEFAULT_TOTAL_THRUST and (v.load_mass, v.cable_length) == (0.3, 0.5)
    real = preset("realistic")
    assert (real.motor_tau, real.motor_tau_down, real.motor_rate_max, real.vehicle_drag, real.load_drag) == (
        0.03, None, 2000.0, (0.2, 0.2, 0.05), 2.3e-3)
    assert preset("realistic", "paper") is real and preset("paper", "paper") is preset("paper")
    # its parameters are make_params' Table 1 defaults, leaf for leaf, bit for bit
    for kw in (params_kwargs(preset("paper")), vehicle_kwargs(v)):
        for a, b in zip(make_params(0.3, **kw), make_params(0.3)):
            np.testing.assert_array_equal(a, b)


def test_the_crazyflie_numbers_are_cf2x_urdf_s():
    v = vehicle("crazyflie")
    b = CF["kf"] / RPM**2
    assert v.quad_mass == CF["m"] and v.inertia == CF["inertia"]
    assert v.thrust_coeff == pytest.approx(b, rel=1e-14) and v.drag_coeff == pytest.approx(CF["km"] / RPM**2, rel=1e-14)
    w_max = math.sqrt(CF["t2w"] * CF["g"] * CF["m"] / (4 * CF["kf"])) * RPM  # BaseAviary's MAX_RPM, in rad/s
    assert v.rotor_speed_max == pytest.approx(w_max, rel=1e-14) and 2200 < v.rotor_speed_max < 2300
    assert max_thrust(v) == pytest.approx(CF["t2w"] * CF["g"] * CF["m"], rel=1e-12)
    assert v.arm_length == pytest.approx(math.sqrt(2) * CF["arm"], rel=1e-14)  # X frame -> '+' (module docstring)
    assert (v.motor_tau_up, v.motor_tau_down, v.motor_rate_max) == (CF["up"], CF["down"], math.inf)
    sum_w = 4 * math.sqrt(CF["m"] * GRAVITY / (4 * b))
    assert v.vehicle_drag == pytest.approx((CF["kxy"] * sum_w, CF["kxy"] * sum_w, CF["kz"] * sum_w), rel=1e-12)


def test_the_x500_numbers_are_px4_model_sdf_s():
    v = vehicle("x500")
    assert v.quad_mass == pytest.approx(X5["base"] + 4 * X5["rotor"], rel=1e-15)
    r2 = X5["xy"] ** 2 + X5["z"] ** 2
    ixx = X5["ixx"] + 4 * (X5["rotor"] * r2 + 0.5 * (X5["r_ixx"] + X5["r_iyy"]))
    izz = X5["izz"] + 4 * (X5["rotor"] * 2 * X5["xy"] ** 2 + X5["r_izz"])
    assert v.inertia == pytest.approx((ixx, ixx, izz), rel=1e-14)
    assert (v.thrust_coeff, v.rotor_speed_max) == (X5["b"], X5["w_max"])
    assert v.drag_coeff == pytest.approx(X5["moment"] * X5["b"], rel=1e-15)  # Q = momentConstant F
    assert v.arm_length == pytest.approx(2 * X5["xy"], rel=1e-14)  # rotors at (+-a, +-a): l = 2a = sqrt(2) r
    assert (v.motor_tau_up, v.motor_tau_down, v.motor_rate_max) == (X5["up"], X5["down"], math.inf)
    w_h = math.sqrt(v.quad_mass * GRAVITY / (4 * X5["b"]))
    assert v.vehicle_drag == pytest.approx((4 * w_h * X5["rotor_drag"],) * 2 + (0.0,), rel=1e-12)


@pytest.mark.parametrize("name", list(VEHICLES))
def test_each_default_load_hovers_below_90_percent_of_the_rotors_thrust(name):
    v = vehicle(name)
    p = make_params(v.load_mass, cable_length=v.cable_length, **vehicle_kwargs(v, effects=True), dtype=jnp.float32)
    share = (v.quad_mass + v.load_mass) * GRAVITY / max_thrust(v)
    assert share < 0.9 and float(max_total_thrust(p)) == pytest.approx(max_thrust(v), rel=1e-6)
    assert 0 < v.load_mass < 0.5 * v.quad_mass  # a load in proportion to the vehicle: grams for the Crazyflie


def test_the_x_frame_conversion_keeps_the_single_axis_torque_authority():
    """The '+' arm l = sqrt(2) r gives the same largest roll torque at hover as the X frame's four rotors
    (each rotor in [0, F_max]): l F_max (one rotor full, its opposite off) = 4 a F_max / 2 with a = r/sqrt(2)."""
    for name in ("crazyflie", "x500"):
        v = vehicle(name)
        f_max = max_thrust(v) / 4
        r = v.arm_length / math.sqrt(2)
        x_frame = 4 * (r / math.sqrt(2)) * (f_max / 2)  # two rotors +F_max/2, two -F_max/2 about a half-thrust hover
        assert v.arm_length * f_max == pytest.approx(x_frame, rel=1e-12)


# ---- the asymmetric motor lag -----------------------------------------------------------------------------
MOTOR = jax.jit(motor_speed)


def test_the_rotor_rises_with_tau_up_and_falls_with_tau_down():
    t = jnp.linspace(0.0, 0.1, 11)
    up, down, w0 = 0.0125, 0.025, 500.0
    rise = MOTOR(jnp.full((11, 4), w0), jnp.full((11, 4), 900.0), up, jnp.inf, t, down)[:, 0]
    fall = MOTOR(jnp.full((11, 4), w0), jnp.full((11, 4), 100.0), up, jnp.inf, t, down)[:, 0]
    np.testing.assert_allclose(rise, 900.0 - 400.0 * np.exp(-np.asarray(t) / up), rtol=1e-6)
    np.testing.assert_allclose(fall, 100.0 + 400.0 * np.exp(-np.asarray(t) / down), rtol=1e-6)
    # with a rate limit: the fall ramps at R until |e| = R tau_down, then decays with tau_down
    rate = 5000.0
    t1 = 400.0 / rate - down  # 0.055 s of ramp
    fall_r = MOTOR(jnp.full((11, 4), w0), jnp.full((11, 4), 100.0), up, rate, t, down)[:, 0]
    tt = np.asarray(t)
    closed = np.where(tt < t1, w0 - rate * tt, 100.0 + rate * down * np.exp(-np.maximum(tt - t1, 0) / down))
    np.testing.assert_allclose(fall_r, closed, rtol=1e-6)


def test_a_symmetric_lag_is_the_one_time_constant_law_bit_for_bit():
    w0 = jnp.asarray([[300.0, 400.0, 500.0, 350.0]])
    wc = jnp.asarray([[350.0, 380.0, 520.0, 100.0]])
    t = jnp.asarray([0.004])
    one = jax.jit(motor_speed)(w0, wc, 0.03, 2000.0, t)
    for down in (SAME_TAU, 0.03, -5.0):
        np.testing.assert_array_equal(MOTOR(w0, wc, 0.03, 2000.0, t, down), one)
    assert float(make_params(motor_tau=0.03).motor_tau_down) == SAME_TAU
    with pytest.raises(ValueError, match="motor_tau_down"):
        make_params(motor_tau_down=-0.01)


def test_the_asymmetric_lag_has_finite_gradients_in_both_time_constants():
    def f(taus):
        w = motor_speed(jnp.asarray([400.0, 400.0, 400.0, 400.0]), jnp.asarray([500.0, 300.0, 450.0, 380.0]),
                        taus[0], jnp.inf, 0.01, taus[1])
        return jnp.sum(w)

    g = jax.jit(jax.grad(f))(jnp.asarray([0.0125, 0.025]))
    assert np.all(np.isfinite(g)) and g[0] != 0 and g[1] != 0


# ---- flights on the paper square: one compiled program per plant, every vehicle through it ------------------
def _fly(name: str, plant_name: str, duration: float, light: bool = False):
    """``(status, metrics)`` of the PD on the square; ``light``: the realistic preset's vehicle effects (priority
    mixer, the vehicle's motor lag, rate limit and drag) with the state sensor and the rigid cable."""
    v = vehicle(name)
    p = preset(plant_name, name)
    if light:
        p = p._replace(sensors="state", noise={k: 0.0 for k in p.noise}, latency=0.0, cable="rigid", ground=False)
    params = make_params(v.load_mass, cable_length=v.cable_length, **params_kwargs(p))
    mission = square_mission()
    model = model_of(p, 1e-3)
    config = SimConfig(dt=1e-3, duration=duration, log_every=100, model=model)
    _, gains = get_controller("pd")
    extra = {} if model.is_ideal() else dict(environment=environment_of(p), key=jax.random.PRNGKey(0),
                                             cable_params=make_cable_params())
    res = simulate(params, scaled_to_vehicle("pd", gains, v.quad_mass, v.inertia, v.arm_length), mission,
                   plant.hover_state(params, mission.start), make_pd(), config,
                   episodes=episodes(mission, duration), keep_log=False, **extra)
    return int(res.status), {k: float(x) for k, x in res.metrics.items()}


@pytest.mark.parametrize("plant_name", ["paper", "realistic"])
def test_every_vehicle_flies_the_first_10_s_of_the_square(plant_name):
    """One compiled program per plant (the parameters are its arguments), every vehicle through it; the
    realistic plant's vehicle effects, its sensors and slack cable in the slow test below."""
    for name in VEHICLES:
        status, m = _fly(name, plant_name, 10.0, light=True)
        assert status == 0, (name, plant_name, status)
        assert m["e_max_m"] < 0.02 and m["swing_max_deg"] < 5.0, (name, plant_name, m)


@pytest.mark.slow
@pytest.mark.parametrize("plant_name", ["paper", "realistic"])
def test_every_vehicle_flies_the_whole_square(plant_name):
    for name in VEHICLES:
        status, m = _fly(name, plant_name, 75.0)
        assert status == 0, (name, plant_name, status)
        assert m["e_max_m"] < 0.02 and m["swing_max_deg"] < 5.0, (name, plant_name, m)


# ---- the command line --------------------------------------------------------------------------------------
def test_an_unknown_vehicle_is_refused_in_one_line(capsys):
    assert main(["simulate", "--vehicle", "nope", "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown vehicle 'nope'" in err and "crazyflie" in err


def test_a_load_beyond_the_vehicle_s_lift_is_refused(capsys):
    assert main(["simulate", "--vehicle", "crazyflie", "--load-mass", "0.05", "--duration", "1"]) == 2
    assert "beyond what the rotors can lift" in capsys.readouterr().err


def test_the_defaults_come_from_the_vehicle_and_options_override_them():
    parse = build_parser().parse_args
    args = parse(["simulate", "--vehicle", "crazyflie"])
    assert (args.load_mass, args.cable_length) == (None, None)
    vehicle_of(args)
    assert (args.load_mass, args.cable_length) == (0.010, 0.2)
    args = parse(["simulate"])
    vehicle_of(args)
    assert (args.load_mass, args.cable_length) == (0.3, 0.5)
    args = parse(["simulate", "--vehicle", "x500", "--plant", "realistic", "--load-mass", "0.2",
                  "--motor-tau-down", "0.04"])
    p = plant_preset(args)
    assert (args.load_mass, args.cable_length) == (0.2, 1.0)
    assert (p.vehicle, p.motor_tau, p.motor_tau_down, p.name) == ("x500", 0.0125, 0.04, "realistic/x500+overrides")
    p = plant_preset(parse(["simulate", "--vehicle", "x500", "--plant", "realistic", "--motor-tau", "0.02"]))
    assert (p.motor_tau, p.motor_tau_down) == (0.02, None)  # --motor-tau alone: both ways
    p = plant_preset(parse(["simulate", "--vehicle", "x500"]))
    assert (p.motor_tau, p.vehicle_drag, p.load_drag) == (0.0, (0.0, 0.0, 0.0), 0.0)  # the ideal plant


def test_the_sweep_manifest_records_the_vehicle():
    for p in (preset("paper", "crazyflie"), preset("realistic", "x500"), preset("realistic")):
        assert plant_from_json(plant_to_json(p)) == p
    assert "vehicle" not in plant_to_json(preset("paper"))
    assert "motor_tau_down" not in plant_to_json(preset("realistic"))
    assert plant_to_json(preset("paper", "crazyflie")) != plant_to_json(preset("paper", "x500"))


def test_vehicle_paper_gives_the_same_metrics_as_no_vehicle(capsys):
    base = ["simulate", "--duration", "2", "--json"]
    assert main(base) == 0
    default = capsys.readouterr().out
    assert main(base + ["--vehicle", "paper"]) == 0
    assert capsys.readouterr().out == default


def test_the_pd_gains_carry_over_and_the_mpc_s_rotational_weights_scale():
    _, pd = get_controller("pd")
    v = vehicle("crazyflie")
    assert scaled_to_vehicle("pd", pd, v.quad_mass, v.inertia, v.arm_length) is pd
    _, mpc = get_controller("mpc")
    p = vehicle("paper")
    assert scaled_to_vehicle("mpc", mpc, p.quad_mass, p.inertia, p.arm_length) is mpc
    scaled = scaled_to_vehicle("mpc", mpc, v.quad_mass, v.inertia, v.arm_length)
    b_paper = TABLE1["arm_length"] / TABLE1["inertia"][0]
    b_cf = v.arm_length / v.inertia[0]
    # the dimensionless r = Y b^2 dT^4 / S is the paper's
    np.testing.assert_allclose(float(scaled.s_rot[0]) / b_cf**2, float(mpc.s_rot[0]) / b_paper**2, rtol=1e-5)


def test_a_scenario_sweep_flies_the_vehicle_s_default_gains():
    """A scenario sweep's spec carries the vehicle's MPC weights, as a plain sweep's does: it does not fly the
    Table 1 vehicle's weights on a Crazyflie (and carries no gains for the paper's vehicle)."""
    from quadload_jax.commands.scenario_sweep import scenario_from_args

    v = vehicle("crazyflie")
    _, mpc = get_controller("mpc")
    expected = scaled_to_vehicle("mpc", mpc, v.quad_mass, v.inertia, v.arm_length)
    common = ["sweep", "--scenario", "pickup", "--cable", "hybrid", "--controllers", "mpc", "--out", "unused"]
    sweep = scenario_from_args(build_parser().parse_args(common + ["--vehicle", "crazyflie", "--masses", "0.005"]))
    np.testing.assert_allclose(np.asarray(sweep.gains["mpc"]["s_rot"], float), np.asarray(expected.s_rot), rtol=1e-6)
    assert scenario_from_args(build_parser().parse_args(common + ["--masses", "0.1"])).gains is None
