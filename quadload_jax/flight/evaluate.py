"""Judging a model on prediction windows: the 3-D load error and the swing-angle error per window, and their
summaries per window length and per phase (docs/flight.md, "Metrics").

Per window and length: ``rms_m`` and ``max_m``, the RMS and the largest distance between the predicted and the
measured load marker over the scored ticks; ``swing_rms_deg``, the RMS angle between the predicted and the
measured direction from the vehicle's (smoothed) motion-capture origin to the load marker.  Per length, over
the windows that fit it: ``median_rms_m``, ``p90_rms_m`` (90th percentile), ``median_max_m`` and
``swing_rms_deg`` (the median of the windows' swing RMS), and ``windows`` (their count).

Models: ``fitted`` or ``nominal`` (:func:`predict`: the prescribed-motion rollout with those
:class:`~quadload_jax.flight.rollout.FlightParams`) and ``null`` (:func:`null_prediction`: the load frozen
at its initial offset from the vehicle).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import phases
from .rollout import FlightParams, Grid, batch_prediction, make_grid
from .windows import Windows

SUMMARY_FIELDS = ("median_rms_m", "p90_rms_m", "median_max_m", "swing_rms_deg", "windows")


class Batch(NamedTuple):
    """What a batch of windows is predicted from, as JAX arrays: the shared :class:`Grid` and the windows'
    ``start``, ``stop`` (W,) int and ``load0`` (W, 2, 3)."""

    grid: Grid
    start: jnp.ndarray
    stop: jnp.ndarray
    load0: jnp.ndarray


def make_batch(windows: Windows, vehicle, euler, dtype=None) -> Batch:
    """The :class:`Batch` of :func:`~quadload_jax.flight.windows.build_windows`'s output."""
    return Batch(make_grid(vehicle, euler, dtype), jnp.asarray(windows.start), jnp.asarray(windows.stop),
                 jnp.asarray(windows.load0, dtype))


@functools.partial(jax.jit, static_argnames=("n_ticks", "substeps", "rate"))
def predict_batch(rig, fp: FlightParams, batch: Batch, scales, *, n_ticks: int, substeps: int, rate: float):
    """Jitted :func:`~quadload_jax.flight.rollout.batch_prediction` of a :class:`Batch`: ``(positions (W, n, 3),
    smallest tensions (W,))``; ``scales`` (W,) the windows' time scales."""
    return batch_prediction(rig, fp, batch.grid, batch.start, batch.stop, scales, batch.load0, n_ticks=n_ticks,
                            substeps=substeps, rate=rate)


def predict(rig, fp: FlightParams, batch: Batch, windows: Windows, scales=None):
    """The predicted load positions (W, n, 3) m (NumPy) and the smallest tension of each window (W,) N;
    ``scales``: (W,) time scales (None: ``fp.time_scale`` for every window)."""
    if scales is None:
        scales = jnp.broadcast_to(fp.time_scale, batch.start.shape)
    pos, t_min = predict_batch(rig, fp, batch, scales, n_ticks=max(windows.ticks), substeps=windows.substeps,
                               rate=windows.rate)
    return np.asarray(pos), np.asarray(t_min)


def null_prediction(windows: Windows) -> np.ndarray:
    """The null model's load positions (W, n, 3): the vehicle's smoothed path plus the load's initial offset."""
    offset0 = windows.load0[:, 0] - windows.vehicle[:, 0]
    return windows.vehicle[:, 1:] + offset0[:, None, :]


def swing_error_deg(windows: Windows, predicted: np.ndarray) -> np.ndarray:
    """The angle between the predicted and measured directions from the vehicle's origin to the load, deg,
    (W, n)."""
    a = predicted - windows.vehicle[:, 1:]
    b = windows.measured - windows.vehicle[:, 1:]
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    return np.degrees(np.arctan2(cross, np.sum(a * b, axis=-1)))


def window_metrics(windows: Windows, predicted: np.ndarray) -> dict:
    """``rms_m``, ``max_m``, ``swing_rms_deg``: (W, L) arrays (NaN where length l does not fit window w)."""
    err = np.linalg.norm(predicted - windows.measured, axis=-1)
    swing = swing_error_deg(windows, predicted)
    j = np.arange(err.shape[1])
    out = {k: np.full(windows.fits.shape, np.nan) for k in ("rms_m", "max_m", "swing_rms_deg")}
    for li, n in enumerate(windows.ticks):
        m = windows.scored & (j < n)[None, :]
        count = np.maximum(m.sum(axis=1), 1)
        ok = windows.fits[:, li] & (m.sum(axis=1) > 0)
        out["rms_m"][ok, li] = np.sqrt(np.sum(np.where(m, err**2, 0.0), axis=1) / count)[ok]
        out["max_m"][ok, li] = np.max(np.where(m, err, 0.0), axis=1)[ok]
        out["swing_rms_deg"][ok, li] = np.sqrt(np.sum(np.where(m, swing**2, 0.0), axis=1) / count)[ok]
    return out


def summarise(metrics: dict, keep: np.ndarray) -> dict:
    """The summary fields (:data:`SUMMARY_FIELDS`) of the windows where ``keep`` (W,) bool and the metrics
    are defined, for one length (``metrics``: (W,) arrays of one length)."""
    rms = metrics["rms_m"][keep & np.isfinite(metrics["rms_m"])]
    if rms.size == 0:
        return {"median_rms_m": None, "p90_rms_m": None, "median_max_m": None, "swing_rms_deg": None, "windows": 0}
    ok = keep & np.isfinite(metrics["rms_m"])
    return {"median_rms_m": float(np.median(rms)), "p90_rms_m": float(np.percentile(rms, 90)),
            "median_max_m": float(np.median(metrics["max_m"][ok])),
            "swing_rms_deg": float(np.median(metrics["swing_rms_deg"][ok])), "windows": int(rms.size)}


def length_key(length: float) -> str:
    """A window length's key in reports: "10" for 10 s, "7.5" for 7.5 s."""
    return f"{length:g}"


def summary(windows: Windows, metrics: dict) -> dict:
    """``{"windows": {length: fields}, "by_phase": {phase: {length: fields}}}`` of a model's window metrics."""
    every = np.ones(len(windows.start), bool)
    out = {"windows": {}, "by_phase": {p: {} for p in phases.PHASES}}
    for li, length in enumerate(windows.lengths):
        one = {k: v[:, li] for k, v in metrics.items()}
        out["windows"][length_key(length)] = summarise(one, every)
        for pi, name in enumerate(phases.PHASES):
            out["by_phase"][name][length_key(length)] = summarise(one, windows.phase[:, li] == pi)
    return out
