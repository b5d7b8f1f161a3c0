"""Mission metrics (the paper's Sec. 4.2 and robust variants; docs/model.md, 'Metrics'), computed from a
:class:`~quadload_jax.simulation.rollout.Log`.

All functions are pure ``jnp`` over one run's log (vmap them for batches).  Episode boundaries come from
the mission's timing and are static (Python floats), see :func:`episodes`.

Definitions implemented (angles in degrees, band +-0.2 deg by default):

* ``e_max_m``: max over t of the horizontal Euclidean error |(x_ref - x, y_ref - y)|; ``e_max_x_m``,
  ``e_max_y_m`` per axis; ``e_max_z_m`` the altitude error (reported apart: it dominates for a controller
  that knows only m_q); ``rms_xy_m`` and ``rms_z_m`` the RMS errors.
* ``phi_max_deg``, ``theta_max_deg``: max |roll|, max |pitch|.
* ``swing_max_deg``: max cable angle off the vertical, asin(sqrt(r^2 + s^2)/L).
* ``t_smax_s`` (the paper's, as we read it): the tilt that drives an axis has two stabilisation episodes per
  edge along that axis, starting when the reference acceleration starts (accel phase) and when the
  deceleration starts (roll: 15, 27.5, 45, 57.5 s; pitch: 0, 12.5, 30, 42.5 s).  An episode lasts until the
  next one of the same angle (or the end).  Its stabilisation time is (first time, after the episode's
  peak |angle|, that |angle| <= band) - (episode start); if the angle never re-enters the band, the episode
  length (censored); 0 if it never leaves the band.  ``t_smax_s`` is the maximum over all episodes of roll
  and pitch (``t_smax_roll_s``/``t_smax_pitch_s`` apart).
* ``t_settle_exit_s`` (conventional): per episode, the last exit from the band minus the episode start.
* ``t_settle_rel_s`` (relative-tilt settling, the one that measures stabilisation on this mission; why:
  docs/model.md, 'Metrics'): the angle is measured relative to the quasi-static tilt the reference demands,
  phi - phi_ref with phi_ref = -atan(a_y,ref / g) and theta - theta_ref with theta_ref = atan(a_x,ref / g)
  (:func:`~quadload_jax.missions.square.quasi_static_tilt`); every change of the reference acceleration
  starts a window that lasts until the next change on the same axis; settling = last time the relative
  angle is outside the band minus the change time (0 if it never leaves); the maximum over windows.
* ``swing_rms_deg``: RMS of the swing angle asin(sqrt(r^2 + s^2)/L).
* ``t_swing_settle_s`` (load-swing settling): the swing is measured relative to the quasi-static swing the
  reference demands, (r, s)_qs = -L a_h / sqrt(g^2 + |a_h|^2) (:func:`~quadload_jax.missions.square.quasi_static_swing`),
  as the angle asin(|(r, s) - (r, s)_qs| / L); every change of the reference acceleration (on either axis)
  starts a window that lasts until the next change; settling = last time the deviation is outside
  ``swing_band_deg`` (default 0.2 deg, static, in :class:`Episodes`) minus the change time (0 if it never
  leaves); the maximum over windows.

Samples before ``Episodes.start`` (the mission's settle hover, :func:`episodes`) count in no metric; the
episode windows of a mission with a settle hover begin after it.  With ``start = 0`` (default) no sample is
masked and the metrics are computed by exactly the operations they were before the option existed.

The swing metrics (``swing_max_deg``, ``swing_rms_deg``, ``t_swing_settle_s``) describe the attached load:
with ``attached_until`` (the release time, s, traced) only the samples before it count in them (a detached
load's "cable" is the line to wherever it fell); None (default): every sample, by the same operations.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..missions.square import (Mission, maneuver_starts, phase_changes, quasi_static_swing,
                      quasi_static_tilt)
from ..missions.library import phase_times, total_duration

METRIC_NAMES = (
    "e_max_m",
    "e_max_x_m",
    "e_max_y_m",
    "e_max_z_m",
    "rms_xy_m",
    "rms_z_m",
    "phi_max_deg",
    "theta_max_deg",
    "swing_max_deg",
    "t_smax_s",
    "t_smax_roll_s",
    "t_smax_pitch_s",
    "t_settle_exit_s",
    "t_settle_rel_s",
    "swing_rms_deg",
    "t_swing_settle_s",
)


class Episodes(NamedTuple):
    """Static windows of the metrics (hashable; a jit static argument).

    Attributes:
      roll, pitch: windows ((start, end) s tuples) of the paper's t_smax / t_settle_exit episodes.
      roll_rel, pitch_rel: windows of t_settle_rel (between consecutive changes of a_y,ref resp. a_x,ref).
      swing: windows of t_swing_settle (between consecutive changes of the reference acceleration, x or y;
        default none).
      start: samples with t < start are ignored by every metric, s (default 0: none).
      swing_band_deg: band of t_swing_settle, deg (default 0.2).
    """

    roll: tuple
    pitch: tuple
    roll_rel: tuple
    pitch_rel: tuple
    swing: tuple = ()
    start: float = 0.0
    swing_band_deg: float = 0.2


def _windows(starts, end):
    starts = [float(s) for s in starts if s < end]
    return tuple((s, starts[i + 1] if i + 1 < len(starts) else end) for i, s in enumerate(starts))


def _union(a, b, tol=1e-9):
    """Sorted union of two time lists, times closer than ``tol`` s merged."""
    out = []
    for x in sorted(float(v) for v in list(a) + list(b)):
        if not out or x - out[-1] > tol:
            out.append(x)
    return out


def episodes(mission: Mission, duration: float | None = None, swing_band_deg: float = 0.2) -> Episodes:
    """Metric windows of ``mission`` (concrete, unbatched values) over ``duration`` s (default: the
    mission's); ``start`` is the mission's settle time (its hover before the first edge).  The square's
    windows start at its edges' phases per axis; a library mission's (:mod:`quadload_jax.missions`) at the
    times its reference changes phase (:func:`~quadload_jax.missions.library.phase_times`), the same for both axes."""
    end = total_duration(mission) if duration is None else float(duration)
    if not isinstance(mission, Mission):  # the library's missions: windows between the reference's phases
        w = _windows(phase_times(mission)[:-1], end)
        return Episodes(roll=w, pitch=w, roll_rel=w, pitch_rel=w, swing=w, start=float(mission.settle_time),
                        swing_band_deg=float(swing_band_deg))
    return Episodes(
        roll=_windows(maneuver_starts(mission, 1), end),
        pitch=_windows(maneuver_starts(mission, 0), end),
        roll_rel=_windows(phase_changes(mission, 1), end),
        pitch_rel=_windows(phase_changes(mission, 0), end),
        swing=_windows(_union(phase_changes(mission, 0), phase_changes(mission, 1)), end),
        start=float(mission.settle_time),
        swing_band_deg=float(swing_band_deg),
    )


def _first_true(mask):
    """(index of the first True, any True) for a 1-D boolean array."""
    return jnp.argmax(mask), jnp.any(mask)


def _paper_time(t, angle_abs, window, band):
    t0, t1 = window
    inside = (t >= t0) & (t < t1)
    masked = jnp.where(inside, angle_abs, -1.0)
    i_peak = jnp.argmax(masked)
    after = inside & (jnp.arange(t.shape[0]) >= i_peak) & (angle_abs <= band)
    i_in, found = _first_true(after)
    never_left = jnp.max(masked) <= band
    return jnp.where(never_left, 0.0, jnp.where(found, t[i_in] - t0, t1 - t0))


def _last_exit_time(t, dev_abs, window, band):
    t0, t1 = window
    outside = (t >= t0) & (t < t1) & (dev_abs > band)
    dt = t[1] - t[0]
    last = jnp.max(jnp.where(outside, t + dt, t0))  # first sample back inside (one sample later)
    return jnp.minimum(last, t1) - t0


def swing_deviation_deg(cable, ref_acc, cable_length, gravity=9.81):
    """Angle between the cable and its quasi-static direction, deg: asin(|(r, s) - (r, s)_qs| / L) with
    (r, s)_qs of :func:`~quadload_jax.missions.square.quasi_static_swing`.  ``cable`` (..., 2) m, ``ref_acc``
    (..., 3) m/s^2 (world); traceable."""
    diff = cable - quasi_static_swing(ref_acc, cable_length, gravity)
    dist = jnp.sqrt(jnp.sum(diff**2, axis=-1))
    return jnp.arcsin(jnp.clip(dist / cable_length, 0.0, 1.0)) * (180.0 / jnp.pi)


def _max_over(values):
    if not values:
        return jnp.asarray(0.0)
    return jnp.max(jnp.stack(values))


def compute_metrics(log, episodes: Episodes, cable_length, gravity=9.81, band_deg: float = 0.2,
                    attached_until=None) -> dict:
    """Metrics of one run (see module docstring).  ``log`` fields have a leading time axis only;
    ``attached_until``: the release time, s (the swing metrics count the samples before it), or None.

    Returns:
      dict name -> scalar array, keys :data:`METRIC_NAMES`.
    """
    t = log.t
    err = log.ref_pos - log.quad_pos
    e_h = jnp.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2)
    deg = 180.0 / jnp.pi
    roll = jnp.abs(log.euler[:, 0]) * deg
    pitch = jnp.abs(log.euler[:, 1]) * deg
    rs = jnp.sqrt(jnp.sum(log.cable**2, axis=-1))
    swing = jnp.arcsin(jnp.clip(rs / cable_length, 0.0, 1.0)) * deg

    t_roll = [_paper_time(t, roll, w, band_deg) for w in episodes.roll]
    t_pitch = [_paper_time(t, pitch, w, band_deg) for w in episodes.pitch]
    t_exit = [_last_exit_time(t, roll, w, band_deg) for w in episodes.roll]
    t_exit += [_last_exit_time(t, pitch, w, band_deg) for w in episodes.pitch]
    tilt_ref = quasi_static_tilt(jnp.asarray(log.ref_acc), gravity)
    roll_dev = jnp.abs(log.euler[:, 0] - tilt_ref[:, 0]) * deg
    pitch_dev = jnp.abs(log.euler[:, 1] - tilt_ref[:, 1]) * deg
    t_rel = [_last_exit_time(t, roll_dev, w, band_deg) for w in episodes.roll_rel]
    t_rel += [_last_exit_time(t, pitch_dev, w, band_deg) for w in episodes.pitch_rel]
    swing_dev = swing_deviation_deg(log.cable, jnp.asarray(log.ref_acc), cable_length, gravity)
    if attached_until is not None:  # (static) a detached load swings in no metric
        swing, swing_dev = _attached(t, attached_until, swing), _attached(t, attached_until, swing_dev)
    t_swing = [_last_exit_time(t, swing_dev, w, episodes.swing_band_deg) for w in episodes.swing]

    if episodes.start > 0.0:  # static: a mission with a settle hover; its samples count nowhere
        valid = t >= episodes.start
        n_valid = jnp.sum(valid.astype(e_h.dtype))
        vmax = lambda x: jnp.max(jnp.where(valid, x, 0.0))  # noqa: E731  (every value is >= 0)
        vmean = lambda x: jnp.sum(jnp.where(valid, x, 0.0)) / n_valid  # noqa: E731
    else:
        vmax, vmean = jnp.max, jnp.mean

    swing_rms = jnp.sqrt(vmean(swing**2))
    if attached_until is not None:
        on = (t >= episodes.start) & (t < attached_until)
        n_on = jnp.maximum(jnp.sum(on.astype(swing.dtype)), 1.0)
        swing_rms = jnp.sqrt(jnp.sum(jnp.where(on, swing**2, 0.0)) / n_on)
    t_smax_roll = _max_over(t_roll)
    t_smax_pitch = _max_over(t_pitch)
    return {
        "e_max_m": vmax(e_h),
        "e_max_x_m": vmax(jnp.abs(err[:, 0])),
        "e_max_y_m": vmax(jnp.abs(err[:, 1])),
        "e_max_z_m": vmax(jnp.abs(err[:, 2])),
        "rms_xy_m": jnp.sqrt(vmean(e_h**2)),
        "rms_z_m": jnp.sqrt(vmean(err[:, 2] ** 2)),
        "phi_max_deg": vmax(roll),
        "theta_max_deg": vmax(pitch),
        "swing_max_deg": vmax(swing),
        "t_smax_s": jnp.maximum(t_smax_roll, t_smax_pitch),
        "t_smax_roll_s": t_smax_roll,
        "t_smax_pitch_s": t_smax_pitch,
        "t_settle_exit_s": _max_over(t_exit),
        "t_settle_rel_s": _max_over(t_rel),
        "swing_rms_deg": swing_rms,
        "t_swing_settle_s": _max_over(t_swing),
    }


def _attached(t, attached_until, value):
    """``value`` (>= 0) where the load is attached (t < attached_until s), else 0."""
    return jnp.where(t < attached_until, value, 0.0)


# ----------------------------------------------------------------------------------------------------------
# Online metrics: the same definitions accumulated sample by sample in the rollout's carry, so that a sweep's
# memory does not grow with the number of time steps.  They see exactly the samples the log would hold, so
# they equal :func:`compute_metrics` of the full log (tested).


class OnlineMetrics(NamedTuple):
    """Accumulators carried through the scan (one run).  Episode arrays have one entry per window."""

    e_max: jnp.ndarray
    e_abs_max: jnp.ndarray  # (3,) max |error| per axis
    sum_eh2: jnp.ndarray
    sum_ez2: jnp.ndarray
    count: jnp.ndarray
    tilt_max: jnp.ndarray  # (2,) max |roll|, |pitch| in deg
    swing_max: jnp.ndarray
    peak: jnp.ndarray  # (n_roll + n_pitch,) running peak |angle| per paper episode
    enter: jnp.ndarray  # time of first in-band sample after the running peak, or -1
    exit: jnp.ndarray  # (n_roll + n_pitch,) end of the last out-of-band sample (last-exit settling)
    exit_rel: jnp.ndarray  # (n_roll_rel + n_pitch_rel,) same for the relative tilt
    sum_swing2: jnp.ndarray  # sum of swing angle^2, deg^2
    exit_swing: jnp.ndarray  # (n_swing,) end of the last sample with swing deviation out of its band
    count_swing: jnp.ndarray  # samples in the swing metrics (the attached ones)


def _episode_arrays(episodes: Episodes):
    paper = episodes.roll + episodes.pitch
    rel = episodes.roll_rel + episodes.pitch_rel
    axis = [0] * len(episodes.roll) + [1] * len(episodes.pitch)
    axis_rel = [0] * len(episodes.roll_rel) + [1] * len(episodes.pitch_rel)
    as_arr = lambda w, i: np.array([x[i] for x in w], dtype=float)  # noqa: E731
    return (as_arr(paper, 0), as_arr(paper, 1), np.array(axis, int),
            as_arr(rel, 0), as_arr(rel, 1), np.array(axis_rel, int))


def online_init(episodes: Episodes, dtype) -> OnlineMetrics:
    """Empty accumulators for ``episodes``."""
    t0, _, _, r0, _, _ = _episode_arrays(episodes)
    z = jnp.zeros((), dtype)
    return OnlineMetrics(
        e_max=z, e_abs_max=jnp.zeros(3, dtype), sum_eh2=z, sum_ez2=z, count=z, tilt_max=jnp.zeros(2, dtype),
        swing_max=z, peak=-jnp.ones(t0.shape, dtype), enter=-jnp.ones(t0.shape, dtype),
        exit=jnp.asarray(t0, dtype), exit_rel=jnp.asarray(r0, dtype), sum_swing2=z,
        exit_swing=jnp.asarray(_swing_arrays(episodes)[0], dtype), count_swing=z,
    )


def _swing_arrays(episodes: Episodes):
    return (np.array([w[0] for w in episodes.swing], dtype=float),
            np.array([w[1] for w in episodes.swing], dtype=float))


def online_update(acc: OnlineMetrics, row, episodes: Episodes, dt_log: float, cable_length, gravity,
                  band_deg: float = 0.2, attached_until=None) -> OnlineMetrics:
    """Fold one logged sample ``row`` (a Log without the time axis) into the accumulators; ``attached_until``
    as :func:`compute_metrics`."""
    t0, t1, axis, r0, r1, axis_rel = _episode_arrays(episodes)
    t = row.t
    err = row.ref_pos - row.quad_pos
    e_h = jnp.sqrt(err[0] ** 2 + err[1] ** 2)
    deg = 180.0 / jnp.pi
    tilt = jnp.abs(row.euler[:2]) * deg
    rs = jnp.sqrt(jnp.sum(row.cable**2))
    swing = jnp.arcsin(jnp.clip(rs / cable_length, 0.0, 1.0)) * deg

    # paper's t_smax: running peak, first in-band sample at or after it
    a = tilt[axis] if axis.size else jnp.zeros((0,), tilt.dtype)
    inside = (t >= t0) & (t < t1)
    new_peak = inside & (a > acc.peak)
    peak = jnp.where(new_peak, a, acc.peak)
    enter = jnp.where(new_peak, -1.0, acc.enter)
    enter = jnp.where(inside & (enter < 0) & (a <= band_deg), t, enter)
    exit_ = jnp.where(inside & (a > band_deg), t + dt_log, acc.exit)

    ref_tilt = quasi_static_tilt(row.ref_acc, gravity)
    dev = jnp.abs(row.euler[:2] - ref_tilt) * deg
    d = dev[axis_rel] if axis_rel.size else jnp.zeros((0,), dev.dtype)
    inside_rel = (t >= r0) & (t < r1)
    exit_rel = jnp.where(inside_rel & (d > band_deg), t + dt_log, acc.exit_rel)

    s0, s1 = _swing_arrays(episodes)
    swing_dev = swing_deviation_deg(row.cable, row.ref_acc, cable_length, gravity)
    inside_swing = (t >= s0) & (t < s1)
    if attached_until is not None:  # (static) a detached load swings in no metric
        swing, swing_dev = _attached(t, attached_until, swing), _attached(t, attached_until, swing_dev)
    exit_swing = jnp.where(inside_swing & (swing_dev > episodes.swing_band_deg), t + dt_log, acc.exit_swing)

    if episodes.start > 0.0:  # static: samples of the settle hover change no accumulator
        valid = t >= episodes.start
        keep = lambda new, old: jnp.where(valid, new, old)  # noqa: E731
    else:
        keep = lambda new, old: new  # noqa: E731
    one = jnp.ones((), acc.count.dtype) if attached_until is None else _attached(t, attached_until, 1.0)
    return OnlineMetrics(
        e_max=keep(jnp.maximum(acc.e_max, e_h), acc.e_max),
        e_abs_max=keep(jnp.maximum(acc.e_abs_max, jnp.abs(err)), acc.e_abs_max),
        sum_eh2=keep(acc.sum_eh2 + e_h**2, acc.sum_eh2), sum_ez2=keep(acc.sum_ez2 + err[2] ** 2, acc.sum_ez2),
        count=keep(acc.count + 1.0, acc.count),
        tilt_max=keep(jnp.maximum(acc.tilt_max, tilt), acc.tilt_max),
        swing_max=keep(jnp.maximum(acc.swing_max, swing), acc.swing_max),
        peak=peak, enter=enter, exit=exit_, exit_rel=exit_rel,
        sum_swing2=keep(acc.sum_swing2 + swing**2, acc.sum_swing2), exit_swing=exit_swing,
        count_swing=keep(acc.count_swing + one, acc.count_swing),
    )


def online_finalize(acc: OnlineMetrics, episodes: Episodes, band_deg: float = 0.2) -> dict:
    """Metrics dict (keys :data:`METRIC_NAMES`) from the accumulators."""
    t0, t1, axis, r0, r1, _ = _episode_arrays(episodes)
    n_roll = len(episodes.roll)
    never_left = acc.peak <= band_deg
    ts = jnp.where(never_left, 0.0, jnp.where(acc.enter >= 0, acc.enter - t0, t1 - t0))
    t_exit = jnp.minimum(acc.exit, t1) - t0
    t_rel = jnp.minimum(acc.exit_rel, r1) - r0
    s0, s1 = _swing_arrays(episodes)
    t_swing = jnp.minimum(acc.exit_swing, s1) - s0
    mx = lambda x: jnp.max(x) if x.shape[0] else jnp.zeros((), acc.e_max.dtype)  # noqa: E731
    t_roll, t_pitch = mx(ts[:n_roll]), mx(ts[n_roll:])
    return {
        "e_max_m": acc.e_max,
        "e_max_x_m": acc.e_abs_max[0],
        "e_max_y_m": acc.e_abs_max[1],
        "e_max_z_m": acc.e_abs_max[2],
        "rms_xy_m": jnp.sqrt(acc.sum_eh2 / acc.count),
        "rms_z_m": jnp.sqrt(acc.sum_ez2 / acc.count),
        "phi_max_deg": acc.tilt_max[0],
        "theta_max_deg": acc.tilt_max[1],
        "swing_max_deg": acc.swing_max,
        "t_smax_s": jnp.maximum(t_roll, t_pitch),
        "t_smax_roll_s": t_roll,
        "t_smax_pitch_s": t_pitch,
        "t_settle_exit_s": mx(t_exit),
        "t_settle_rel_s": mx(t_rel),
        "swing_rms_deg": jnp.sqrt(acc.sum_swing2 / jnp.maximum(acc.count_swing, 1.0)),
        "t_swing_settle_s": mx(t_swing),
    }
