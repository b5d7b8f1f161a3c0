"""Physical parameters of the quadrotor, its rotors and the suspended load (Table 1 of Zhou, Zhang, Zhang
and Liu, "Stabilization and Trajectory Control of a Quadrotor with Uncertain Suspended Load").

Every field is an array leaf so that any of them (load mass, cable length, inertia, thrust limit, ...)
can be swept with ``jax.vmap`` or differentiated.  Units are SI throughout; the world frame is
x, y horizontal and **z up**, gravity ``-gravity * e_z`` (docs/model.md, 'Frames and state').
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

#: Gravitational acceleration used throughout, m/s^2 (paper: g = 9.81).
GRAVITY = 9.81

#: Largest roll or pitch of the small-angle regime the paper's linearised controllers assume (6 deg): the
#: rollout flags a run that leaves it (status bit 16), the MPC's default tilt limit, the tuner's tilt penalty.
SMALL_ANGLE_LIMIT_DEG = 6.0
SMALL_ANGLE_LIMIT = math.radians(SMALL_ANGLE_LIMIT_DEG)  #: the same, rad

# Table 1 of the paper.
TABLE1 = dict(
    inertia=(7.5e-3, 7.5e-3, 1.3e-2),  # I_x, I_y, I_z  kg m^2
    quad_mass=1.0,  # m_q  kg
    thrust_coeff=3.13e-5,  # b  N s^2 / rad^2
    drag_coeff=7.5e-7,  # d  N m s^2 / rad^2
    arm_length=0.25,  # l  m
    cable_length=0.5,  # L  m
    max_payload=0.6,  # M_max  kg
)


#: The default total thrust limit, N: (m_q + M_max) g = 15.70 N (docs/model.md, 'Rotors and thrust limit').
DEFAULT_TOTAL_THRUST = (TABLE1["quad_mass"] + TABLE1["max_payload"]) * GRAVITY


class Params(NamedTuple):
    """Plant parameters (one vehicle + one load); a pytree whose leaves are all arrays.

    Attributes:
      quad_mass: m_q, vehicle mass, kg, shape ().
      inertia: (I_x, I_y, I_z), principal moments of inertia in the body frame, kg m^2, shape (3,).
      arm_length: l, rotor centre to centre of gravity, m, shape ().
      thrust_coeff: b in F_i = b w_i^2, N s^2/rad^2, shape ().
      drag_coeff: d in Q_i = d w_i^2, N m s^2/rad^2, shape ().
      rotor_speed_max: w_max, rotor speed limit, rad/s, shape (); ``inf`` means no limit.
      load_mass: m_L, suspended point mass, kg, shape ().
      cable_length: L, massless taut cable attached at the centre of gravity, m, shape ().
      gravity: g, m/s^2, shape ().
      motor_tau: tau_m, time constant of the first-order lag of each rotor's speed behind its command, s,
        shape () (0: instant rotors, the paper's model).  Used only with ``PlantModel(motors=True)``.
      motor_rate_max: largest rate of change of a rotor's speed, rad/s^2, shape () (``inf``: no limit).
      vehicle_drag: linear (rotor) drag of the vehicle along its body x, y, z axes, N s/m, shape (3,):
        force ``-R diag(vehicle_drag) R^T (v - wind)``.  Used only with ``PlantModel(aero=True)``.
      load_drag: quadratic drag of the load, 0.5 rho C_d A, kg/m, shape (): force
        ``-load_drag |v_L - wind| (v_L - wind)``.  Used only with ``PlantModel(aero=True)``.
      motor_tau_down: the time constant while a rotor slows (command below its speed), s, shape ();
        ``motor_tau`` is then the one while it speeds up.  Negative (:func:`make_params`' default): the same
        as ``motor_tau``, whatever that is set to later (a sweep's or a randomisation's motor time constant).
    """

    quad_mass: jnp.ndarray
    inertia: jnp.ndarray
    arm_length: jnp.ndarray
    thrust_coeff: jnp.ndarray
    drag_coeff: jnp.ndarray
    rotor_speed_max: jnp.ndarray
    load_mass: jnp.ndarray
    cable_length: jnp.ndarray
    gravity: jnp.ndarray
    motor_tau: jnp.ndarray
    motor_rate_max: jnp.ndarray
    vehicle_drag: jnp.ndarray
    load_drag: jnp.ndarray
    motor_tau_down: jnp.ndarray


#: ``Params.motor_tau_down`` of a symmetric lag: the falling rotor follows ``motor_tau`` (any negative value).
SAME_TAU = -1.0


def default_rotor_speed_max(
    quad_mass: float = TABLE1["quad_mass"],
    max_payload: float = TABLE1["max_payload"],
    thrust_coeff: float = TABLE1["thrust_coeff"],
    gravity: float = GRAVITY,
) -> float:
    """Rotor speed limit (rad/s) at which the total thrust is (m_q + M_max) g, ~354 rad/s: the paper gives no
    limit; this one lets the vehicle just hover with the maximum payload (docs/model.md, 'Rotors and thrust
    limit')."""
    return float(rotor_speed_for_thrust((quad_mass + max_payload) * gravity, thrust_coeff))


def rotor_speed_for_thrust(total_thrust, thrust_coeff: float = TABLE1["thrust_coeff"]):
    """Rotor speed limit w_max at which the four rotors give ``total_thrust`` N together: sqrt(U / 4b),
    rad/s (floats or NumPy arrays; ``inf`` gives ``inf``)."""
    w = np.sqrt(np.asarray(total_thrust, dtype=float) / (4.0 * thrust_coeff))
    return float(w) if w.ndim == 0 else w


def make_params(
    load_mass: float = 0.3,
    *,
    cable_length: float = TABLE1["cable_length"],
    quad_mass: float = TABLE1["quad_mass"],
    inertia=TABLE1["inertia"],
    arm_length: float = TABLE1["arm_length"],
    thrust_coeff: float = TABLE1["thrust_coeff"],
    drag_coeff: float = TABLE1["drag_coeff"],
    rotor_speed_max: float | None = None,
    max_total_thrust: float | None = None,
    gravity: float = GRAVITY,
    motor_tau: float = 0.0,
    motor_rate_max: float = math.inf,
    vehicle_drag=(0.0, 0.0, 0.0),
    load_drag: float = 0.0,
    motor_tau_down: float | None = None,
    rated_rotor_speed: float | None = None,
    dtype=None,
) -> Params:
    """Build validated :class:`Params` with Table 1 defaults.

    Args:
      load_mass: m_L, kg (> 0).
      cable_length: L, m (> 0).
      rotor_speed_max: per-rotor speed limit w_max, rad/s; ``math.inf`` for no limit.  Default: the speed
        at which the four rotors give (m_q + M_max) g in total (15.70 N, ~354 rad/s).
      max_total_thrust: alternative to ``rotor_speed_max``: the total thrust 4 b w_max^2, N.
      rated_rotor_speed: the vehicle's own rotor speed limit, rad/s, used when neither ``rotor_speed_max``
        nor ``max_total_thrust`` is given (None: the Table 1 vehicle's default above).
      motor_tau: rotor speed time constant, s (>= 0; 0: instant rotors); while speeding up when
        ``motor_tau_down`` is given.
      motor_tau_down: the time constant while a rotor slows, s (>= 0; None: ``motor_tau``, stored as
        :data:`SAME_TAU`).
      motor_rate_max: rotor speed rate limit, rad/s^2 (> 0, ``inf``: none).
      vehicle_drag: linear drag along body x, y, z, N s/m (>= 0), a number or three.
      load_drag: quadratic load drag 0.5 rho C_d A, kg/m (>= 0).
      dtype: floating dtype of the leaves (default: JAX's default float, float32 unless x64 is on).

    Raises:
      ValueError: on non-finite or non-positive masses, lengths, inertia or coefficients, or negative
        motor or drag constants.
    """
    _positive("load_mass", load_mass, "kg")
    _positive("cable_length", cable_length, "m")
    _positive("quad_mass", quad_mass, "kg")
    _positive("arm_length", arm_length, "m")
    _positive("thrust_coeff", thrust_coeff, "N s^2/rad^2")
    _positive("drag_coeff", drag_coeff, "N m s^2/rad^2")
    _positive("gravity", gravity, "m/s^2")
    inertia = np.asarray(inertia, dtype=float)
    if inertia.shape != (3,) or not np.all(np.isfinite(inertia)) or np.any(inertia <= 0):
        raise ValueError(f"inertia must be three positive finite numbers (kg m^2), got {inertia.tolist()}")
    _non_negative("motor_tau", motor_tau, "s")
    if motor_tau_down is not None:
        _non_negative("motor_tau_down", motor_tau_down, "s")
    _non_negative("load_drag", load_drag, "kg/m")
    try:
        rate = float(motor_rate_max)
    except (TypeError, ValueError):
        raise ValueError(f"motor_rate_max must be a number (rad/s^2), got {motor_rate_max!r}") from None
    if math.isnan(rate) or rate <= 0:
        raise ValueError(f"motor_rate_max must be > 0 rad/s^2 (or inf), got {motor_rate_max!r}")
    vehicle_drag = np.broadcast_to(np.asarray(vehicle_drag, dtype=float), (3,))
    if not np.all(np.isfinite(vehicle_drag)) or np.any(vehicle_drag < 0):
        raise ValueError(f"vehicle_drag must be three finite numbers >= 0 (N s/m), got {vehicle_drag.tolist()}")
    if rotor_speed_max is None and max_total_thrust is None and rated_rotor_speed is not None:
        rotor_speed_max = rated_rotor_speed
    rotor_speed_max = _rotor_speed_limit(rotor_speed_max, max_total_thrust, quad_mass, thrust_coeff, gravity)
    tau_down = SAME_TAU if motor_tau_down is None else motor_tau_down
    values = (quad_mass, inertia, arm_length, thrust_coeff, drag_coeff, rotor_speed_max, load_mass, cable_length,
              gravity, motor_tau, rate, vehicle_drag, load_drag, tau_down)  # in the order of Params' fields
    return Params(*(jnp.asarray(v, dtype=dtype) for v in values))


def _rotor_speed_limit(rotor_speed_max, total_thrust, quad_mass, thrust_coeff, gravity) -> float:
    """The validated rotor speed limit w_max, rad/s: ``rotor_speed_max`` as given, or the speed at which the
    four rotors give ``total_thrust`` N together, or (both None) :func:`default_rotor_speed_max`."""
    if rotor_speed_max is not None and total_thrust is not None:
        raise ValueError("give rotor_speed_max or max_total_thrust, not both")
    if total_thrust is not None:
        if not (total_thrust > 0):
            raise ValueError(f"max_total_thrust must be > 0 N, got {total_thrust}")
        rotor_speed_max = float(rotor_speed_for_thrust(total_thrust, thrust_coeff))
    if rotor_speed_max is None:
        rotor_speed_max = default_rotor_speed_max(quad_mass, TABLE1["max_payload"], thrust_coeff, gravity)
    if math.isnan(rotor_speed_max) or rotor_speed_max <= 0:
        raise ValueError(f"rotor_speed_max must be > 0 rad/s (or inf), got {rotor_speed_max}")
    return rotor_speed_max


def max_total_thrust(params: Params):
    """Largest total thrust 4 b w_max^2 the rotors can give, N (inf without a limit)."""
    return 4.0 * params.thrust_coeff * params.rotor_speed_max**2


def max_liftable_load(params: Params):
    """Heaviest load the rotors can hold in hover, kg: max_total_thrust / g - m_q (:func:`lift_limit` of
    the parameters' own limit)."""
    return lift_limit(max_total_thrust(params), params.quad_mass, params.gravity)


def lift_limit(total_thrust: float | None = None, quad_mass: float = TABLE1["quad_mass"],
               gravity: float = GRAVITY) -> float:
    """Heaviest load a total thrust limit (N) can hold in hover: U / g - m_q, kg.

    ``None`` is the default limit (m_q + M_max) g, which gives M_max = 0.6 kg to the last bit of float64 (and
    0.6 itself within 1e-12); ``inf`` gives ``inf``.  Floats, NumPy or JAX arrays.  Commands check loads
    against it in float64, from their options: float32 leaves would put the default limit below M_max."""
    if total_thrust is None:
        total_thrust = DEFAULT_TOTAL_THRUST
    return total_thrust / gravity - quad_mass


def _positive(name: str, value, unit: str) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number ({unit}), got {value!r}")


def _non_negative(name: str, value, unit: str) -> None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0 ({unit}), got {value!r}")
