"""Slung-load scenarios with a ground and a cable that can go slack: pick a load up, set it down, let it go.

World frame z up, the ground is the plane z = 0, SI units.  Every scenario is a mission (a rest-to-rest
profile, :func:`quadload_jax.missions.square.square_mission` with one vertical edge, or the paper's square), an
initial plant state with its :class:`~quadload_jax.model.cable.CableState`, and for ``release`` the time the
cable is detached.  They need a hybrid or elastic cable and the ground
(``PlantModel(cable='hybrid', ground=True)``).

* ``pickup`` (``rate`` m/s, ``height`` m): the load rests on the ground directly below the vehicle, which
  hovers with its centre of gravity ``0.8 L`` above the ground (the cable slack by 0.2 L).  After 1 s the
  vehicle climbs ``height`` at ``rate`` (1 s acceleration and deceleration), then holds for 8 s: the cable
  tautens with a jerk and the load lifts off.
* ``setdown`` (``rate``, ``height``): the vehicle hovers at ``0.8 L + height`` with the load hanging taut,
  then descends ``height`` at ``rate`` and holds at ``0.8 L``: the load touches the ground and the cable
  slackens (the mirror of ``pickup``).
* ``release`` (``time`` s): the paper's square mission with the cable detached at ``time`` (default 20 s):
  the load falls to the ground; the controller is not told.

In ``setdown`` and ``release`` the load starts hanging at rest: on the inextensible (hybrid) cable at the
cable's length, on the elastic one at its static stretch ``m_L g / k`` beyond it
(:func:`~quadload_jax.model.cable.hanging_cable_state`), so the cable holds the load's weight from the first
step and the start rings only as the controller's first command makes it.

Spec strings (the command line's ``--scenario``): ``pickup``, ``pickup:rate=0.5,height=1``,
``setdown:rate=0.3``, ``release:time=20``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from ..model import plant
from ..model.cable import hanging_cable_state, slack_cable_state, taut_cable_state
from .square import square_mission
from ..options import MAX_RUN_TIME, parse_options
from ..model.params import Params

SCENARIOS = ("pickup", "setdown", "release")
_DEFAULTS = {"pickup": {"rate": 0.5, "height": 1.0}, "setdown": {"rate": 0.3, "height": 1.0},
             "release": {"time": 20.0}}
#: Vehicle height above the ground at a pickup's start, in cable lengths (the cable slack by the rest).
PICKUP_HEIGHT = 0.8
_ACCEL_TIME = 1.0  # s, acceleration and deceleration of the vertical profile
_SETTLE = 1.0  # s of hover before the vertical edge
_HOLD = 8.0  # s of hover after it


class Scenario(NamedTuple):
    """A parsed scenario: ``name`` (one of :data:`SCENARIOS`) and its options (rate m/s, height m, time s)."""

    name: str
    options: dict


def parse_scenario(text: str) -> Scenario:
    """``NAME`` or ``NAME:key=value,...`` -> :class:`Scenario` (ValueError, one line, for a bad spec or one
    that lasts more than :data:`~quadload_jax.options.MAX_RUN_TIME`; a release time must also lie inside
    the run, which the command checks)."""
    name, _, body = str(text).strip().partition(":")
    name = name.strip().lower()
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    opts = {**_DEFAULTS[name], **parse_options(body, f"scenario {name}", _DEFAULTS[name],
                                               check=lambda v: v > 0, requirement="must be positive")}
    if name in ("pickup", "setdown") and opts["height"] / opts["rate"] < _ACCEL_TIME:
        raise ValueError(f"scenario {name}: height/rate must be at least {_ACCEL_TIME:g} s (the profile's "
                         f"acceleration time), got {opts['height'] / opts['rate']:g} s")
    span = opts["time"] if name == "release" else profile_duration(opts["height"], opts["rate"])
    if not span <= MAX_RUN_TIME:
        raise ValueError(f"scenario {name}: {'the release time' if name == 'release' else 'the profile'} "
                         f"{span:.3g} s is longer than the {MAX_RUN_TIME:g} s a run may last")
    return Scenario(name, opts)


def profile_duration(height: float, rate: float) -> float:
    """Length of a pickup's or set-down's run, s: the settle hover, the vertical edge (|height| / rate plus
    one acceleration time) and the final hold."""
    return _SETTLE + abs(height) / rate + _ACCEL_TIME + _HOLD


def _vertical_mission(start_z: float, height: float, rate: float, dtype=None):
    """Rest-to-rest vertical edge of ``height`` m (sign: direction) at cruise ``rate`` m/s, after a 1 s hover."""
    cruise = abs(height) / rate - _ACCEL_TIME
    return square_mission(edge_length=abs(height), accel_time=_ACCEL_TIME, cruise_time=cruise, hover_time=_HOLD,
                          start=(0.0, 0.0, start_z), directions=((0.0, 0.0, math.copysign(1.0, height)),),
                          settle_time=_SETTLE, dtype=dtype)


def scenario_setup(scenario: Scenario, params: Params, dtype=None, stiffness=None):
    """``(mission, init_state, init_cable, release_time or None)`` of ``scenario`` for ``params`` (concrete,
    one run): the rollout's ``mission``, ``init_state``, ``init_cable`` and ``release_time`` arguments.
    ``stiffness``: the elastic cable's k, N/m (its hanging load starts at the static stretch); None for the
    hybrid cable (the hanging load at the cable's length)."""
    length = float(params.cable_length)
    o = scenario.options
    if scenario.name == "pickup":
        z0 = PICKUP_HEIGHT * length
        mission = _vertical_mission(z0, o["height"], o["rate"], dtype)
        s0 = plant.hover_state(params, mission.start, dtype=dtype)
        zero = jnp.zeros(3, s0.pos.dtype)
        s0, c0 = slack_cable_state(s0, jnp.zeros(3, s0.pos.dtype), zero)
        return mission, s0, c0, None
    if scenario.name == "setdown":
        mission = _vertical_mission(PICKUP_HEIGHT * length + o["height"], -o["height"], o["rate"], dtype)
    else:
        mission = square_mission(dtype=dtype)
    s0 = plant.hover_state(params, mission.start, dtype=dtype)
    c0 = taut_cable_state(params, s0) if stiffness is None else hanging_cable_state(params, s0, stiffness)
    return mission, s0, c0, (float(o["time"]) if scenario.name == "release" else None)


#: Columns of :func:`scenario_metrics`.
SCENARIO_METRICS = ("peak_tension_n", "peak_impulse_ns", "lift_off_s", "touchdown_s", "peak_swing_deg",
                    "slack_fraction", "load_height_end_m")


def scenario_metrics(log, lift_height: float = 0.01, release_time=None) -> dict:
    """Metrics of one logged run (a :class:`~quadload_jax.simulation.rollout.Log` of NumPy or JAX arrays, no batch axis;
    pure ``jnp``, so it traces under jit and vmaps over a batch of logs; 0-d arrays):

    * ``peak_tension_n``: the largest cable tension, N: of every physics step where the log has
      ``cable_tension_peak`` (a hybrid or elastic cable; a jerk is an impulse and not in it), else of the
      logged samples;
    * ``peak_impulse_ns``: the largest tautening-jerk impulse within one log interval, N s (hybrid cable;
      0 without a ``cable_impulse`` series);
    * ``lift_off_s``: the first time the load is more than ``lift_height`` m above the ground after resting
      on it (z <= 1 mm; nan if it never rested or never lifted);
    * ``touchdown_s``: the first time an airborne load reaches the ground (z <= 1 mm; nan if never);
    * ``peak_swing_deg``: the largest angle of the cable off the downward vertical (from the Cartesian
      load), deg, while the load is attached (samples before ``release_time`` s; None: every sample);
    * ``slack_fraction``: the share of samples with zero logged tension (the hybrid cable logs a log
      interval's jerks as their impulse averaged over the interval, so a load carried by a chatter of
      jerks is not slack);
    * ``load_height_end_m``: the load's height at the end, m.
    """
    t = jnp.asarray(log.t)
    z_l = jnp.asarray(log.load_pos)[:, 2]
    d = jnp.asarray(log.load_pos) - jnp.asarray(log.quad_pos)
    tension = jnp.asarray(log.cable_tension)
    n = t.shape[0]
    idx = jnp.arange(n)
    nan = jnp.asarray(jnp.nan, t.dtype)

    def first(mask):  # index of the first True (n if none)
        return jnp.min(jnp.where(mask, idx, n))

    def time_at(k):
        return jnp.where(k < n, t[jnp.minimum(k, n - 1)], nan)

    on_ground = z_l <= 1e-3
    rest = first(on_ground)
    lift = jnp.where(rest < n, time_at(first((z_l > lift_height) & (idx > rest))), nan)
    air = first(~on_ground)
    touch = jnp.where(air < n, time_at(first(on_ground & (idx > air))), nan)
    swing = jnp.degrees(jnp.arctan2(jnp.hypot(d[:, 0], d[:, 1]), -d[:, 2]))
    if release_time is not None:
        swing = jnp.where(t < release_time, swing, 0.0)
    peak_series = tension if getattr(log, "cable_tension_peak", None) is None else jnp.asarray(log.cable_tension_peak)
    impulse = (jnp.zeros((), t.dtype) if getattr(log, "cable_impulse", None) is None
               else jnp.max(jnp.asarray(log.cable_impulse)))
    return {"peak_tension_n": jnp.max(peak_series), "peak_impulse_ns": impulse,
            "lift_off_s": lift, "touchdown_s": touch, "peak_swing_deg": jnp.max(swing),
            "slack_fraction": jnp.mean((tension <= 0.0).astype(t.dtype)), "load_height_end_m": z_l[-1]}
