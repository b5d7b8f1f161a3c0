"""The flight controller's inner loop behind an agent's action, and the observation an agent reads.

An action is four numbers in [-1, 1] (normalised; clipped there), held over the environment's control period,
and turned into the generalised inputs (U1 N, U2 N, U3 N, U4 N m) at every physics step by
:func:`action_inputs`, in one of three modes (static), the interfaces PX4 and Betaflight expose:

* ``"attitude"``: ``a[0]`` collective thrust ``U1 = T_ref (1 + k_T a[0])``; ``a[1], a[2]`` roll and pitch
  setpoints ``tilt_max a`` rad; ``a[3]`` the yaw setpoint ``yaw_max a`` rad (ZYX Euler angles).  The inner
  loop is the PD cascade's attitude law (:func:`quadload_jax.controllers.laws.attitude_errors`,
  :func:`~quadload_jax.controllers.laws.torque_inputs`): angular acceleration
  ``K_p,att (angle_d - angle) - K_d,att (Euler rate)`` per axis.
* ``"rates"``: ``a[0]`` the collective thrust as above; ``a[1:4]`` body-rate setpoints (p, q, r)
  ``rate_max a`` rad/s; the inner loop is proportional on the body rates, angular acceleration
  ``K_rate (w_d - w)``, through the same :func:`~quadload_jax.controllers.laws.torque_inputs`.
* ``"rotors"``: ``a[i]`` rotor i's thrust ``F_i = T_ref / 4 (1 + k_T a[i])`` N, no inner loop (Eq. 6's
  :func:`~quadload_jax.model.rotors.forces_to_inputs`: U2 = F3 - F1, U3 = F4 - F2, U4 = d/b (F1 - F2 + F3 - F4)).

``T_ref`` (N) is ``EnvParams.thrust_ref``, ``k_T`` ``EnvParams.thrust_range``: ``a = 0`` is the hover of the
nominal vehicle and load in every mode.  The loop's mixer then clips what the rotors cannot give.

The observation (:func:`observation_vector`, float32) is built from what the controller sees at the control
instant (the sensor model's noisy, late measurement, or the estimator's estimate) and the reference there.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax.numpy as jnp

from ..controllers.common import Controller
from ..controllers.laws import ScalarController, attitude_errors, scalar_observation, torque_inputs
from ..model.dynamics import Inputs, rotation
from ..model.rotors import Forces, forces_to_inputs

#: The action modes (static).
ACTION_MODES = ("attitude", "rates", "rotors")
#: Entries of the observation vector, in order (``load_sensor``: the last four are present).
OBS_NAMES = ("ex", "ey", "ez", "evx", "evy", "evz", "r11", "r12", "r13", "r21", "r22", "r23", "r31", "r32", "r33",
             "p", "q", "r", "ref_vx", "ref_vy", "ref_vz", "ref_ax", "ref_ay", "ref_az", "cable_r", "cable_s",
             "cable_dr", "cable_ds")


class InnerGains(NamedTuple):
    """The action's scaling and the inner loop's gains (array leaves; from ``EnvParams``).

    Attributes:
      thrust_ref: T_ref, the collective thrust of ``a[0] = 0``, N.  thrust_range: k_T, its fraction per unit action.
      tilt_max: roll/pitch setpoint of a unit action, rad.  yaw_max: yaw setpoint of a unit action, rad.
      rate_max: body-rate setpoint of a unit action, rad/s.
      kp_att: (3,) 1/s^2 and kd_att: (3,) 1/s: the attitude loop's gains (roll, pitch, yaw).
      k_rate: (3,) 1/s, the rate loop's gain (p, q, r).
    """

    thrust_ref: jnp.ndarray
    thrust_range: jnp.ndarray
    tilt_max: jnp.ndarray
    yaw_max: jnp.ndarray
    rate_max: jnp.ndarray
    kp_att: jnp.ndarray
    kd_att: jnp.ndarray
    k_rate: jnp.ndarray


def obs_size(load_sensor: bool) -> int:
    """Length of the observation vector."""
    return len(OBS_NAMES) if load_sensor else len(OBS_NAMES) - 4


def action_inputs(mode: str, gains: InnerGains, params, action, obs):
    """``(Inputs, desired Euler angles 3-tuple rad)`` of the held ``action`` (4,) at the observation ``obs``
    (:class:`~quadload_jax.controllers.laws.ScalarObservation`) for the ``mode`` (static; module docstring).
    ``params``: the plant's :class:`~quadload_jax.model.params.Params` (inertia, arm, rotor constants)."""
    a = [jnp.clip(action[j], -1.0, 1.0) for j in range(4)]
    y = obs.state
    if mode == "rotors":
        f = [0.25 * gains.thrust_ref * (1.0 + gains.thrust_range * a[j]) for j in range(4)]
        return forces_to_inputs(params, Forces(*f)), (y.roll, y.pitch, y.yaw)
    u1 = gains.thrust_ref * (1.0 + gains.thrust_range * a[0])
    if mode == "attitude":
        euler_d = (gains.tilt_max * a[1], gains.tilt_max * a[2], gains.yaw_max * a[3])
        zero = jnp.zeros_like(u1)
        _, err, derr = attitude_errors(obs, euler_d, (zero, zero, zero))
        ang = tuple(gains.kp_att[i] * err[i] + gains.kd_att[i] * derr[i] for i in range(3))
        return Inputs(u1, *torque_inputs(params, ang)), euler_d
    if mode == "rates":
        w = (y.wx, y.wy, y.wz)
        ang = tuple(gains.k_rate[i] * (gains.rate_max * a[i + 1] - w[i]) for i in range(3))
        return Inputs(u1, *torque_inputs(params, ang)), (y.roll, y.pitch, y.yaw)
    raise ValueError(f"action must be one of {ACTION_MODES}, got {mode!r}")


def observation_vector(obs, ref, load_sensor: bool):
    """The agent's observation, float32 (:data:`OBS_NAMES`): the position and velocity errors ``ref - seen``
    (world, m and m/s), the seen attitude as the body-to-world rotation matrix (row-major), the seen body rates
    (rad/s), the reference's velocity and acceleration (world), and with ``load_sensor`` the seen cable
    coordinates (r, s) m and their rates m/s.  ``obs``: the :class:`~quadload_jax.controllers.laws.ScalarObservation`
    the controller sees; ``ref``: the mission's :class:`~quadload_jax.missions.square.Reference` at that instant."""
    y = obs.state
    pos, vel = (y.px, y.py, y.pz), (y.vx, y.vy, y.vz)
    parts = [ref.pos[i] - pos[i] for i in range(3)] + [ref.vel[i] - vel[i] for i in range(3)]
    parts += [entry for row in rotation(obs.trig) for entry in row]
    parts += [y.wx, y.wy, y.wz] + [ref.vel[i] for i in range(3)] + [ref.acc[i] for i in range(3)]
    if load_sensor:
        parts += [y.cr, y.cs, y.dcr, y.dcs]
    return jnp.stack([jnp.asarray(p, jnp.float32) for p in parts])


@functools.lru_cache(maxsize=None)
def action_controller(mode: str, load_sensor: bool) -> Controller:
    """The loop's :class:`~quadload_jax.controllers.common.Controller` of an environment: its state is the held
    action (4,) (the environment writes its agent's action there before each step; 0 at the start), its gains
    the :class:`InnerGains`; it runs every physics step (``control_every = 1``).  ``load_sensor``: the sensors
    track the load (:attr:`~quadload_jax.controllers.common.Controller.load_sensor`)."""
    if mode not in ACTION_MODES:
        raise ValueError(f"action must be one of {ACTION_MODES}, got {mode!r}")

    def law_apply(gains, params, action, obs, ref, dref, dt):
        u, euler_d = action_inputs(mode, gains, params, action, obs)
        return u, action, {"desired_euler": euler_d}

    def init(gains, params, obs, reference_fn, t):
        return jnp.zeros(4, obs.state.vel.dtype)

    def apply(gains, params, action, obs, reference_fn, t, dt):  # the vector interface (the rollout uses the law)
        u, _, info = law_apply(gains, params, action, scalar_observation(obs), None, None, dt)
        return jnp.stack(list(u)), action, {"desired_euler": jnp.stack(info["desired_euler"])}

    law = ScalarController(init=lambda gains, params, ctrl_state: ctrl_state, apply=law_apply)
    return Controller(name=f"env-{mode}", init=init, apply=apply, control_every=1, law=law, load_sensor=load_sensor)
