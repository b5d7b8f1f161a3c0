"""Cable models beyond the rigid rod: the pieces of a hybrid taut/slack cable and an elastic cable.

World frame {W}: x, y horizontal, **z up**, gravity ``-g e_z``, SI units (as :mod:`quadload_jax.model.plant`).
The cable runs from the vehicle's centre of gravity to the point load; ``d = p_L - p_q`` is the cable
vector (vehicle -> load), ``n = d / |d|``.

Hybrid cable (the step is :func:`quadload_jax.model.cable_events.hybrid_step`): a mode flag plus two charts.

* **taut**: the plant :class:`~quadload_jax.model.plant.State` is authoritative and evolves by
  :func:`quadload_jax.model.plant.vector_field` unchanged (the rigid-rod model, load at ``pos + (r, s, -zeta)``);
  the :class:`CableState`'s load fields mirror :func:`~quadload_jax.model.plant.load_position` / ``_velocity``.
* **slack**: the load is a free point mass; ``CableState.load_pos`` / ``load_vel`` are authoritative and
  the State's ``cable`` = ``(load_pos - pos)[:2]``, ``cable_rate`` = ``(load_vel - vel)[:2]`` (kept
  consistent for logging and controllers; they are no longer a chart: ``|d| <= L`` and the load may be
  anywhere in the ball).  The vehicle follows the same rotor and attitude equations without cable force
  (:func:`free_vector_field`).
* The cable tautens (``|d|`` reaches L with the two separating) by the impulse of
  :func:`tautening_impulse`, restitution e in [0, 1]; it goes slack when the taut tension would turn
  negative.

Elastic cable (:func:`elastic_vector_field`, :func:`elastic_step`): always Cartesian, a smooth unilateral
spring-damper (:func:`elastic_tension`).

Ground (plane z = 0, :func:`ground_contact`): only for a Cartesian load (slack or elastic).  At the end of
a step a load below the plane is put back on it (z = 0, v_z >= 0: a plastic contact, no penetration at
step ends) and the normal impulse that took bounds a Coulomb friction impulse on the horizontal velocity.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics, plant
from .integrators import rk4_stages
from ..numerics import computed_once
from .params import Params
from .plant import PlantAux, State
from .rotors import rotor_speeds_to_inputs
from .wind import safe_norm as _norm

DEFAULT_RESTITUTION = 0.0  #: inextensible cable that does not bounce
#: k = EA / L, N/m: a 0.5 m braided polyester line, EA ~ 1e3-1e4 N, gives k ~ 2e3-2e4 N/m.
DEFAULT_STIFFNESS = 1e4
#: c, N s/m: damping ratio c / (2 sqrt(k mu)) ~ 0.05 at k = 1e4 N/m, m_q = 1 kg, m_L = 0.3 kg (mu = 0.23 kg).
DEFAULT_DAMPING = 5.0
DEFAULT_FRICTION = 0.5  #: Coulomb coefficient load/ground (dimensionless)
#: Default width of the elastic tension's smoothing, as a fraction of the static stretch m_L g / k.
ELASTIC_WIDTH_FRACTION = 0.05
_DIST_FLOOR = 1e-9  # m; keeps n = d / |d| finite for a load at the vehicle


class CableState(NamedTuple):
    """Mode and Cartesian load of the hybrid (and elastic) cable; leaves may carry leading batch axes.

    Attributes:
      slack: bool, shape (): True while the cable is slack (load a free point mass).  For the elastic
        cable: ``|d| < L`` at the end of the step (informational).
      load_pos: load position, world frame, m, (3,) (authoritative while slack, a mirror while taut).
      load_vel: load velocity, world frame, m/s, (3,).
    """

    slack: jnp.ndarray
    load_pos: jnp.ndarray
    load_vel: jnp.ndarray


class CableParams(NamedTuple):
    """Physical cable/ground constants (array leaves: vmap or differentiate any of them).

    Attributes:
      restitution: e in [0, 1] of the tautening jerk (0: plastic, the cable becomes taut), shape ().
      stiffness: k = EA / L of the elastic cable, N/m (> 0), shape ().
      damping: c of the elastic cable, N s/m (>= 0), shape ().
      friction: Coulomb coefficient mu between load and ground (>= 0), shape ().
    """

    restitution: jnp.ndarray
    stiffness: jnp.ndarray
    damping: jnp.ndarray
    friction: jnp.ndarray


def make_cable_params(restitution=DEFAULT_RESTITUTION, stiffness=DEFAULT_STIFFNESS, damping=DEFAULT_DAMPING,
                      friction=DEFAULT_FRICTION, dtype=None) -> CableParams:
    """Validated :class:`CableParams` (numbers or NumPy arrays of one shape for a batch).

    Raises:
      ValueError (one-line message): e outside [0, 1], stiffness <= 0, damping < 0, friction < 0, or any
        value not finite.
    """
    checks = (("restitution", restitution, lambda v: (v >= 0) & (v <= 1), "in [0, 1]"),
              ("stiffness", stiffness, lambda v: v > 0, "> 0 N/m"),
              ("damping", damping, lambda v: v >= 0, ">= 0 N s/m"),
              ("friction", friction, lambda v: v >= 0, ">= 0"))
    for name, value, ok, text in checks:
        try:
            v = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number {text}, got {value!r}") from None
        if not (np.all(np.isfinite(v)) and np.all(ok(v))):
            raise ValueError(f"{name} must be finite and {text}, got {np.array2string(v, max_line_width=10**6)}")
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    return CableParams(f(restitution), f(stiffness), f(damping), f(friction))


def cartesian_from_chart(params: Params, state: State):
    """(load_pos (3,) m, load_vel (3,) m/s), world frame, of a taut-chart State."""
    return plant.load_position(params, state), plant.load_velocity(params, state)


def sync_chart(state: State, load_pos, load_vel) -> State:
    """The State with ``cable = (load_pos - pos)[:2]``, ``cable_rate = (load_vel - vel)[:2]`` (slack mode)."""
    return state._replace(cable=(load_pos - state.pos)[..., :2], cable_rate=(load_vel - state.vel)[..., :2])


def chart_from_cartesian(params: Params, state: State, load_pos, load_vel) -> State:
    """Taut-chart State from a Cartesian load: the offset projected onto ``|d| = L`` (the load moved along
    n, the vehicle kept) and the radial relative velocity removed.  Only valid right after a plastic
    (e = 0) tautening, when that radial velocity is zero anyway, and for a load below the vehicle (d_z < 0:
    the chart's ``-zeta``)."""
    d = load_pos - state.pos
    n = d / _norm(d, _DIST_FLOOR)[..., None]
    w = load_vel - state.vel
    w_t = w - jnp.sum(n * w, axis=-1, keepdims=True) * n
    return state._replace(cable=(params.cable_length * n)[..., :2], cable_rate=w_t[..., :2])


def taut_cable_state(params: Params, state: State) -> CableState:
    """:class:`CableState` of a taut cable whose load is where the State's chart puts it."""
    lp, lv = cartesian_from_chart(params, state)
    return CableState(jnp.zeros(lp.shape[:-1], bool), lp, lv)


def slack_cable_state(state: State, load_pos, load_vel):
    """``(state, cstate)`` of a slack cable with the load at ``load_pos`` (3,) m, moving at ``load_vel``
    (3,) m/s, world frame; the caller keeps ``|load_pos - state.pos| <= L``."""
    load_pos, load_vel = jnp.asarray(load_pos, state.pos.dtype), jnp.asarray(load_vel, state.pos.dtype)
    return sync_chart(state, load_pos, load_vel), CableState(jnp.ones(load_pos.shape[:-1], bool), load_pos,
                                                             load_vel)


def tautening_impulse(m_q, m_l, v_q, v_l, n, e):
    """The jerk of a cable that reaches its length: ``(v_q', v_l', J)``.

    Args:
      m_q, m_l: vehicle and load masses, kg.
      v_q, v_l: their velocities just before, world frame, m/s, (3,).
      n: unit vector vehicle -> load, (3,).
      e: restitution in [0, 1].

    ``u = n.(v_l - v_q)`` (> 0: separating); ``J = (1 + e) max(u, 0) m_q m_l / (m_q + m_l)`` N s along n:
    ``v_q' = v_q + J n / m_q``, ``v_l' = v_l - J n / m_l``, so ``n.(v_l' - v_q') = -e u``.  Linear momentum
    is conserved exactly; kinetic energy for e = 1 (lost: ``(1 - e^2) mu u^2 / 2``).
    """
    u = jnp.maximum(jnp.sum(n * (v_l - v_q), axis=-1), 0.0)
    j = (1.0 + e) * u * m_q * m_l / (m_q + m_l)
    return v_q + (j / m_q)[..., None] * n, v_l - (j / m_l)[..., None] * n, j


def separation_acceleration(n, dv, da, dist):
    """Second derivative of the cable's span ``|d|`` in free flight, m/s^2, (...):
    ``n.da + (|dv|^2 - (n.dv)^2) / |d|`` with ``dv = v_l - v_q`` m/s, ``da = a_l - a_q`` m/s^2 (3,) (the free
    accelerations, no cable force), ``n`` the unit vector vehicle -> load and ``dist = |d|`` m.  Positive:
    load and vehicle accelerate apart along the cable (F / m_q for a load hanging below a vehicle of thrust
    F N, mass m_q kg), so a rebound comes back to the cable's length."""
    u = jnp.sum(n * dv, axis=-1)
    return jnp.sum(n * da, axis=-1) + (jnp.sum(dv * dv, axis=-1) - u**2) / dist


def bounce_ends(e, u, a_sep, dt):
    """Whether a tautening jerk ends its bounce sequence (plastic instead of a rebound at ``e u``), bool:
    ``e u <= max(a_sep, 0) dt`` (u the separating speed m/s, a_sep :func:`separation_acceleration` m/s^2, dt
    the step s).  Such a rebound would return after ``2 e u / a_sep <= 2 dt``, at most ``a_sep dt^2 / 2``
    m off the cable's length, below what the step resolves; ending it removes ``mu (e u)^2 / 2 <=
    mu (a_sep dt)^2 / 2`` J (mu the reduced mass) once per sequence.  With e = 0 every jerk is plastic."""
    return e * u <= jnp.maximum(a_sep, 0.0) * dt


def hanging_cable_state(params: Params, state: State, stiffness) -> CableState:
    """:class:`CableState` of an elastic cable of stiffness k N/m holding its load hanging at rest: the
    load along the State's cable direction at ``L + m_L g / k`` m (the static stretch: with the cable
    straight down the tension :func:`elastic_tension` is m_L g to ~1e-9, the load in equilibrium), moving
    with the chart's load velocity."""
    lp, lv = cartesian_from_chart(params, state)
    stretch = params.load_mass * params.gravity / stiffness
    lp = state.pos + (lp - state.pos) * (1.0 + stretch / params.cable_length)
    return CableState(jnp.zeros(lp.shape[:-1], bool), lp, lv)


def cartesian_derivatives(k, y, load_pos, load_vel, u, trig, ext=None, pull=None):
    """The vehicle and a Cartesian load, on scalars: the equations of every cable mode that carries the load
    in Cartesian coordinates (the slack hybrid cable, the elastic one).

    Args:
      k: :class:`~quadload_jax.model.dynamics.PlantConstants`; y: the vehicle's
        :class:`~quadload_jax.model.dynamics.ScalarState` (its cable fields are not read).
      load_pos, load_vel: 3 scalars each, m, m/s world.
      u: the rotors' :class:`~quadload_jax.model.rotors.Inputs`; trig: :func:`~quadload_jax.model.dynamics.attitude_trig`
        of ``y``; ext: :class:`~quadload_jax.model.dynamics.ExternalScalars` or None (no drag, no push).
      pull: None (no cable force: the slack mode), or the cable force on the vehicle, N world (3 scalars;
        minus on the load).

    Returns:
      ``(dy, d_load_pos, d_load_vel)``: ``dy`` a ScalarState of derivatives whose cable fields move as
      ``(load - vehicle)[:2]``; the others 3 scalars each.
    """
    thrust = dynamics.thrust_world(u, trig)
    if ext is None:
        (fx, fy, fz), (gx, gy, gz) = thrust, (0.0, 0.0, 0.0)
    else:
        fx, fy, fz, gx, gy, gz = computed_once(dynamics.external_forces(k, y, trig, load_vel, thrust, ext))
    if pull is not None:
        fx, fy, fz, gx, gy, gz = fx + pull[0], fy + pull[1], fz + pull[2], gx - pull[0], gy - pull[1], gz - pull[2]
    ax, ay, az = fx * k.inv_quad_mass, fy * k.inv_quad_mass, fz * k.inv_quad_mass - k.gravity
    lax, lay, laz = gx * k.inv_load_mass, gy * k.inv_load_mass, gz * k.inv_load_mass - k.gravity
    dy = dynamics.ScalarState(y.vx, y.vy, y.vz, ax, ay, az, *dynamics.attitude_derivatives(k, y, u, trig),
                            load_vel[0] - y.vx, load_vel[1] - y.vy, lax - ax, lay - ay)
    return dy, tuple(load_vel), (lax, lay, laz)


def _cartesian_field(params, state, load_pos, load_vel, rotor_speeds, external, tension_fn):
    """:func:`cartesian_derivatives` for vectors, with a cable force ``tension_fn(d, d_dot) * n`` on the
    vehicle (minus on the load; ``tension_fn`` None: no cable force)."""
    inputs = rotor_speeds_to_inputs(params, rotor_speeds)
    y = dynamics.to_scalars(state)
    trig = dynamics.attitude_trig(y)
    u = dynamics.Inputs(*[inputs[j] for j in range(4)])
    d, d_dot = load_pos - state.pos, load_vel - state.vel
    tension, pull = jnp.zeros((), d.dtype), None
    if tension_fn is not None:
        tension = tension_fn(d, d_dot)
        n = d / _norm(d, _DIST_FLOOR)
        pull = tuple(tension * n[j] for j in range(3))
    dy, _, load_acc = cartesian_derivatives(dynamics.plant_constants(params), y, dynamics.components(load_pos),
                                            dynamics.components(load_vel), u,
                                            trig, plant.external_to_scalars(external), pull)
    d_state = dynamics.from_scalars(dy)
    aux = PlantAux(inputs=inputs, thrust_world=jnp.stack(dynamics.thrust_world(u, trig)), cable_tension=tension,
                   zeta_sq=-d[2] * jnp.abs(d[2]), quad_acc=d_state.vel, load_acc=jnp.stack(load_acc))
    return (d_state, load_vel, jnp.stack(load_acc)), aux


def free_vector_field(params: Params, state: State, load_pos, load_vel, rotor_speeds, external=None):
    """Vehicle and load without any cable force (the slack mode).

    Args:
      params: plant parameters.
      state: vehicle State (its cable fields are not read).
      load_pos, load_vel: load position m and velocity m/s, world frame, (3,).
      rotor_speeds: (4,) rad/s.
      external: :class:`~quadload_jax.model.plant.External` or None, used as by ``plant.vector_field``: the
        vehicle feels ``quad_force`` and ``body_frame_drag``, the load ``load_force`` and
        ``load_drag_force`` (relative to the wind).

    Returns:
      ``((d_state, d_load_pos, d_load_vel), aux)``: d_state a State of derivatives (``cable`` and
      ``cable_rate`` as those of ``(load - vehicle)[:2]``), aux a :class:`~quadload_jax.model.plant.PlantAux`
      with ``cable_tension = 0`` and ``zeta_sq = -d_z |d_z|`` (m^2, > 0 while the load is below the vehicle,
      as the chart's L^2 - r^2 - s^2 is when taut).
    """
    return _cartesian_field(params, state, load_pos, load_vel, rotor_speeds, external, None)


def elastic_width(params: Params, stiffness):
    """Default smoothing width of :func:`elastic_tension`, m: ``ELASTIC_WIDTH_FRACTION m_L g / k`` (5 % of
    the static stretch, so the model tends to the inextensible cable as k grows)."""
    return ELASTIC_WIDTH_FRACTION * params.load_mass * params.gravity / stiffness


def elastic_tension(d, d_dot, length, stiffness, damping, width):
    """Smooth unilateral spring-damper tension T >= 0, N.

    With stretch ``x = |d| - L`` m, its rate ``x' = n.d_dot`` m/s, ``u = x / w`` (width w m):

        s = w softplus(u)                  (smooth max(x, 0))
        F = k s + c sigmoid(u) x'          (Kelvin-Voigt on s: c ds/dt)
        T = sigmoid(u) k w softplus(F / (k w))

    Stretched (x >> w): T = max(k x + c x', 0) smoothed over k w N (the damper cannot push); slack
    (x << -w): T ~ k w e^(x/w) -> 0.  At x = 0, T ~ 0.55 k w.  Every function is C-infinity: gradients are
    finite everywhere (also at d = 0, through the floored norm).
    """
    dist = _norm(d, _DIST_FLOOR)
    x = dist - length
    x_dot = jnp.sum(d * d_dot, axis=-1) / dist
    u = x / width
    gate = jax.nn.sigmoid(u)
    fw = stiffness * width
    f = stiffness * width * jax.nn.softplus(u) + damping * gate * x_dot
    return gate * fw * jax.nn.softplus(f / fw)


def elastic_vector_field(params: Params, state: State, load_pos, load_vel, rotor_speeds, stiffness, damping,
                         external=None, width=None):
    """Vehicle and load joined by the elastic cable (:func:`elastic_tension` along n), Cartesian.

    A braided polyester line of 0.5 m has EA ~ 1e3-1e4 N, so ``stiffness`` k = EA / L ~ 2e3-2e4 N/m; its
    damping ratio ``c / (2 sqrt(k mu))``, mu = m_q m_L / (m_q + m_L), is ~0.05-0.1.  The axial oscillation
    has the angular frequency sqrt(k / mu): an RK4 step needs dt well below 2.8 sqrt(mu / k) to be stable
    (e.g. dt <= 1e-3 s for k = 1e4 N/m, mu = 0.23 kg).

    Args: as :func:`free_vector_field`, plus ``stiffness`` k N/m (> 0), ``damping`` c N s/m (>= 0) and
    ``width`` m (None: :func:`elastic_width`).  Returns: as :func:`free_vector_field`, with the tension in
    ``aux.cable_tension``.
    """
    width = elastic_width(params, stiffness) if width is None else width
    tension = lambda d, d_dot: elastic_tension(d, d_dot, params.cable_length, stiffness, damping, width)  # noqa: E731
    return _cartesian_field(params, state, load_pos, load_vel, rotor_speeds, external, tension)


def ground_contact(load_pos, load_vel, dt, friction):
    """End-of-step contact of a Cartesian load with the ground z = 0: ``(load_pos, load_vel, contact)``.

    A load below the plane (z < 0) is put on it (z = 0) and its downward velocity removed (a plastic
    contact: no penetration at step ends; within a step the load may sink by about ``|v_z| dt``).  The
    normal velocity change ``dv_n = max(-v_z, 0)`` (``g dt`` for a resting load) bounds the friction:
    the horizontal speed s falls by ``min(s, mu dv_n)`` (Coulomb, ``mu g dt`` per step at rest, stopping at
    zero), and the position is corrected as for a constant deceleration ``a = mu dv_n / dt`` over the step
    (``s dt - (s t_s - a t_s^2 / 2)``, ``t_s = min(dt, s / a)``), so a sliding load stops after
    ``s^2 / (2 mu g)``.  Shapes (3,) (leading batch axes allowed), m, m/s; dt s.
    """
    contact = load_pos[..., 2] < 0.0
    dv_n = jnp.where(contact, jnp.maximum(-load_vel[..., 2], 0.0), 0.0)
    v_h = load_vel[..., :2]
    s = _norm(v_h)
    dir_h = v_h / jnp.where(s > 0, s, 1.0)[..., None]
    dv_f = friction * dv_n
    new_s = jnp.maximum(s - dv_f, 0.0)
    a = dv_f / dt
    t_s = jnp.where(dv_f > s, dt * s / jnp.where(dv_f > 0, dv_f, 1.0), dt)
    back = s * dt - (s * t_s - 0.5 * a * t_s**2)
    pos_h = load_pos[..., :2] - back[..., None] * dir_h
    vel_h = new_s[..., None] * dir_h
    z = jnp.maximum(load_pos[..., 2], 0.0)
    v_z = jnp.where(contact, jnp.maximum(load_vel[..., 2], 0.0), load_vel[..., 2])
    new_pos = jnp.concatenate([pos_h, z[..., None]], axis=-1)
    new_vel = jnp.concatenate([vel_h, v_z[..., None]], axis=-1)
    return new_pos, new_vel, contact


def vehicle_hit_ground(state: State):
    """True where the vehicle's centre of gravity is at or below the ground plane z = 0, bool (...)."""
    return state.pos[..., 2] <= 0.0


def cable_energy(params: Params, state: State, cstate: CableState):
    """Mechanical energy, J, from the Cartesian load (valid in both modes): translational KE of vehicle
    and load, rotational KE, potential m g z (the elastic cable's strain energy is not included)."""
    ke = 0.5 * params.quad_mass * jnp.sum(state.vel**2) + 0.5 * params.load_mass * jnp.sum(cstate.load_vel**2)
    ke_rot = 0.5 * jnp.sum(params.inertia * state.body_rates**2)
    pe = params.gravity * (params.quad_mass * state.pos[2] + params.load_mass * cstate.load_pos[2])
    return ke + ke_rot + pe


def elastic_step(params: Params, state: State, cstate: CableState, rotor_speeds_at, dt, stiffness, damping,
                 external_at=None, friction=None, width=None):
    """One RK4 step of the elastic cable: ``(new_state, new_cstate, aux)``.

    Args:
      params, state: plant parameters and vehicle State (cable fields are outputs only).
      cstate: the Cartesian load (``slack`` is not read).
      rotor_speeds_at: ``tl -> (4,)`` rad/s at local time tl in [0, dt] (as rollout's physics step).
      dt: step, s.  stiffness, damping, width: see :func:`elastic_vector_field`.
      external_at: ``tl -> External`` or None.
      friction: None (no ground) or mu: the ground contact :func:`ground_contact` after the step.

    Returns:
      the State (cable fields synced), the :class:`CableState` (``slack``: ``|d| < L``), the aux of the
      first stage (tension in ``aux.cable_tension``).
    """
    h = jnp.asarray(dt, state.vel.dtype)

    def f(tl, y):
        s, lp, lv = y
        ext = None if external_at is None else external_at(tl)
        return elastic_vector_field(params, s, lp, lv, rotor_speeds_at(tl), stiffness, damping, ext, width)

    (s1, lp, lv), (aux, *_) = rk4_stages(f, jnp.zeros((), h.dtype), (state, cstate.load_pos, cstate.load_vel), h)
    if friction is not None:
        lp, lv, _ = ground_contact(lp, lv, h, friction)
    slack = _norm(lp - s1.pos) < params.cable_length
    return sync_chart(s1, lp, lv), CableState(slack, lp, lv), aux
