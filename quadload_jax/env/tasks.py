"""The environments' tasks (missions and starts) and their parameters, :class:`EnvParams`.

World frame z up, SI units.  Tasks (:data:`TASKS`):

* ``"paper-square"``: the paper's 75 s square (:func:`quadload_jax.missions.square.square_mission`), from hover
  at its start.
* ``"lemniscate"``: one lap of a figure-8 of half-width 1 m and period 10 s, with 10 s of rate ramps and 5 s of
  hover (:func:`quadload_jax.missions.library.orbit`; 35 s).
* ``"pickup"``: the load rests on the ground below the vehicle, which climbs 1 m at 0.5 m/s and holds
  (:func:`quadload_jax.missions.load_handling.scenario_setup`'s ``pickup``, 12 s; a hybrid cable and the
  ground, as ``quadload simulate --scenario pickup --cable hybrid``).
* ``"hover"``: hold the hover point (0, 0, 1.5) m for 5 s from a start up to 0.3 m off it per axis: a short,
  easy first task.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..controllers.pd import pd_gains
from ..missions.library import orbit
from ..missions.load_handling import parse_scenario, scenario_setup
from ..missions.square import square_mission
from .inner import InnerGains

TASKS = ("paper-square", "lemniscate", "pickup", "hover")

#: The parameters that are ranges ``(low, high)`` of a uniform draw per episode (:mod:`quadload_jax.env.randomise`).
RANGES = ("load_mass", "cable_length", "thrust_scale", "motor_tau")


class EnvParams(NamedTuple):
    """An environment's parameters: a pytree of arrays (batch it, sweep it; the static choices are the
    :class:`~quadload_jax.env.core.Environment`'s attributes).

    The plant drawn per episode (uniform in each range, :func:`quadload_jax.env.randomise.draw_params`):
      load_mass: (2,) kg.  cable_length: (2,) m.  thrust_scale: (2,), the rotors' maximum thrust as a multiple
      of the preset's.  motor_tau: (2,) s, the motor time constant (with the preset's motor dynamics only).
      init_offset: () m, the start's offset from the mission's start, uniform in [-init_offset, init_offset]
      per axis.
    The action's scaling and the inner loop (:class:`~quadload_jax.env.inner.InnerGains`): thrust_ref N,
      thrust_range, tilt_max rad, yaw_max rad, rate_max rad/s, kp_att (3,) 1/s^2, kd_att (3,) 1/s, k_rate (3,) 1/s.
    The reward per step, ``w_track exp(-|e| / track_scale) - w_swing swing - w_effort mean(a^2)
      - term_penalty [terminated]`` (|e| m, swing rad): w_track, track_scale m, w_swing 1/rad, w_effort,
      term_penalty; and max_error m, the distance to the reference that ends an episode (inf: none).
    """

    load_mass: jnp.ndarray
    cable_length: jnp.ndarray
    thrust_scale: jnp.ndarray
    motor_tau: jnp.ndarray
    init_offset: jnp.ndarray
    thrust_ref: jnp.ndarray
    thrust_range: jnp.ndarray
    tilt_max: jnp.ndarray
    yaw_max: jnp.ndarray
    rate_max: jnp.ndarray
    kp_att: jnp.ndarray
    kd_att: jnp.ndarray
    k_rate: jnp.ndarray
    w_track: jnp.ndarray
    track_scale: jnp.ndarray
    w_swing: jnp.ndarray
    w_effort: jnp.ndarray
    term_penalty: jnp.ndarray
    max_error: jnp.ndarray


def task_mission(name: str, base_params, dtype=None):
    """The mission of task ``name`` for the nominal plant ``base_params`` (concrete)."""
    if name == "paper-square":
        return square_mission(dtype=dtype)
    if name == "lemniscate":
        return orbit("lemniscate", size=1.0, period=10.0, laps=1.0, hover_time=5.0, dtype=dtype)
    if name == "pickup":
        return scenario_setup(parse_scenario("pickup"), base_params, dtype)[0]
    if name == "hover":
        return square_mission(edge_length=0.0, accel_time=1.0, cruise_time=0.0, hover_time=3.0,
                              directions=((1.0, 0.0, 0.0),), dtype=dtype)
    raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")


def default_values(name: str, motor_tau: float, load_scale: float = 1.0, cable_scale: float = 1.0) -> dict:
    """The defaults of task ``name``'s :class:`EnvParams` (Python numbers) for the preset's motor time constant
    ``motor_tau`` s (``thrust_ref`` None: :func:`env_params` derives it).  The load-mass range (0.05-0.5 kg) and
    the cable-length range (0.4-0.6 m; the pickup's 0.45-0.6 m) are those of the paper's vehicle, whose default
    load is 0.3 kg on 0.5 m; another vehicle's are scaled by its default load over 0.3 kg (``load_scale``) and
    its default cable over 0.5 m (``cable_scale``, :mod:`quadload_jax.model.vehicles`)."""
    gains = pd_gains()
    load = (0.05 * load_scale, 0.5 * load_scale)
    cable = (0.45, 0.6) if name == "pickup" else (0.4, 0.6)
    return dict(
        load_mass=load, cable_length=(cable[0] * cable_scale, cable[1] * cable_scale), thrust_scale=(0.95, 1.05),
        motor_tau=(0.67 * motor_tau, 1.33 * motor_tau), init_offset=0.3 if name == "hover" else 0.0,
        thrust_ref=None, thrust_range=0.5, tilt_max=float(gains.tilt_limit), yaw_max=math.pi, rate_max=4.0,
        kp_att=tuple(np.asarray(gains.kp_att).tolist()), kd_att=tuple(np.asarray(gains.kd_att).tolist()),
        k_rate=tuple(np.asarray(gains.kd_att).tolist()),
        w_track=1.0, track_scale=0.2, w_swing=0.5, w_effort=0.05, term_penalty=10.0, max_error=3.0)


def _range(name: str, value) -> tuple:
    lo, hi = (value, value) if np.ndim(value) == 0 else tuple(value)
    lo, hi = float(lo), float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must be a number or a range (low, high) of finite numbers, low <= high, "
                         f"got {value!r}")
    floor_ok = lo >= 0 if name == "motor_tau" else lo > 0
    if not floor_ok:
        raise ValueError(f"{name}: the range must lie {'>= 0' if name == 'motor_tau' else 'above 0'}, got {value!r}")
    return lo, hi


def env_params(name: str, base_params, preset_motor_tau: float, dtype=None, /, *, load_scale: float = 1.0,
               cable_scale: float = 1.0, **overrides) -> EnvParams:
    """Task ``name``'s :class:`EnvParams` for the nominal plant ``base_params`` and the preset's motor time constant
    ``preset_motor_tau`` s: its defaults (:func:`default_values`, with the vehicle's ``load_scale`` and
    ``cable_scale``) with ``overrides`` (fields by
    name; a range as ``(low, high)`` or one number).  ``thrust_ref`` defaults to the hover thrust of the
    nominal vehicle with the middle of the load-mass range, (m_q + mean load) g.  ValueError for an unknown
    field or a value out of its domain (the flyability of the ranges is checked by
    :func:`quadload_jax.env.randomise.check_flyable`)."""
    values = default_values(name, preset_motor_tau, load_scale, cable_scale)
    unknown = set(overrides) - set(values)
    if unknown:
        raise ValueError(f"unknown environment parameter(s) {sorted(unknown)}; known: {', '.join(EnvParams._fields)}")
    values.update(overrides)
    out = {}
    for field in EnvParams._fields:
        v = values[field]
        if field in RANGES:
            out[field] = _range(field, v)
            continue
        if field == "thrust_ref" and v is None:
            v = (float(base_params.quad_mass) + float(np.mean(out["load_mass"]))) * float(base_params.gravity)
        arr = np.asarray(v, float)
        if arr.shape != ((3,) if field in ("kp_att", "kd_att", "k_rate") else ()):
            raise ValueError(f"{field}: wrong shape {arr.shape}")
        positive = field in ("track_scale", "thrust_ref", "max_error")
        finite = np.all(np.isfinite(arr)) or (field == "max_error" and arr == np.inf)
        if not (finite and np.all(arr > 0 if positive else arr >= 0)):
            raise ValueError(f"{field} must be {'> 0' if positive else '>= 0'} and finite"
                             f"{' (or inf)' if field == 'max_error' else ''}, got {v!r}")
        out[field] = arr
    return EnvParams(**{k: jnp.asarray(v, dtype=dtype) for k, v in out.items()})


def inner_gains(p: EnvParams) -> InnerGains:
    """The :class:`~quadload_jax.env.inner.InnerGains` of an environment's parameters."""
    return InnerGains(p.thrust_ref, p.thrust_range, p.tilt_max, p.yaw_max, p.rate_max, p.kp_att, p.kd_att, p.k_rate)
