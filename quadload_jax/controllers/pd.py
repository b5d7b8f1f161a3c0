"""PD cascade (Fig. 3, Table 2).  The paper never writes the PD law out; this is the same cascade as its
SMC (docs/model.md, 'Controllers').

Outer loop, per world axis: a = a_ref + K_p (p_ref - p) + K_d (v_ref - v) (feed-forward a_ref optional),
then Eq. 13 gives U1 and the desired roll/pitch.  Inner loop:
U2 = (I_x/l)(K_pphi e_phi + K_dphi de_phi), U3 = (I_y/l)(...theta...), U4 = I_z (K_ppsi e_psi + K_dpsi de_psi),
with de = d/dt(angle_d) - d/dt(angle): the derivative of the *error*, where d/dt(angle_d) is the exact
rate of the Eq. 13 command along the motion (``attitude_rate_ff=False`` drops it: with these
inertia-scaled gains that loop is lightly damped and the load's swing grows).  Gains in (m/s^2)/m,
(m/s^2)/(m/s), (rad/s^2)/rad and (rad/s^2)/(rad/s).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp

from .common import Controller
from .laws import pd_law, vector_controller


class PDGains(NamedTuple):
    """PD gains (Table 2) and the controller's knowledge; all array leaves.

    Attributes:
      kp_pos: (K_px, K_py, K_pz) = (10, 10, 20) 1/s^2.
      kd_pos: (K_dx, K_dy, K_dz) = (8, 8, 15) 1/s.
      kp_att: (K_pphi, K_ptheta, K_ppsi) = (50, 50, 20) 1/s^2.
      kd_att: (K_dphi, K_dtheta, K_dpsi) = (20, 20, 15) 1/s.
      load_mass_estimate: load mass the controller assumes, kg (0: knows only m_q, the default).
      tilt_limit: bound on the commanded roll and pitch, rad.
    """

    kp_pos: jnp.ndarray
    kd_pos: jnp.ndarray
    kp_att: jnp.ndarray
    kd_att: jnp.ndarray
    load_mass_estimate: jnp.ndarray
    tilt_limit: jnp.ndarray


def pd_gains(
    kp_pos=(10.0, 10.0, 20.0),
    kd_pos=(8.0, 8.0, 15.0),
    kp_att=(50.0, 50.0, 20.0),
    kd_att=(20.0, 20.0, 15.0),
    load_mass_estimate=0.0,
    tilt_limit=math.radians(30.0),
    dtype=None,
) -> PDGains:
    """Table 2 PD gains as a pytree."""
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return PDGains(f(kp_pos), f(kd_pos), f(kp_att), f(kd_att), f(load_mass_estimate), f(tilt_limit))


@functools.lru_cache(maxsize=None)
def make_pd(feedforward: bool = True, attitude_rate_ff: bool = True) -> Controller:
    """The PD cascade as a :class:`Controller` (runs every physics step; the law:
    :func:`quadload_jax.controllers.laws.pd_law`).  The same options give the same object (cached, as the SMC
    and MPC factories): a jitted rollout keeps one compiled program for it."""

    law = pd_law(feedforward, attitude_rate_ff)  # the law, on scalars (controllers.laws)
    init, apply = vector_controller(law, lambda info: ())
    name = "pd" if (feedforward and attitude_rate_ff) else f"pd(ff={feedforward},rate_ff={attitude_rate_ff})"
    return Controller(name=name, init=init, apply=apply, control_every=1, law=law)
