"""Sweep grids: parse value specs, take the Cartesian product of the axes, number its members stably.

A grid is an ordered list of :class:`Axis` (load mass, cable length, thrust limit, the realistic plant's
motor time constant, mean wind speed and noise scale, gain scalings, seeds).  Its
members are the Cartesian product in row-major order, the *last* axis varying fastest, so member ``i``
of a grid is always the same combination (ids are stable across runs, chunkings and machines) and a grid
that varies only the load mass numbers its members in the order of the masses.  Members are computed on
demand for a range of ids (:meth:`Grid.members`), so a grid of 10^7 members costs nothing until it runs.

Value specs (:func:`parse_values`):

* ``paper``: the paper's eleven load masses (only where a default list is given, i.e. ``--masses``);
* a comma list ``0.1,0.2,0.35``;
* ``start:stop:count``: ``count`` evenly spaced values from ``start`` to ``stop`` inclusive
  (``0.005:0.6:10000``).

Gain scalings (``--gain-scales``, repeatable):

* ``VALUES``: one scalar multiplying all of the controller's gains (the registry's ``scalable`` fields,
  :func:`quadload_jax.controllers.registry.scalable_fields`: PD ``kp_pos, kd_pos, kp_att, kd_att``; SMC
  ``k, lam``; MPC the output weights ``y_trans, y_rot``, i.e. the move weights divided by the scalar: a
  uniform scaling of all MPC weights would change nothing; a variant such as ``smc-sat`` scales the fields of
  its family);
* ``FIELD=VALUES``: scales one field of the gains (``kp_att=0.5:2:7``); every controller of the sweep must
  have that field;
* ``CTRL.FIELD=VALUES``: one field of one controller (``pd.kd_att=0.5,1,2``); the other controllers'
  grids do not have this axis.

Scalings multiply (``--gain-scales 2 --gain-scales kp_att=0.5`` gives kp_att x 1).  A spec's values must lie
within [:data:`~quadload_jax.options.GAIN_SCALE_MIN`, :data:`~quadload_jax.options.GAIN_SCALE_MAX`] (1e-6 ..
1e6): a zero or negative gain is no controller, and a scaled gain stays a finite float32.  (An :class:`Axis`
built directly may hold any finite scale: a negative one gives an unstable loop, which the sweep flags.)

Sizes: an axis holds at most, and a sweep's grids together (every controller's) at most,
:data:`~quadload_jax.options.MAX_GRID_RUNS` values and members (:func:`check_size`); checked before anything
is materialised or written.

Plant axes of the realistic model (values >= 0, :func:`parse_nonnegative`): ``motor_tau_s`` (the rotors'
time constant, s), ``wind_speed_m_s`` (the mean wind's magnitude along the base wind's horizontal
direction, +x in calm air, m/s), ``noise_scale`` (multiplies every standard deviation of the measurement
noise); ``seed`` (``--seeds N``: the seeds base, ..., base + N - 1 of the noise and turbulence draws) is
the last axis, so the seeds of one combination are consecutive members.

Mission axes (values > 0, at most one of them): ``mission_scale`` (``--mission-scales``: factors of the
mission's displacements) or ``peak_accel`` (``--peak-accels``: the peak reference acceleration, m/s^2, that
each member's scaled copy of the mission has; its scale is a / the mission's peak acceleration).
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import NamedTuple

import numpy as np

from ..controllers.registry import scalable_fields
from ..options import GAIN_SCALE_MAX, GAIN_SCALE_MIN, MAX_GRID_RUNS, SEED_LIMIT, whole_number

#: Column names of the plant axes, in grid order.
LOAD_MASS = "load_mass_kg"
CABLE_LENGTH = "cable_length_m"
MAX_THRUST = "max_thrust_n"
ROTOR_SPEED_MAX = "rotor_speed_max_rad_s"
GAIN_SCALE = "gain_scale"
MOTOR_TAU = "motor_tau_s"
WIND_SPEED = "wind_speed_m_s"
NOISE_SCALE = "noise_scale"
SEED = "seed"
MISSION_SCALE = "mission_scale"
#: Peak reference acceleration of a member's scaled mission, m/s^2 (the axis of ``--peak-accels``; the
#: runner turns it into the member's ``mission_scale``).
PEAK_ACCEL = "peak_accel"
#: The realistic plant's axes, in grid order (each column only when its axis is in the grid).
REALISM_COLUMNS = (MOTOR_TAU, WIND_SPEED, NOISE_SCALE)
#: The plant columns every results.csv row has (the grid's or the base plant's values).
PLANT_COLUMNS = (LOAD_MASS, CABLE_LENGTH, MAX_THRUST, ROTOR_SPEED_MAX)


class GridError(ValueError):
    """A grid spec that cannot be parsed or does not fit the controllers (the CLI turns it into exit 2)."""


def parse_values(text: str, what: str, *, paper=None, positive: bool = False, allow_inf: bool = False,
                 max_count: int = MAX_GRID_RUNS) -> tuple:
    """Values of a spec: ``'paper'`` (when ``paper`` is given), ``'a,b,c'`` or ``'start:stop:count'``.

    Args:
      what: option name, for error messages.
      positive: require every value > 0.
      allow_inf: accept ``inf`` (e.g. no thrust limit).

    Returns:
      tuple of Python floats, in the order given (duplicates are kept: they are distinct members).

    Raises:
      GridError: on anything else (empty, non-numeric, NaN, count < 1, out of range).
    """
    text = (text or "").strip()
    form = "a comma list or start:stop:count" + (" or 'paper'" if paper is not None else "")
    if not text:
        raise GridError(f"{what} is empty")
    if paper is not None and text == "paper":
        values = [float(v) for v in paper]
    elif ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise GridError(f"{what} must be {form}, got {text!r}")
        try:
            a, b = float(parts[0]), float(parts[1])
        except ValueError:
            raise GridError(f"{what} must be {form}, got {text!r}") from None
        n = whole_number(parts[2], GridError, f"{what} must be {form}, got {text!r}",
                         1, lambda n: f"{what}: the count in start:stop:count must be >= 1, got {parts[2]!r}",
                         max_count, lambda n: f"{what}: {n} values is more than the {max_count:.3g} a grid axis may hold")
        if not (math.isfinite(a) and math.isfinite(b)):
            raise GridError(f"{what}: start and stop must be finite, got {text!r}")
        values = [a] if n == 1 else np.linspace(a, b, n).tolist()
    else:
        try:
            values = [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise GridError(f"{what} must be {form}, got {text!r}") from None
        if not values:
            raise GridError(f"{what} is empty")
    for v in values:
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise GridError(f"{what}: values must be finite, got {v}")
        if positive and not v > 0:
            raise GridError(f"{what}: values must be > 0, got {v:g}")
    return tuple(values)


def parse_nonnegative(text: str, what: str) -> tuple:
    """:func:`parse_values` of a spec whose values must be finite and >= 0 (``--motor-taus``, ...)."""
    values = parse_values(text, what)
    for v in values:
        if v < 0:
            raise GridError(f"{what}: values must be >= 0, got {v:g}")
    return values


def seed_values(count, base: int = 0) -> tuple:
    """The seeds ``base .. base + count - 1`` of ``--seeds count`` (floats, as every axis holds).

    Raises:
      GridError: ``count`` not a whole number within 1 .. :data:`~quadload_jax.options.MAX_GRID_RUNS`, or
        seeds past 2^31 - 1 (``base`` itself is the caller's ``--seed``, checked where it is parsed).
    """
    text = str(count).strip()
    n = whole_number(text, GridError, f"--seeds must be a whole number of seeds >= 1, got {text!r}",
                     1, lambda n: f"--seeds must be >= 1, got {n}",
                     MAX_GRID_RUNS, lambda n: f"--seeds {n} is more than the {MAX_GRID_RUNS:.3g} seeds a grid axis may hold")
    if base + n > SEED_LIMIT:
        raise GridError(f"--seeds: seeds up to {base + n - 1} exceed 2^31 - 1")
    return tuple(float(base + k) for k in range(n))


class Axis(NamedTuple):
    """One grid axis.

    Attributes:
      name: column name in results.csv (``load_mass_kg``, ``cable_length_m``, ``max_thrust_n``,
        ``rotor_speed_max_rad_s``, ``motor_tau_s``, ``wind_speed_m_s``, ``noise_scale``, ``gain_scale``,
        ``gain_scale_<field>``, ``gain_scale_<ctrl>_<field>``, ``seed``).
      values: tuple of floats.
      spec: the text it was parsed from (for messages and the manifest).
      controllers: the controllers whose grids have this axis (None: all).
      field: for a named gain scaling, the gains field it scales (None otherwise).
    """

    name: str
    values: tuple
    spec: str = ""
    controllers: tuple | None = None
    field: str | None = None

    def to_json(self) -> dict:
        return {"name": self.name, "values": [repr(float(v)) for v in self.values], "spec": self.spec,
                "controllers": None if self.controllers is None else list(self.controllers), "field": self.field}

    @staticmethod
    def from_json(d: dict) -> "Axis":
        return Axis(d["name"], tuple(float(v) for v in d["values"]), d.get("spec", ""),
                    None if d.get("controllers") is None else tuple(d["controllers"]), d.get("field"))


def parse_gain_scale(text: str, controllers=None) -> Axis:
    """``VALUES``, ``FIELD=VALUES`` or ``CTRL.FIELD=VALUES`` -> an :class:`Axis` (see module docstring)."""
    text = text.strip()
    if "=" not in text:
        return Axis(GAIN_SCALE, _gain_scales(text, "--gain-scales"), text)
    key, _, spec = text.partition("=")
    key = key.strip()
    ctrl, field = (key.split(".", 1) if "." in key else (None, key))
    if not field.isidentifier() or (ctrl is not None and not ctrl.isidentifier()):
        raise GridError(f"--gain-scales: expected FIELD=VALUES or CTRL.FIELD=VALUES, got {text!r}")
    if ctrl is not None and controllers is not None and ctrl not in controllers:
        raise GridError(f"--gain-scales {text!r}: controller {ctrl!r} is not in the sweep ({', '.join(controllers)})")
    values = _gain_scales(spec, f"--gain-scales {key}")
    name = f"gain_scale_{field}" if ctrl is None else f"gain_scale_{ctrl}_{field}"
    return Axis(name, values, text, None if ctrl is None else (ctrl,), field)


def _gain_scales(text: str, what: str) -> tuple:
    """The values of a gain-scale spec, each within [GAIN_SCALE_MIN, GAIN_SCALE_MAX]."""
    values = parse_values(text, what)
    for v in values:
        if not GAIN_SCALE_MIN <= v <= GAIN_SCALE_MAX:
            raise GridError(f"{what}: a gain scale must lie within {GAIN_SCALE_MIN:g} .. {GAIN_SCALE_MAX:g}, got {v:g}")
    return values


def check_size(grid: "Grid", controllers) -> int:
    """The runs of ``grid`` over ``controllers`` (each controller's members, together); GridError when they
    are more than :data:`~quadload_jax.options.MAX_GRID_RUNS`."""
    runs = sum(math.prod(grid.shape(c)) for c in controllers)  # Python ints: no int64 overflow
    if runs > MAX_GRID_RUNS:
        shape = " x ".join(str(len(a.values)) for a in grid.axes)
        raise GridError(f"the sweep is {runs:.3g} runs ({len(controllers)} controller(s) over {shape}), more than the "
                        f"{MAX_GRID_RUNS:.3g} a sweep may hold: split it")
    return runs


class Grid(NamedTuple):
    """An ordered tuple of :class:`Axis`; members are their Cartesian product (last axis fastest)."""

    axes: tuple

    # -- structure -------------------------------------------------------------------------------------
    def axes_for(self, controller: str) -> tuple:
        """The axes of ``controller``'s grid (axes restricted to other controllers dropped)."""
        return tuple(a for a in self.axes if a.controllers is None or controller in a.controllers)

    def shape(self, controller: str) -> tuple:
        return tuple(len(a.values) for a in self.axes_for(controller))

    def size(self, controller: str) -> int:
        return int(np.prod(self.shape(controller), dtype=np.int64))

    def axis(self, name: str) -> Axis | None:
        return next((a for a in self.axes if a.name == name), None)

    def columns(self, controllers) -> tuple:
        """Grid column names over all ``controllers`` (in grid order)."""
        names = []
        for a in self.axes:
            if a.controllers is None or any(c in a.controllers for c in controllers):
                names.append(a.name)
        return tuple(names)

    def varied(self, controller: str) -> tuple:
        """Names of the axes of ``controller`` with more than one value."""
        return tuple(a.name for a in self.axes_for(controller) if len(a.values) > 1)

    def members(self, controller: str, start: int, stop: int) -> dict:
        """Members ``start <= id < stop`` of ``controller``'s grid: ``{"member_id": int64 array,
        axis name: float64 array}``."""
        axes = self.axes_for(controller)
        n = self.size(controller)
        if not (0 <= start <= stop <= n):
            raise IndexError(f"member range [{start}, {stop}) outside [0, {n})")
        ids = np.arange(start, stop, dtype=np.int64)
        out = {"member_id": ids}
        if not axes:
            return out
        idx = np.unravel_index(ids, self.shape(controller)) if ids.size else [ids] * len(axes)
        for a, i in zip(axes, idx):
            out[a.name] = np.asarray(a.values, dtype=np.float64)[i]
        return out

    # -- identity --------------------------------------------------------------------------------------
    def to_json(self) -> list:
        return [a.to_json() for a in self.axes]

    @staticmethod
    def from_json(items) -> "Grid":
        return Grid(tuple(Axis.from_json(d) for d in items))

    def digest(self) -> str:
        """SHA-256 of the axes (names, exact values, restrictions): equal grids, equal digests."""
        payload = json.dumps([{k: v for k, v in a.to_json().items() if k != "spec"} for a in self.axes],
                             sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()


def make_grid(masses, cable_lengths=None, max_thrusts=None, rotor_speeds_max=None, gain_scales=(), *,
              motor_taus=None, wind_speeds=None, noise_scales=None, seeds=None, mission_scales=None,
              peak_accels=None) -> Grid:
    """Grid from already parsed values (tuples of floats or None) and gain-scale :class:`Axis` objects.

    Axis order: load mass, cable length, thrust limit (total N or per-rotor rad/s), mission scale or peak
    acceleration (m/s^2; not both), motor time constant, wind speed, noise scale, gain scalings as given,
    seed.  Mission scales and peak accelerations must be finite and > 0.  Axes left None are not in the grid
    (the base parameters apply).  Values of the realistic axes must be >= 0 (seeds whole numbers).
    """
    if max_thrusts is not None and rotor_speeds_max is not None:
        raise GridError("give --max-thrusts or --rotor-speeds-max, not both")
    if mission_scales is not None and peak_accels is not None:
        raise GridError("give --mission-scales or --peak-accels, not both")
    axes = [Axis(LOAD_MASS, tuple(float(m) for m in masses))]
    if cable_lengths is not None:
        axes.append(Axis(CABLE_LENGTH, tuple(cable_lengths)))
    if max_thrusts is not None:
        axes.append(Axis(MAX_THRUST, tuple(max_thrusts)))
    if rotor_speeds_max is not None:
        axes.append(Axis(ROTOR_SPEED_MAX, tuple(rotor_speeds_max)))
    for name, vals in ((MISSION_SCALE, mission_scales), (PEAK_ACCEL, peak_accels)):
        if vals is not None:
            vals = tuple(float(v) for v in vals)
            if not vals or any(not (math.isfinite(v) and v > 0) for v in vals):
                raise GridError(f"{name}: values must be finite and > 0, got {list(vals)}")
            axes.append(Axis(name, vals))
    for name, vals in ((MOTOR_TAU, motor_taus), (WIND_SPEED, wind_speeds), (NOISE_SCALE, noise_scales)):
        if vals is not None:
            vals = tuple(float(v) for v in vals)
            if not vals or any(not (math.isfinite(v) and v >= 0) for v in vals):
                raise GridError(f"{name}: values must be finite and >= 0, got {list(vals)}")
            axes.append(Axis(name, vals))
    names = [a.name for a in axes]
    for g in gain_scales:
        if g.name in names:
            raise GridError(f"--gain-scales: {g.spec!r} repeats the axis {g.name}")
        names.append(g.name)
        axes.append(g)
    if seeds is not None:
        seeds = tuple(float(v) for v in seeds)
        if not seeds or any(not (math.isfinite(v) and v >= 0 and v == int(v)) for v in seeds):
            raise GridError(f"seeds must be whole numbers >= 0, got {list(seeds)}")
        axes.append(Axis(SEED, seeds))
    return Grid(tuple(axes))


def check_gain_fields(grid: Grid, gains_by_controller: dict) -> None:
    """Raise :class:`GridError` if a named gain scaling names a field a controller of the sweep lacks."""
    for a in grid.axes:
        if a.field is None:
            continue
        for name, gains in gains_by_controller.items():
            if a.controllers is not None and name not in a.controllers:
                continue
            fields = [f for f in gains._fields if getattr(gains, f) is not None]  # (None: solved, not a gain)
            if a.field not in fields:
                raise GridError(f"--gain-scales {a.spec!r}: {name} gains have no field {a.field!r} "
                                f"(fields: {', '.join(fields)})")
            if a.field == "load_mass_estimate":
                raise GridError(f"--gain-scales {a.spec!r}: the load-mass estimate is set by --load-estimate")


def gain_multipliers(grid: Grid, controller: str, gains, members: dict) -> dict:
    """Per-field multipliers ``{field: float64 array (n,)}`` for the members of ``controller``
    (fields not scaled are absent)."""
    n = members["member_id"].shape[0]
    out = {}
    for a in grid.axes_for(controller):
        if a.name == GAIN_SCALE:
            fields = scalable_fields(controller)
        elif a.field is not None:
            fields = (a.field,)
        else:
            continue
        for f in fields:
            out[f] = out.get(f, np.ones(n)) * members[a.name]
    return out
