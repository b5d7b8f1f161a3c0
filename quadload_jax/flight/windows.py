"""Prediction windows over one or more flights (docs/flight.md, "Prediction windows").

A window starts at every :data:`WINDOW_STEP_S` of a flight's clock (from its first tick) where a segment
holds at least its shortest length; it is scored at every tick after its start, for each length (5, 10 and
30 s by default) that fits its segment, against the raw (unsmoothed) load marker positions of valid rows.
One rollout per window covers its longest length; beyond its segment's end the attachment point is held at
the segment's last sample and those ticks are not scored.  The windows of several flights share one grid
(their :class:`~quadload_jax.flight.motion.Motion` concatenated), so one batch covers them all.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import phases
from .motion import SMOOTHING, SUBSTEPS, Motion, flight_motion
from .record import FlightError, FlightRecord

WINDOW_STEP_S = 2.5  #: s between window starts
#: The per-window fields of :class:`Windows`.
PER_WINDOW = ("flight", "start_tick", "start", "stop", "load0", "vehicle", "measured", "scored", "fits", "phase")
DEFAULT_LENGTHS = (5.0, 10.0, 30.0)  #: s


class Windows(NamedTuple):
    """A batch of W windows (NumPy), each scored at n ticks after its start.

    Attributes:
      flight: (W,) int: the window's flight (index into the flights given).
      start_tick: (W,) int: its first tick on its flight's clock.
      start: (W,) int: its first index in the shared grid.  stop: (W,) int: its segment's last grid index.
      load0: (W, 2, 3): the load's smoothed position m and velocity m/s at the start.
      vehicle: (W, n + 1, 3): the vehicle's smoothed position at the start and at each tick (the null model).
      measured: (W, n, 3): the load marker's measured position at each tick after the start.
      scored: (W, n) bool: the tick lies in the window's segment and its row is valid.
      fits: (W, L) bool: length l fits the window's segment.
      phase: (W, L) int: the window's phase (:data:`~quadload_jax.flight.phases.PHASES`) for each length.
      lengths: the window lengths, s.  ticks: (L,) ticks of each length.  rate: ticks per second.
      substeps: RK4 steps per tick.  names: the flights' names.
    """

    flight: np.ndarray
    start_tick: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    load0: np.ndarray
    vehicle: np.ndarray
    measured: np.ndarray
    scored: np.ndarray
    fits: np.ndarray
    phase: np.ndarray
    lengths: tuple
    ticks: tuple
    rate: float
    substeps: int
    names: tuple

    def subset(self, keep) -> "Windows":
        """The windows where ``keep`` (a (W,) bool mask or an index array)."""
        keep = np.asarray(keep)
        return self._replace(**{f: getattr(self, f)[keep] for f in PER_WINDOW})


def flight_phases(record: FlightRecord, motion: Motion) -> np.ndarray:
    """The phase of every tick of ``record`` (from the smoothed vehicle speed where the Motion covers it)."""
    first = int(record.tick[0])
    speed = np.full(int(record.tick[-1]) - first + 1, np.nan)
    for s in np.where(motion.segment_start >= 0)[0]:
        a, b = motion.segment_ticks[s]
        idx = motion.grid_index(s, np.arange(a, b + 1))
        speed[a - first: b - first + 1] = np.linalg.norm(motion.vehicle[1][idx], axis=1)
    return phases.tick_phases(speed, record.rate)


def flight_windows(record: FlightRecord, motion: Motion, lengths, offset: int, flight: int) -> dict:
    """The windows of one flight as a dict of Windows' per-window fields (grid indices from ``offset``)."""
    rate = record.rate
    ticks = [int(round(length * rate)) for length in lengths]
    n = max(ticks)
    labels = flight_phases(record, motion)
    step = int(round(WINDOW_STEP_S * rate))
    first_tick = int(record.tick[0])
    out = {k: [] for k in PER_WINDOW}
    for s in np.where(motion.segment_start >= 0)[0]:
        a, b = (int(v) for v in motion.segment_ticks[s])
        row0 = int(np.searchsorted(record.tick, a))
        for t0 in range(a + (-(a - first_tick)) % step, b - min(ticks) + 1, step):
            j = np.arange(1, n + 1)
            inside = t0 + j <= b
            rows = row0 + np.minimum(t0 + j, b) - a
            g = motion.grid_index(s, np.minimum(t0 + np.arange(n + 1), b))
            out["flight"].append(flight)
            out["start_tick"].append(t0)
            out["start"].append(offset + motion.grid_index(s, t0))
            out["stop"].append(offset + motion.grid_index(s, b))
            out["load0"].append(motion.load[:, motion.grid_index(s, t0)])
            out["vehicle"].append(motion.vehicle[0][g])
            out["measured"].append(record.load_pos[rows])
            out["scored"].append(inside & record.valid[rows])
            out["fits"].append([t0 + m <= b for m in ticks])
            out["phase"].append([phases.window_phase(labels[t0 - first_tick + 1: t0 - first_tick + m + 1])
                                 for m in ticks])
    return out


def build_windows(records, lengths=DEFAULT_LENGTHS, *, substeps: int = SUBSTEPS, lam: float = SMOOTHING):
    """``(windows, vehicle, euler)``: the :class:`Windows` of ``records`` (a sequence of
    :class:`~quadload_jax.flight.record.FlightRecord`, one tick rate) and their shared grid's smoothed vehicle
    arrays (:class:`~quadload_jax.flight.motion.Motion`'s ``vehicle`` and ``euler``, concatenated).
    :class:`~quadload_jax.flight.record.FlightError` when the rates differ or no window fits."""
    rates = {r.rate for r in records}
    if len(rates) != 1:
        raise FlightError(f"the flights have different tick rates ({', '.join(f'{r:g}' for r in sorted(rates))} Hz)")
    rate = rates.pop()
    lengths = tuple(float(x) for x in lengths)
    min_ticks = int(round(min(lengths) * rate))
    parts, vehicles, eulers, offset = [], [], [], 0
    for i, record in enumerate(records):
        motion = flight_motion(record, min_ticks=min_ticks, substeps=substeps, lam=lam)
        parts.append(flight_windows(record, motion, lengths, offset, i))
        vehicles.append(motion.vehicle)
        eulers.append(motion.euler)
        offset += motion.vehicle.shape[1]
    if not any(p["start"] for p in parts):
        raise FlightError(f"no window of {min(lengths):g} s fits between the stalls of "
                          f"{', '.join(r.name for r in records)}")
    fields = {k: np.concatenate([np.asarray(p[k]) for p in parts if p["start"]]) for k in parts[0]}
    windows = Windows(**fields, lengths=lengths, ticks=tuple(int(round(x * rate)) for x in lengths), rate=rate,
                      substeps=substeps, names=tuple(r.name for r in records))
    return windows, np.concatenate(vehicles, axis=1), np.concatenate(eulers, axis=1)
