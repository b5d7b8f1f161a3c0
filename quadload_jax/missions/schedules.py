"""Load-mass schedules: the load mass as a function of time, and the text form of
``quadload simulate --load-schedule SPEC``.

A schedule (:class:`LoadSchedule`, an array pytree that the rollout takes and a batch can vmap) is the load
mass in kg against time in s, piecewise linear and constant outside its points; the controllers are not told.  Four forms, every
mass in kg, every time in s from the start of the run (spaces are ignored):

``0.3``
    constant 0.3 kg.
``step:0.3@20>0.05``
    0.3 kg until t = 20 s, then 0.05 kg (a drop).  More steps chain: ``step:0.05@10>0.35@40>0.05`` picks
    up 0.3 kg at 10 s and drops it at 40 s.  Read ``M@T>`` as "M until T, then".  Times > 0, increasing.
``ramp:0.4@5>0.2@15``
    0.4 kg until 5 s, linearly down to 0.2 kg at 15 s, then constant (a leaking load).  Read ``M@T`` as
    "M at T"; more points chain: ``ramp:0.4@5>0.2@15>0.2@30>0.1@40``.  Times >= 0, increasing.
``points:0=0.3,20=0.3,20=0.05``
    the general form: ``T=M`` points, linear in between; a repeated time is a step (at most two points
    per time).  Times >= 0, non-decreasing.

Masses must be positive (use 0.005 kg, the paper's stand-in, for "no load": the taut-cable model needs a
mass).  Any other text raises ``ValueError`` with a message that says what is wrong.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..options import finite_number

#: One-line summary for the CLI's --help.
SCHEDULE_HELP = ("load mass against time, the controller not told (overrides --load-mass): 'M' constant kg; "
                 "'step:M0@T1>M1[@T2>M2...]' M0 until T1 s, then M1, ...; 'ramp:M0@T0>M1@T1[>...]' linear "
                 "between the points; 'points:T0=M0,T1=M1,...' (a repeated time is a step)")

_FORMS = "'M', 'step:M0@T1>M1...', 'ramp:M0@T0>M1@T1...' or 'points:T0=M0,T1=M1,...'"


class LoadSchedule(NamedTuple):
    """Load mass as a function of time (the controllers are not told): piecewise linear through
    ``(times[i], masses[i])``, constant before the first and after the last point.  A repeated time makes a
    step (``times = (0, 20, 20, 75)``, ``masses = (0.3, 0.3, 0.05, 0.05)`` drops 0.25 kg at 20 s).  When the
    mass changes, the load's velocity is unchanged (mass leaving or joining with the load's velocity: a
    leak or a drop without impulse).

    Attributes:
      times: (K,) s, non-decreasing.  masses: (K,) kg, > 0.
    """

    times: jnp.ndarray
    masses: jnp.ndarray


def make_load_schedule(times, masses, dtype=None) -> LoadSchedule:
    """Validated :class:`LoadSchedule` (ValueError on unsorted times, non-positive or non-finite masses)."""
    t = np.asarray(times, dtype=float).ravel()
    m = np.asarray(masses, dtype=float).ravel()
    if t.size < 1 or t.shape != m.shape:
        raise ValueError("a load schedule needs matching, non-empty times and masses")
    if not (np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)):
        raise ValueError(f"load schedule times must be finite and non-decreasing, got {t.tolist()}")
    if not (np.all(np.isfinite(m)) and np.all(m > 0)):
        raise ValueError(f"load schedule masses must be positive and finite (kg), got {m.tolist()}")
    if t.size == 1:
        t, m = np.concatenate([t, t]), np.concatenate([m, m])
    return LoadSchedule(jnp.asarray(t, dtype), jnp.asarray(m, dtype))


def load_mass_at(schedule: LoadSchedule, t):
    """Load mass (kg) of ``schedule`` at time ``t`` s."""
    times, masses = schedule.times, schedule.masses
    k = times.shape[0]
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, k - 2)
    t0, t1 = times[i], times[i + 1]
    m0, m1 = masses[i], masses[i + 1]
    w = jnp.clip((t - t0) / jnp.maximum(t1 - t0, 1e-12), 0.0, 1.0)
    m = m0 + w * (m1 - m0)
    return jnp.where(t >= times[-1], masses[-1], jnp.where(t < times[0], masses[0], m))


def _number(text: str, what: str, spec: str) -> float:
    return finite_number(text, f"load schedule {spec!r}: {what}")


def _mass(text: str, spec: str) -> float:
    m = _number(text, "mass", spec)
    if m <= 0:
        raise ValueError(f"load schedule {spec!r}: mass {text!r} must be > 0 kg (use 0.005 kg for 'no load')")
    return m


def _time(text: str, spec: str) -> float:
    t = _number(text, "time", spec)
    if t < 0:
        raise ValueError(f"load schedule {spec!r}: time {text!r} must be >= 0 s")
    return t


def parse_schedule_points(text: str) -> tuple:
    """``(times, masses)`` (two tuples of floats, s and kg) of a schedule spec (see the module docstring).

    Raises:
      ValueError: with a message naming the offending part.
    """
    if not isinstance(text, str):
        raise ValueError(f"load schedule must be a string, got {type(text).__name__}")
    spec = text
    s = "".join(text.split())
    if not s:
        raise ValueError(f"load schedule is empty; give {_FORMS}")
    kind, sep, body = s.partition(":")
    if not sep:
        try:
            float(s)
        except ValueError:
            raise ValueError(f"load schedule {spec!r} is not understood; give {_FORMS}") from None
        m = _mass(s, spec)
        return (0.0,), (m,)
    kind = kind.lower()
    if not body:
        raise ValueError(f"load schedule {spec!r}: nothing after '{kind}:'")
    form = {"step": _step_points, "ramp": _ramp_points, "points": _listed_points}.get(kind)
    if form is None:
        raise ValueError(f"load schedule {spec!r}: unknown form {kind!r}; give {_FORMS}")
    return form(body, spec)


def _step_points(body: str, spec: str) -> tuple:
    """``(times, masses)`` of a ``step:`` schedule's ``body`` (``M0@T1>M1...``; ``spec``: the whole text, for
    the messages)."""
    parts = body.split(">")
    if len(parts) < 2:
        raise ValueError(f"load schedule {spec!r}: a step needs 'M0@T1>M1' (at least one change)")
    masses, change_times = [], []
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if last:
            if "@" in part:
                raise ValueError(f"load schedule {spec!r}: the last mass {part!r} takes no '@time' "
                                 "(it holds to the end)")
            masses.append(_mass(part, spec))
        else:
            m, at, t = part.partition("@")
            if not at or not m or not t:
                raise ValueError(f"load schedule {spec!r}: {part!r} must be 'MASS@TIME' (MASS kg held "
                                 "until TIME s)")
            masses.append(_mass(m, spec))
            change_times.append(_time(t, spec))
    if change_times[0] <= 0:
        raise ValueError(f"load schedule {spec!r}: step times must be > 0 s (a change at 0 is just a "
                         "different constant)")
    if any(b <= a for a, b in zip(change_times, change_times[1:])):
        raise ValueError(f"load schedule {spec!r}: step times must increase, got {change_times}")
    times, ms = [0.0], [masses[0]]
    for t, m_before, m_after in zip(change_times, masses, masses[1:]):
        times += [t, t]
        ms += [m_before, m_after]
    return tuple(times), tuple(ms)


def _ramp_points(body: str, spec: str) -> tuple:
    """``(times, masses)`` of a ``ramp:`` schedule's ``body`` (``M0@T0>M1@T1...``)."""
    parts = body.split(">")
    if len(parts) < 2:
        raise ValueError(f"load schedule {spec!r}: a ramp needs at least two points 'M0@T0>M1@T1'")
    times, ms = [], []
    for part in parts:
        m, at, t = part.partition("@")
        if not at or not m or not t:
            raise ValueError(f"load schedule {spec!r}: ramp point {part!r} must be 'MASS@TIME'")
        ms.append(_mass(m, spec))
        times.append(_time(t, spec))
    if any(b <= a for a, b in zip(times, times[1:])):
        raise ValueError(f"load schedule {spec!r}: ramp times must increase, got {times} "
                         "(use 'step:' or 'points:' for a jump)")
    return tuple(times), tuple(ms)


def _listed_points(body: str, spec: str) -> tuple:
    """``(times, masses)`` of a ``points:`` schedule's ``body`` (``T0=M0,T1=M1,...``)."""
    times, ms = [], []
    for part in body.split(","):
        if not part:
            raise ValueError(f"load schedule {spec!r}: empty point (doubled or trailing ',')")
        t, eq, m = part.partition("=")
        if not eq or not t or not m:
            raise ValueError(f"load schedule {spec!r}: point {part!r} must be 'TIME=MASS'")
        times.append(_time(t, spec))
        ms.append(_mass(m, spec))
    if any(b < a for a, b in zip(times, times[1:])):
        raise ValueError(f"load schedule {spec!r}: point times must not decrease, got {times}")
    if any(a == b == c for a, b, c in zip(times, times[1:], times[2:])):
        raise ValueError(f"load schedule {spec!r}: at most two points may share a time (a step)")
    return tuple(times), tuple(ms)


def parse_load_schedule(text: str, dtype=None):
    """Parse a schedule spec into a :class:`LoadSchedule` (pass it to ``rollout(..., load_schedule=...)``).
    ValueError on invalid text (see the module docstring)."""
    times, masses = parse_schedule_points(text)
    return make_load_schedule(times, masses, dtype=dtype)


def schedule_masses(text: str) -> tuple:
    """The masses (kg) a spec visits, e.g. to check them against what the rotors can lift."""
    return parse_schedule_points(text)[1]


def initial_mass(text: str) -> float:
    """Load mass (kg) at t = 0 under the spec (the mass of the initial hover)."""
    times, masses = parse_schedule_points(text)
    at0 = [m for t, m in zip(times, masses) if t <= 0.0]  # a 'points' step at t = 0 takes its second mass
    return float(at0[-1] if at0 else masses[0])
