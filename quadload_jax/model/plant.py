"""Coupled quadrotor + cable-suspended load dynamics (the paper's Eqs. 1-8, Eq. 8 corrected: docs/model.md,
'Equations of motion').

World frame {W}: x, y horizontal, **z up**, gravity ``-g e_z``.  Attitude: ZYX Euler angles
(yaw psi, pitch theta, roll phi), body-to-world rotation ``R = Rz(psi) Ry(theta) Rx(phi)``; the rotors
push along the body +z axis.  The load is a point mass on a massless taut cable of length L attached at
the vehicle's centre of gravity, at ``quad_pos + (r, s, -zeta)``, ``zeta = sqrt(L^2 - r^2 - s^2) > 0``.

The coupled accelerations are computed in closed form from the cable tension

    T = m_q m_L / (M L) * (|dv|^2 - F.d / m_q),     M = m_q + m_L,

with ``d = (r, s, -zeta)`` the cable vector (vehicle -> load), ``dv`` its rate and ``F`` the thrust in the
world frame; then ``a_q = (F + T d / L) / m_q - g e_z`` and ``a_L = -T d / (L m_L) - g e_z``.  This is the
same motion as the corrected Eq. 8 (checked in the tests against an independent Lagrange-multiplier
model) without a linear solve.  The cable force on the vehicle acts through its centre of gravity, so the
rotational dynamics (Euler's equations, Eq. 4) are not affected by the load.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..numerics import computed_once
from . import dynamics
from .dynamics import ZETA_SQ_FLOOR, State  # noqa: F401  (the plant's state and its floor, re-exported)
from .params import SMALL_ANGLE_LIMIT, Params
from .rotors import rotor_speeds_to_inputs

# Status bits (per run, OR-accumulated over a rollout; a bitmask instead of exceptions, so that one bad
# member of a batch never stops the others; docs/model.md, 'Status bits').
STATUS_OK = 0
STATUS_SLACK = 1  #: cable tension fell below zero (taut-cable model no longer valid)
STATUS_LOAD_ABOVE = 2  #: load reached the vehicle's horizontal plane (zeta <= 0)
STATUS_SATURATED = 4  #: at least one rotor was clipped at 0 or w_max
STATUS_NONFINITE = 8  #: the state became NaN/inf; the run's state was frozen at its last finite value
STATUS_TILT = 16  #: |roll| or |pitch| exceeded 6 deg (the paper's small-angle range); informational
STATUS_BELOW_GROUND = 32  #: the vehicle went below z = 0 (the model has no ground); informational
STATUS_THRUST_GIVEN_UP = 64  #: the attitude-priority mixer changed the collective thrust; informational
STATUS_TORQUE_GIVEN_UP = 128  #: the priority mixer could not deliver the commanded roll/pitch or yaw torque
STATUS_CABLE_SLACKENED = 256  #: a hybrid or elastic cable was slack at some step; informational
STATUS_HIT_GROUND = 512  #: the vehicle reached the ground plane (modelled ground only); fatal for a mission

STATUS_BITS = {
    STATUS_SLACK: "cable slack (tension < 0)",
    STATUS_LOAD_ABOVE: "load at or above the vehicle's horizontal plane",
    STATUS_SATURATED: "rotor saturation",
    STATUS_NONFINITE: "non-finite state (run diverged)",
    STATUS_TILT: "tilt beyond 6 deg",
    STATUS_BELOW_GROUND: "vehicle below z = 0",
    STATUS_THRUST_GIVEN_UP: "collective thrust given up for attitude (priority mixer)",
    STATUS_TORQUE_GIVEN_UP: "torque given up (priority mixer)",
    STATUS_CABLE_SLACKENED: "cable went slack (hybrid/elastic cable)",
    STATUS_HIT_GROUND: "vehicle hit the ground",
}
#: Bits that make a run's results invalid (as opposed to informational ones).
STATUS_FATAL = STATUS_SLACK | STATUS_LOAD_ABOVE | STATUS_NONFINITE | STATUS_HIT_GROUND


def step_status(cable_tension, zeta_sq, roll, pitch, height):
    """Status bits of one physics step (int32): a slack cable (tension < 0 N), the load at the vehicle's
    horizontal plane (zeta_sq = L^2 - r^2 - s^2 <= 0 m^2), tilt beyond the small-angle range
    (max(|roll|, |pitch|) > 6 deg, rad) and the vehicle below z = 0 (``height``, m), all at the step's start."""
    s = jnp.where(cable_tension < 0.0, STATUS_SLACK, 0)
    s = s | jnp.where(zeta_sq <= 0.0, STATUS_LOAD_ABOVE, 0)
    s = s | jnp.where(jnp.maximum(jnp.abs(roll), jnp.abs(pitch)) > SMALL_ANGLE_LIMIT, STATUS_TILT, 0)
    s = s | jnp.where(height < 0.0, STATUS_BELOW_GROUND, 0)
    return s.astype(jnp.int32)


def describe_status(status: int) -> str:
    """Human-readable list of the bits set in ``status`` ("ok" for 0)."""
    status = int(status)
    if status == 0:
        return "ok"
    return ", ".join(text for bit, text in STATUS_BITS.items() if status & bit)


class PlantAux(NamedTuple):
    """Quantities computed alongside the state derivative (for logging and status).

    Attributes:
      inputs: generalised inputs (U1 N, U2 N, U3 N, U4 N m) produced by the rotors, (4,).
      thrust_world: thrust vector in the world frame, N, (3,).
      cable_tension: T, N (>= 0 while the cable is taut).
      zeta_sq: L^2 - r^2 - s^2, m^2 (must stay > 0: load below the vehicle).
      quad_acc: vehicle acceleration, world frame, m/s^2, (3,).
      load_acc: load acceleration, world frame, m/s^2, (3,).
    """

    inputs: jnp.ndarray
    thrust_world: jnp.ndarray
    cable_tension: jnp.ndarray
    zeta_sq: jnp.ndarray
    quad_acc: jnp.ndarray
    load_acc: jnp.ndarray


class External(NamedTuple):
    """What the air and the experimenter apply at one instant (world frame, z up).

    Attributes:
      wind: air velocity at the vehicle and the load, m/s, (3,).
      quad_force: external force on the vehicle's centre of gravity, N, (3,).
      load_force: external force on the load, N, (3,).
    """

    wind: jnp.ndarray
    quad_force: jnp.ndarray
    load_force: jnp.ndarray


def _trig(euler) -> dynamics.Trig:
    return dynamics.euler_trig(euler[0], euler[1], euler[2])


def rotation_matrix(euler):
    """Body-to-world rotation R = Rz(psi) Ry(theta) Rx(phi) for ``euler = (phi, theta, psi)``, (3, 3)
    (:func:`quadload_jax.model.dynamics.rotation`)."""
    return jnp.stack([jnp.stack(row) for row in dynamics.rotation(_trig(euler))])


def thrust_direction(euler):
    """Body z axis in the world frame, (3,): (cf st cp + sf sp, cf st sp - sf cp, cf ct) (Eq. 5)."""
    return jnp.stack(dynamics.thrust_direction(_trig(euler)))


def euler_rates(euler, body_rates):
    """ZYX Euler-angle rates (dphi, dtheta, dpsi) rad/s from body rates (p, q, r) rad/s, (3,)
    (:func:`quadload_jax.model.dynamics.euler_rates`)."""
    return jnp.stack(dynamics.euler_rates(_trig(euler), *dynamics.components(body_rates)))


def body_rates_from_euler_rates(euler, rates):
    """Inverse of :func:`euler_rates`: body rates (p, q, r) from (dphi, dtheta, dpsi), rad/s."""
    t = _trig(euler)
    dphi, dtheta, dpsi = rates[0], rates[1], rates[2]
    return jnp.stack([dphi - t.st * dpsi, t.cf * dtheta + t.sf * t.ct * dpsi, -t.sf * dtheta + t.cf * t.ct * dpsi])


def cable_vector(params: Params, state: State):
    """(d, d_dot, zeta_sq): cable vector vehicle -> load (3,) m, its rate (3,) m/s, L^2 - r^2 - s^2 m^2
    (:func:`quadload_jax.model.dynamics.cable_offset`)."""
    y = dynamics.to_scalars(state)
    zeta_sq, zeta, dz = dynamics.cable_offset(dynamics.plant_constants(params), y)
    return jnp.stack([y.cr, y.cs, -zeta]), jnp.stack([y.dcr, y.dcs, dz]), zeta_sq


def load_position(params: Params, state: State):
    """Load position, world frame, m, (3,)."""
    return state.pos + cable_vector(params, state)[0]


def load_velocity(params: Params, state: State):
    """Load velocity, world frame, m/s, (3,)."""
    return state.vel + cable_vector(params, state)[1]


def body_frame_drag(params: Params, euler, vel, wind):
    """Linear rotor drag on the vehicle, N, world (3,): -R diag(vehicle_drag) R^T (vel - wind)
    (:func:`quadload_jax.model.dynamics.vehicle_drag`)."""
    return jnp.stack(dynamics.vehicle_drag(dynamics.components(params.vehicle_drag), _trig(euler), dynamics.components(vel - wind)))


def load_drag_force(params: Params, load_vel, wind):
    """Quadratic drag on the load, N, world (3,): -load_drag |v_L - wind| (v_L - wind)
    (:func:`quadload_jax.model.dynamics.load_drag`)."""
    return jnp.stack(dynamics.load_drag(params.load_drag, dynamics.components(load_vel - wind)))


def external_to_scalars(external: External | None):
    """An :class:`External` of (3,) vectors as the scalars of :class:`quadload_jax.model.dynamics.ExternalScalars`."""
    if external is None:
        return None
    return dynamics.ExternalScalars(dynamics.components(external.wind), dynamics.components(external.quad_force), dynamics.components(external.load_force))


def vector_field(params: Params, state: State, rotor_speeds, external: External | None = None):
    """Time derivative of the plant state for given rotor speeds: the equations of motion
    (:func:`quadload_jax.model.dynamics.state_derivatives`) for a :class:`State` of vectors.

    Args:
      params: plant parameters (scalar leaves; vmap for batches).
      state: current :class:`State`.
      rotor_speeds: (4,) rad/s, already within [0, w_max] (see :func:`quadload_jax.model.rotors.mix`).
      external: wind and external forces (:class:`External`); ``None`` is the paper's model: no drag, no
        external force.  With it, the vehicle feels ``quad_force`` and the linear drag :func:`body_frame_drag`,
        the load ``load_force`` and the quadratic drag :func:`load_drag_force`, both relative to ``wind``; the
        cable tension becomes T = m_q m_L / (M L) (|dv|^2 + d.F_L / m_L - d.(F + F_q) / m_q) (the constraint's
        second derivative with the extra forces F_q on the vehicle and F_L on the load).

    Returns:
      ``(d_state, aux)``: ``d_state`` is a :class:`State` of derivatives, ``aux`` a :class:`PlantAux`.
    """
    inputs = computed_once(rotor_speeds_to_inputs(params, rotor_speeds))
    y = dynamics.to_scalars(state)
    dy, aux = dynamics.state_derivatives(dynamics.plant_constants(params), y,
                                         dynamics.Inputs(*[inputs[j] for j in range(4)]), dynamics.attitude_trig(y),
                                         external_to_scalars(external))
    return dynamics.from_scalars(dy), PlantAux(
        inputs=inputs, thrust_world=jnp.stack(aux.thrust), cable_tension=aux.cable_tension, zeta_sq=aux.zeta_sq,
        quad_acc=jnp.stack(aux.quad_acc), load_acc=jnp.stack(aux.load_acc))


def hover_state(params: Params, pos=(0.0, 0.0, 1.5), swing_angle=0.0, dtype=None, yaw=0.0) -> State:
    """Vehicle at rest at ``pos`` (m, world), level, heading ``yaw`` rad (a mission's initial yaw,
    :func:`quadload_jax.missions.library.start_yaw`), the load at rest ``swing_angle`` rad off the vertical in the
    world x-z plane (0: straight down).  One compiled program (a command's setup calls it outside a trace)."""
    return _hover_state(params.cable_length, pos, swing_angle, yaw, dtype=dtype or jnp.asarray(params.cable_length).dtype)


@functools.partial(jax.jit, static_argnames="dtype")
def _hover_state(cable_length, pos, swing_angle, yaw, dtype) -> State:
    z3 = jnp.zeros(3, dtype)
    euler = z3.at[2].set(jnp.asarray(yaw, dtype))
    r = cable_length * jnp.sin(jnp.asarray(swing_angle, dtype))
    return State(
        pos=jnp.asarray(pos, dtype),
        vel=z3,
        euler=euler,
        body_rates=z3,
        cable=jnp.stack([r, jnp.zeros((), dtype)]).astype(dtype),
        cable_rate=jnp.zeros(2, dtype),
    )


def hover_rotor_speeds(params: Params):
    """Equal rotor speeds (4,) rad/s whose total thrust holds vehicle and load in hover: (m_q + m_L) g."""
    w = jnp.sqrt((params.quad_mass + params.load_mass) * params.gravity / (4.0 * params.thrust_coeff))
    return jnp.stack([w, w, w, w])


def total_energy(params: Params, state: State):
    """Mechanical energy, J: translational KE of vehicle and load, rotational KE, potential m g z."""
    v_l = load_velocity(params, state)
    p_l = load_position(params, state)
    ke = 0.5 * params.quad_mass * jnp.sum(state.vel**2) + 0.5 * params.load_mass * jnp.sum(v_l**2)
    ke_rot = 0.5 * jnp.sum(params.inertia * state.body_rates**2)
    pe = params.gravity * (params.quad_mass * state.pos[2] + params.load_mass * p_l[2])
    return ke + ke_rot + pe
