"""The plant's equations of motion, written once, on scalars: what the rollout integrates, and what
:func:`quadload_jax.model.plant.vector_field` (the same equations for a :class:`State` of vectors) evaluates.

Under ``jax.vmap`` a function of (3,) vectors becomes one of (B, 3) arrays: every ``x[0]`` is a strided
read and every ``jnp.stack`` a copy, and XLA's CPU kernels vectorise poorly across such layouts.  Here every
quantity is a scalar leaf, so a vmapped batch is a structure of arrays, one contiguous (B,) array per state
component, and the step is straight-line elementwise code that XLA fuses and vectorises across members.

The physics is that of :func:`quadload_jax.model.plant.vector_field` without wind, drag or external forces (the
paper's model): world frame z up, ZYX Euler angles, closed-form cable tension (see :mod:`quadload_jax.model.plant`);
the tests hold it to an independent model (``tests/test_reference.py``).  Sines and cosines are polynomials
(:func:`quadload_jax.numerics.sincos`), per-member constants are computed once per run (:class:`PlantConstants`),
and in the rollout the rotor inputs come straight from the mixer's clipped thrusts and are held over the step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..numerics import computed_once, sincos
from .params import Params
from .integrators import rk4_stages
from .rotors import Forces, Inputs, forces_to_inputs, speeds_from_forces  # noqa: F401  (re-exported)

ZETA_SQ_FLOOR = 1e-12  # m^2; keeps sqrt and divisions finite if the load reaches the horizontal plane


class State(NamedTuple):
    """Plant state; every leaf may carry leading batch axes.

    Attributes:
      pos: vehicle centre of gravity, world frame, m, (3,).
      vel: its velocity, world frame, m/s, (3,).
      euler: (phi, theta, psi) roll, pitch, yaw (ZYX), rad, (3,).
      body_rates: (p, q, r) angular velocity in the body frame, rad/s, (3,).
      cable: (r, s) horizontal offset of the load from the vehicle, world frame, m, (2,).
      cable_rate: (dr/dt, ds/dt), m/s, (2,).
    """

    pos: jnp.ndarray
    vel: jnp.ndarray
    euler: jnp.ndarray
    body_rates: jnp.ndarray
    cable: jnp.ndarray
    cable_rate: jnp.ndarray


class ScalarState(NamedTuple):
    """:class:`~quadload_jax.model.plant.State` as 16 scalars (world frame z up; m, m/s, rad, rad/s).

    Attributes:
      px, py, pz: vehicle position.  vx, vy, vz: its velocity.  roll, pitch, yaw: ZYX Euler angles.
      wx, wy, wz: body rates (p, q, r).  cr, cs: the load's horizontal offset (r, s).  dcr, dcs: its rate.
    """

    px: jnp.ndarray
    py: jnp.ndarray
    pz: jnp.ndarray
    vx: jnp.ndarray
    vy: jnp.ndarray
    vz: jnp.ndarray
    roll: jnp.ndarray
    pitch: jnp.ndarray
    yaw: jnp.ndarray
    wx: jnp.ndarray
    wy: jnp.ndarray
    wz: jnp.ndarray
    cr: jnp.ndarray
    cs: jnp.ndarray
    dcr: jnp.ndarray
    dcs: jnp.ndarray


def components(v, n: int = 3) -> tuple:
    """The ``n`` components of a vector ``v`` (its leading axis) as a tuple of scalars."""
    return tuple(v[j] for j in range(n))


def to_scalars(state: State) -> ScalarState:
    """A :class:`State` of one run (vector leaves) as a :class:`ScalarState` of scalars."""
    v = [state.pos, state.vel, state.euler, state.body_rates]
    out = [x[i] for x in v for i in range(3)]
    out += [state.cable[0], state.cable[1], state.cable_rate[0], state.cable_rate[1]]
    return ScalarState(*out)


def from_scalars(y: ScalarState) -> State:
    """Inverse of :func:`to_scalars`."""
    return State(pos=jnp.stack([y.px, y.py, y.pz]), vel=jnp.stack([y.vx, y.vy, y.vz]),
                 euler=jnp.stack([y.roll, y.pitch, y.yaw]), body_rates=jnp.stack([y.wx, y.wy, y.wz]),
                 cable=jnp.stack([y.cr, y.cs]), cable_rate=jnp.stack([y.dcr, y.dcs]))


class Trig(NamedTuple):
    """Cosines and sines of (roll, pitch, yaw): cf, sf, ct, st, cp, sp."""

    cf: jnp.ndarray
    sf: jnp.ndarray
    ct: jnp.ndarray
    st: jnp.ndarray
    cp: jnp.ndarray
    sp: jnp.ndarray


def euler_trig(roll, pitch, yaw) -> Trig:
    """:class:`Trig` of ZYX Euler angles, rad (polynomial sines and cosines), computed once and shared."""
    sf, cf = sincos(roll)
    st, ct = sincos(pitch)
    sp, cp = sincos(yaw)
    return computed_once(Trig(cf, sf, ct, st, cp, sp))


def attitude_trig(y: ScalarState) -> Trig:
    """:class:`Trig` of the state's attitude."""
    return euler_trig(y.roll, y.pitch, y.yaw)


def euler_rates(trig: Trig, wx, wy, wz):
    """ZYX Euler-angle rates (dphi, dtheta, dpsi) rad/s from body rates (p, q, r) rad/s (as plant.euler_rates)."""
    tt = trig.st / trig.ct
    return (wx + trig.sf * tt * wy + trig.cf * tt * wz, trig.cf * wy - trig.sf * wz,
            (trig.sf * wy + trig.cf * wz) / trig.ct)


class PlantConstants(NamedTuple):
    """Per-run constants of the vector field (computed once per rollout, not once per stage).

    Attributes:
      gravity: g, m/s^2.  inv_quad_mass: 1/m_q, 1/kg.  inv_load_mass: 1/m_L, 1/kg.
      tension_coef: m_q m_L / ((m_q + m_L) L), kg/m.  inv_length: 1/L, 1/m.  length_sq: L^2, m^2.
      arm_length: l, m.  inertia_x, inertia_y, inertia_z: kg m^2.
      vehicle_drag: (dx, dy, dz) linear rotor drag, body frame, N s/m.  load_drag: quadratic load drag, kg/m
        (both read only with a :class:`ExternalScalars`).
    """

    gravity: jnp.ndarray
    inv_quad_mass: jnp.ndarray
    inv_load_mass: jnp.ndarray
    tension_coef: jnp.ndarray
    inv_length: jnp.ndarray
    length_sq: jnp.ndarray
    arm_length: jnp.ndarray
    inertia_x: jnp.ndarray
    inertia_y: jnp.ndarray
    inertia_z: jnp.ndarray
    vehicle_drag: tuple
    load_drag: jnp.ndarray


def plant_constants(params: Params) -> PlantConstants:
    """:class:`PlantConstants` of one run's parameters."""
    m_q, m_l, length = params.quad_mass, params.load_mass, params.cable_length
    return PlantConstants(gravity=params.gravity, inv_quad_mass=1.0 / m_q, inv_load_mass=1.0 / m_l,
                         tension_coef=m_q * m_l / ((m_q + m_l) * length), inv_length=1.0 / length,
                         length_sq=length**2, arm_length=params.arm_length, inertia_x=params.inertia[0],
                         inertia_y=params.inertia[1], inertia_z=params.inertia[2],
                         vehicle_drag=components(params.vehicle_drag), load_drag=params.load_drag)


class ExternalScalars(NamedTuple):
    """What the air and the experimenter apply at a stage (:class:`quadload_jax.model.plant.External` on scalars;
    world frame, z up): ``wind`` (3 scalars) m/s, ``quad_force`` and ``load_force`` (3 scalars each) N."""

    wind: tuple
    quad_force: tuple
    load_force: tuple


class FieldAux(NamedTuple):
    """What a stage computes beside the derivative: ``cable_tension`` N and ``zeta_sq`` = L^2 - r^2 - s^2 m^2
    (for the status bits), the ``thrust`` U1 R e_z N, and the vehicle's and the load's accelerations
    ``quad_acc``, ``load_acc`` m/s^2 (3 scalars each, world frame; for the log and the vector API)."""

    cable_tension: jnp.ndarray
    zeta_sq: jnp.ndarray
    thrust: tuple = None
    quad_acc: tuple = None
    load_acc: tuple = None


def rotation(trig: Trig):
    """The body-to-world rotation R = Rz(psi) Ry(theta) Rx(phi) as three rows of three scalars; its third
    column, the thrust direction (Eq. 5), is :func:`thrust_direction`."""
    cf, sf, ct, st, cp, sp = trig
    bz = thrust_direction(trig)
    return ((cp * ct, cp * st * sf - sp * cf, bz[0]),
            (sp * ct, sp * st * sf + cp * cf, bz[1]),
            (-st, ct * sf, bz[2]))


def thrust_direction(trig: Trig):
    """The body z axis in the world frame (Eq. 5), 3 scalars: (cf st cp + sf sp, cf st sp - sf cp, cf ct)."""
    cf, sf, ct, st, cp, sp = trig
    return cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct


def cable_offset(k: "PlantConstants", y: "ScalarState"):
    """``(zeta_sq, zeta, dz)`` of the taut chart: L^2 - r^2 - s^2 m^2, zeta = sqrt(max(zeta_sq, floor)) m
    (computed once) and the rate of d_z = -zeta, m/s, with d = (r, s, -zeta) the cable vector vehicle -> load."""
    zeta_sq = k.length_sq - y.cr**2 - y.cs**2
    zeta = computed_once(jnp.sqrt(jnp.maximum(zeta_sq, ZETA_SQ_FLOOR)))
    return zeta_sq, zeta, (y.cr * y.dcr + y.cs * y.dcs) / zeta


def state_derivatives(k: PlantConstants, y: ScalarState, u: Inputs, trig: Trig, ext: ExternalScalars | None = None):
    """Time derivative of the state (:func:`quadload_jax.model.plant.vector_field`): ``(dy ScalarState, FieldAux)``.
    ``trig`` is :func:`attitude_trig` of ``y``.  ``ext`` None: the paper's plant (no drag, no external force);
    a :class:`ExternalScalars`: the vehicle's linear body-frame drag and the load's quadratic drag relative to
    its wind, and its forces (``vector_field`` with ``external``)."""
    # values read by several outputs are computed once (quadload_jax.numerics), not once per output
    tx, ty, tz = thrust_world(u, trig)
    zeta_sq, zeta, dz = cable_offset(k, y)
    if ext is None:
        fx, fy, fz = tx, ty, tz
        tension = computed_once(k.tension_coef * (y.dcr**2 + y.dcs**2 + dz**2
                                                  - (tx * y.cr + ty * y.cs - tz * zeta) * k.inv_quad_mass))
        pull = tension * k.inv_length  # T / L
        lx = -pull * y.cr * k.inv_load_mass
        ly = -pull * y.cs * k.inv_load_mass
        lz = pull * zeta * k.inv_load_mass - k.gravity
    else:
        load_vel = (y.vx + y.dcr, y.vy + y.dcs, y.vz + dz)
        fx, fy, fz, gx, gy, gz = computed_once(external_forces(k, y, trig, load_vel, (tx, ty, tz), ext))
        tension = computed_once(k.tension_coef * (y.dcr**2 + y.dcs**2 + dz**2
                                                  + (gx * y.cr + gy * y.cs - gz * zeta) * k.inv_load_mass
                                                  - (fx * y.cr + fy * y.cs - fz * zeta) * k.inv_quad_mass))
        pull = tension * k.inv_length
        lx = (gx - pull * y.cr) * k.inv_load_mass
        ly = (gy - pull * y.cs) * k.inv_load_mass
        lz = (gz + pull * zeta) * k.inv_load_mass - k.gravity
    ax = (fx + pull * y.cr) * k.inv_quad_mass
    ay = (fy + pull * y.cs) * k.inv_quad_mass
    az = (fz - pull * zeta) * k.inv_quad_mass - k.gravity
    droll, dpitch, dyaw, dwx, dwy, dwz = attitude_derivatives(k, y, u, trig)
    dy = ScalarState(y.vx, y.vy, y.vz, ax, ay, az, droll, dpitch, dyaw, dwx, dwy, dwz, y.dcr, y.dcs, lx - ax, ly - ay)
    return dy, FieldAux(tension, zeta_sq, (tx, ty, tz), (ax, ay, az), (lx, ly, lz))


def thrust_world(u: Inputs, trig: Trig):
    """The thrust U1 R e_z, N world (3 scalars), computed once (it is read by several outputs)."""
    bz = thrust_direction(trig)
    return computed_once((u.u1 * bz[0], u.u1 * bz[1], u.u1 * bz[2]))


def attitude_derivatives(k: PlantConstants, y: ScalarState, u: Inputs, trig: Trig):
    """The Euler-angle rates rad/s and the body-rate derivatives rad/s^2 (Euler's equations with the rotor
    torques l U2, l U3, U4): 6 scalars."""
    ix, iy, iz = k.inertia_x, k.inertia_y, k.inertia_z
    wx, wy, wz = y.wx, y.wy, y.wz
    dwx = (k.arm_length * u.u2 - (wy * (iz * wz) - wz * (iy * wy))) / ix
    dwy = (k.arm_length * u.u3 - (wz * (ix * wx) - wx * (iz * wz))) / iy
    dwz = (u.u4 - (wx * (iy * wy) - wy * (ix * wx))) / iz
    droll, dpitch, dyaw = euler_rates(trig, wx, wy, wz)
    return droll, dpitch, dyaw, dwx, dwy, dwz


def external_forces(k: PlantConstants, y: ScalarState, trig: Trig, load_vel, thrust, ext: ExternalScalars):
    """The vehicle's total force but gravity and tension (thrust + push + ``-R diag(D) R^T (v - wind)``) and
    the load's (push + ``-c_L |v_L - wind| (v_L - wind)``), N world: 6 scalars.  ``load_vel``: the load's
    velocity (3 scalars, m/s world); ``thrust``: the thrust vector (3 scalars, N world)."""
    rel = (y.vx - ext.wind[0], y.vy - ext.wind[1], y.vz - ext.wind[2])
    drag = vehicle_drag(k.vehicle_drag, trig, rel)
    f_q = [thrust[i] + ext.quad_force[i] + drag[i] for i in range(3)]
    rel_l = (load_vel[0] - ext.wind[0], load_vel[1] - ext.wind[1], load_vel[2] - ext.wind[2])
    f_l = [ext.load_force[i] + f for i, f in enumerate(load_drag(k.load_drag, rel_l))]
    return (*f_q, *f_l)


def vehicle_drag(coefficients, trig: Trig, rel):
    """Linear rotor drag on the vehicle, N world (3 scalars): ``-R diag(D) R^T rel`` with ``rel`` its velocity
    relative to the air (3 scalars, m/s world) and ``coefficients`` D = (dx, dy, dz), N s/m body frame."""
    rot = rotation(trig)
    body = [coefficients[j] * (rot[0][j] * rel[0] + rot[1][j] * rel[1] + rot[2][j] * rel[2]) for j in range(3)]
    return tuple(-(rot[i][0] * body[0] + rot[i][1] * body[1] + rot[i][2] * body[2]) for i in range(3))


def load_drag(coefficient, rel):
    """Quadratic drag on the load, N world (3 scalars): ``-c_L |rel| rel``, ``rel`` its velocity relative to
    the air (3 scalars, m/s), ``coefficient`` c_L kg/m; its derivative is finite at rel = 0."""
    sq = rel[0]**2 + rel[1]**2 + rel[2]**2
    pos = sq > 0.0
    speed = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    return tuple(-coefficient * speed * r for r in rel)


#: the stage derivatives worth a mark (each read by the next stage and the RK4 sum): the accelerations and
#: Euler rates; the position and cable-offset derivatives are copies of state components, the body-rate
#: derivatives a few products (marking them measured slower)
_MARKED = ("vx", "vy", "vz", "roll", "pitch", "yaw", "dcr", "dcs")


def _mark_stage(dy: ScalarState) -> ScalarState:
    return dy._replace(**{f: computed_once(getattr(dy, f)) for f in _MARKED})


def plant_rk4_step(k: PlantConstants, y: ScalarState, u, dt, trig0: Trig | None = None, ext=None,
                   stage_aux: bool = False):
    """One classical RK4 step (:func:`quadload_jax.model.integrators.rk4_stages`) of :func:`state_derivatives`:
    ``(y_next, FieldAux)`` (the aux of the first stage; with ``stage_aux`` (static) a 4-tuple of every
    stage's, times 0, dt/2, dt/2, dt).  ``k``: the :class:`PlantConstants`, or a 3-tuple of them at the stage
    times 0, dt/2 and dt (a scheduled load).

    ``u``: the :class:`Inputs` held over the step, or a 3-tuple of them at the stage times 0, dt/2 and dt
    (motor dynamics).  ``ext``: None, or a 3-tuple of :class:`ExternalScalars` at those times.  ``trig0``:
    :func:`attitude_trig` of ``y`` when the caller has it already."""
    us = (u, u, u) if isinstance(u, Inputs) else tuple(u)
    ks = (k, k, k) if isinstance(k, PlantConstants) else tuple(k)
    exts = (None, None, None) if ext is None else tuple(ext)

    def field(j, trig=None):
        return lambda t, yy: state_derivatives(ks[j], yy, us[j], attitude_trig(yy) if trig is None else trig,
                                               exts[j])

    y_next, auxes = rk4_stages((field(0, trig0), field(1), field(2)), 0.0, y, dt, mark=_mark_stage)
    return computed_once(y_next), (auxes if stage_aux else auxes[0])


def forces_to_speeds(params: Params, f: Forces):
    """Rotor speeds sqrt(F/b) rad/s, (4,), with finite gradients where a rotor is off (as the mixer)."""
    return speeds_from_forces(params, jnp.stack(list(f)))
