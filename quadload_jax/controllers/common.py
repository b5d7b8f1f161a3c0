"""Pieces shared by the cascaded controllers (Fig. 3): controller interface, Eq. 13, its time derivative
(docs/model.md, 'Controllers')."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from ..model.plant import State, euler_rates


class Observation(NamedTuple):
    """What a controller measures at a control instant.

    Attributes:
      state: the full plant :class:`~quadload_jax.model.plant.State` (perfect state feedback; the load's
        (r, s) is available but the cascades of the paper do not use it).
      accel: vehicle acceleration, world frame, m/s^2, (3,) (as an accelerometer plus known gravity
        gives it; the rollout takes it from the velocity over the last physics step).
    """

    state: State
    accel: jnp.ndarray


class Controller(NamedTuple):
    """A controller: static, hashable bundle of pure functions (a jit static argument).

    ``init(gains, params, obs, reference_fn, t) -> ctrl_state`` and
    ``apply(gains, params, ctrl_state, obs, reference_fn, t, dt) -> (inputs, ctrl_state, info)`` where
    ``inputs`` are the commanded (U1 N, U2 N, U3 N, U4 N m), ``reference_fn(t) ->``
    :class:`~quadload_jax.missions.square.Reference`, ``dt`` the controller's sample time (s, static) and ``info``
    a dict of arrays to log (at least ``desired_euler`` (3,) rad).  ``params`` are the plant's
    parameters: a controller may read only what it is allowed to know (m_q, inertia, l, g, the rotor
    limits), never ``load_mass`` (the uncertainty); its load-mass knowledge is ``gains.load_mass_estimate``.
    """

    name: str
    init: Callable[..., Any]
    apply: Callable[..., Any]
    control_every: int = 1  #: physics steps per controller update (zero-order hold in between)
    #: the same law on scalars (:class:`~quadload_jax.controllers.flat.FlatController`: the command's rate in
    #: closed form), or None: the rollout calls ``apply`` on the state as vectors
    flat: Any = None
    #: ``apply`` takes a keyword ``batch_axis``: the axis name of the rollout's enclosing ``vmap`` over runs
    #: (None outside one), for branches that run only when some member of the batch needs them
    #: (:func:`quadload_jax.integrators.batch_cond`); False: ``apply`` is called without it
    takes_batch_axis: bool = False
    #: None, or ``prepare_gains(gains) -> gains`` run on the host before a compiled call (outside jit):
    #: it solves beforehand what ``init`` would otherwise solve through a host callback (the offset-free
    #: MPC's predictor gain), the same numbers, so that the program holds no callback and the persistent
    #: compilation cache keeps it.  What it solves is then a constant of the call (not differentiated).
    prepare_gains: Any = None


def prepared_gains(controller: Controller, gains):
    """``controller.prepare_gains(gains)`` where the controller has one, else ``gains`` (host side)."""
    return gains if controller.prepare_gains is None else controller.prepare_gains(gains)


def yaw_frame(vec_xy, yaw):
    """World horizontal components (x, y) expressed in the frame turned by ``yaw`` (rad) about world z:
    ``(c x + s y, -s x + c y)``.  Exact identity at yaw = 0 (the paper's missions)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return c * vec_xy[0] + s * vec_xy[1], -s * vec_xy[0] + c * vec_xy[1]


def tilt_command(accel_des, euler, mass_model, gravity, tilt_limit, yaw=None):
    """Eq. 13 written for z up: desired world acceleration -> (U1, phi_d, theta_d).

    U1 = m (g + a_z) / (cos phi cos theta), phi_d = asin(-m a_y' / U1), theta_d = asin(m a_x' / (U1 cos phi_d))
    with (a_x', a_y') the horizontal demand in the frame of the desired yaw ``yaw`` (rad; None: 0, the
    paper's Eq. 13): for Z-Y-X Euler angles the thrust axis R e_3 = Rz(psi) (cos phi sin theta, -sin phi,
    cos phi cos theta), so (phi_d, theta_d, psi_d) point the thrust along the demand at any heading.
    ``mass_model`` is the mass the controller believes it carries (kg); ``tilt_limit`` (rad) clips both
    commanded angles.  U1 is floored at 0.1 m g so that the angles stay defined when the demand asks for
    free fall.
    """
    if yaw is not None:
        ax, ay = yaw_frame(accel_des[:2], yaw)
        accel_des = jnp.stack([ax, ay, accel_des[2]])
    cf, ct = jnp.cos(euler[0]), jnp.cos(euler[1])
    u1 = mass_model * (gravity + accel_des[2]) / (cf * ct)
    u1 = jnp.maximum(u1, 0.1 * mass_model * gravity)
    smax = jnp.sin(tilt_limit)
    phi_d = jnp.arcsin(jnp.clip(-mass_model * accel_des[1] / u1, -smax, smax))
    theta_d = jnp.arcsin(jnp.clip(mass_model * accel_des[0] / (u1 * jnp.cos(phi_d)), -smax, smax))
    return u1, phi_d, theta_d


def command_with_rate(command_fn, obs: Observation, reference_fn, t):
    """Evaluate ``command_fn(pos, vel, euler, ref) -> pytree`` and its time derivative along the motion.

    The derivative is exact (``jax.jvp``) given the measured velocity, acceleration and Euler rates and
    the analytic reference rates; discontinuous terms (``sign``, ``clip``) contribute zero, which is what
    keeps the derivative of a chattering command bounded.

    Returns:
      ``(value, rate)`` with the structure of ``command_fn``'s output.
    """
    st = obs.state

    def f(pos, vel, euler, tt):
        return command_fn(pos, vel, euler, reference_fn(tt))

    tangents = (
        st.vel,
        obs.accel,
        euler_rates(st.euler, st.body_rates),
        jnp.ones_like(jnp.asarray(t, dtype=st.vel.dtype)),
    )
    return jax.jvp(f, (st.pos, st.vel, st.euler, jnp.asarray(t, dtype=st.vel.dtype)), tangents)
