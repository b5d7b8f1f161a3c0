"""Vehicle presets: the physical constants of real quadrotors, each number with its source (docs/vehicles.md).

A :class:`Vehicle` is plain data (floats and tuples, SI units, body frame x forward, z up): the rigid body, the
rotors (``F = b w^2``, ``Q = d w^2``, a speed limit), the motors' lag and rate limit, the drag, and the load it
is flown with by default.  :func:`params_kwargs` turns one into :func:`~quadload_jax.model.params.make_params`
keywords; which plant effects are on (instant rotors and no drag, or the vehicle's own lag and drag) is the plant
preset's choice (:mod:`quadload_jax.presets`).

The project's mixer is a '+' configuration: the roll torque is ``l (F3 - F1)``, two rotors on the body x axis
(:mod:`quadload_jax.model.rotors`).  An X frame with rotors at ``(+-a, +-a)`` (``a = r / sqrt(2)`` for rotors
``r`` from the centre) makes a roll torque ``a (sum of four rotor forces with signs)``: a roll torque ``T``
moves each of its four rotors by ``T / (4 a)``, the '+' mixer moves two by ``T / (2 l)``.  With
``l = 2 a = sqrt(2) r`` both move each rotor they use by the same force, so one axis saturates at the same torque
(at hover, ``sqrt(2) r F_max``, which is gym-pybullet-drones' ``MAX_XY_TORQUE`` of its X-frame Crazyflie);
thrust and yaw are unchanged.  A roll and a pitch command together load the same rotors of an X frame but
different rotors of the '+' one: there the '+' model keeps more authority.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from .params import DEFAULT_TOTAL_THRUST, GRAVITY, TABLE1, rotor_speed_for_thrust

#: Rotor speeds in revolutions per minute -> rad/s.
RPM = 2.0 * math.pi / 60.0

#: Air density, kg/m^3, and the drag coefficient of a sphere (the load's drag model: 0.5 rho C_d A).
AIR_DENSITY = 1.225
SPHERE_CD = 0.47


class Vehicle(NamedTuple):
    """One vehicle's constants (plain floats, SI; body frame x forward, z up).

    Attributes:
      name: the ``--vehicle`` name.  description: one line.
      quad_mass: m_q, kg.  inertia: (I_x, I_y, I_z), kg m^2.
      arm_length: l of the '+' mixer, m (an X frame's converted: the module docstring).
      thrust_coeff: b in F = b w^2, N s^2/rad^2.  drag_coeff: d in Q = d w^2, N m s^2/rad^2.
      rotor_speed_max: w_max, rad/s; None: the Table 1 vehicle's, where the rotors give (m_q + M_max) g.
      motor_tau_up, motor_tau_down: the rotor's time constant while it speeds up and slows down, s.
      motor_rate_max: largest |dw/dt|, rad/s^2 (inf: none).
      vehicle_drag: linear drag along body x, y, z, N s/m.  load_drag: 0.5 rho C_d A of the default load, kg/m.
      load_mass: the default load, kg.  cable_length: the default cable, m.
      sources: field -> where the number comes from (docs/vehicles.md restates them).
    """

    name: str
    description: str
    quad_mass: float
    inertia: tuple
    arm_length: float
    thrust_coeff: float
    drag_coeff: float
    rotor_speed_max: float | None
    motor_tau_up: float
    motor_tau_down: float
    motor_rate_max: float
    vehicle_drag: tuple
    load_drag: float
    load_mass: float
    cable_length: float
    sources: dict


def x_frame_arm(rotor_distance: float) -> float:
    """The '+' mixer's arm length l of an X frame whose rotors are ``rotor_distance`` m from the centre:
    sqrt(2) r (the same single-axis torque per rotor force and the same saturation; the module docstring)."""
    return math.sqrt(2.0) * rotor_distance


def sphere_drag(diameter: float) -> float:
    """0.5 rho C_d A of a sphere of ``diameter`` m, kg/m (rho = 1.225 kg/m^3, C_d = 0.47)."""
    return 0.5 * AIR_DENSITY * SPHERE_CD * math.pi * (0.5 * diameter) ** 2


def hover_speed(mass: float, thrust_coeff: float, gravity: float = GRAVITY) -> float:
    """Rotor speed at which four rotors hold ``mass`` kg, rad/s: sqrt(m g / 4 b)."""
    return math.sqrt(mass * gravity / (4.0 * thrust_coeff))


# ---- paper: Table 1, and the realistic preset's motors and drag (docs/model.md, 'Plant presets') ----------
_PAPER = Vehicle(
    "paper", "the paper's 1 kg quadrotor (Table 1); lag and drag of a typical 1 kg vehicle",
    TABLE1["quad_mass"], tuple(TABLE1["inertia"]), TABLE1["arm_length"], TABLE1["thrust_coeff"],
    TABLE1["drag_coeff"], None, 0.03, 0.03, 2000.0, (0.2, 0.2, 0.05), 2.3e-3, 0.3, TABLE1["cable_length"],
    {"rigid body, rotors": "Zhou et al., Table 1",
     "rotor_speed_max": "where the rotors give (m_q + M_max) g = 15.70 N (docs/model.md)",
     "motors, drag": "the realistic preset (docs/model.md, 'Plant presets')",
     "load": "the command line's defaults (0.3 kg, Table 1's L = 0.5 m)"})

# ---- Crazyflie 2.x: gym-pybullet-drones' cf2x.urdf (utiasDSL/gym-pybullet-drones, commit 998746d) ---------
#   mass 0.027, ixx = iyy 1.4e-5, izz 2.17e-5, arm 0.0397 (rotors at (+-0.028, +-0.028)), kf 3.16e-10 N/RPM^2,
#   km 7.94e-12 N m/RPM^2, thrust2weight 2.25 (MAX_RPM = sqrt(2.25 G m / 4 kf), G = 9.8 in BaseAviary),
#   drag_coeff_xy 9.1785e-7, drag_coeff_z 10.311e-7 kg/rad (Forster 2015), times the sum of the rotor speeds.
_CF_MASS, _CF_KF, _CF_KM, _CF_T2W, _CF_G = 0.027, 3.16e-10, 7.94e-12, 2.25, 9.8
_CF_B = _CF_KF / RPM**2
_CF_W_MAX = math.sqrt(_CF_T2W * _CF_G * _CF_MASS / (4.0 * _CF_KF)) * RPM
_CF_SUM_W = 4.0 * hover_speed(_CF_MASS, _CF_B)
_CRAZYFLIE = Vehicle(
    "crazyflie", "Bitcraze Crazyflie 2.x (27 g, X frame, rotors 39.7 mm from the centre)",
    _CF_MASS, (1.4e-5, 1.4e-5, 2.17e-5), x_frame_arm(0.0397), _CF_B, _CF_KM / RPM**2, _CF_W_MAX,
    1.0 / 80.0, 1.0 / 40.0, math.inf,
    (9.1785e-7 * _CF_SUM_W, 9.1785e-7 * _CF_SUM_W, 10.311e-7 * _CF_SUM_W), sphere_drag(0.02), 0.010, 0.2,
    {"rigid body, rotors": "gym-pybullet-drones cf2x.urdf (mass, ixx/iyy/izz, arm, kf, km, thrust2weight)",
     "motors": "gz-sim MulticopterMotorModel's default timeConstantUp/Down (Bitcraze crazyflie-simulation's "
               "Gazebo model sets none); no rate limit (none of the sources has one)",
     "vehicle_drag": "Forster 2015 via cf2x.urdf drag_coeff_xy/z, times the rotor speeds at hover",
     "load": "chosen: 10 g on 0.2 m (Bitcraze: about 15 g of payload), a 2 cm sphere's drag"})

# ---- Holybro X500: PX4-gazebo-models models/x500 and models/x500_base (model.sdf) -------------------------
#   base_link 2.0 kg, ixx = iyy 0.02166666666666667, izz 0.04000000000000001; four rotor links of
#   0.016076923076923075 kg at (+-0.174, +-0.174, 0.06) with ixx 3.8464910483993325e-07, iyy 2.6115851691700804e-05,
#   izz 2.649858234714004e-05; motorConstant 8.54858e-06, momentConstant 0.016 (Q = 0.016 F), maxRotVelocity 1000,
#   timeConstantUp 0.0125, timeConstantDown 0.025, rotorDragCoefficient 8.06428e-05 (per rotor, -|w| k v_perp).
_X5_ROTOR_M, _X5_XY, _X5_Z = 0.016076923076923075, 0.174, 0.06
_X5_ROTOR_I = (3.8464910483993325e-07, 2.6115851691700804e-05, 2.649858234714004e-05)
_X5_MASS = 2.0 + 4.0 * _X5_ROTOR_M
_X5_SPIN = 0.5 * (_X5_ROTOR_I[0] + _X5_ROTOR_I[1])  # a spinning rotor's in-plane inertia, averaged over a turn
_X5_INERTIA = (0.02166666666666667 + 4.0 * (_X5_ROTOR_M * (_X5_XY**2 + _X5_Z**2) + _X5_SPIN),
               0.02166666666666667 + 4.0 * (_X5_ROTOR_M * (_X5_XY**2 + _X5_Z**2) + _X5_SPIN),
               0.04000000000000001 + 4.0 * (_X5_ROTOR_M * 2.0 * _X5_XY**2 + _X5_ROTOR_I[2]))
_X5_B = 8.54858e-06
_X5_ROTOR_DRAG = 4.0 * hover_speed(_X5_MASS, _X5_B) * 8.06428e-05
_X500 = Vehicle(
    "x500", "Holybro X500 of PX4's Gazebo simulation (2.06 kg, X frame, 0.49 m between opposite rotors)",
    _X5_MASS, _X5_INERTIA, x_frame_arm(math.hypot(_X5_XY, _X5_XY)), _X5_B, 0.016 * _X5_B, 1000.0,
    0.0125, 0.025, math.inf, (_X5_ROTOR_DRAG, _X5_ROTOR_DRAG, 0.0), sphere_drag(0.1), 0.5, 1.0,
    {"rigid body": "PX4-gazebo-models x500_base/model.sdf: base_link and the four rotor links together",
     "rotors, motors": "PX4-gazebo-models x500/model.sdf (motorConstant, momentConstant, maxRotVelocity, "
                       "timeConstantUp/Down); no rate limit (the plugin has none)",
     "vehicle_drag": "rotorDragCoefficient x |w| per rotor at hover, in the rotor plane only (none along z)",
     "load": "chosen: 0.5 kg on 1 m, a 10 cm sphere's drag"})

#: The vehicles by name (``--vehicle``).
VEHICLES = {v.name: v for v in (_PAPER, _CRAZYFLIE, _X500)}


def vehicle(name: str) -> Vehicle:
    """The vehicle called ``name`` (ValueError naming the choices for an unknown one)."""
    if name not in VEHICLES:
        raise ValueError(f"unknown vehicle {name!r}; choose from {', '.join(VEHICLES)}")
    return VEHICLES[name]


def max_thrust(v: Vehicle) -> float:
    """The vehicle's total thrust limit 4 b w_max^2, N (the paper's: :data:`DEFAULT_TOTAL_THRUST` exactly)."""
    return DEFAULT_TOTAL_THRUST if v.rotor_speed_max is None else 4.0 * v.thrust_coeff * v.rotor_speed_max**2


def rotor_speed_limit(v: Vehicle) -> float:
    """w_max, rad/s (the paper's from its thrust limit)."""
    return rotor_speed_for_thrust(max_thrust(v), v.thrust_coeff) if v.rotor_speed_max is None else v.rotor_speed_max


def body_kwargs(v: Vehicle) -> dict:
    """The rigid body's and rotors' :func:`~quadload_jax.model.params.make_params` keywords (the paper's give
    make_params' own defaults, value for value)."""
    out = dict(quad_mass=v.quad_mass, inertia=v.inertia, arm_length=v.arm_length, thrust_coeff=v.thrust_coeff,
               drag_coeff=v.drag_coeff)
    if v.rotor_speed_max is not None:
        out["rated_rotor_speed"] = v.rotor_speed_max
    return out


def effect_kwargs(v: Vehicle) -> dict:
    """The vehicle's motor and drag keywords (``motor_tau_down`` None where the lag is symmetric)."""
    down = None if v.motor_tau_down == v.motor_tau_up else v.motor_tau_down
    return dict(motor_tau=v.motor_tau_up, motor_tau_down=down, motor_rate_max=v.motor_rate_max,
                vehicle_drag=v.vehicle_drag, load_drag=v.load_drag)


def params_kwargs(v: Vehicle, effects: bool = False) -> dict:
    """:func:`~quadload_jax.model.params.make_params` keywords of vehicle ``v``: its body and rotors, and with
    ``effects`` its motors' lag and rate limit and its drag (without: instant rotors, no drag, the paper's
    idealisation).  The load and cable are the caller's (``v.load_mass``, ``v.cable_length`` by default)."""
    return {**body_kwargs(v), **(effect_kwargs(v) if effects else {})}
