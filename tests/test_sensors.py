"""Motion capture and an IMU at their own rates, and the estimator between them and every controller.

The estimator's gains are checked against an independent iteration of the Kalman filter's covariance; in
closed loop its error must have the statistics that covariance predicts -- the same for a 1 kHz PD and a
100 Hz MPC, since both read the same sensors -- and with noise off it must follow a fast mission to a
fraction of a millimetre, through the motion capture's 10 ms delay (which only holds when each innovation
is compared with the estimate of the instant the sample was taken)."""

import math

import jax
import numpy as np
import pytest
import scipy.linalg

from quadload_jax.cli import main
from quadload_jax.controllers.pd import make_pd, pd_gains
from quadload_jax.controllers.registry import controller_options, get_controller
from quadload_jax.missions.spec import parse_mission
from quadload_jax.missions.square import square_mission
from quadload_jax.model import plant
from quadload_jax.model.environment import make_environment
from quadload_jax.model.estimator import estimator_gains
from quadload_jax.model.params import make_params
from quadload_jax.model.sensing import (ACCEL_DENSITY, GYRO_DENSITY, MOCAP_EULER_STD, MOCAP_POS_STD, imu_std,
                                        make_sensing, mocap_sampled, sensor_suite, suite_steps)
from quadload_jax.presets import model_of, preset
from quadload_jax.simulation.rollout import PlantModel, SimConfig, simulate

SUITE = sensor_suite()  # the realistic preset's: 120 Hz mocap 10 ms late, 1 kHz IMU 1 ms late
NOISE = make_sensing(pos_std=MOCAP_POS_STD, euler_std=MOCAP_EULER_STD, rate_std=imu_std(GYRO_DENSITY, 1000.0),
                     accel_std=imu_std(ACCEL_DENSITY, 1000.0))


def _kalman_by_iteration(T, pos_std, accel_density, n=20000):
    """The position filter's gain and prior covariance by iterating the covariance recursion (not the DARE)."""
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = accel_density ** 2 * np.array([[T ** 3 / 3, T ** 2 / 2], [T ** 2 / 2, T]])
    H = np.array([[1.0, 0.0]])
    P = np.eye(2)
    for _ in range(n):
        K = P @ H.T / (H @ P @ H.T + pos_std ** 2)
        P = F @ ((np.eye(2) - K @ H) @ P) @ F.T + Q
    K = P @ H.T / (H @ P @ H.T + pos_std ** 2)
    return K.ravel(), P


def test_the_gains_are_the_kalman_filters_steady_state():
    T = 1 / 120
    kp, kv, ka = estimator_gains(T, MOCAP_POS_STD, MOCAP_EULER_STD, ACCEL_DENSITY, GYRO_DENSITY)
    K, _ = _kalman_by_iteration(T, MOCAP_POS_STD, ACCEL_DENSITY)
    np.testing.assert_allclose([kp, kv], K, rtol=1e-6)
    p = 1.0  # the attitude's scalar random walk, by the same recursion
    for _ in range(200000):
        k = p / (p + MOCAP_EULER_STD ** 2)
        p = (1 - k) * p + GYRO_DENSITY ** 2 * T
    assert ka == pytest.approx(p / (p + MOCAP_EULER_STD ** 2), rel=1e-6)
    assert SUITE.position_gain == pytest.approx((kp, kv)) and SUITE.attitude_gain == pytest.approx(ka)


def test_motion_capture_samples_at_its_own_rate_on_the_physics_clock():
    st = suite_steps(SUITE, 1e-3)
    n = np.arange(0, 3000)
    taken = np.asarray(mocap_sampled(st, jax.numpy.asarray(n)))
    assert taken.sum() == 360  # 3 s at 120 Hz
    # the sample k is taken at the first physics step at or after k / 120 s
    np.testing.assert_array_equal(n[taken], np.ceil(np.arange(360) * 1000 / 120 - 1e-9).astype(int))
    assert (st.mocap_delay, st.imu_delay, st.lag, st.cycle) == (10, 1, 9, 450)
    with pytest.raises(ValueError, match="whole number of physics steps"):
        suite_steps(SUITE, 1.5e-3)


def test_the_realistic_preset_flies_the_suite():
    m = model_of(preset("realistic"), 1e-3)
    assert m.latency == 0 and m.sensors is not None
    s = m.sensors
    assert (s.mocap_hz, s.mocap_latency, s.imu_hz, s.imu_latency) == (120.0, 0.01, 1000.0, 0.001)
    noise = preset("realistic").noise
    assert noise["pos_std"] == 0.5e-3 and noise["euler_std"] == pytest.approx(math.radians(0.1))
    assert noise["rate_std"] == pytest.approx(1e-4 * math.sqrt(1000)) and noise["vel_std"] == 0.0
    assert noise["accel_std"] == pytest.approx(2e-3 * math.sqrt(1000))


def _hover(controller, gains, noise, mission=None, duration=12.0, log_every=10, seed=0):
    params = make_params(0.3)
    mission = mission if mission is not None else square_mission(edge_length=0.0, hover_time=60.0)
    cfg = SimConfig(dt=1e-3, duration=duration, log_every=log_every,
                    model=PlantModel(sensing=noise is not None, sensors=SUITE))
    env = make_environment(sensing=noise) if noise is not None else None
    r = simulate(params, gains, mission, plant.hover_state(params, mission.start), controller, cfg, environment=env,
                 key=jax.random.PRNGKey(seed))
    return jax.tree_util.tree_map(np.asarray, r)


def _predicted_position_std():
    """Between the filter's posterior and prior position standard deviations (scipy's DARE)."""
    T = 1 / 120
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = ACCEL_DENSITY ** 2 * np.array([[T ** 3 / 3, T ** 2 / 2], [T ** 2 / 2, T]])
    H = np.array([[1.0, 0.0]])
    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, np.array([[MOCAP_POS_STD ** 2]]))
    k = P[0, 0] / (P[0, 0] + MOCAP_POS_STD ** 2)
    return math.sqrt((1 - k) * P[0, 0]), math.sqrt(P[0, 0])


@pytest.mark.parametrize("name", ["pd", "mpc"])
def test_every_controller_reads_the_same_sensors(name):
    """The estimate's error in hover has the filter's predicted spread whatever the controller's period
    (a 1 kHz PD and a 100 Hz MPC; a per-control-sample noise would give the MPC a tenth of the noise power)."""
    if name == "pd":
        ctrl, gains = make_pd(), pd_gains()
    else:
        ctrl, gains = get_controller("mpc",
                                     **controller_options("mpc", measurement_noise=(MOCAP_POS_STD, MOCAP_EULER_STD)))
    r = _hover(ctrl, gains, NOISE)
    late = r.log.t > 2.0
    err = r.log.measured_pos[late] - r.log.quad_pos[late]
    lo, hi = _predicted_position_std()
    std = err.std(axis=0)
    assert np.all(std > 0.8 * lo) and np.all(std < 1.3 * hi), (std, lo, hi)
    assert np.all(np.abs(err.mean(axis=0)) < 0.3 * hi)


def test_the_noise_free_estimate_follows_a_fast_mission_through_the_delays():
    """Zero noise, the lemniscate (peak 3.4 m/s^2): the estimate, which is the state 1 ms ago (the IMU's
    latency), matches it to well under the 10 ms the motion capture's samples are late by times the speed."""
    mission = parse_mission("lemniscate")
    r = _hover(make_pd(), pd_gains(), None, mission=mission, duration=8.0, log_every=1)
    assert int(r.status) & plant.STATUS_NONFINITE == 0
    est, truth = r.log.measured_pos[1:], r.log.quad_pos[:-1]  # the estimate at t is the state at t - 1 ms
    speed = np.linalg.norm(r.log.quad_vel, axis=1).max()
    assert speed > 0.5
    err = np.abs(est - truth).max()
    assert err < 0.02 * speed * 0.01, (err, speed)  # < 2 % of the motion over the 10 ms delay
    att = np.abs(r.log.measured_euler[1:] - r.log.euler[:-1]).max()
    assert att < math.radians(0.02), math.degrees(att)


def test_the_sensor_options_are_checked_at_the_boundary(capsys, tmp_path):
    for argv, msg in ((["--plant", "realistic", "--noise", "vel=0.01"], "measure no velocity"),
                      (["--mocap-rate", "100"], "needs --sensors mocap-imu"),
                      (["--plant", "realistic", "--dt", "0.0015"], "whole number of physics steps"),
                      (["--plant", "realistic", "--mocap-rate", "2000"], "faster than the physics step")):
        out = tmp_path / "x.npz"
        code = main(["simulate", "--controller", "pd", "--load-mass", "0.3", "--duration", "1", "--out", str(out),
                     *argv])
        assert code == 2
        err = capsys.readouterr().err.strip()
        assert msg in err and "\n" not in err and not out.exists(), err
