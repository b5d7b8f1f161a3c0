"""The flight's phases, found from the vehicle's motion alone (docs/flight.md, "Phases").

Rule, on the vehicle's smoothed speed at every tick (:class:`~quadload_jax.flight.motion.Motion`):

* ``hold``: the speed stays below :data:`HOLD_SPEED` for at least :data:`HOLD_MIN_S` (the autopilot's
  position hold);
* ``stop``: the :data:`STOP_S` after a hold ends that are not a hold themselves (the dash and the authors'
  NMPC stopping the load: the upstream description gives about 10 s of NMPC after a dash of a few seconds);
* ``transit``: the rest (the flight back to the hold, take-off and landing).

A window's phase is the phase of most of its ticks (:func:`window_phase`).
"""

from __future__ import annotations

import numpy as np

HOLD_SPEED = 0.2  #: m/s
HOLD_MIN_S = 5.0  #: s
STOP_S = 12.0  #: s
PHASES = ("hold", "stop", "transit")
HOLD, STOP, TRANSIT = range(3)


def runs(mask: np.ndarray):
    """``(first, end)`` index pairs of the runs of True in a bool array (end exclusive)."""
    edges = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.where(edges == 1)[0], np.where(edges == -1)[0]))


def tick_phases(speed: np.ndarray, rate: float) -> np.ndarray:
    """The phase index (:data:`PHASES`) of every tick, from the vehicle's speed m/s at each tick (NaN where
    unknown: never a hold), (n,) int."""
    label = np.full(len(speed), TRANSIT, np.int64)
    slow = np.nan_to_num(speed, nan=np.inf) < HOLD_SPEED
    holds = [(a, b) for a, b in runs(slow) if b - a >= HOLD_MIN_S * rate]
    for first, end in holds:
        label[first:end] = HOLD
    stop_ticks = int(round(STOP_S * rate))
    for _, end in holds:
        after = label[end:end + stop_ticks]
        after[after != HOLD] = STOP
    return label


def window_phase(labels: np.ndarray) -> int:
    """The phase of most of a window's ticks (``labels``: their phase indices)."""
    return int(np.argmax(np.bincount(labels, minlength=len(PHASES))))
