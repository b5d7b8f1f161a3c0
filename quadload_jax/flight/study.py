"""What ``quadload flight`` does, as functions: judge a model on a flight's windows (:func:`judge`) and
identify the parameters on training flights (:func:`identify`)."""

from __future__ import annotations

import time

import jax
import numpy as np

from . import evaluate, identify as ident
from .fitfile import spread
from .rollout import FlightParams, flight_params, rig_params
from .windows import DEFAULT_LENGTHS, build_windows

#: Adam steps of a per-flight refit (warm-started at the joint fit) for the spread across flights.
SPREAD_STEPS = 60
#: Where a fit starts: the nominal constants with a longer cable (the marker distance) and a little drag.
START = dict(cable_length=3.1, drag_quadratic=0.01, hover_speed=0.3)


def judge(records, fp: FlightParams | None, lengths=DEFAULT_LENGTHS, dtype=None) -> dict:
    """The windows of ``records`` judged with ``fp`` (None: the nominal model) and both baselines:
    ``{"model", "windows", "by_phase", "baselines": {"nominal", "null"}, "smallest_tension_n", "seconds",
    "flights"}`` (the summaries of :func:`~quadload_jax.flight.evaluate.summary`), and the windows, the
    model's predictions and metrics (for a figure)."""
    t0 = time.perf_counter()
    windows, vehicle, euler = build_windows(records, lengths)
    batch = evaluate.make_batch(windows, vehicle, euler, dtype)
    rig = rig_params(dtype)
    nominal = flight_params(dtype=dtype)
    model = nominal if fp is None else fp
    pos, t_min = evaluate.predict(rig, model, batch, windows)
    metrics = evaluate.window_metrics(windows, pos)
    out = {"model": "nominal" if fp is None else "fitted", **evaluate.summary(windows, metrics)}
    baselines = {}
    if fp is not None:
        npos, _ = evaluate.predict(rig, nominal, batch, windows)
        baselines["nominal"] = evaluate.summary(windows, evaluate.window_metrics(windows, npos))
    baselines["null"] = evaluate.summary(windows, evaluate.window_metrics(windows, evaluate.null_prediction(windows)))
    out["baselines"] = baselines
    out["smallest_tension_n"] = float(np.min(t_min))
    out["flights"] = list(windows.names)
    out["seconds"] = time.perf_counter() - t0
    return out, (windows, pos, metrics)


def identify(records, *, length: float = ident.FIT_LENGTH, steps: int = ident.STEPS, names=ident.FIT_NAMES,
             per_flight: bool = True, check: bool = False, dtype=None) -> dict:
    """Fit ``names`` on ``records`` (all their windows in one batch), then (``per_flight``) refit each flight
    alone from the joint fit for the spread, and (``check``) minimise the same loss by
    :func:`scipy.optimize.least_squares`.  Returns the fit file's fields (:func:`~quadload_jax.flight.fitfile.write_fit`)
    and ``seconds``."""
    t0 = time.perf_counter()
    windows, vehicle, euler = build_windows(records, (float(length),))
    batch = evaluate.make_batch(windows, vehicle, euler, dtype)
    problem, n_ticks = ident.make_problem(windows, batch, length, dtype)
    rig = rig_params(dtype)
    start = flight_params(**START, dtype=dtype)
    args = (rig, start, problem, len(records), n_ticks, windows.substeps, windows.rate)
    joint = ident.fit(*args, names=names, steps=steps)
    fits = {"optimiser": "adam", "steps": steps, "learning_rate": ident.LEARNING_RATE, "fit_length_s": length,
            "windows": int(problem.batch.start.shape[0]), "names": list(names), "seconds": joint.seconds}
    per = [_refit(records[i], joint, length, names, dtype) for i in range(len(records))] if per_flight else [joint.params]
    doc = {"fp": _as_jax(joint.params, dtype), "flights": list(windows.names), "time_scales": joint.scales.tolist(),
           "loss_m2": joint.loss, "fit": fits, "spread": spread(per)}
    if check:
        ls, res = ident.least_squares_fit(*args, names=names)
        doc["check"] = {"method": "scipy.optimize.least_squares (trf, central finite differences)",
                        "parameters": {n: np.asarray(getattr(ls.params, n)).tolist() for n in FlightParams._fields},
                        "time_scales": ls.scales.tolist(), "loss_m2": ls.loss, "evaluations": int(res.nfev),
                        "seconds": ls.seconds}
    doc["seconds"] = time.perf_counter() - t0
    return doc


def _refit(record, joint, length, names, dtype):
    """One flight's parameters refitted from the joint fit (its time scale as start)."""
    windows, vehicle, euler = build_windows([record], (float(length),))
    batch = evaluate.make_batch(windows, vehicle, euler, dtype)
    problem, n_ticks = ident.make_problem(windows, batch, length, dtype)
    start = _as_jax(joint.params, dtype)
    result = ident.fit(rig_params(dtype), start, problem, 1, n_ticks, windows.substeps, windows.rate, names=names,
                       steps=SPREAD_STEPS)
    return result.params


def _as_jax(fp: FlightParams, dtype):
    return jax.tree_util.tree_map(lambda v: jax.numpy.asarray(v, dtype), fp)
