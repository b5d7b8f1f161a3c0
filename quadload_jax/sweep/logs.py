"""A sweep's saved trajectories (``--save-logs``): the log settings a folder is started with, one chunk's log
file made from its batched log, and the checks of the log files a manifest lists (the file format, the
decimation and the reading: :mod:`quadload_jax.simulation.logfiles`).

The results do not depend on it: a sweep that saves logs runs the program with the log kept
(``Output.keep_log``), whose online metrics are the same as without it; the log is decimated on the host.
The settings live in the manifest (``logs``: each controller's decimation ``every``, logged samples per
saved one, and the saved interval, s); a folder is resumed only with the settings it was started with.
"""

from __future__ import annotations

import os

import numpy as np

from ..simulation import logfiles
from .folder import SweepError, bad_chunk

#: The grid values of a member kept in its log file (besides its member id): every value column.
_SKIP = ("member_id",)


def settings(spec, interval: float | None) -> dict:
    """The manifest's ``logs`` entry of a sweep saving its logs every ``interval`` s (None: the default
    :data:`~quadload_jax.simulation.logfiles.DEFAULT_INTERVAL`, as near as each controller's log interval
    allows; a given one must be a multiple of every controller's).

    Raises:
      SweepError: a given interval that is not a multiple of a controller's log interval, or longer than the
        run."""
    every, seconds = {}, {}
    for name in spec.controllers:
        sample = spec.log_every[name] * spec.dt
        if interval is None:
            k = max(1, int(round(logfiles.DEFAULT_INTERVAL / sample)))
        else:
            if not interval <= spec.duration:
                raise SweepError(f"--log-interval {interval:g} s is longer than the run ({spec.duration:g} s)")
            try:
                k = logfiles.decimation(interval, sample)
            except ValueError as e:
                raise SweepError(f"--log-interval: {e} ({name})") from None
        every[name], seconds[name] = k, repr(k * sample)
    return {"every": every, "interval_s": seconds}


def same_settings(old, new) -> bool:
    """Whether a folder's ``logs`` entry and a run's (either None: no logs) save the same samples."""
    if old is None or new is None:
        return old is None and new is None
    return isinstance(old, dict) and old.get("every") == new.get("every")


def settings_problem(old, new, out_dir: str) -> str | None:
    """Why a folder started with log settings ``old`` cannot be resumed with ``new`` (None: it can)."""
    if same_settings(old, new):
        return None
    if old is None:
        return (f"{out_dir} holds a sweep started without --save-logs (its finished chunks have no logs): resume "
                f"it without --save-logs, or pass --restart to run it all with logs")
    if new is None:
        return f"{out_dir} holds a sweep started with --save-logs: resume it with --save-logs"
    return (f"{out_dir} holds a sweep saving logs at other intervals ({old.get('interval_s')}): resume it with "
            f"its own --log-interval")


def chunk_log(runner, log, vals: dict, n: int) -> bytes:
    """The log file of members ``vals["member_id"]`` (``n`` of them) of ``runner``'s controller: the batched
    ``log`` (:class:`~quadload_jax.simulation.records.Log`, (C, n_log, ...), padded) cut to the members,
    decimated by ``runner.save_every``."""
    series = {k: np.asarray(v)[:n] for k, v in log._asdict().items() if v is not None}
    series = logfiles.decimate(series, runner.save_every)
    spec = runner.spec
    offset = sum(spec.grid.size(c) for c in spec.controllers[:spec.controllers.index(runner.name)])
    ids = np.asarray(vals["member_id"], np.int64)
    values = {k: np.asarray(v, np.float64) for k, v in vals.items() if k not in _SKIP}
    sample = runner.config.log_every * runner.config.dt
    return logfiles.encode(series, controller=runner.name, rows=offset + ids, member_ids=ids, values=values,
                           dt=runner.config.dt, interval=runner.save_every * sample,
                           ground=bool(runner.config.model.ground), cable_model=runner.config.model.cable,
                           arm_length=float(runner.base.arm_length))


def check_log(out_dir: str, cid: str, record, n_rows: int) -> None:
    """Chunk ``cid``'s log file checked against its manifest ``record`` (SHA-256, size, members); a
    :class:`SweepError` naming the chunk and its log file otherwise."""
    path = logfiles.log_path(out_dir, cid)
    try:
        logfiles.read_checked(path, record.get("log") if isinstance(record, dict) else None, n_rows)
    except logfiles.LogFileError as e:
        raise bad_chunk(path, cid, str(e).removeprefix(path + " ")) from None


def log_paths(out_dir: str, ids) -> list:
    """The log files of chunks ``ids`` (a manifest's own: removed with its chunks)."""
    return [logfiles.log_path(out_dir, c) for c in ids]


def has_log(out_dir: str, cid: str) -> bool:
    return os.path.lexists(logfiles.log_path(out_dir, cid))
