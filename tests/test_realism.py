"""The real vehicle in the rollout: motor lag, noisy and late measurements, wind, drag and pushes.

Each feature compiled in at zero magnitude must give the ideal model's run to the last bit; at non-zero
magnitude each must do what its physics says (noise statistics, a delay line that returns the state k
periods old, the drag-balance tilt in constant wind, the steady offset under a push), reproducibly from
its seed, with finite gradients when everything is on."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import fsolve

from quadload_jax.model import plant
from quadload_jax.cli import main
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.model.environment import make_environment, make_push
from quadload_jax.missions.square import square_mission
from quadload_jax.model.params import make_params
from quadload_jax.presets import build, preset
from quadload_jax.simulation.rollout import PlantModel, SimConfig, rollout, simulate
from quadload_jax.model.sensing import make_sensing
from quadload_jax.model.wind import make_wind

HOVER = square_mission(edge_length=0.0, hover_time=60.0)


def _run(model=PlantModel(), duration=2.0, log_every=1, params=None, env=None, key=None, mission=None,
         gains=None):
    p = params if params is not None else make_params(0.3)
    m = mission if mission is not None else square_mission()
    cfg = SimConfig(dt=1e-3, duration=duration, log_every=log_every, model=model)
    return simulate(p, gains if gains is not None else pd_gains(), m, plant.hover_state(p, m.start), make_pd(),
                    cfg, environment=env, key=key)


def _same(a, b):
    for name in ("quad_pos", "quad_vel", "euler", "body_rates", "cable", "cable_rate", "controls", "rotor_speeds"):
        x, y = np.asarray(getattr(a.log, name)), np.asarray(getattr(b.log, name))
        assert np.array_equal(x, y), f"{name} differs by {np.max(np.abs(x - y))}"


def _close(a, b, tol=1e-6):
    """Equal to float32 rounding (the rotor inputs of a motor model are b w^2 of w = sqrt(F/b), not F itself)."""
    for name in ("quad_pos", "quad_vel", "euler", "body_rates", "cable", "cable_rate", "controls"):
        x, y = np.asarray(getattr(a.log, name)), np.asarray(getattr(b.log, name))
        scale = max(1.0, float(np.max(np.abs(y))))
        assert np.max(np.abs(x - y)) <= tol * scale, f"{name} differs by {np.max(np.abs(x - y))}"


def test_zero_motor_lag_zero_noise_zero_latency_are_the_ideal_model():
    ideal = _run()
    # sensing compiled in with zero noise (latency 0), and with a key
    _close(ideal, _run(PlantModel(sensing=True), env=make_environment(), key=jax.random.PRNGKey(3)))
    # motor model compiled in, tau = 0 and no rate limit
    _close(ideal, _run(PlantModel(motors=True)))
    _close(ideal, _run(PlantModel(motors=True, sensing=True), env=make_environment()))


def test_priority_mixer_equals_clip_when_nothing_saturates():
    # the mission at 0.3 kg never saturates a rotor with Table 2 gains
    _same(_run(), _run(PlantModel(mixer="priority")))


@pytest.mark.slow
def test_aero_in_calm_air_without_drag_is_the_ideal_model_to_rounding():
    a, b = _run(), _run(PlantModel(aero=True))
    np.testing.assert_allclose(b.log.quad_pos, a.log.quad_pos, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.log.cable, a.log.cable, rtol=0, atol=1e-6)


def test_motor_lag_starts_at_hover_speed_and_follows_the_command():
    p = make_params(0.3, motor_tau=0.03)
    res = _run(PlantModel(motors=True), duration=0.5, params=p)
    w = np.asarray(res.log.rotor_speeds)
    np.testing.assert_allclose(w[0], np.asarray(plant.hover_rotor_speeds(p)), rtol=1e-6)
    # the PD that knows only m_q commands less thrust than hover: the rotors slow down with tau = 30 ms,
    # not at once
    cmd_u1 = float(res.log.controls_cmd[0, 0])
    u1 = np.asarray(res.log.controls[:, 0])
    assert u1[0] > cmd_u1 + 2.0  # still at the hover thrust at t = 0
    assert u1[1] > u1[5] > u1[30]  # decaying over tens of ms


def test_noise_statistics_and_reproducibility():
    std = 2e-3
    env = make_environment(sensing=make_sensing(pos_std=std))
    model = PlantModel(sensing=True)
    a = _run(model, duration=4.0, env=env, key=jax.random.PRNGKey(1), mission=HOVER)
    err = np.asarray(a.log.measured_pos) - np.asarray(a.log.quad_pos)
    n = err.shape[0]
    assert n == 4000
    # mean within 4 standard errors, std within 4 standard errors of a sample std
    assert np.all(np.abs(err.mean(axis=0)) < 4 * std / math.sqrt(n))
    assert np.all(np.abs(err.std(axis=0) - std) < 4 * std / math.sqrt(2 * n))
    # independent over time and axes
    lag1 = np.mean(err[1:] * err[:-1], axis=0) / std**2
    assert np.all(np.abs(lag1) < 4 / math.sqrt(n))
    same = _run(model, duration=4.0, env=env, key=jax.random.PRNGKey(1), mission=HOVER)
    _same(a, same)
    assert np.array_equal(np.asarray(a.log.measured_pos), np.asarray(same.log.measured_pos))
    other = _run(model, duration=4.0, env=env, key=jax.random.PRNGKey(2), mission=HOVER)
    assert not np.array_equal(np.asarray(a.log.measured_pos), np.asarray(other.log.measured_pos))
    assert not np.array_equal(np.asarray(a.log.quad_pos), np.asarray(other.log.quad_pos))


@pytest.mark.parametrize("latency", [1, 7])
def test_latency_delivers_the_state_k_periods_old(latency):
    res = _run(PlantModel(latency=latency), duration=1.0)
    seen, true = np.asarray(res.log.measured_pos), np.asarray(res.log.quad_pos)
    assert np.array_equal(seen[latency:], true[:-latency])
    assert np.array_equal(seen[:latency], np.broadcast_to(true[0], (latency, 3)))
    seen_e, true_e = np.asarray(res.log.measured_euler), np.asarray(res.log.euler)
    assert np.array_equal(seen_e[latency:], true_e[:-latency])


def _balance(w, m_q, m_l, kx, kz, c, g=9.81):
    """Steady hover at rest in a constant wind w along +x (vehicle drag diag(kx, ky, kz) in the body frame,
    load drag c): thrust U, pitch theta and the load's cable angle alpha, from the force balance."""

    def eqs(x):
        u, th = x
        fx = u * math.sin(th) + w * (kx * math.cos(th) ** 2 + kz * math.sin(th) ** 2) + c * w * w
        fz = u * math.cos(th) + w * math.sin(th) * math.cos(th) * (kz - kx) - (m_q + m_l) * g
        return [fx, fz]

    u, th = fsolve(eqs, [(m_q + m_l) * g, 0.0], xtol=1e-14)
    alpha = math.atan2(c * w * w, m_l * g)  # load pushed downwind
    return u, th, alpha


def test_constant_wind_gives_the_drag_balance_tilt():
    w, kx, kz, c = 5.0, 0.2, 0.05, 0.01
    p = make_params(0.3, vehicle_drag=(kx, kx, kz), load_drag=c)
    env = make_environment(wind=make_wind(mean=(w, 0.0, 0.0)))
    res = _run(PlantModel(aero=True), duration=25.0, log_every=10, params=p, env=env, mission=HOVER)
    assert int(res.status) & plant.STATUS_FATAL == 0
    u, th, alpha = _balance(w, 1.0, 0.3, kx, kz, c)
    last = slice(-200, None)  # the last 2 s
    np.testing.assert_allclose(np.mean(res.log.euler[last, 1]), th, atol=2e-4)
    np.testing.assert_allclose(np.mean(res.log.controls[last, 0]), u, rtol=2e-4)
    r = np.mean(res.log.cable[last, 0])
    np.testing.assert_allclose(math.asin(r / 0.5), alpha, atol=2e-4)
    assert th < -0.01  # leans into the wind (negative pitch faces -x)
    np.testing.assert_allclose(res.log.wind[-1], [w, 0.0, 0.0])


def test_push_on_the_vehicle_gives_the_pd_offset():
    """A constant push F on the vehicle: at rest the tilt's horizontal thrust cancels it, and the PD's
    tilt comes from m_q K_px e_x (Eq. 13 with the model mass m_q), so e_x = F / (m_q K_px) exactly."""
    force = 0.5
    env = make_environment(push=make_push(quad_force=(force, 0.0, 0.0), start=1.0))
    res = _run(PlantModel(aero=True), duration=25.0, log_every=10, env=env, mission=HOVER)
    offset = np.mean(res.log.quad_pos[-200:, 0] - res.log.ref_pos[-200:, 0])
    np.testing.assert_allclose(offset, force / (1.0 * 10.0), rtol=2e-3)
    assert abs(float(res.log.quad_pos[50, 0] - res.log.ref_pos[50, 0])) < 1e-5  # not before the push


# CI time (70 s): the default run checks a realistic sweep member against a direct rollout with its seed
# (tests/test_sweep_realism.py)
@pytest.mark.slow
def test_a_batch_of_seeds_equals_a_loop():
    from quadload_jax.simulation.batch import batch_params, hover_states, run_batch

    # the seeds' noise and the realistic actuation; the rigid cable (a batch of hybrid-cable runs in different
    # modes equals a loop: tests/test_cable_rollout.py)
    model, kwargs, env = build(preset("realistic")._replace(cable="rigid", ground=False), 1e-3)
    p = make_params(0.3, **kwargs)
    mis = square_mission()
    cfg = SimConfig(dt=1e-3, duration=1.0, log_every=10, model=model)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(3))
    pb = batch_params(p, load_mass=np.full(3, 0.3))
    out = run_batch(pb, pd_gains(), mis, hover_states(pb, mis), make_pd(), cfg, environment=env, key=keys,
                    batch_key=True)
    for i in range(3):
        one = simulate(p, pd_gains(), mis, plant.hover_state(p, mis.start), make_pd(), cfg, environment=env,
                       key=keys[i])
        np.testing.assert_allclose(out.log.quad_pos[i], one.log.quad_pos, rtol=0, atol=1e-6)
    assert not np.allclose(out.log.quad_pos[0], out.log.quad_pos[1], rtol=0, atol=1e-9)


@pytest.mark.x64
# CI time (~90 s of compile): slow.  By default the loop's FD check runs on the paper plant (tests/test_loop.py)
# and the actuation and wind gradients are checked finite
# (tests/test_actuation.py, tests/test_wind.py)
@pytest.mark.slow
def test_gradients_finite_with_every_feature_on_and_match_finite_differences():
    # every actuation, sensing and air feature; the rigid cable: gradients through the hybrid cable's events
    # are checked in tests/test_cable.py (and cost 4x the compile time here)
    model, kwargs, _ = build(preset("realistic")._replace(cable="rigid", ground=False), 1e-3)
    model = model._replace(aero=True, turbulence=True)  # (a calm preset compiles the filters out: turn them on)
    wind = make_wind(mean=(3.0, 0.0, 0.0), turbulence=dict(sigma=(0.5, 0.5, 0.2), length=(5.0, 5.0, 1.5)))
    mis = square_mission()
    cfg = SimConfig(dt=1e-3, duration=0.3, log_every=10, model=model)

    def loss(tau, drag, kp, noise, wind_x):
        p = make_params(0.3, **{**kwargs, "motor_tau": 0.03})._replace(motor_tau=tau, load_drag=drag)
        env = make_environment(sensing=make_sensing(euler_std=1e-3)._replace(pos_std=jnp.full(3, noise)),
                               wind=wind._replace(mean=jnp.stack([wind_x, 0.0, 0.0])))
        g = pd_gains()._replace(kp_pos=pd_gains().kp_pos * kp)
        res = rollout(p, g, mis, plant.hover_state(p, mis.start), make_pd(), cfg, environment=env,
                      key=jax.random.PRNGKey(0))
        return jnp.sum(res.final_state.pos**2) + jnp.sum(res.final_state.euler**2)

    args = (0.03, 2.3e-3, 1.0, 1e-3, 3.0)
    grad_fn = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))
    grads = grad_fn(*args)
    assert all(np.isfinite(float(g)) for g in grads), grads
    f = jax.jit(loss)
    for i in (0, 2, 4):
        h = 1e-6 * max(1.0, abs(args[i]))
        up = list(args)
        dn = list(args)
        up[i] += h
        dn[i] -= h
        fd = (float(f(*up)) - float(f(*dn))) / (2 * h)
        np.testing.assert_allclose(float(grads[i]), fd, rtol=1e-4, atol=1e-9)
    # tau = 0 and rate inf (the ideal motors) still give finite gradients
    g0 = grad_fn(0.0, 0.0, 1.0, 0.0, 0.0)
    assert all(np.isfinite(float(g)) for g in g0), g0


def test_bad_values_refused_by_the_constructors():
    with pytest.raises(ValueError, match="motor_tau"):
        make_params(0.3, motor_tau=-0.01)
    with pytest.raises(ValueError, match="vehicle_drag"):
        make_params(0.3, vehicle_drag=-1.0)
    with pytest.raises(ValueError, match="load_drag"):
        make_params(0.3, load_drag=-1.0)
    with pytest.raises(ValueError, match="pos_std"):
        make_sensing(pos_std=-1.0)
    with pytest.raises(ValueError, match="unknown plant preset"):
        preset("nope")
    with pytest.raises(ValueError, match="latency"):
        _run(PlantModel(latency=1.5))


@pytest.mark.parametrize("args,needle", [
    (["--plant", "nope"], "unknown plant preset"),
    (["--motor-tau", "-0.01"], "--motor-tau"),
    (["--noise", "-1"], "--noise"),
    (["--noise", "pos=-0.1"], "--noise: pos must be >= 0"),
    (["--noise", "foo=1"], "unknown key"),
    (["--latency", "0.0015"], "whole number"),
    (["--latency", "-0.01"], "--latency"),
    (["--controller", "mpc", "--latency", "0.005"], "whole number"),
    (["--mixer", "fancy"], "--mixer"),
    (["--motor-rate-max", "0"], "--motor-rate-max"),
    (["--wind", "hurricane:9"], "--wind"),
    (["--settle-time", "-1"], "--settle-time"),
])
def test_bad_plant_options_exit_2_with_one_line(args, needle, capsys):
    code = main(["simulate", "--duration", "0.1", *args])
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert err.count("\n") == 1
