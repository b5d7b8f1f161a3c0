"""Differentiable surrogates of the mission metrics, each beside the true (non-smooth) metric it stands for.

The true metrics (:mod:`quadload_jax.simulation.metrics`) are maxima, argmaxima and first/last crossing times of
logged samples: piecewise constant or kinked in the gains, so their gradient is zero or undefined almost
everywhere.  The surrogates replace every hard operation by a temperature-scaled smooth one and converge
to the true metric as the temperatures go to zero (``tests/test_surrogates.py`` checks that on real logs).

The smooth building blocks (``soft_max``, ``soft_min``, their cumulative versions, ``hinge``,
``indicator``; their bias bounds) are in :mod:`.smooth` and re-exported here.

Surrogates (``T_a`` = ``Temperatures.angle_deg``, ``T_x`` = ``Temperatures.extremum_deg``):

* ``e_max``: ``soft_max`` over the log of the horizontal error ``sqrt(e_x^2 + e_y^2 + eps^2)`` (eps =
  1e-9 m keeps the gradient finite at zero error; it adds at most eps to the value).
* ``t_smax`` (the paper's definition, :func:`quadload_jax.simulation.metrics.compute_metrics`): per episode window
  with samples y_j = |angle_j| (deg) and g_j = y_j - band, the true time is dt * #{j < r} where r is the
  first sample at or after the (first) peak p with g_r <= 0, and 0 if max g <= 0.  Exactly,
  ``j < r  <=>  min_{k <= j} max(g_k, c_k) > 0`` with ``c_k = max_{l > k} y_l - max_{l <= k} y_l``
  (c_k > 0 before the first peak, <= 0 from it on), so the surrogate is

      t = [max_j g_j > 0] * dt * sum_j sigmoid(softmin_{k<=j} softmax(g_k, c_k) / T_a)

  with the prefix/suffix maxima in c soft at ``T_x`` and ``[max g > 0] ~ sigmoid(max g / T_a)``.  The
  maximum over episodes (roll and pitch) is a ``soft_max`` at ``Temperatures.time_s``.
* ``t_settle`` (last exit from the band, used for ``t_settle_rel_s`` on the deviation from the
  quasi-static tilt, and for ``t_settle_exit_s`` on the absolute angle): per window
  ``dt * sum_j sigmoid(softsuffixmax_{k>=j}(g_k) / T_a)`` (the true value counts the samples up to the
  last one outside the band), then a ``soft_max`` over windows.
* tilt penalty: ``(hinge(soft_max_t max(|phi|, |theta|) - 6 deg) / 6 deg)^2`` (0 while the tilt stays
  well within 6 deg; the true value uses relu and the hard max).
* rotor saturation penalty: the commanded rotor thrusts F = ``inputs_to_rotor_forces(controls_cmd)``
  against [0, b w_max^2]: ``sum over the two bounds of (hinge(soft_max_t,i violation) / f_max)^2``
  (true value with relu and the hard max).  Only the logged samples are seen (every ``log_every``
  physics steps), as everything else here.

Window boundaries are static: they come from :func:`quadload_jax.simulation.metrics.episodes` and the static log
sample times ``i * log_every * dt`` (:func:`sample_times`), reproduced with the comparisons that
:mod:`quadload_jax.simulation.metrics` applies to ``log.t`` (``t0 <= t < t1``).  Windows are assumed to start on a
sample (true for the square mission at 10 ms logging); otherwise the offset to the first sample is added.

Which metric to tune: ``docs/autotuning.md`` (and docs/model.md, 'Metrics', for why the paper's
``t_smax`` is the default target on this mission and ``t_settle_rel`` an alternative).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..simulation.metrics import Episodes, episodes as mission_episodes
from ..missions.square import quasi_static_tilt
from ..model.params import SMALL_ANGLE_LIMIT_DEG
from ..model.rotors import inputs_to_rotor_forces
from .smooth import (cum_soft_max, cum_soft_min, hinge, indicator, soft_max, soft_max2,  # noqa: F401  (re-exported)
                     soft_min)

_DEG = 180.0 / math.pi
_EPS_NORM_M = 1e-9  # m, inside sqrt(e_x^2 + e_y^2 + eps^2)
_EPS_ABS_DEG = 1e-6  # deg, inside sqrt(x^2 + eps^2) for |angle|
_NEG_BIG = -1e3  # finite "minus infinity" for empty suffixes (deg; far below any angle)
TILT_LIMIT_DEG = SMALL_ANGLE_LIMIT_DEG  #: the tilt penalty's limit, deg: the small-angle regime


class Temperatures(NamedTuple):
    """Temperatures of the surrogates (static Python floats; smaller = closer to the true metric, rougher).

    Attributes:
      e_max_m: soft max of the horizontal error, m (1e-5: bias <= 1e-5 log n, < 0.1 mm on a 75 s log).
      angle_deg: sigmoid width of the band indicators, deg (0.005 deg; the band is 0.2 deg and the PD's
        overshoot above it ~0.05 deg).
      extremum_deg: soft prefix/suffix extrema inside the settling surrogates, deg (0.001; 0 = hard).
      time_s: soft max over the episode windows, s (0.02: bias <= 0.02 log(#windows) < 0.06 s).
      tilt_deg: tilt penalty (soft max and hinge), deg.
      force_n: rotor saturation penalty (soft max and hinge), N.
    """

    e_max_m: float = 1e-5
    angle_deg: float = 0.005
    extremum_deg: float = 0.001
    time_s: float = 0.02
    tilt_deg: float = 0.05
    force_n: float = 0.01

    def scaled(self, factor: float) -> "Temperatures":
        """All temperatures multiplied by ``factor`` (for convergence studies)."""
        return Temperatures(*(float(v) * factor for v in self))


def _smooth_abs(x, eps):
    return jnp.sqrt(x * x + eps * eps)


# --------------------------------------------------------------------------------------------------
# Static window indices
# --------------------------------------------------------------------------------------------------


class Window(NamedTuple):
    """One episode window on the log: samples ``[i0, i1)``; ``offset`` = t[i0] - t0 (s); ``length`` = t1 - t0."""

    i0: int
    i1: int
    offset: float
    length: float


class SurrogateWindows(NamedTuple):
    """Static (hashable) window indices of :class:`~quadload_jax.simulation.metrics.Episodes` on a log grid.

    ``roll``/``pitch``: the paper's t_smax episodes; ``roll_rel``/``pitch_rel``: the relative-tilt
    windows (every change of the reference acceleration); ``dt``: log sample spacing, s.
    """

    roll: tuple
    pitch: tuple
    roll_rel: tuple
    pitch_rel: tuple
    dt: float


def sample_times(n_log: int, dt: float, log_every: int) -> np.ndarray:
    """Static log sample times, s: ``i * log_every * dt`` (what the rollout writes into ``log.t``)."""
    return (np.arange(n_log) * log_every) * dt


def window_indices(episodes: Episodes, times) -> SurrogateWindows:
    """Map the episode windows (s) onto the sample grid ``times`` (1-D, ascending, NumPy)."""
    times = np.asarray(times, dtype=float)

    def conv(windows):
        out = []
        for t0, t1 in windows:
            i0 = int(np.searchsorted(times, t0, side="left"))
            i1 = int(np.searchsorted(times, t1, side="left"))
            if i1 > i0:
                out.append(Window(i0, i1, float(times[i0] - t0), float(t1 - t0)))
        return tuple(out)

    dt = float(times[1] - times[0]) if times.shape[0] > 1 else 0.0
    return SurrogateWindows(conv(episodes.roll), conv(episodes.pitch), conv(episodes.roll_rel),
                            conv(episodes.pitch_rel), dt)


def windows_for(mission, n_log: int, dt: float, log_every: int, duration: float) -> SurrogateWindows:
    """Convenience: :func:`window_indices` of ``episodes(mission, duration)`` on the rollout's log grid."""
    return window_indices(mission_episodes(mission, duration), sample_times(n_log, dt, log_every))


# --------------------------------------------------------------------------------------------------
# Per-window settling times
# --------------------------------------------------------------------------------------------------


def _gather_windows(signals, wins):
    """Stack the windows ``wins`` = ((channel, Window), ...) of ``signals`` (n_channels, n) into a padded
    (n_windows, L) array (padding ``_NEG_BIG``), with the validity mask and the static offsets/lengths.

    One batched array instead of one small computation per window keeps the compiled program small.
    """
    n_max = max(w.i1 - w.i0 for _, w in wins)
    idx = np.zeros((len(wins), n_max), dtype=np.int32)
    ch = np.zeros((len(wins), n_max), dtype=np.int32)
    mask = np.zeros((len(wins), n_max), dtype=bool)
    for k, (c, w) in enumerate(wins):
        n = w.i1 - w.i0
        idx[k, :n] = np.arange(w.i0, w.i1)
        idx[k, n:] = w.i0
        ch[k] = c
        mask[k, :n] = True
    y = jnp.where(mask, signals[ch, idx], _NEG_BIG)
    offsets = np.asarray([w.offset for _, w in wins])
    lengths = np.asarray([w.length for _, w in wins])
    return y, mask, offsets, lengths


def _paper_times(signals, wins, band, dt, t_a, t_x):
    """Surrogate of the paper's stabilisation time of each window, s, (n_windows,).

    ``signals``: (n_channels, n) |angle| in deg; ``wins``: ((channel, Window), ...).  All temperatures 0
    give the true value (module docstring).
    """
    y, mask, offsets, _ = _gather_windows(signals, wins)
    g = y - band  # padding: far below the band
    pre = jnp.swapaxes(cum_soft_max(jnp.swapaxes(y, 0, 1), t_x), 0, 1)  # max_{l <= k} y_l
    suf = jnp.swapaxes(cum_soft_max(jnp.swapaxes(y, 0, 1), t_x, reverse=True), 0, 1)  # max_{l >= k} y_l
    suf_excl = jnp.concatenate([suf[:, 1:], jnp.full((y.shape[0], 1), _NEG_BIG, y.dtype)], axis=1)
    c = suf_excl - pre
    h = soft_max2(g, c, t_x)
    m = jnp.swapaxes(cum_soft_min(jnp.swapaxes(h, 0, 1), t_x), 0, 1)
    count = jnp.sum(jnp.where(mask, indicator(m, t_a), 0.0), axis=1)
    left = indicator(jnp.max(g, axis=1), t_a)  # 0 if the angle never leaves the band
    # Censored windows (never re-entered) count every sample: dt * n = length (up to the offset).
    return left * (offsets + dt * count)


def _last_exit_times(signals, wins, band, dt, t_a, t_x):
    """Surrogate of the last-exit settling time of each window, s, (n_windows,) (``signals``: deviation
    from the band centre, deg, (n_channels, n))."""
    y, mask, offsets, lengths = _gather_windows(signals, wins)
    g = y - band
    suf = jnp.swapaxes(cum_soft_max(jnp.swapaxes(g, 0, 1), t_x, reverse=True), 0, 1)  # max_{k >= j} g_k
    count = jnp.sum(jnp.where(mask, indicator(suf, t_a), 0.0), axis=1)
    left = indicator(jnp.max(g, axis=1), t_a)
    t = left * offsets + dt * count
    return jnp.minimum(t, lengths) if t_a == 0 else t


def _windows_max(values, t_time, dtype):
    if values is None or values.shape[0] == 0:
        return jnp.zeros((), dtype)
    return soft_max(values, t_time)


def _tagged(channel, wins):
    return tuple((channel, w) for w in wins)


# --------------------------------------------------------------------------------------------------
# Surrogates of the metrics
# --------------------------------------------------------------------------------------------------


def horizontal_error(log):
    """|(x_ref - x, y_ref - y)| per sample, m, with the gradient-safe norm (adds <= 1e-9 m)."""
    err = log.ref_pos - log.quad_pos
    return jnp.sqrt(err[..., 0] ** 2 + err[..., 1] ** 2 + _EPS_NORM_M**2)


def soft_e_max(log, temperature=Temperatures().e_max_m):
    """Soft e_max, m: ``soft_max`` of :func:`horizontal_error` (true: ``metrics`` ``e_max_m``).

    ``e_max <= soft_e_max <= e_max + T log n + 1e-9 m``.
    """
    return soft_max(horizontal_error(log), temperature)


def soft_e_z_max(log, temperature=Temperatures().e_max_m):
    """Soft maximum of the altitude error |z_ref - z|, m (true: ``e_max_z_m``)."""
    ez = log.ref_pos[..., 2] - log.quad_pos[..., 2]
    return soft_max(_smooth_abs(ez, _EPS_NORM_M), temperature)


def soft_t_smax(log, windows: SurrogateWindows, band_deg=0.2, temps: Temperatures = Temperatures()):
    """Soft version of the paper's t_smax, s: ``(t_smax, t_smax_roll, t_smax_pitch)``.

    True metric: ``metrics.compute_metrics(...)['t_smax_s']`` (all temperatures 0 reproduce it).
    """
    ang = _smooth_abs(log.euler[:, :2].T * _DEG, _EPS_ABS_DEG)  # (2, n): roll, pitch
    wins = _tagged(0, windows.roll) + _tagged(1, windows.pitch)
    dtype = ang.dtype
    if not wins:
        z = jnp.zeros((), dtype)
        return z, z, z
    vals = _paper_times(ang, wins, band_deg, windows.dt, temps.angle_deg, temps.extremum_deg)
    n_r = len(windows.roll)
    t_roll = _windows_max(vals[:n_r], temps.time_s, dtype)
    t_pitch = _windows_max(vals[n_r:], temps.time_s, dtype)
    return _windows_max(vals, temps.time_s, dtype), t_roll, t_pitch


def relative_tilt_deg(log, gravity=9.81):
    """(roll, pitch) deviation from the quasi-static tilt the reference demands, deg, (n, 2) (signed)."""
    return (log.euler[:, :2] - quasi_static_tilt(jnp.asarray(log.ref_acc), gravity)) * _DEG


def soft_t_settle_rel(log, windows: SurrogateWindows, band_deg=0.2, gravity=9.81,
                      temps: Temperatures = Temperatures()):
    """Soft relative-tilt settling time, s (true: ``t_settle_rel_s``): last exit of |angle - angle_ref|."""
    dev = _smooth_abs(relative_tilt_deg(log, gravity).T, _EPS_ABS_DEG)  # (2, n)
    wins = _tagged(0, windows.roll_rel) + _tagged(1, windows.pitch_rel)
    if not wins:
        return jnp.zeros((), dev.dtype)
    vals = _last_exit_times(dev, wins, band_deg, windows.dt, temps.angle_deg, temps.extremum_deg)
    return _windows_max(vals, temps.time_s, dev.dtype)


def soft_t_settle_exit(log, windows: SurrogateWindows, band_deg=0.2, temps: Temperatures = Temperatures()):
    """Soft conventional settling time, s (true: ``t_settle_exit_s``): last exit of |angle| per episode."""
    ang = _smooth_abs(log.euler[:, :2].T * _DEG, _EPS_ABS_DEG)
    wins = _tagged(0, windows.roll) + _tagged(1, windows.pitch)
    if not wins:
        return jnp.zeros((), ang.dtype)
    vals = _last_exit_times(ang, wins, band_deg, windows.dt, temps.angle_deg, temps.extremum_deg)
    return _windows_max(vals, temps.time_s, ang.dtype)


def max_tilt_deg(log, temperature=0.0):
    """(Soft) maximum of max(|roll|, |pitch|) over the log, deg."""
    tilt = _smooth_abs(log.euler[:, :2] * _DEG, _EPS_ABS_DEG)
    return soft_max(tilt, temperature)


def tilt_penalty(log, limit_deg=TILT_LIMIT_DEG, temperature=Temperatures().tilt_deg):
    """Smooth penalty for tilt beyond ``limit_deg``: ``(hinge(softmax tilt - limit) / limit)^2``.

    True counterpart: :func:`true_tilt_excess` (``temperature = 0``).  About 0 (< 1e-30) while the tilt
    stays a few temperatures below the limit.
    """
    excess = max_tilt_deg(log, temperature) - limit_deg
    return (hinge(excess, temperature) / limit_deg) ** 2


def true_tilt_excess(log, limit_deg=TILT_LIMIT_DEG):
    """``(relu(max tilt - limit) / limit)^2`` with the hard max: the tilt penalty at T = 0."""
    return tilt_penalty(log, limit_deg, 0.0)


def rotor_forces_cmd(log, params):
    """Commanded rotor thrusts, N, (n, 4): ``inputs_to_rotor_forces(params, log.controls_cmd)``."""
    return inputs_to_rotor_forces(params, log.controls_cmd)


def saturation_penalty(log, params, temperature=Temperatures().force_n):
    """Smooth penalty for commanded rotor thrusts outside [0, b w_max^2] (logged samples).

    ``sum_{bound} (hinge(soft_max over samples and rotors of the violation) / f_max)^2``, violation
    ``F - f_max`` (upper) and ``-F`` (lower); f_max = b w_max^2 (per rotor).  With no speed limit
    (w_max = inf) only the lower bound counts, normalised by the hover thrust of the vehicle per rotor.
    True counterpart (T = 0): :func:`true_saturation_excess`; 0 exactly when no logged command saturates.
    """
    forces = rotor_forces_cmd(log, params)
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    finite = jnp.isfinite(f_max)
    f_ref = jnp.where(finite, f_max, params.quad_mass * params.gravity / 4.0)
    f_cap = jnp.where(finite, f_max, jnp.max(forces) + 1.0)  # no upper bound: never violated
    over = soft_max(forces - f_cap, temperature)
    under = soft_max(-forces, temperature)
    return (hinge(over, temperature) / f_ref) ** 2 + (hinge(under, temperature) / f_ref) ** 2


def true_saturation_excess(log, params):
    """:func:`saturation_penalty` at T = 0 (hard max, relu): 0 iff no logged command leaves the limits."""
    return saturation_penalty(log, params, 0.0)


def saturated_fraction(log, params):
    """Fraction of logged samples whose commanded rotor thrusts leave [0, b w_max^2] (true, not smooth)."""
    forces = rotor_forces_cmd(log, params)
    f_max = params.thrust_coeff * params.rotor_speed_max**2
    bad = jnp.any((forces < 0.0) | (forces > f_max), axis=-1)
    return jnp.mean(bad.astype(forces.dtype))


#: Names returned by :func:`surrogate_metrics` (and by :func:`true_counterparts`).
SURROGATE_NAMES = ("e_max", "e_z_max", "t_smax", "t_settle_rel", "t_settle_exit", "tilt_penalty",
                   "saturation_penalty")


def surrogate_metrics(log, windows: SurrogateWindows, params, band_deg=0.2,
                      temps: Temperatures = Temperatures()) -> dict:
    """All surrogates of one run's log, dict name -> scalar (keys :data:`SURROGATE_NAMES`).

    Units: e_max, e_z_max in m; t_smax, t_settle_rel, t_settle_exit in s; penalties dimensionless.
    """
    return {
        "e_max": soft_e_max(log, temps.e_max_m),
        "e_z_max": soft_e_z_max(log, temps.e_max_m),
        "t_smax": soft_t_smax(log, windows, band_deg, temps)[0],
        "t_settle_rel": soft_t_settle_rel(log, windows, band_deg, params.gravity, temps),
        "t_settle_exit": soft_t_settle_exit(log, windows, band_deg, temps),
        "tilt_penalty": tilt_penalty(log, TILT_LIMIT_DEG, temps.tilt_deg),
        "saturation_penalty": saturation_penalty(log, params, temps.force_n),
    }


def true_counterparts(log, windows: SurrogateWindows, params, band_deg=0.2) -> dict:
    """The surrogates at zero temperature (hard max, step indicators): what each one converges to.

    For the settling times these equal :func:`quadload_jax.simulation.metrics.compute_metrics`' values when the
    windows start on samples (tests check it against the true metrics themselves).
    """
    return surrogate_metrics(log, windows, params, band_deg, Temperatures(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
