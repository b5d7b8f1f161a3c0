"""The cascaded MPC's gains (:mod:`quadload_jax.controllers.mpc`): weights, bounds and knowledge as a pytree,
and their defaults.

The default weights are set through the dimensionless r = Y b^2 dT^4 / S of each axis (input gain b,
sample time dT; :func:`move_weight`) at the default sample times dT = :data:`DEFAULT_DT_MPC` (translation)
and :data:`DEFAULT_DT_ATT` (attitude); the mpc module's docstring, 'Weights', gives the reasoning.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model.params import GRAVITY, SMALL_ANGLE_LIMIT, TABLE1

DEFAULT_DT_MPC = 0.05  #: default translational sample time dT, s (the default weights are tuned for it)
DEFAULT_DT_ATT = 0.01  #: default rotational sample time, s (the default weights are tuned for it)


class MPCGains(NamedTuple):
    """MPC weights, bounds and knowledge; all array leaves (batchable, differentiable).

    Attributes:
      y_trans: output weights Y (diagonal) on (x, y, z), 1/m^2, (3,).
      s_trans: input-move weights S (diagonal) on (theta, phi, G), 1/rad^2, 1/rad^2, s^4/m^2, (3,).
      y_rot: output weights on (phi, theta, psi), 1/rad^2, (3,).
      s_rot: input-move weights on (U2, U3, U4), 1/N^2, 1/N^2, 1/(N m)^2, (3,).
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q, the default).
      tilt_limit: bound on the commanded roll and pitch, rad (6 deg).
      thrust_margin: fraction of the rotors' total thrust kept free for the torques, ().
      thrust_min: lowest thrust as a fraction of the model's hover thrust m g, ().
      yaw_share: fraction of each rotor's headroom given to the yaw torque U4, ().
      disturbance_cov_scale: multiplier of the offset-free estimator's disturbance covariance W_d
        (``make_mpc(noise_w_dist=...)``) per translational axis (x, y, z), (3,) (1: the factory's value).
        The predictor gain is solved from it once per rollout and differentiated implicitly
        (:func:`quadload_jax.controllers.kalman.disturbance_gains`); unused by the plain estimator.
      trans_predictor_gain: None (the default), or that predictor gain solved beforehand on the host,
        (3, n) per translational axis (n = 3 states (p, v, d)), in the gains' dtype: what the controller's
        ``prepare_gains`` sets at a command's boundary so that the compiled closed loop holds no host
        callback (the persistent compilation cache then keeps it); the same numbers bit for bit.  It is a
        constant of the rollout: derivatives with respect to ``disturbance_cov_scale`` need it None.
    """

    y_trans: jnp.ndarray
    s_trans: jnp.ndarray
    y_rot: jnp.ndarray
    s_rot: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray
    thrust_margin: jnp.ndarray
    thrust_min: jnp.ndarray
    yaw_share: jnp.ndarray
    disturbance_cov_scale: jnp.ndarray = np.ones(3)  # NumPy: importing the module starts no JAX backend
    trans_predictor_gain: Any = None


def move_weight(ratio: float, gain: float, dt: float, y: float = 1.0) -> float:
    """The move weight S giving the dimensionless r = Y b^2 dT^4 / S = ``ratio`` for output weight ``y``."""
    return y * gain**2 * dt**4 / ratio


_G = GRAVITY
_B_ROT = (TABLE1["arm_length"] / TABLE1["inertia"][0], TABLE1["arm_length"] / TABLE1["inertia"][1],
          1.0 / TABLE1["inertia"][2])
#: Default translational weights: Y = 1/m^2; r = 3e-4 on x, y and 3e-3 on z at dT = 0.05 s.
DEFAULT_Y_TRANS = (1.0, 1.0, 1.0)
DEFAULT_R_TRANS = (3e-4, 3e-4, 3e-3)
DEFAULT_S_TRANS = tuple(move_weight(r, b, DEFAULT_DT_MPC) for r, b in zip(DEFAULT_R_TRANS, (_G, -_G, 1.0)))
#: Default rotational weights: Y = 1/rad^2 and r = 1e-3 on every axis at dT = 0.01 s.
DEFAULT_Y_ROT = (1.0, 1.0, 1.0)
DEFAULT_R_ROT = (1e-3, 1e-3, 1e-3)
DEFAULT_S_ROT = tuple(move_weight(r, b, DEFAULT_DT_ATT) for r, b in zip(DEFAULT_R_ROT, _B_ROT))


def mpc_gains(
    y_trans=DEFAULT_Y_TRANS,
    s_trans=DEFAULT_S_TRANS,
    y_rot=DEFAULT_Y_ROT,
    s_rot=DEFAULT_S_ROT,
    load_mass_estimate=0.0,
    tilt_limit=SMALL_ANGLE_LIMIT,
    thrust_margin=0.03,
    thrust_min=0.2,
    yaw_share=0.2,
    disturbance_cov_scale=(1.0, 1.0, 1.0),
    dtype=None,
) -> MPCGains:
    """Default MPC gains as a pytree (tuned for dT = 0.05 s and dT_att = 0.01 s; see
    :mod:`quadload_jax.controllers.mpc`, 'Weights')."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return MPCGains(f(y_trans), f(s_trans), f(y_rot), f(s_rot), f(load_mass_estimate), f(tilt_limit),
                    f(thrust_margin), f(thrust_min), f(yaw_share), f(disturbance_cov_scale))
