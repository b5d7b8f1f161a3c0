"""The fit file (``FIT.json``, docs/flight.md "The fit file"): the fitted parameters by name, the flights they
were fitted on, the loss and the spread across flights; written atomically, read back with :mod:`json` only
(nothing in it is executed) and validated.
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..io import atomic_write
from .rollout import PARAM_NAMES, FlightParams, flight_params

FORMAT = "quadload-flight-fit"
VERSION = 1
#: Each parameter's shape and unit.
SHAPES = {"offset": (3,), "cable_length": (), "drag_quadratic": (), "drag_linear": (), "wake": (2,),
          "hover_speed": (), "time_scale": ()}
UNITS = {"offset": "m (body frame)", "cable_length": "m", "drag_quadratic": "kg/m", "drag_linear": "N s/m",
         "wake": "1/s^2", "hover_speed": "m/s", "time_scale": "true s per record s"}
#: Ranges a fit file's values must lie in (a file outside them is refused).
RANGES = {"offset": (-1.0, 1.0), "cable_length": (0.1, 100.0), "drag_quadratic": (0.0, 10.0),
          "drag_linear": (0.0, 100.0), "wake": (-100.0, 100.0), "hover_speed": (0.01, 100.0),
          "time_scale": (0.5, 2.0)}
#: Largest fit file read, bytes.
MAX_BYTES = 10**6


class FitFileError(ValueError):
    """A fit file that cannot be read or is not one (one line)."""


def params_dict(fp: FlightParams) -> dict:
    """``{name: value}`` of :class:`FlightParams` (lists for vectors)."""
    return {n: np.asarray(getattr(fp, n), float).tolist() for n in PARAM_NAMES}


def write_fit(path: str, fp: FlightParams, *, flights, time_scales, loss_m2: float, fit: dict, spread: dict,
              check: dict | None = None) -> str:
    """Write the fit file atomically; returns its absolute path."""
    doc = {"format": FORMAT, "version": VERSION, "parameters": params_dict(fp), "units": UNITS,
           "flights": list(flights), "time_scales": {f: float(s) for f, s in zip(flights, time_scales)},
           "loss_m2": float(loss_m2), "fit": fit, "spread": spread}
    if check is not None:
        doc["check"] = check
    return atomic_write(path, json.dumps(doc, indent=2) + "\n")


def parse_value(name: str, value, where: str):
    """A parameter's value as a float or list of floats of its shape, in its range."""
    arr = np.asarray(value, dtype=float) if _numbers(value) else None
    if arr is None or arr.shape != SHAPES[name]:
        raise FitFileError(f"{where}: parameter {name!r} must be {_shape_text(name)}, got {value!r}")
    lo, hi = RANGES[name]
    if not (np.all(np.isfinite(arr)) and np.all(arr >= lo) and np.all(arr <= hi)):
        raise FitFileError(f"{where}: parameter {name!r} must lie in [{lo:g}, {hi:g}] ({UNITS[name]}), got {value!r}")
    return arr


def _numbers(value) -> bool:
    flat = value if isinstance(value, list) else [value]
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat)


def _shape_text(name: str) -> str:
    shape = SHAPES[name]
    return "a number" if shape == () else f"a list of {shape[0]} numbers"


def read_fit(path: str, dtype=None) -> tuple:
    """``(FlightParams, document)`` of a fit file; :class:`FitFileError` (one line) for a missing, oversized or
    malformed file, an unknown format, a missing or unknown parameter, or a value out of its range."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_BYTES + 1)
    except OSError as e:
        raise FitFileError(f"cannot read --params file {path!r}: {e.strerror or e}") from None
    if len(data) > MAX_BYTES:
        raise FitFileError(f"--params file {path!r} is larger than {MAX_BYTES / 1e6:g} MB")
    try:
        doc = json.loads(data.decode("utf-8"), parse_constant=_refuse_constant)
    except (UnicodeDecodeError, ValueError) as e:
        raise FitFileError(f"--params file {path!r} is not JSON: {str(e).splitlines()[0]}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise FitFileError(f"--params file {path!r} is not a {FORMAT} file (written by quadload flight --fit)")
    params = doc.get("parameters")
    if not isinstance(params, dict):
        raise FitFileError(f"--params file {path!r} has no 'parameters' object")
    unknown = sorted(set(params) - set(PARAM_NAMES))
    missing = [n for n in PARAM_NAMES if n not in params]
    if unknown or missing:
        raise FitFileError(f"--params file {path!r}: " + (f"unknown parameter {unknown[0]!r}" if unknown
                                                          else f"missing parameter {missing[0]!r}"))
    values = {n: parse_value(n, params[n], f"--params file {path!r}") for n in PARAM_NAMES}
    return flight_params(**values, dtype=dtype), doc


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def spread(per_flight: list) -> dict:
    """``{name: {"per_flight": [...], "std": ..., "range": [lo, hi]}}`` of per-flight FlightParams."""
    out = {}
    for n in PARAM_NAMES:
        vals = np.asarray([np.asarray(getattr(fp, n), float) for fp in per_flight])
        out[n] = {"per_flight": vals.tolist(), "std": np.std(vals, axis=0).tolist(),
                  "range": [np.min(vals, axis=0).tolist(), np.max(vals, axis=0).tolist()]}
    return out


def finite_or_none(x):
    """A float, or None where it is not finite (JSON has no NaN)."""
    return float(x) if x is not None and math.isfinite(float(x)) else None
