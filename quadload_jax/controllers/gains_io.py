"""Controller gains on disk: a small, validated JSON format (``quadload tune`` writes it; ``--gains`` reads it).

Format (``format`` and ``version`` are checked)::

    {"format": "quadload-gains", "version": 1, "controller": "pd",
     "gains": {"kp_pos": [10.0, 10.0, 20.0], ..., "tilt_limit": 0.5236},
     "meta": {...free-form, e.g. how the gains were tuned...}}

Every field the controller's registry entry lists (:data:`~quadload_jax.controllers.registry.REGISTRY`,
``file_fields``: PD, SMC and the MPC's weights) must be present, with its shape, finite, and positive
(``load_mass_estimate`` and ``rate_filter_tau`` may be 0; the MPC's ``thrust_margin``, ``thrust_min`` and
``yaw_share`` are fractions in [0, 1)) as the run holds it: after the cast to the run's dtype (1e300 is inf
in float32, 1e-300 is 0); unknown fields are refused.  A file holds at most
:data:`~quadload_jax.options.MAX_FILE_BYTES` (checked before it is read).  Values are written with ``repr``
precision, so a save/load round trip is exact in float64.
"""

from __future__ import annotations

import json
import math
import os

import jax.numpy as jnp
import numpy as np

from .registry import REGISTRY, file_families
from ..io import atomic_write
from ..options import read_limited

FORMAT = "quadload-gains"
VERSION = 1


def _spec(name: str) -> dict:
    spec = REGISTRY[name].file_fields if name in REGISTRY else None
    if spec is None:
        raise ValueError(f"gains files support the controllers {', '.join(file_families())}, not {name!r}")
    return spec


def _validate_fields(name: str, fields: dict, where: str, dtype=np.float64) -> dict:
    """The fields as float64 arrays, each checked as ``dtype`` holds it."""
    spec = _spec(name)
    missing = [k for k in spec if k not in fields]
    if missing:
        raise ValueError(f"{where}: {name} gains are missing field(s) {', '.join(missing)}")
    unknown = [k for k in fields if k not in spec]
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)} for {name} gains "
                         f"(expected {', '.join(spec)})")
    out = {}
    for key, (shape, kind) in spec.items():
        try:
            v = np.asarray(fields[key], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {key} must be numbers, got {fields[key]!r}") from None
        if v.shape != shape:
            raise ValueError(f"{where}: {key} must have shape {shape}, got {v.shape}")
        if np.all(np.isfinite(v)):  # the value the run computes with (float32 overflows at 3.4e38)
            with np.errstate(over="ignore", under="ignore"):
                v = v.astype(dtype).astype(float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{where}: {key} must be finite in {np.dtype(dtype).name}, got "
                             f"{np.asarray(fields[key], dtype=float).tolist()}")
        if kind == "pos" and np.any(v <= 0):
            raise ValueError(f"{where}: {key} must be positive in {np.dtype(dtype).name}, got "
                             f"{np.asarray(fields[key], dtype=float).tolist()}")
        if kind == "nonneg" and np.any(v < 0):
            raise ValueError(f"{where}: {key} must be >= 0, got {v.tolist()}")
        if kind == "fraction" and np.any((v < 0) | (v >= 1)):
            raise ValueError(f"{where}: {key} must be in [0, 1), got {v.tolist()}")
        if key == "tilt_limit" and not float(v) < math.pi / 2:
            raise ValueError(f"{where}: tilt_limit must be below pi/2 rad, got {float(v)}")
        out[key] = v
    return out


def gains_to_dict(controller_name: str, gains) -> dict:
    """Validated ``{field: list or float}`` of a gains NamedTuple (unbatched): its gains-file fields (what a
    command solves from them before a call, e.g. ``MPCGains.trans_predictor_gain``, is not written)."""
    if hasattr(gains, "_asdict"):
        spec = _spec(controller_name)
        fields = {k: v for k, v in gains._asdict().items() if k in spec}
    else:
        fields = dict(gains)
    clean = _validate_fields(controller_name, fields, "gains")
    return {k: (v.tolist() if v.ndim else float(v)) for k, v in clean.items()}


def dict_to_gains(controller_name: str, fields: dict, dtype=None, where: str = "gains"):
    """Gains NamedTuple of ``controller_name`` from a field dict (validated as ``dtype`` holds it: JAX's
    default float when None), leaves ``jnp`` arrays."""
    clean = _validate_fields(controller_name, fields, where, jnp.zeros((), dtype).dtype)
    cls = REGISTRY[controller_name].gains_type
    return cls(**{k: jnp.asarray(v, dtype=dtype) for k, v in clean.items()})


def save_gains(path, controller_name: str, gains, meta: dict | None = None) -> str:
    """Write ``gains`` of ``controller_name`` ('pd', 'smc' or 'mpc') to ``path`` (JSON, atomic replace).

    Raises:
      ValueError: unsupported controller, or gains that would not load back (see module docstring).
    Returns:
      the absolute path written.
    """
    doc = {"format": FORMAT, "version": VERSION, "controller": controller_name,
           "gains": gains_to_dict(controller_name, gains), "meta": dict(meta or {})}
    return atomic_write(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def load_gains(path, expected_controller: str | None = None, dtype=None):
    """Read a gains file: ``(controller_name, gains NamedTuple)``.

    Args:
      expected_controller: if given, the file must hold this controller's gains.
      dtype: dtype of the returned leaves (default JAX's default float).
    Raises:
      ValueError: unreadable file, not JSON, wrong format/version, wrong controller, missing or unknown
        fields, wrong shapes, non-finite or non-positive values.  (``OSError`` subclasses are turned into
        ValueError too, so the CLI has one exception to report.)
    """
    where = os.fspath(path)
    try:
        doc = json.loads(read_limited(where, "gains file"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{where} is not a valid JSON gains file: {e}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{where} is not a quadload gains file (missing \"format\": \"{FORMAT}\")")
    if doc.get("version") != VERSION:
        raise ValueError(f"{where}: unsupported gains file version {doc.get('version')!r} (expected {VERSION})")
    name = doc.get("controller")
    if not isinstance(name, str):
        raise ValueError(f"{where}: missing controller name")
    _spec(name)
    if expected_controller is not None and name != expected_controller:
        raise ValueError(f"{where} holds gains for controller {name!r}, not {expected_controller!r}")
    fields = doc.get("gains")
    if not isinstance(fields, dict):
        raise ValueError(f"{where}: missing \"gains\" object")
    return name, dict_to_gains(name, fields, dtype=dtype, where=where)
