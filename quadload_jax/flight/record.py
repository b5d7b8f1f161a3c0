"""Flight records: read a motion-capture flight of a vehicle carrying a slung load (docs/flight.md, "Formats").

Two formats, told apart by their first line:

* **upstream** (``dataset.csv``, or gzip-compressed ``.csv.gz``): headerless, 24 comma-separated numbers a row,
  one row per tick of a 30 Hz timer (t = row / 30 s).  Read: columns 0-2 the vehicle's position m, 3-6 its
  attitude quaternion (x, y, z, w), 14-16 the load's position m (world frame, z up); the others (camera
  estimate, load attitude, gimbal) are not used.
* **simple CSV**: a header line of 11 names, the first ``t``, then rows ``t, x, y, z, qx, qy, qz, qw`` of the
  vehicle and ``x, y, z`` of the load (s, m; world frame, z up), times ascending on a uniform tick (the median
  step; a longer step is a gap).

Nothing is executed or unpickled: the text is parsed by NumPy (gzip by :mod:`gzip`), at most
:data:`MAX_TEXT_BYTES` of it.  A file that is not such a record raises :class:`FlightError` (one line).

Stale samples and logging stalls (:func:`find_stalls`): a row whose vehicle or load position repeats the
previous row's exactly is *stale* (kept out of every fit and score).  A *stall*: where vehicle and load
together move, from the row before a row to the row after it, :data:`STALL_TICKS` ticks' worth or more beyond
the 2 ticks between them (measured along their local velocity, :func:`local_velocity`, when that is at least
:data:`STALL_MIN_SPEED`), or either moves more than :data:`JUMP_M` in one tick, or the ticks skip.  The record
is split there (before the longer of the two steps) into segments, and nothing (no smoothing spline, no
window) crosses a split.
"""

from __future__ import annotations

import gzip
import io
import os
import warnings
import zlib
from typing import NamedTuple

import numpy as np

#: Tick rate of the upstream format, Hz.
UPSTREAM_RATE = 30.0
UPSTREAM_COLUMNS = 24
SIMPLE_COLUMNS = 11
#: Most bytes of text read from a file (after decompression).
MAX_TEXT_BYTES = 64 * 10**6
#: Fewest rows a record may have.
MIN_ROWS = 30
#: Excess ticks, over the 2 between the rows either side of a row, that make a stall.
STALL_TICKS = 1.5
#: Local speed (vehicle and load together, m/s) below which steps are not judged for stalls.
STALL_MIN_SPEED = 1.0
#: The rows, ticks away on either side, whose quadratic fit gives a row's local velocity.
FIT_ROWS = (2, 3, 4, 5, 6)
#: A step longer than this (m, vehicle or load, in one tick) is a stall whatever the speed.
JUMP_M = 0.5
#: Largest deviation of a quaternion's norm from 1 accepted (the record's, before normalising).
QUAT_NORM_TOLERANCE = 0.05


class FlightError(ValueError):
    """A file that is not a flight record (the command line turns it into one line and exit code 2)."""


class FlightRecord(NamedTuple):
    """A flight (NumPy arrays, n rows).

    Attributes:
      name: what the record is called in reports (its folder and file name).
      tick: (n,) int, the row's tick on the record's clock (ascending).
      rate: ticks per second of the record's clock, Hz.
      vehicle_pos: (n, 3) m world.  vehicle_quat: (n, 4) unit quaternion (x, y, z, w), body to world.
      load_pos: (n, 3) m world (the load marker's origin).
      valid: (n,) bool: False for stale rows.
      segment: (n,) int: the segment (run between stalls or gaps) each row belongs to, from 0.
    """

    name: str
    tick: np.ndarray
    rate: float
    vehicle_pos: np.ndarray
    vehicle_quat: np.ndarray
    load_pos: np.ndarray
    valid: np.ndarray
    segment: np.ndarray

    @property
    def time(self) -> np.ndarray:
        """(n,) s on the record's clock, from 0."""
        return self.tick / self.rate

    def duration(self) -> float:
        """The record's span, s."""
        return float((self.tick[-1] - self.tick[0]) / self.rate)


def record_name(path: str) -> str:
    """``folder/file`` of a path: the flight's name in reports."""
    path = os.path.abspath(path)
    return os.path.join(os.path.basename(os.path.dirname(path)), os.path.basename(path))


def read_text(path: str, limit: int = MAX_TEXT_BYTES) -> str:
    """The text of ``path`` (gzip-decompressed when it starts with gzip's magic bytes), at most ``limit``
    bytes; :class:`FlightError` for a missing, unreadable, oversized or non-text file."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(2)
            fh.seek(0)
            stream = gzip.GzipFile(fileobj=fh) if magic == b"\x1f\x8b" else fh
            data = stream.read(limit + 1)
    except FileNotFoundError:
        raise FlightError(f"flight file {path!r} does not exist") from None
    except IsADirectoryError:
        raise FlightError(f"flight file {path!r} is a directory") from None
    except (OSError, EOFError, zlib.error) as e:
        raise FlightError(f"cannot read flight file {path!r}: {e}") from None
    if len(data) > limit:
        raise FlightError(f"flight file {path!r} holds more than {limit / 1e6:g} MB of text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise FlightError(f"flight file {path!r} is not a text file") from None


def parse_table(text: str, path: str, columns: int, skip: int) -> np.ndarray:
    """The numbers of a comma-separated table of ``columns`` columns (``skip`` header lines), (n, columns)."""
    if not text.strip():
        raise FlightError(f"flight file {path!r} is empty")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a header without rows: "no data", refused below
            table = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=skip, ndmin=2, dtype=float)
    except ValueError as e:
        raise FlightError(f"flight file {path!r} is not a table of {columns} numbers a row: "
                          f"{str(e).splitlines()[0].split(';')[0]}") from None
    if table.shape[0] < MIN_ROWS:
        raise FlightError(f"flight file {path!r} has {table.shape[0]} rows, fewer than {MIN_ROWS}")
    if table.shape[1] != columns:
        raise FlightError(f"flight file {path!r} has {table.shape[1]} columns a row, not {columns}")
    return table


def simple_ticks(t: np.ndarray, path: str):
    """``(tick, rate)`` of a simple CSV's times: the rate is 1 / the median step, each time rounded to its
    tick; :class:`FlightError` unless they ascend by at least half a tick."""
    dt = np.diff(t)
    if not np.all(np.isfinite(t)) or not np.all(dt > 0):
        raise FlightError(f"flight file {path!r}: the times t do not ascend")
    step = float(np.median(dt))
    tick = np.round((t - t[0]) / step).astype(np.int64)
    if not np.all(np.diff(tick) >= 1):
        raise FlightError(f"flight file {path!r}: the times are not on a uniform tick (median step {step:g} s)")
    return tick, 1.0 / step


def read_flight(path: str) -> FlightRecord:
    """The :class:`FlightRecord` of a file of either format (module docstring)."""
    text = read_text(path)
    first = text.lstrip().split("\n", 1)[0]
    head = [c.strip().lower() for c in first.split(",")]
    if head and head[0] == "t":
        if len(head) != SIMPLE_COLUMNS:
            raise FlightError(f"flight file {path!r}: a simple CSV has {SIMPLE_COLUMNS} columns "
                              f"(t, x, y, z, qx, qy, qz, qw, load x, y, z), its header has {len(head)}")
        table = parse_table(text, path, SIMPLE_COLUMNS, 1)
        tick, rate = simple_ticks(table[:, 0], path)
        vp, vq, lp = table[:, 1:4], table[:, 4:8], table[:, 8:11]
    else:
        table = parse_table(text, path, UPSTREAM_COLUMNS, 0)
        tick, rate = np.arange(len(table), dtype=np.int64), UPSTREAM_RATE
        vp, vq, lp = table[:, 0:3], table[:, 3:7], table[:, 14:17]
    return make_record(record_name(path), tick, rate, vp, vq, lp, path)


def make_record(name, tick, rate, vehicle_pos, vehicle_quat, load_pos, where: str = "record") -> FlightRecord:
    """A validated :class:`FlightRecord` (stale rows and stalls found) of arrays of n rows."""
    vp, vq, lp = (np.asarray(a, dtype=float) for a in (vehicle_pos, vehicle_quat, load_pos))
    if not (np.all(np.isfinite(vp)) and np.all(np.isfinite(vq)) and np.all(np.isfinite(lp))):
        raise FlightError(f"flight file {where!r}: a vehicle or load column holds a value that is not finite")
    norm = np.linalg.norm(vq, axis=1)
    if np.any(np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE):
        raise FlightError(f"flight file {where!r}: the vehicle's quaternion columns are not unit quaternions "
                          f"(norm {norm.min():.3g}..{norm.max():.3g})")
    tick = np.asarray(tick, dtype=np.int64)
    valid, breaks = find_stalls(tick, float(rate), vp, lp)
    segment = np.cumsum(breaks).astype(np.int64)
    return FlightRecord(name, tick, float(rate), vp, vq / norm[:, None], lp, valid, segment)


def local_velocity(p: np.ndarray) -> np.ndarray:
    """Each row's velocity, per tick, from a quadratic fit to the rows :data:`FIT_ROWS` ticks away on either
    side (the row and its neighbours left out), (n, k); the ends are edge-padded.  The fit's design is the
    same for every row, so the estimate is one fixed linear filter of the positions."""
    offsets = np.r_[-np.asarray(FIT_ROWS)[::-1], np.asarray(FIT_ROWS)].astype(float)
    design = np.stack([np.ones_like(offsets), offsets, offsets**2], axis=1)
    weights = np.linalg.pinv(design)[1]  # the linear coefficient: velocity per tick
    reach = int(max(FIT_ROWS))
    padded = np.pad(p, ((reach, reach), (0, 0)), mode="edge")
    n = len(p)
    return sum(w * padded[reach + int(o): reach + int(o) + n] for w, o in zip(weights, offsets))


def find_stalls(tick, rate: float, vehicle_pos, load_pos):
    """``(valid, breaks)``, (n,) bool each: the stale rows (False in ``valid``) and the rows that start a new
    segment (a stall, a jump or a gap in the ticks before them; module docstring)."""
    n = len(tick)
    stale = np.zeros(n, bool)
    stale[1:] = (np.all(vehicle_pos[1:] == vehicle_pos[:-1], axis=1) | np.all(load_pos[1:] == load_pos[:-1], axis=1))
    p = np.concatenate([vehicle_pos, load_pos], axis=1)
    u = local_velocity(p)
    uu = np.maximum(np.sum(u * u, axis=1), 1e-300)
    step = np.zeros_like(p)
    step[1:] = np.diff(p, axis=0)
    along = np.sum(step * u, axis=1) / uu  # each row's step (from the row before) in ticks of local motion
    span = np.zeros(n)
    span[1:-1] = along[1:-1] + along[2:]  # row before -> row after: 2 ticks unless a stall lies between
    fast = np.sqrt(uu) * rate >= STALL_MIN_SPEED
    inner = (np.arange(n) >= max(FIT_ROWS)) & (np.arange(n) < n - max(FIT_ROWS))
    flagged = np.where(inner & fast & (span - 2.0 >= STALL_TICKS))[0]
    breaks = np.zeros(n, bool)
    later = flagged + 1
    breaks[np.where(along[later] > along[flagged], later, flagged)] = True
    jump = np.maximum(np.linalg.norm(step[:, :3], axis=1), np.linalg.norm(step[:, 3:], axis=1)) > JUMP_M
    breaks |= jump
    breaks[1:] |= np.diff(tick) > 1
    breaks[0] = False
    return ~stale, breaks
