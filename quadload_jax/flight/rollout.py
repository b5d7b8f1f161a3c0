"""The load's motion with the measured vehicle prescribed, over a batch of prediction windows (docs/flight.md).

The parameters a flight is judged with are :class:`FlightParams` (array leaves: what is fitted is
differentiated through the rollout); the rig's other constants (masses, g) are its
:class:`~quadload_jax.model.params.Params` (:func:`rig_params`).  The attachment point is the point fixed in
the vehicle's body at ``offset`` from its motion-capture origin (:func:`~quadload_jax.model.prescribed.attachment_point`);
the load marker is the cable's end, ``cable_length`` from it.  A window starts the load at its smoothed state,
projected onto the cable (:func:`initial_chart`), and integrates :mod:`quadload_jax.model.prescribed` on the
stage grid of :mod:`~quadload_jax.flight.motion`.

The record's clock may run off the true one: with ``time_scale`` s, a record second lasts s true seconds, so
the step is ``s h`` and the measured velocities and accelerations are divided by s and s^2.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import plant, prescribed
from ..model.cable import chart_from_cartesian
from ..model.params import Params, make_params

#: The rig's constants as stated upstream: load and vehicle mass kg, nominal cable length m, g m/s^2.
RIG = dict(load_mass=0.4623, quad_mass=1.8306, cable_length=3.0, gravity=9.82)
#: The default speed scale of :func:`hover_factor`, m/s (fitted: FlightParams.hover_speed).
HOVER_SPEED = 0.3


class FlightParams(NamedTuple):
    """What a flight's load is predicted with (array leaves).

    Attributes:
      offset: (3,) m: the cable's attachment point from the vehicle's motion-capture origin, body frame.
      cable_length: () m: attachment point to the load's marker origin.
      drag_quadratic: () kg/m: the load's ``-c |v| v``.  drag_linear: () N s/m: its ``-b v``.
      wake: (2,) 1/s^2: the hovering vehicle's wake push (kx, ky) (:func:`~quadload_jax.model.prescribed.wake_force`).
      hover_speed: () m/s: the speed scale of :func:`hover_factor`.
      time_scale: () true seconds per record second.
    """

    offset: jnp.ndarray
    cable_length: jnp.ndarray
    drag_quadratic: jnp.ndarray
    drag_linear: jnp.ndarray
    wake: jnp.ndarray
    hover_speed: jnp.ndarray
    time_scale: jnp.ndarray


PARAM_NAMES = FlightParams._fields


def flight_params(offset=(0.0, 0.0, 0.0), cable_length=RIG["cable_length"], drag_quadratic=0.0, drag_linear=0.0,
                  wake=(0.0, 0.0), hover_speed=HOVER_SPEED, time_scale=1.0, dtype=None) -> FlightParams:
    """:class:`FlightParams` (defaults: the nominal model, the upstream constants without drag or wake)."""
    f = lambda v: jnp.asarray(np.asarray(v, dtype=float), dtype=dtype)  # noqa: E731
    return FlightParams(f(offset), f(cable_length), f(drag_quadratic), f(drag_linear), f(wake), f(hover_speed),
                        f(time_scale))


def rig_params(dtype=None) -> Params:
    """The rig's :class:`~quadload_jax.model.params.Params` (:data:`RIG`)."""
    return make_params(RIG["load_mass"], cable_length=RIG["cable_length"], quad_mass=RIG["quad_mass"],
                       gravity=RIG["gravity"], dtype=dtype)


def plant_params(rig: Params, fp: FlightParams) -> Params:
    """The rig's Params with the flight's cable length and quadratic load drag."""
    return rig._replace(cable_length=fp.cable_length, load_drag=fp.drag_quadratic)


class Grid(NamedTuple):
    """The smoothed vehicle on the stage grid (:class:`~quadload_jax.flight.motion.Motion`), as JAX arrays:
    ``vehicle`` (3, N, 3) position, velocity, acceleration; ``rotations`` (R, R_dot, R_ddot), (N, 3, 3) each;
    ``speed`` (N,) the vehicle's speed m/s."""

    vehicle: jnp.ndarray
    rotations: tuple
    speed: jnp.ndarray


def hover_factor(speed, hover_speed):
    """How fully a vehicle moving at ``speed`` m/s leaves its rotor wake on the load below, in [0, 1]:
    ``exp(-(speed / hover_speed)^2)`` (1 hovering, falling off over ``hover_speed`` m/s)."""
    return jnp.exp(-(speed / hover_speed) ** 2)


def make_grid(vehicle, euler, dtype=None) -> Grid:
    """:class:`Grid` of a Motion's ``vehicle`` and ``euler`` arrays (the rotations computed here, once)."""
    e = jnp.asarray(euler, dtype)
    v = jnp.asarray(vehicle, dtype)
    rot = jax.jit(jax.vmap(prescribed.rotation_derivatives))(e[0], e[1], e[2])
    return Grid(v, rot, jnp.sqrt(jnp.sum(v[1] ** 2, axis=-1)))


def pivot_path(grid: Grid, fp: FlightParams):
    """The attachment point on the whole grid, with its :func:`hover_factor`, as one (N, 10) table (record
    clock): position, velocity, acceleration and hover factor per row (one gather reads a row)."""
    path = prescribed.attachment_point(grid.vehicle[0], grid.vehicle[1], grid.vehicle[2], grid.rotations, fp.offset)
    return jnp.stack([*path.pos, *path.vel, *path.acc, hover_factor(grid.speed, fp.hover_speed)], axis=-1)


def pivot_at(path, i, scale) -> prescribed.Pivot:
    """The Pivot at grid index ``i`` of a :func:`pivot_path` table, its derivatives on the true clock
    (``scale``: the time scale)."""
    row = path[i]
    return prescribed.Pivot(tuple(row[j] for j in range(3)), tuple(row[3 + j] / scale for j in range(3)),
                            tuple(row[6 + j] / scale**2 for j in range(3)), row[9])


def initial_chart(params: Params, pivot: prescribed.Pivot, load_pos, load_vel) -> prescribed.Chart:
    """The rigid cable's Chart nearest a measured load (3,) m, (3,) m/s: the offset from the attachment point
    projected onto ``|d| = L`` and its radial rate removed (:func:`~quadload_jax.model.cable.chart_from_cartesian`)."""
    z3 = jnp.zeros(3, load_pos.dtype)
    state = plant.State(pos=jnp.stack(pivot.pos), vel=jnp.stack(pivot.vel), euler=z3, body_rates=z3,
                        cable=z3[:2], cable_rate=z3[:2])
    chart = chart_from_cartesian(params, state, load_pos, load_vel)
    return prescribed.Chart(chart.cable[0], chart.cable[1], chart.cable_rate[0], chart.cable_rate[1])


def window_prediction(k: prescribed.LoadConstants, chart0: prescribed.Chart, path, start, stop,
                      scale, h, n_ticks: int, substeps: int):
    """The rigid cable's load over one window: ``(positions (n_ticks, 3) m at the ends of its ticks,
    smallest tension N)``.  ``path``: the :func:`pivot_path` table; ``start``: the window's first grid index;
    ``stop``: its segment's last (the
    attachment point is held there beyond it); ``h``: the step on the record's clock, s."""
    dt = h * scale
    at = lambda i: pivot_at(path, jnp.minimum(i, stop), scale)  # noqa: E731

    def tick(carry, _):
        y, i, t_min = carry
        for _m in range(substeps):
            y, tension = prescribed.rigid_step(k, y, (at(i), at(i + 1), at(i + 2)), dt)
            i, t_min = i + 2, jnp.minimum(t_min, tension)
        pos, _ = prescribed.chart_load(k, y, at(i))
        return (y, i, t_min), jnp.stack(pos)

    carry0 = (chart0, jnp.asarray(start), jnp.asarray(jnp.inf, chart0.cr.dtype))
    (_, _, t_min), positions = jax.lax.scan(tick, carry0, None, length=n_ticks)
    return positions, t_min


def batch_prediction(rig: Params, fp: FlightParams, grid: Grid, starts, stops, scales, load0, *, n_ticks: int,
                     substeps: int, rate: float):
    """The rigid cable's load over a batch of W windows: ``(positions (W, n_ticks, 3), smallest tensions (W,))``.

    Args:
      rig: the rig's Params; fp: the flight's parameters (``fp.time_scale`` is not read: ``scales``).
      grid: the stage grid of every window's flight; starts, stops: (W,) int grid index of each window's
        start and of its segment's last sample.
      scales: (W,) the time scale of each window's flight.
      load0: (W, 2, 3) the load's smoothed position m and velocity m/s (record clock) at each start.
      n_ticks, substeps, rate: static: ticks predicted, RK4 steps per tick, ticks per record second.
    """
    params = plant_params(rig, fp)
    k = prescribed.load_constants(params, fp.drag_linear, (fp.wake[0], fp.wake[1]))
    path = pivot_path(grid, fp)
    h = 1.0 / (rate * substeps)

    def one(start, stop, scale, l0):
        chart0 = initial_chart(params, pivot_at(path, start, scale), l0[0], l0[1] / scale)
        return window_prediction(k, chart0, path, start, stop, scale, h, n_ticks, substeps)

    return jax.vmap(one)(starts, stops, scales, load0)

