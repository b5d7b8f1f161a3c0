"""Motion capture, IMU and estimator inside the closed loop (a :class:`~quadload_jax.model.sensing.SensorSuite`
in ``PlantModel.sensors``): their part of the rollout's carry and their step after every physics step.

The carry's ``ex["est"]`` holds the estimate (:class:`~quadload_jax.model.estimator.Estimate`), the newest
delivered IMU sample, the velocity at the last IMU sample, and the delay lines: the IMU's samples, the
motion capture's, and the history of estimates an innovation is compared with.  Each line is a ring buffer
indexed by the (unbatched) step index, so only its slot is read and written; the motion capture's noise is
drawn only at its sample steps (a ``lax.cond`` on the step index, the same for every member of a batch).
The draws are keyed by the physics step: ``fold_in(run key, n)`` then 2 (IMU) or 3 (motion capture).

For a controller that reads the load (``Controller.load_sensor``, a static flag: every other controller's
program is the same as without it) the motion capture also tracks the load: ``ex["est"]["load"]`` holds the
newest delivered sample of its horizontal offset (r, s) from below the attachment point and the difference of
the last two as its rate (dr, ds) ``= (sample_k - sample_{k-1}) mocap_hz``, the samples taken with the
vehicle's, as late (their own delay line), with the position noise drawn from a fourth stream,
``fold_in(step key, 4)``, so the other streams' draws do not change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..model import draws
from ..model.dynamics import ScalarState
from ..model.estimator import Estimate, correct, predict, world_acceleration
from ..model.sensing import delay_init, delay_swap, imu_sample, load_sample, mocap_sample, mocap_sampled, \
    suite_steps


def steps_of(run):
    """The run's :class:`~quadload_jax.model.sensing.SuiteSteps`."""
    return suite_steps(run.model.sensors, run.config.dt)


def _sensing(run):
    """The noise's standard deviations, or None where no noise is drawn (``PlantModel.sensing`` off)."""
    return run.environment.sensing if run.model.sensing else None


def _step_key(run, n):
    """The step ``n``'s key (None where no noise is drawn); its streams are ``fold_in(key, 2)`` (IMU) and 3."""
    return draws.fold_in(run.run_words, n) if run.model.sensing else None


def _stream(key, which: int):
    return None if key is None else draws.fold_in(key, which)


def suite_init(run, y0: ScalarState) -> dict:
    """The sensors' and estimator's carry at t = 0: the estimate is the true state, the lines hold the
    start's samples (the vehicle at rest on its start)."""
    st = steps_of(run)
    zero = jnp.zeros_like(y0.px)
    x0 = Estimate((y0.px, y0.py, y0.pz), (y0.vx, y0.vy, y0.vz), (y0.roll, y0.pitch, y0.yaw))
    imu0 = imu_sample(None, y0, (zero, zero, zero), run.params.gravity, None)
    est = {"x": x0, "imu": imu0, "v_imu": x0.vel}
    if st.imu_delay:
        est["imu_line"] = delay_init(imu0, st.imu_delay // st.imu_every)
    if st.mocap_delay:
        est["mocap_line"] = delay_init((x0.pos, x0.euler), st.mocap_delay)
    if st.lag:
        est["hist"] = delay_init((x0.pos, x0.euler), st.lag)
    if run.controller.load_sensor:
        est["load"] = (y0.cr, y0.cs, y0.dcr, y0.dcs)
        if st.mocap_delay:
            est["load_line"] = delay_init((y0.cr, y0.cs), st.mocap_delay)
    return est


def _imu_update(run, y: ScalarState, est: dict, n, key) -> dict:
    """Sample the IMU at step ``n`` (``key``: the step's, :func:`_step_key`), deliver the sample ``imu_latency``
    old and predict the estimate with it."""
    st = steps_of(run)
    dt = run.config.dt * st.imu_every
    accel = tuple((v - v0) / dt for v, v0 in zip((y.vx, y.vy, y.vz), est["v_imu"]))
    sample = imu_sample(_sensing(run), y, accel, run.params.gravity, _stream(key, 2))
    if st.imu_delay:
        line_len = st.imu_delay // st.imu_every
        sample, line = delay_swap(est["imu_line"], sample, (n // st.imu_every) % line_len)
        est = dict(est, imu_line=line)
    x = predict(est["x"], sample[0], sample[1], run.params.gravity, dt)
    return dict(est, x=x, imu=sample, v_imu=(y.vx, y.vy, y.vz))


def _load_update(run, y: ScalarState, est: dict, n, key, valid) -> dict:
    """The load's motion capture at step ``n``: sample the offset at the sample steps (noise from stream 4),
    deliver the sample ``mocap_latency`` old, and where one is delivered (``valid``) hold it and its difference
    rate."""
    st, sensing = steps_of(run), _sensing(run)
    if run.model.sensing:  # noise drawn only at the sample steps
        sample = jax.lax.cond(mocap_sampled(st, n), lambda: load_sample(sensing, y, _stream(key, 4)),
                              lambda: load_sample(sensing, y, None))
    else:
        sample = load_sample(sensing, y, None)
    if st.mocap_delay:
        sample, line = delay_swap(est["load_line"], sample, n % st.mocap_delay)
        est = dict(est, load_line=line)
    r, s, _, _ = est["load"]
    rate = run.model.sensors.mocap_hz
    new = (sample[0], sample[1], (sample[0] - r) * rate, (sample[1] - s) * rate)
    return dict(est, load=tuple(jnp.where(valid, a, b) for a, b in zip(new, est["load"])))


def suite_step(run, y: ScalarState, ex: dict, n) -> dict:
    """The sensors and estimator after the physics step that reached step ``n`` (>= 1) with state ``y``."""
    st = steps_of(run)
    est, key = ex["est"], _step_key(run, n)
    if st.imu_every == 1:
        est = _imu_update(run, y, est, n, key)
    else:
        est = jax.lax.cond(n % st.imu_every == 0, lambda e: _imu_update(run, y, e, n, key), lambda e: e, est)
    sensing = _sensing(run)
    if run.model.sensing:  # noise drawn only at the sample steps
        sample = jax.lax.cond(mocap_sampled(st, n), lambda: mocap_sample(sensing, y, _stream(key, 3)),
                              lambda: mocap_sample(sensing, y, None))
    else:
        sample = mocap_sample(sensing, y, None)
    taken = n - st.mocap_delay
    valid = mocap_sampled(st, taken) & (taken >= 0)
    if st.mocap_delay:
        sample, line = delay_swap(est["mocap_line"], sample, n % st.mocap_delay)
        est = dict(est, mocap_line=line)
    if run.controller.load_sensor:
        est = _load_update(run, y, est, n, key, valid)
    x = est["x"]
    then = (x.pos, x.euler)
    if st.lag:
        then, _ = delay_swap(est["hist"], then, n % st.lag)
    k_p, k_v = run.model.sensors.position_gain
    x = correct(x, then, sample[0], sample[1], (k_p, k_v, run.model.sensors.attitude_gain),
                st.lag * run.config.dt, valid)
    est = dict(est, x=x)
    if st.lag:
        _, hist = delay_swap(est["hist"], (x.pos, x.euler), n % st.lag)
        est = dict(est, hist=hist)
    return dict(ex, est=est)


def suite_seen(run, y: ScalarState, ex: dict):
    """What the controller reads: ``(ScalarState, world acceleration 3-tuple)`` -- the estimated position,
    velocity and attitude, the newest delivered gyro sample as body rates, and the cable: for a controller with
    ``load_sensor`` the load's newest delivered motion-capture sample and its difference rate, else the cable
    as it is (no controller of the paper measures it)."""
    est = ex["est"]
    x, (gyro, force) = est["x"], est["imu"]
    cable = est["load"] if run.controller.load_sensor else (y.cr, y.cs, y.dcr, y.dcs)
    seen = ScalarState(*x.pos, *x.vel, *x.euler, *gyro, *cable)
    return seen, world_acceleration(x, force, run.params.gravity)
