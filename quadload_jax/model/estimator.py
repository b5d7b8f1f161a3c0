"""The vehicle's state estimator: motion capture and an IMU into the state every controller reads
(docs/model.md, 'Sensing').

A fixed-gain (steady-state Kalman) filter, the structure of the complementary filters and error-state
filters flown with motion capture:

* **Prediction, at every IMU sample** (period ``dt`` s, the sample delivered ``imu_latency`` late): the
  attitude integrates the gyro through the ZYX Euler-angle kinematics, ``eta += W(eta) w_gyro dt``; the
  velocity integrates the accelerometer's specific force turned into the world frame by the estimated
  attitude, ``v += (R(eta) f - g e_z) dt``; the position integrates the velocity by the trapezoidal rule.
* **Correction, at every motion-capture sample** (delivered ``mocap_latency`` late): the innovation is the
  sample minus the estimate of the same instant (kept in a short history); the correction ``K nu`` found for
  that instant is carried forward to now through the constant-velocity model: position
  ``+= (K_p + lag K_v) nu``, velocity ``+= K_v nu``, attitude ``+= K_att nu_att`` (the yaw innovation wrapped
  to (-pi, pi]).  The gains are the steady-state Kalman gains (:func:`estimator_gains`) of a double integrator
  per axis driven by the accelerometer's white noise and of an attitude driven by the gyro's, measured at the
  motion-capture rate.

The controllers read the estimated position, velocity and attitude, the newest delivered gyro sample as
body rates and the newest specific force turned into a world acceleration; the MPC's own Kalman predictor
keeps its disturbance estimate on top.  All functions act on one run's scalars (vmap for batches).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .dynamics import euler_rates, euler_trig, rotation


class Estimate(NamedTuple):
    """The estimator's state: position (3 scalars, world, m), velocity (world, m/s), ZYX Euler angles (rad)."""

    pos: tuple
    vel: tuple
    euler: tuple


def estimator_gains(period: float, pos_std: float, euler_std: float, accel_density: float,
                    gyro_density: float) -> tuple:
    """``(K_p, K_v, K_att)``: the steady-state Kalman gains of measurements every ``period`` s.

    Position: the per-axis double integrator ``[p, v]`` whose acceleration is white noise of density
    ``accel_density`` (m/s^2/sqrt(Hz)) -- process covariance ``q^2 [[T^3/3, T^2/2], [T^2/2, T]]`` over ``T`` --
    measured in position with variance ``pos_std^2`` (m).  Attitude: a random walk of density ``gyro_density``
    (rad/s/sqrt(Hz)) measured with variance ``euler_std^2`` (rad).  From the discrete algebraic Riccati
    equation (:func:`scipy.linalg.solve_discrete_are`).
    """
    T = float(period)
    F = np.array([[1.0, T], [0.0, 1.0]])
    Q = accel_density ** 2 * np.array([[T ** 3 / 3.0, T ** 2 / 2.0], [T ** 2 / 2.0, T]])
    H = np.array([[1.0, 0.0]])
    R = np.array([[pos_std ** 2]])
    import scipy.linalg  # (imported where used: every command imports this module)

    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, R)
    K = P @ H.T / (H @ P @ H.T + R)[0, 0]
    q_att, r_att = gyro_density ** 2 * T, euler_std ** 2
    p_att = 0.5 * (q_att + math.sqrt(q_att ** 2 + 4.0 * q_att * r_att))  # prior of the scalar Riccati equation
    return float(K[0, 0]), float(K[1, 0]), float(p_att / (p_att + r_att))


def predict(x: Estimate, gyro: tuple, force: tuple, gravity, dt) -> Estimate:
    """The estimate one IMU period ``dt`` s later from the sample ``(gyro rad/s, specific force m/s^2)``, both
    body frame."""
    trig = euler_trig(*x.euler)
    rates = euler_rates(trig, *gyro)
    acc = _world(trig, force, gravity)
    vel = tuple(v + a * dt for v, a in zip(x.vel, acc))
    pos = tuple(p + 0.5 * (v0 + v1) * dt for p, v0, v1 in zip(x.pos, x.vel, vel))
    euler = tuple(e + r * dt for e, r in zip(x.euler, rates))
    return Estimate(pos, vel, euler)


def _world(trig, force: tuple, gravity) -> tuple:
    """``R f - g e_z``: the acceleration (world, m/s^2) of a specific force ``f`` (body) at the attitude ``trig``."""
    rot = rotation(trig)
    acc = tuple(sum(rot[i][j] * force[j] for j in range(3)) for i in range(3))
    return acc[0], acc[1], acc[2] - gravity


def world_acceleration(x: Estimate, force: tuple, gravity) -> tuple:
    """The vehicle's acceleration (world, m/s^2) from a specific force (body) and the estimated attitude."""
    return _world(euler_trig(*x.euler), force, gravity)


def wrap_angle(a):
    """``a`` wrapped to (-pi, pi], rad."""
    return a - 2.0 * jnp.pi * jnp.round(a / (2.0 * jnp.pi))


def correct(x: Estimate, then: tuple, pos: tuple, euler: tuple, gains: tuple, lag_s, valid) -> Estimate:
    """The estimate corrected by a motion-capture sample ``(pos m, euler rad)`` of the instant whose estimate was
    ``then`` (``(position, Euler angles)``, ``lag_s`` s before now); ``gains`` ``(K_p, K_v, K_att)``;
    unchanged where ``valid`` is False."""
    kp, kv, ka = gains
    nu_p = tuple(jnp.where(valid, z - e, 0.0) for z, e in zip(pos, then[0]))
    nu_a = tuple(jnp.where(valid, wrap_angle(z - e), 0.0) for z, e in zip(euler, then[1]))
    k_pos = kp + lag_s * kv
    return Estimate(tuple(p + k_pos * n for p, n in zip(x.pos, nu_p)),
                    tuple(v + kv * n for v, n in zip(x.vel, nu_p)),
                    tuple(e + ka * n for e, n in zip(x.euler, nu_a)))
