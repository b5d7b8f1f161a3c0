"""Mission spec strings (the command line's ``--mission``) and mission CSV files, read into the missions of
:mod:`quadload_jax.missions` (world frame z up, SI units; yaw given in degrees on the command line)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from .heading import sampled_heading
from .library import Sampled, orbit, polynomial_mission, total_duration
from ..options import MAX_FILE_BYTES, MAX_RUN_TIME, MAX_WAYPOINTS, MIN_TIME_SPACING, parse_options, read_limited

MISSION_HELP = ("square (the paper's), circle[:radius=1,period=8,laps=2,ramp=P], lemniscate[:size=1,period=8,"
                "laps=2,ramp=P], climb[:height=1,speed=0.5] (negative height: a descent), waypoints:FILE[,speed=1] "
                "(CSV x,y,z[,t] -> minimum snap; or t,x,y,z,vx,vy,vz,ax,ay,az -> sampled); all take yaw=DEG, "
                "hover=S; circle, lemniscate and waypoints also yaw=heading (the yaw follows the direction of "
                f"the horizontal reference velocity, held at rest); limits: at most {MAX_RUN_TIME:g} s in all, "
                f"a file of at most {MAX_FILE_BYTES / 1e6:g} MB, {MAX_WAYPOINTS} minimum-snap waypoints, times "
                f"at least {MIN_TIME_SPACING:g} s apart")

_ORBIT_OPTS = {"circle": {"radius": 1.0, "period": 8.0, "laps": 2.0, "ramp": None},
               "lemniscate": {"size": 1.0, "period": 8.0, "laps": 2.0, "ramp": None}}
_COMMON = {"yaw": 0.0, "hover": 10.0}


def _options(name: str, body: str, allowed: dict, heading: bool = False) -> dict:
    """``key=value`` options of a spec over ``allowed`` (their defaults); numbers, and ``yaw=heading`` where
    ``heading``."""
    given = parse_options(body, f"mission {name}", allowed, words={"yaw": ("heading",)})
    if given.get("yaw") == "heading" and not heading:
        raise ValueError(f"mission {name}: yaw=heading needs horizontal motion (use yaw=DEG)")
    return {**allowed, **given}


def read_mission_csv(path: str, speed: float = 1.0, yaw: float | str = 0.0, settle_time: float = 0.0,
                     hover_time: float = 10.0, dtype=None):
    """A mission from a CSV file with a header: ``x,y,z`` waypoints (m; optional ``t``, the time at each
    waypoint, s, ascending from 0) -> the minimum-snap :class:`Polynomial`; ``t,x,y,z,vx,vy,vz,ax,ay,az``
    (optional ``yaw`` rad) samples -> :class:`Sampled`.  ``yaw``: rad (a sampled file's column wins), or
    ``'heading'`` (:mod:`quadload_jax.heading`; the file's column is then ignored).  ValueError (one line)
    for an unreadable file or one over :data:`~quadload_jax.options.MAX_FILE_BYTES` (checked before it is
    read), missing columns, non-numbers, times that do not ascend by at least
    :data:`~quadload_jax.options.MIN_TIME_SPACING` in ``dtype``, more than
    :data:`~quadload_jax.options.MAX_WAYPOINTS` waypoints, or ``yaw='heading'`` on a path without
    horizontal motion."""
    import csv
    import io

    data = read_limited(path, "waypoints file")
    try:
        rows = list(csv.DictReader(io.StringIO(data.decode("utf-8"), newline="")))
    except (UnicodeDecodeError, csv.Error) as e:
        raise ValueError(f"waypoints file {path!r} is not a CSV text file: {e}") from None
    if not rows:
        raise ValueError(f"waypoints file {path!r} has no rows")
    cols = {c.strip() for c in rows[0] if c is not None}

    def column(name):
        try:
            return np.array([float(r[name]) for r in rows])
        except (TypeError, ValueError, KeyError):
            raise ValueError(f"waypoints file {path!r}: column {name!r} must hold numbers in every row") from None

    for c in ("x", "y", "z"):
        if c not in cols:
            raise ValueError(f"waypoints file {path!r} needs columns x, y, z (got {', '.join(sorted(cols))})")
    pos = np.stack([column(c) for c in ("x", "y", "z")], axis=1)
    if not np.all(np.isfinite(pos)):
        raise ValueError(f"waypoints file {path!r}: positions must be finite")
    t = column("t") if "t" in cols else None
    if t is not None and (not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0) or t[0] != 0.0):
        raise ValueError(f"waypoints file {path!r}: t must start at 0 and increase strictly")
    if t is not None and t.size > 1:  # as the run holds them: close times in float32 would be one
        step = float(np.min(np.diff(np.asarray(jnp.asarray(t, dtype=dtype), float))))
        if not step >= MIN_TIME_SPACING:
            raise ValueError(f"waypoints file {path!r}: times {step:.3g} s apart in the run's precision; they "
                             f"must be at least {MIN_TIME_SPACING:g} s apart")
    sampled = {"vx", "vy", "vz", "ax", "ay", "az"} <= cols
    f = lambda v: jnp.asarray(v, dtype=dtype)  # noqa: E731
    if sampled:
        if t is None:
            raise ValueError(f"waypoints file {path!r}: a sampled trajectory needs a t column")
        vel = np.stack([column(c) for c in ("vx", "vy", "vz")], axis=1)
        acc = np.stack([column(c) for c in ("ax", "ay", "az")], axis=1)
        heading = isinstance(yaw, str)
        if heading and yaw.strip().lower() != "heading":
            raise ValueError(f"yaw must be an angle (rad) or 'heading', got {yaw!r}")
        yaws = column("yaw") if "yaw" in cols and not heading else np.full(t.size, 0.0 if heading else float(yaw))
        if not (np.all(np.isfinite(vel)) and np.all(np.isfinite(acc)) and np.all(np.isfinite(yaws))):
            raise ValueError(f"waypoints file {path!r}: velocities, accelerations and yaw must be finite")
        if heading:
            try:
                yaws = sampled_heading(t, vel, dtype=dtype)
            except ValueError as e:
                raise ValueError(f"waypoints file {path!r}: {e}") from None
        return Sampled(f(t), f(pos), f(vel), f(acc), yaws if heading else f(yaws), f(settle_time))
    if pos.shape[0] < 2:
        raise ValueError(f"waypoints file {path!r} needs at least two waypoints")
    if pos.shape[0] > MAX_WAYPOINTS:
        raise ValueError(f"waypoints file {path!r} has {pos.shape[0]} waypoints, more than the {MAX_WAYPOINTS} "
                         "a minimum-snap path may have (give a sampled trajectory, t,x,y,z,vx,..., instead)")
    try:
        return polynomial_mission(pos, None if t is None else np.diff(t), speed=speed, yaw=yaw,
                                  settle_time=settle_time, hover_time=hover_time, dtype=dtype)
    except ValueError as e:
        raise ValueError(f"waypoints file {path!r}: {e}") from None


def parse_mission(text: str, start=(0.0, 0.0, 1.5), settle_time: float = 0.0, dtype=None):
    """A mission from its spec (:data:`MISSION_HELP`); ``square`` returns None (the caller's square, built
    with its own options).  ValueError, one line, for an unknown name, a bad option, a bad file or a mission
    longer than :data:`~quadload_jax.options.MAX_RUN_TIME` with its hovers."""
    mission = _parse_mission(text, start, settle_time, dtype)
    if mission is not None and not total_duration(mission) <= MAX_RUN_TIME:
        raise ValueError(f"the mission lasts {total_duration(mission):.3g} s with its hovers, more than the "
                         f"{MAX_RUN_TIME:g} s a run may last (fewer laps, a shorter path or a higher speed)")
    return mission


def _parse_mission(text: str, start, settle_time: float, dtype):
    name, _, body = str(text).strip().partition(":")
    name = name.strip().lower()
    if name not in ("square", "circle", "lemniscate", "climb", "waypoints"):
        raise ValueError(f"unknown mission {name!r}; choose from square, circle, lemniscate, climb, waypoints")
    if name == "square":
        if body.strip():
            raise ValueError("mission square takes no options (use --edge-length)")
        return None
    if name in _ORBIT_OPTS:
        o = _options(name, body, {**_ORBIT_OPTS[name], **_COMMON}, heading=True)
        size = o["radius"] if name == "circle" else o["size"]
        return orbit(name, size=size, period=o["period"], laps=o["laps"], ramp_time=o["ramp"], start=start,
                     yaw=_yaw(o["yaw"]), settle_time=settle_time, hover_time=o["hover"], dtype=dtype)
    if name == "climb":
        o = _options(name, body, {"height": 1.0, "speed": 0.5, **_COMMON})
        if o["height"] == 0:
            raise ValueError("mission climb: height must be non-zero (negative: a descent)")
        if not o["speed"] > 0:
            raise ValueError(f"mission climb: speed must be positive, got {o['speed']}")
        p0 = np.asarray(start, float)
        return polynomial_mission(np.stack([p0, p0 + [0.0, 0.0, o["height"]]]), speed=o["speed"],
                                  yaw=math.radians(o["yaw"]), settle_time=settle_time, hover_time=o["hover"],
                                  dtype=dtype)
    path, _, rest = body.partition(",")
    if not path.strip():
        raise ValueError("mission waypoints needs a file: waypoints:FILE[,speed=1]")
    o = _options(name, rest, {"speed": 1.0, **_COMMON}, heading=True)
    if not o["speed"] > 0:
        raise ValueError(f"mission waypoints: speed must be positive, got {o['speed']}")
    return read_mission_csv(path.strip(), speed=o["speed"], yaw=_yaw(o["yaw"]), settle_time=settle_time,
                            hover_time=o["hover"], dtype=dtype)


def _yaw(value):
    """An option's yaw: degrees -> rad, ``'heading'`` kept."""
    return value if isinstance(value, str) else math.radians(value)
