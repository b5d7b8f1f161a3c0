"""Saved trajectories: the NPZ files of logged series that a sweep keeps (``quadload sweep --save-logs``) and
that a single run writes (``quadload simulate --out``), read back as one :class:`SavedRun` per run.

A sweep folder's logs are ``OUT/logs/<chunk id>.npz``, one per chunk, beside ``OUT/chunks/<chunk id>.csv``.
Each holds the :class:`~quadload_jax.simulation.records.Log` fields present in the run (``t``, ``quad_pos``,
``euler``, ``load_pos``, ``cable_tension``, ``ref_pos``, ``status``, ...) with a leading member axis
``(B, n, ...)`` (n saved samples, world frame z up, SI units), decimated from the sweep's log
(:func:`decimate`), and:

* ``row`` (B,) int64: the members' data-row indices in ``results.csv`` (0 is the first row under the header);
* ``member_id`` (B,) int64: their ids in the controller's grid;
* ``grid_names`` (k,) str and ``grid_values`` (B, k) float64: the members' grid and plant values (load mass,
  cable length, thrust limit, ...), so a reader can tell which row a trajectory belongs to;
* ``controller``, ``format`` (str), ``version`` (int), ``dt`` (physics step, s), ``log_interval`` (s between
  saved samples), ``ground`` (bool: the plant has the ground plane z = 0), ``cable_model`` ('rigid',
  'hybrid' or 'elastic'), ``arm_length`` (the vehicle's, rotor centre to centre of gravity, m).

The files hold plain arrays only and are read with ``np.load(..., allow_pickle=False)``.  A sweep's manifest
(``OUT/manifest.json``) lists each chunk's log with its SHA-256, size and member count (``chunks[id]["log"]``,
:func:`file_record`); :func:`read_verified` loads a file only when its bytes match that record, so an edited,
truncated or foreign file is refused (:class:`LogFileError`, one line).  NumPy only.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from typing import Mapping, NamedTuple

import numpy as np

from ..io import read_csv
from .records import Log

#: The folder of a sweep's log files, inside the sweep's folder.
LOG_DIR = "logs"
#: The sweep's manifest and results (names as :mod:`quadload_jax.sweep.folder` writes them).
MANIFEST = "manifest.json"
RESULTS = "results.csv"
#: What a sweep's log file says it is (its ``format`` and ``version`` entries).
FORMAT = "quadload-sweep-log"
VERSION = 1
#: Default seconds between saved samples (20 Hz).
DEFAULT_INTERVAL = 0.05
#: Floats per logged sample of a :class:`~quadload_jax.simulation.records.Log` with every optional field
#: (t 1, quad_pos/vel 6, euler 3, body_rates 3, cable 2, cable_rate 2, load_pos/vel 6, load_mass 1,
#: cable_tension 1, controls/_cmd 8, rotor_speeds 4, ref_pos/vel/acc 9, desired_euler 3, status 1,
#: measured_pos/euler 6, wind 3, cable_tension_peak 1, cable_impulse 1): the log's size for memory estimates.
FLOATS_PER_SAMPLE = 61
#: Per-interval series that a decimation aggregates over the intervals it joins (largest, sum).
_PEAK_FIELDS = ("cable_tension_peak",)
_SUM_FIELDS = ("cable_impulse",)
_META = ("row", "member_id", "grid_names", "grid_values", "controller", "format", "version", "dt",
         "log_interval", "ground", "cable_model")


class LogFileError(ValueError):
    """A log file that cannot be used (missing, not matching its record, not a log file); one line."""


class SavedRun(NamedTuple):
    """One saved run.

    Attributes:
      log: Log field name -> NumPy array, leading axis time (n samples): ``t`` (n,) s, ``quad_pos`` (n, 3) m,
        ``euler`` (n, 3) rad, ``load_pos`` (n, 3) m, ``cable_tension`` (n,) N, ``ref_pos`` (n, 3) m, ...;
        and ``cable_model`` (a 0-d string array) where it is known.
      controller: the controller's name.
      row: the run's data-row index in ``results.csv`` (None: a single run's file).
      values: grid value name -> float, as results.csv names its columns (``load_mass_kg``,
        ``cable_length_m``, ...).
      metrics: results.csv cells (strings) or a single run's metrics (floats); empty when none were found.
      ground: the plant has the ground plane z = 0.
      cable_length: m (nan when unknown).  arm_length: the vehicle's, m (nan when unknown).
    """

    log: dict
    controller: str
    row: int | None
    values: dict
    metrics: dict
    ground: bool
    cable_length: float
    arm_length: float = float("nan")


def log_path(folder: str, cid: str) -> str:
    """``folder/logs/<cid>.npz``: the log file of chunk ``cid``."""
    return os.path.join(folder, LOG_DIR, cid + ".npz")


def decimation(interval: float, sample: float) -> int:
    """Logged samples per saved sample: ``interval / sample`` (both s), which must be a whole number >= 1.

    Raises:
      ValueError: ``interval`` is not a positive multiple of ``sample`` (one line)."""
    if not (np.isfinite(interval) and interval > 0):
        raise ValueError(f"the log interval must be a positive number of seconds, got {interval!r}")
    k = interval / sample
    n = int(round(k))
    if n < 1 or abs(k - n) > 1e-6 * max(k, 1.0):
        raise ValueError(f"the log interval {interval:g} s is not a multiple of the sweep's log interval "
                         f"{sample:g} s")
    return n


def decimate(log: Mapping, every: int, *, axis: int = 1) -> dict:
    """Every ``every``-th sample of each array of ``log`` along ``axis`` (time; 1 for a batch ``(B, n_log,
    ...)``), starting with the first.  The per-interval series join the intervals they cover:
    ``cable_tension_peak`` their largest value, ``cable_impulse`` their sum.  ``None`` entries are dropped."""
    out = {}
    for name, x in log.items():
        if x is None:
            continue
        x = np.asarray(x)
        starts = np.arange(0, x.shape[axis], every)
        if name in _PEAK_FIELDS:
            out[name] = np.maximum.reduceat(x, starts, axis=axis)
        elif name in _SUM_FIELDS:
            out[name] = np.add.reduceat(x, starts, axis=axis)
        else:
            out[name] = np.take(x, starts, axis=axis)
    return out


def encode(log: Mapping, *, controller: str, rows, member_ids, values: Mapping, dt: float, interval: float,
           ground: bool, cable_model: str = "rigid", arm_length: float = float("nan")) -> bytes:
    """The NPZ bytes of one chunk's log file (module docstring): ``log`` Log field -> (B, n, ...) arrays,
    ``rows``/``member_ids`` (B,), ``values`` grid name -> (B,) values."""
    names = [k for k in values]
    data = {k: np.asarray(v) for k, v in log.items() if k in Log._fields and v is not None}
    data.update(row=np.asarray(rows, np.int64), member_id=np.asarray(member_ids, np.int64),
                grid_names=np.array(names, dtype=str),
                grid_values=np.stack([np.asarray(values[k], np.float64) for k in names], axis=1) if names
                else np.zeros((len(rows), 0)),
                controller=np.array(controller), format=np.array(FORMAT), version=np.int64(VERSION),
                dt=np.float64(dt), log_interval=np.float64(interval), ground=np.bool_(ground),
                cable_model=np.array(cable_model), arm_length=np.float64(arm_length))
    buf = io.BytesIO()
    np.savez(buf, **data)
    return buf.getvalue()


def file_record(data: bytes, n_members: int) -> dict:
    """A log file's record in the sweep's manifest: its SHA-256, size (bytes) and member count."""
    return {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data), "members": int(n_members)}


def decode(data: bytes, where: str) -> dict:
    """The arrays of a chunk's log file (bytes read from ``where``), checked to be one: no pickled object,
    its format entry, every series with one leading member axis of the ``row`` count."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - a file that is not an NPZ of plain arrays
        raise LogFileError(f"{where} is not a log file ({type(e).__name__})") from None
    if str(out.get("format", "")) != FORMAT or int(out.get("version", -1)) != VERSION:
        raise LogFileError(f"{where} is not a {FORMAT} file of version {VERSION}")
    missing = [k for k in ("t", "quad_pos", "euler", "load_pos", *_META) if k not in out]
    if missing:
        raise LogFileError(f"{where} lacks {', '.join(missing)}")
    b = out["row"].shape[0] if out["row"].ndim == 1 else -1
    bad = [k for k in out if k in Log._fields and (out[k].ndim < 2 or out[k].shape[0] != b
                                                  or out[k].shape[1] != out["t"].shape[1])]
    if b < 0 or out["grid_values"].shape != (b, out["grid_names"].shape[0]) or bad:
        raise LogFileError(f"{where} has series of inconsistent shapes ({', '.join(bad) or 'rows'})")
    return out


def read_verified(path: str, record, n_members: int) -> dict:
    """The arrays of the log file ``path`` once its bytes match its manifest ``record`` (SHA-256, size,
    ``n_members`` members) and it decodes as a log file (:func:`decode`).  Raises :class:`LogFileError`."""
    data = read_checked(path, record, n_members)
    out = decode(data, path)
    if out["row"].shape[0] != n_members:
        raise LogFileError(f"{path} holds {out['row'].shape[0]} members, its record {n_members}")
    return out


def read_checked(path: str, record, n_members: int) -> bytes:
    """The bytes of ``path`` once they match ``record`` (:func:`file_record`) and ``n_members``."""
    if not isinstance(record, dict) or not isinstance(record.get("sha256"), str):
        raise LogFileError(f"{path} has no SHA-256 in the manifest (it cannot be verified)")
    if record.get("members") != n_members:
        raise LogFileError(f"{path} has {record.get('members')} members in the manifest, the plan {n_members}")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise LogFileError(f"{path} cannot be read ({e.strerror or e})") from None
    if len(data) != record.get("bytes") or hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise LogFileError(f"{path} does not match its SHA-256 in the manifest (edited, truncated or replaced)")
    return data


def split_runs(arrays: Mapping, metrics_of=None) -> list:
    """The :class:`SavedRun` of each member of a decoded chunk log (``metrics_of(row)``: its metrics)."""
    names = [str(n) for n in arrays["grid_names"]]
    series = {k: v for k, v in arrays.items() if k in Log._fields}
    runs = []
    for i, row in enumerate(arrays["row"]):
        values = {n: float(v) for n, v in zip(names, arrays["grid_values"][i])}
        log = {**{k: v[i] for k, v in series.items()}, "cable_model": arrays["cable_model"]}
        runs.append(SavedRun(log=log, controller=str(arrays["controller"]),
                             row=int(row), values=values, metrics=metrics_of(int(row)) if metrics_of else {},
                             ground=bool(arrays["ground"]), cable_length=values.get("cable_length_m", float("nan")),
                             arm_length=float(arrays.get("arm_length", float("nan")))))
    return runs


def folder_runs(folder: str) -> list:
    """Every saved run of a sweep folder, in results.csv order (:class:`SavedRun`, metrics from
    ``results.csv`` when it is there), each log file checked against the manifest.

    Raises:
      LogFileError: no manifest, a manifest without logs (a sweep run without ``--save-logs``), a log file
        that is missing or does not match its record."""
    path = os.path.join(folder, MANIFEST)
    try:
        with open(path, "rb") as fh:
            manifest = json.loads(fh.read().decode("utf-8"))
    except FileNotFoundError:
        raise LogFileError(f"{folder} is not a sweep folder (no {MANIFEST})") from None
    except (OSError, ValueError) as e:
        raise LogFileError(f"cannot read {path}: {type(e).__name__}") from None
    records = manifest.get("chunks") if isinstance(manifest, dict) else None
    done = manifest.get("chunks_done") if isinstance(manifest, dict) else None
    if not isinstance(manifest.get("logs"), dict) or not isinstance(records, dict) or not isinstance(done, list):
        raise LogFileError(f"{folder} holds no saved logs (run the sweep with --save-logs)")
    results = _results_rows(folder)
    runs = []
    for cid in done:
        rec = records.get(cid) if isinstance(cid, str) else None
        if not isinstance(rec, dict) or "/" in cid or cid.startswith("."):
            raise LogFileError(f"{path} lists chunk {cid!r} without a record")
        arrays = read_verified(log_path(folder, cid), rec.get("log"), rec.get("rows"))
        runs.extend(split_runs(arrays, lambda r: results[r] if 0 <= r < len(results) else {}))
    if not runs:
        raise LogFileError(f"{folder} holds no saved runs yet")
    return sorted(runs, key=lambda r: r.row)


def _results_rows(folder: str) -> list:
    """results.csv's rows as dicts of strings (empty when it is not there or cannot be read)."""
    try:
        return read_csv(os.path.join(folder, RESULTS))
    except (OSError, ValueError, csv.Error):  # (a damaged results.csv: the runs without their metrics)
        return []


def simulate_run(path: str) -> SavedRun:
    """The run of a ``quadload simulate --out`` NPZ (Log fields with a leading time axis, and its settings).

    Raises:
      LogFileError: not an NPZ of plain arrays, or without the vehicle's and the load's series."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - not an NPZ of plain arrays
        raise LogFileError(f"{path} is not a saved run ({type(e).__name__})") from None
    missing = [k for k in ("t", "quad_pos", "euler", "load_pos") if k not in d]
    n = d["t"].shape[0] if "t" in d and d["t"].ndim == 1 else -1
    if missing or n < 1 or any(d[k].shape[:1] != (n,) for k in d if k in Log._fields):
        raise LogFileError(f"{path} is not a saved run (it lacks {', '.join(missing) or 'one time axis'})")
    try:
        metrics = json.loads(str(d["metrics_json"])) if "metrics_json" in d else {}
    except ValueError:
        metrics = {}
    values = {k: float(d[v]) for k, v in (("load_mass_kg", "load_mass_kg"), ("cable_length_m", "cable_length"))
              if v in d and d[v].ndim == 0}
    ground = "scenario" in d or bool(d.get("ground", False))
    return SavedRun(log={k: v for k, v in d.items() if k in Log._fields or k == "cable_model"},
                    controller=str(d.get("controller", "run")), row=None, values=values,
                    metrics=metrics if isinstance(metrics, dict) else {}, ground=ground,
                    cable_length=values.get("cable_length_m", float("nan")),
                    arm_length=float(d["arm_length"]) if "arm_length" in d and d["arm_length"].ndim == 0 else float("nan"))


def load_runs(path: str) -> list:
    """The saved runs of ``path``: a sweep folder saved with ``--save-logs`` (:func:`folder_runs`) or a
    ``quadload simulate --out`` file (:func:`simulate_run`).  Raises :class:`LogFileError`."""
    if os.path.isdir(path):
        return folder_runs(path)
    if not os.path.exists(path):
        raise LogFileError(f"{path} does not exist")
    return [simulate_run(path)]


#: How a grid value is shown in a label: results.csv column -> (symbol, unit).
VALUE_LABELS = {"load_mass_kg": ("m_L", "kg"), "cable_length_m": ("L", "m"), "max_thrust_n": ("T_max", "N"),
                "rotor_speed_max_rad_s": ("w_max", "rad/s"), "motor_tau_s": ("tau_m", "s"),
                "wind_speed_m_s": ("v_wind", "m/s"), "noise_scale": ("noise x", ""), "seed": ("seed", ""),
                "mission_scale": ("mission x", ""), "peak_accel": ("a_peak", "m/s^2")}
#: A value left out of the labels while the first of the pair varies (it follows from it).
_FOLLOWS = (("max_thrust_n", "rotor_speed_max_rad_s"), ("peak_accel", "mission_scale"))


def varying(runs) -> list:
    """Names of the grid values that differ among ``runs`` (:class:`SavedRun`), in the first run's order (a
    thrust limit's rotor speed and a peak acceleration's mission scale left out: they follow)."""
    if not runs:
        return []
    names = [n for n in runs[0].values if len({r.values.get(n) for r in runs}) > 1]
    drop = {b for a, b in _FOLLOWS if a in names}
    return [n for n in names if n not in drop]


def value_label(values: Mapping, names) -> str:
    """``m_L = 0.05 kg, L = 0.5 m``: the values ``names`` of a run (:data:`VALUE_LABELS`; those it lacks are
    left out)."""
    parts = []
    for n in (n for n in names if n in values):
        sym, unit = VALUE_LABELS.get(n, (n, ""))
        v = values[n]
        parts.append(f"{sym} = {int(v)}" if n == "seed" else f"{sym} = {v:.4g}{' ' + unit if unit else ''}")
    return ", ".join(parts)
