"""The measured motion, smoothed and sampled for the physics step (docs/flight.md, "Smoothing").

Each segment of a :class:`~quadload_jax.flight.record.FlightRecord` (the runs between stalls) is smoothed on
its own: every coordinate of the vehicle's position, its ZYX Euler angles (from the quaternion, the yaw
unwrapped) and the load's position is a cubic smoothing spline of its valid rows
(:func:`scipy.interpolate.make_smoothing_spline`, penalty :data:`SMOOTHING` on the record's clock, s), and the
splines and their first two derivatives are sampled on the physics step's stage grid: ``substeps`` RK4 steps
per tick, each with a sample at its start, middle and end, so a segment of m ticks has
``2 substeps m + 1`` samples.  The segments' samples are concatenated (:class:`Motion`); a window indexes
them from its start.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .record import FlightRecord

#: Penalty of the smoothing splines (``lam`` of make_smoothing_spline, record clock in s, positions in m
#: and angles in rad): chosen by the prediction error on the training flights (docs/flight.md).
SMOOTHING = 1e-3
#: RK4 steps per tick of the record (the 30 Hz record: 30 Hz physics, stage samples at 60 Hz; 2 and 4
#: steps change the predictions by less than 4 um, docs/flight.md).
SUBSTEPS = 1


class Motion(NamedTuple):
    """The smoothed record on the stage grid of every segment, concatenated (NumPy, N samples; derivatives
    on the record's clock).

    Attributes:
      vehicle: (3, N, 3): the vehicle's position m, velocity m/s and acceleration m/s^2, world frame.
      euler: (3, N, 3): its ZYX Euler angles (roll, pitch, yaw) rad, their rates rad/s and accelerations.
      load: (2, N, 3): the load's smoothed position m and velocity m/s (for the windows' initial states).
      segment_start: (S,) int: the grid index of each segment's first sample.
      segment_ticks: (S, 2) int: each segment's first and last tick.
      substeps: RK4 steps per tick.
    """

    vehicle: np.ndarray
    euler: np.ndarray
    load: np.ndarray
    segment_start: np.ndarray
    segment_ticks: np.ndarray
    substeps: int

    def grid_index(self, segment: int, tick):
        """The grid index of ``tick`` (int or array) in ``segment``."""
        return self.segment_start[segment] + (np.asarray(tick) - self.segment_ticks[segment, 0]) * 2 * self.substeps


def euler_angles(quat: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw) rad of unit quaternions (x, y, z, w), (n, 3), the yaw unwrapped:
    the body-to-world rotation ``R = Rz(yaw) Ry(pitch) Rx(roll)`` of :func:`quadload_jax.model.plant.rotation_matrix`."""
    x, y, z, w = (quat[:, j] for j in range(4))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.unwrap(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    return np.stack([roll, pitch, yaw], axis=1)


def smoothed(t: np.ndarray, values: np.ndarray, grid: np.ndarray, derivatives: int, lam: float):
    """The smoothing splines of ``values`` (n, k) at times ``t`` (n,) s, and their derivatives up to
    ``derivatives``, at ``grid``: (derivatives + 1, len(grid), k)."""
    from scipy.interpolate import make_smoothing_spline  # (imported where used: every command imports this module)

    out = np.empty((derivatives + 1, len(grid), values.shape[1]))
    for j in range(values.shape[1]):
        spline = make_smoothing_spline(t, values[:, j], lam=lam)
        for order in range(derivatives + 1):
            out[order, :, j] = spline(grid) if order == 0 else spline.derivative(order)(grid)
    return out


def segment_spans(record: FlightRecord, min_ticks: int):
    """``(segment, first tick, last tick, rows)`` of every segment with at least ``min_ticks`` ticks and
    enough valid rows for a spline (``rows``: the row mask)."""
    spans = []
    for s in np.unique(record.segment):
        rows = (record.segment == s) & record.valid
        ticks = record.tick[record.segment == s]
        if ticks[-1] - ticks[0] >= min_ticks and rows.sum() >= 8:
            spans.append((int(s), int(ticks[0]), int(ticks[-1]), rows))
    return spans


def flight_motion(record: FlightRecord, *, min_ticks: int = 1, substeps: int = SUBSTEPS,
                  lam: float = SMOOTHING) -> Motion:
    """The :class:`Motion` of every segment of ``record`` at least ``min_ticks`` ticks long (shorter ones
    are left out: their ``segment_start`` is -1)."""
    n_seg = int(record.segment.max()) + 1
    starts, ticks = -np.ones(n_seg, np.int64), np.zeros((n_seg, 2), np.int64)
    parts = []
    size = 0
    eul = euler_angles(record.vehicle_quat)
    for s, first, last, rows in segment_spans(record, min_ticks):
        grid = (first + np.arange(2 * substeps * (last - first) + 1) / (2.0 * substeps)) / record.rate
        t = record.time[rows]
        parts.append((smoothed(t, record.vehicle_pos[rows], grid, 2, lam),
                      smoothed(t, eul[rows], grid, 2, lam), smoothed(t, record.load_pos[rows], grid, 1, lam)))
        starts[s], ticks[s] = size, (first, last)
        size += len(grid)
    if not parts:
        empty = np.zeros((0, 3))
        return Motion(np.stack([empty] * 3), np.stack([empty] * 3), np.stack([empty] * 2), starts, ticks, substeps)
    vehicle, euler, load = (np.concatenate([p[i] for p in parts], axis=1) for i in range(3))
    return Motion(vehicle, euler, load, starts, ticks, substeps)
