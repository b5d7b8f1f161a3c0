"""The load under a prescribed attachment point: the mode of the model in which the cable's upper end follows
a given trajectory (a measured vehicle's attachment point) and only the load is integrated.

World frame z up, SI units, gravity ``-g e_z`` (as :mod:`quadload_jax.model.plant`).  ``p_a(t)``, ``v_a(t)``,
``a_a(t)``: the attachment point's position, velocity and acceleration, known at every RK4 stage time;
``d = p_L - p_a`` the cable vector (attachment -> load), ``n = d / |d|``; ``F_L`` the force on the load
besides gravity and the cable (its air drag, :func:`load_force`).

* **rigid** (:func:`rigid_step`): the taut chart of the coupled plant, ``d = (r, s, -zeta)``,
  ``zeta = sqrt(L^2 - r^2 - s^2)`` (:func:`quadload_jax.model.dynamics.cable_offset`, its floor
  :data:`~quadload_jax.model.dynamics.ZETA_SQ_FLOOR`), so ``|d| = L`` holds exactly.  The tension is the
  closed form of the constraint's second derivative ``d.d_ddot + |d_dot|^2 = 0`` (:func:`rigid_tension`):

      T = (m_L / L) (|d_dot|^2 + F_L.d / m_L - g d_z - a_a.d),      d_ddot = (F_L - T n) / m_L - g e_z - a_a.

  This is the coupled plant's tension (:func:`quadload_jax.model.dynamics.state_derivatives`) with the
  vehicle's acceleration given instead of computed: there ``a_q = (F_q + T n) / m_q - g e_z``, and
  substituting it for ``a_a`` above gives ``T = m_q m_L / ((m_q + m_L) L) (|d_dot|^2 + F_L.d / m_L - F_q.d / m_q)``,
  the plant's formula (``tests/test_flight_model.py`` flies the coupled plant, prescribes its vehicle's
  trajectory and recovers its load).
* **elastic** (:func:`elastic_step`): the load in Cartesian coordinates, the cable force the elastic cable's
  :func:`quadload_jax.model.cable.elastic_tension` along ``n``; it needs the attachment point's position and
  velocity only.

Both share the load's Newton equation :func:`load_acceleration` and its forces :func:`load_force` (the
plant's quadratic drag :func:`quadload_jax.model.dynamics.load_drag`, a linear one and the push of a
hovering vehicle's wake, :func:`wake_force`).  The hybrid
taut/slack cable is not offered in this mode (docs/flight.md says why).  Every quantity is a scalar leaf (as
in :mod:`quadload_jax.model.dynamics`), so a batch of windows under ``vmap`` is a structure of arrays; the
steps are pure and unjitted, the loop over them belongs to the caller.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import dynamics, plant
from .cable import elastic_tension
from .integrators import rk4_stages
from .params import Params


class LoadConstants(NamedTuple):
    """The load's constants (array leaves: fit or differentiate any of them).

    Attributes:
      inv_load_mass: 1/m_L, 1/kg.  length_sq: L^2, m^2 (the name :func:`~quadload_jax.model.dynamics.cable_offset`
      reads).  inv_length: 1/L, 1/m.  gravity: g, m/s^2.  drag_quadratic: c_L of ``-c_L |v| v``, kg/m.
      drag_linear: b of ``-b v``, N s/m.  wake: (kx, ky) of the wake's push :func:`wake_force`, 1/s^2 (a
      pair of scalars).
    """

    inv_load_mass: jnp.ndarray
    length_sq: jnp.ndarray
    inv_length: jnp.ndarray
    gravity: jnp.ndarray
    drag_quadratic: jnp.ndarray
    drag_linear: jnp.ndarray
    wake: tuple


def load_constants(params: Params, drag_linear=0.0, wake=(0.0, 0.0)) -> LoadConstants:
    """:class:`LoadConstants` of the plant's parameters (``load_mass``, ``cable_length``, ``gravity`` and the
    quadratic ``load_drag``), a linear drag ``drag_linear`` N s/m and the wake's push ``wake`` (kx, ky) 1/s^2
    (traceable)."""
    length = params.cable_length
    f = lambda v: jnp.asarray(v, length.dtype)  # noqa: E731
    return LoadConstants(1.0 / params.load_mass, length**2, 1.0 / length, params.gravity, params.load_drag,
                         f(drag_linear), (f(wake[0]), f(wake[1])))


class Pivot(NamedTuple):
    """The attachment point at one instant, world frame: ``pos`` m, ``vel`` m/s, ``acc`` m/s^2 (3 scalars
    each; leaves may carry batch axes), and ``hover`` in [0, 1], how fully the vehicle's rotor wake reaches the
    load (:func:`wake_force`; 0: none)."""

    pos: tuple
    vel: tuple
    acc: tuple
    hover: jnp.ndarray = 0.0


class Chart(NamedTuple):
    """The rigid cable's state: the load's horizontal offset (r, s) from the attachment point, m, and its
    rate, m/s (the coupled plant's chart fields; ``d = (r, s, -zeta)``)."""

    cr: jnp.ndarray
    cs: jnp.ndarray
    dcr: jnp.ndarray
    dcs: jnp.ndarray


def linear_drag(coefficient, rel):
    """Linear drag on the load, N world (3 scalars): ``-b rel``, ``rel`` its velocity relative to the air
    (3 scalars, m/s), ``coefficient`` b N s/m."""
    return tuple(-coefficient * r for r in rel)


def wake_force(k: LoadConstants, d, hover):
    """The push of a hovering vehicle's rotor wake on its load, N world (3 scalars): horizontal, away from
    the point below the attachment, ``m_L hover (kx d_x, ky d_y, 0)`` (``d`` the cable vector, 3 scalars m;
    ``hover`` in [0, 1]).  A phenomenological term: the measured load feels such a force while the vehicle
    holds position and none while it moves (docs/flight.md, "Why the position holds fit worse")."""
    m = hover / k.inv_load_mass
    return (m * k.wake[0] * d[0], m * k.wake[1] * d[1], 0.0 * d[2])


def load_force(k: LoadConstants, load_vel, d, hover):
    """The load's force besides gravity and the cable, N world (3 scalars): quadratic
    (:func:`~quadload_jax.model.dynamics.load_drag`) plus linear (:func:`linear_drag`) drag in still air,
    plus the wake's push (:func:`wake_force`; ``d`` the cable vector m, ``hover`` its strength)."""
    quad = dynamics.load_drag(k.drag_quadratic, load_vel)
    lin = linear_drag(k.drag_linear, load_vel)
    wake = wake_force(k, d, hover)
    return tuple(q + b + w for q, b, w in zip(quad, lin, wake))


def load_acceleration(k: LoadConstants, force, pull):
    """Newton's law for the load, m/s^2 world (3 scalars): ``(F_L - P) / m_L - g e_z``, ``force`` F_L and
    ``pull`` P (the cable's force on the load, towards the attachment point) N, 3 scalars each."""
    return ((force[0] - pull[0]) * k.inv_load_mass, (force[1] - pull[1]) * k.inv_load_mass,
            (force[2] - pull[2]) * k.inv_load_mass - k.gravity)


def rigid_tension(k: LoadConstants, d, d_dot, pivot_acc, force):
    """The rigid cable's tension, N: ``(m_L / L) (|d_dot|^2 + F_L.d / m_L - g d_z - a_a.d)`` (module docstring),
    ``d``, ``d_dot`` the cable vector m and its rate m/s, ``pivot_acc`` a_a m/s^2, ``force`` F_L N (3
    scalars each)."""
    dot = lambda u, v: u[0] * v[0] + u[1] * v[1] + u[2] * v[2]  # noqa: E731
    return (dot(d_dot, d_dot) + dot(force, d) * k.inv_load_mass - k.gravity * d[2] - dot(pivot_acc, d)) \
        * k.inv_length / k.inv_load_mass


def chart_vectors(k: LoadConstants, y: Chart):
    """``(d, d_dot, zeta_sq)`` of the chart: the cable vector (r, s, -zeta) m and its rate m/s (3 scalars
    each; :func:`~quadload_jax.model.dynamics.cable_offset`, which reads only ``k.length_sq`` and the chart
    fields) and L^2 - r^2 - s^2 m^2."""
    zeta_sq, zeta, dz = dynamics.cable_offset(k, y)
    return (y.cr, y.cs, -zeta), (y.dcr, y.dcs, dz), zeta_sq


def rigid_derivatives(k: LoadConstants, y: Chart, pivot: Pivot):
    """Time derivative of the rigid cable's :class:`Chart` under the attachment point ``pivot``:
    ``(dy, tension N)``."""
    d, d_dot, _ = chart_vectors(k, y)
    load_vel = tuple(pivot.vel[j] + d_dot[j] for j in range(3))
    force = load_force(k, load_vel, d, pivot.hover)
    tension = rigid_tension(k, d, d_dot, pivot.acc, force)
    pull_l = tension * k.inv_length  # T / L: the pull is (T / L) d
    acc = load_acceleration(k, force, tuple(pull_l * d[j] for j in range(3)))
    return Chart(y.dcr, y.dcs, acc[0] - pivot.acc[0], acc[1] - pivot.acc[1]), tension


def rigid_step(k: LoadConstants, y: Chart, pivots, dt):
    """One RK4 step (:func:`~quadload_jax.model.integrators.rk4_stages`) of :func:`rigid_derivatives`:
    ``(y_next, tension at the step's start N)``.  ``pivots``: the :class:`Pivot` at the stage times t,
    t + dt/2 and t + dt (a 3-tuple); ``dt`` s."""
    fields = tuple((lambda t, yy, p=p: rigid_derivatives(k, yy, p)) for p in pivots)
    y_next, auxes = rk4_stages(fields, 0.0, y, dt)
    return y_next, auxes[0]


def chart_load(k: LoadConstants, y: Chart, pivot: Pivot):
    """The load's position m and velocity m/s (3 scalars each) of a :class:`Chart` under ``pivot``."""
    d, d_dot, _ = chart_vectors(k, y)
    return tuple(pivot.pos[j] + d[j] for j in range(3)), tuple(pivot.vel[j] + d_dot[j] for j in range(3))


class Cartesian(NamedTuple):
    """The elastic cable's state: the load's position m and velocity m/s, world frame (3 scalars each)."""

    pos: tuple
    vel: tuple


class ElasticCable(NamedTuple):
    """The elastic cable's constants (:func:`~quadload_jax.model.cable.elastic_tension`): ``stiffness`` N/m,
    ``damping`` N s/m, ``width`` m of its smoothing."""

    stiffness: jnp.ndarray
    damping: jnp.ndarray
    width: jnp.ndarray


def elastic_derivatives(k: LoadConstants, cable: ElasticCable, y: Cartesian, pivot: Pivot):
    """Time derivative of the load on the elastic cable under ``pivot`` (its position and velocity are
    read, not its acceleration): ``(dy, tension N)``."""
    d = jnp.stack([y.pos[j] - pivot.pos[j] for j in range(3)], axis=-1)
    d_dot = jnp.stack([y.vel[j] - pivot.vel[j] for j in range(3)], axis=-1)
    length = jnp.sqrt(k.length_sq)
    tension = elastic_tension(d, d_dot, length, cable.stiffness, cable.damping, cable.width)
    dist = jnp.sqrt(jnp.maximum(jnp.sum(d * d, axis=-1), 1e-18))
    force = load_force(k, y.vel, tuple(d[..., j] for j in range(3)), pivot.hover)
    acc = load_acceleration(k, force, tuple(tension * d[..., j] / dist for j in range(3)))
    return Cartesian(tuple(y.vel), acc), tension


def elastic_step(k: LoadConstants, cable: ElasticCable, y: Cartesian, pivots, dt):
    """One RK4 step of :func:`elastic_derivatives` (``pivots`` as :func:`rigid_step`): ``(y_next, tension N)``."""
    fields = tuple((lambda t, yy, p=p: elastic_derivatives(k, cable, yy, p)) for p in pivots)
    y_next, auxes = rk4_stages(fields, 0.0, y, dt)
    return y_next, auxes[0]


def rotation_derivatives(euler, euler_rate, euler_acc):
    """``(R, R_dot, R_ddot)``, (3, 3) each: the body-to-world rotation of ZYX Euler angles ``euler`` rad
    (:func:`quadload_jax.model.plant.rotation_matrix`) and its first two time derivatives, for the angles'
    rates rad/s and accelerations rad/s^2 (3,) (forward-mode derivatives of the one rotation function)."""
    def path(s):
        return plant.rotation_matrix(euler + s * euler_rate + 0.5 * s * s * euler_acc)

    def rate(s):
        return jax.jvp(path, (s,), (jnp.ones_like(s),))

    zero = jnp.zeros((), euler.dtype)
    (rot, rot_dot), (_, rot_ddot) = jax.jvp(rate, (zero,), (jnp.ones_like(zero),))
    return rot, rot_dot, rot_ddot


def attachment_point(pos, vel, acc, rotations, offset) -> Pivot:
    """The :class:`Pivot` of a point fixed in the vehicle's body at ``offset`` (3,) m from its reference
    point: ``p + R o``, ``v + R_dot o``, ``a + R_ddot o`` (``pos``, ``vel``, ``acc``: the reference point's
    (3,) m, m/s, m/s^2; ``rotations``: :func:`rotation_derivatives`).  Leading batch axes allowed."""
    rot, rot_dot, rot_ddot = rotations
    moved = [x + jnp.einsum("...ij,j->...i", r, offset) for x, r in ((pos, rot), (vel, rot_dot), (acc, rot_ddot))]
    return Pivot(*(tuple(m[..., j] for j in range(3)) for m in moved), hover=jnp.zeros(pos.shape[:-1], pos.dtype))
