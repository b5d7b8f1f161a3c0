"""Run (or continue) a sweep into a folder: prepare it, run the chunks not done (locally or on Ray), merge,
and with a ``seed`` axis write the seeds summary (``seeds_summary.csv``).

A member that diverges, goes slack or lifts its load is flagged in its ``status``/``status_text`` and keeps
its row; the rollout freezes its state so the other members of its chunk are unaffected.
"""

from __future__ import annotations

import os
import sys

from . import ray as ray_runner
from . import store
from ..simulation.logfiles import LOG_DIR
from .folder import chunk_folder
from .logs import settings as log_settings
from .grid import SEED
from .progress import Progress
from .report import seeds_summary
from .local import run_local
from .spec import SweepSpec, columns
from .store import SweepError


def run_sweep(spec: SweepSpec, out_dir: str, *, resume: bool = False, restart: bool = False,
              chunk_size: int | None = None, memory_limit: float | None = None, runner: str = "local",
              ray_address: str | None = None, max_retries: int = 2, progress: bool = True, file=None,
              err=None, save_logs: bool = False, log_interval: float | None = None) -> list:
    """Run (or continue) a sweep into ``out_dir``; returns the merged rows (typed, as results.csv).  With a
    ``seed`` axis it also writes ``seeds_summary.csv`` (:func:`quadload_jax.sweep.report.seeds_summary`).

    Args:
      resume: continue the unfinished sweep of the same spec in ``out_dir``.  restart: discard it.
      chunk_size: members per batched call (default: sized to the memory); on resume the manifest's.
      memory_limit: bytes one call may use per device (default: half of what is available).
      runner: 'local' (this process, all local devices) or 'ray' (:mod:`quadload_jax.sweep.ray`).
      max_retries: times a failed chunk is tried again before the sweep gives up on it.
      progress: draw the progress bar on ``err``.
      save_logs: also write each chunk's trajectories (``OUT/logs/<chunk id>.npz``, :mod:`.logs`; the
        results are the same), every ``log_interval`` s (None: 0.05 s, as near as the log allows); a folder
        resumes only with the log settings it was started with.  Local runner only.
      file, err: where the per-controller lines and the messages go (default stdout, stderr).

    The run holds the folder's lock (:func:`quadload_jax.sweep.folder.hold_lock`) from start to end.

    Raises:
      SweepError: the folder is in use by another run, another sweep in ``out_dir`` or a chunk that does
        not match its manifest (see :func:`quadload_jax.sweep.store.prepare`), chunks that failed after
        their retries, a write that failed (a full disk), an unknown runner, logs on the Ray runner or at an
        interval that is not a multiple of the log's.
    """
    if runner not in ("local", "ray"):
        raise SweepError(f"unknown runner {runner!r} (local or ray)")
    if save_logs and runner != "local":
        raise SweepError("--save-logs runs on the local runner only")
    logs = log_settings(spec, log_interval) if save_logs else None
    file = file or sys.stdout
    err = err or sys.stderr
    out_dir = os.path.abspath(out_dir)
    store.precheck(out_dir, (store.MANIFEST,), store.OUTPUTS, store.SCENARIO_FILES)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise SweepError(f"cannot create {out_dir}: {e.strerror or e}") from None
    with store.hold_lock(out_dir):
        return _run_locked(spec, out_dir, logs, resume=resume, restart=restart, chunk_size=chunk_size,
                           memory_limit=memory_limit, runner=runner, ray_address=ray_address,
                           max_retries=max_retries, progress=progress, file=file, err=err)


def _run_locked(spec, out_dir, logs, *, resume, restart, chunk_size, memory_limit, runner, ray_address, max_retries,
                progress, file, err) -> list:
    manifest = store.prepare(out_dir, spec, resume=resume, restart=restart, err=err, logs=logs)
    if logs is not None:
        chunk_folder(out_dir, LOG_DIR)
    cols = columns(spec)
    total = sum(spec.grid.size(c) for c in spec.controllers)
    done_members = store.members_done(spec, manifest)
    bar = Progress(total, done_members, err, enabled=progress)
    if resume and done_members:
        print(f"resuming: {done_members} of {total} members already done", file=err, flush=True)
    try:
        if runner == "ray":
            ray_runner.run_ray(spec, out_dir, manifest, cols, chunk_size=chunk_size, memory_limit=memory_limit,
                               address=ray_address, max_retries=max_retries, progress=bar, file=file)
        else:
            run_local(spec, out_dir, manifest, cols, chunk_size=chunk_size, memory_limit=memory_limit,
                      max_retries=max_retries, progress=bar, file=file, err=err)
    finally:
        bar.close()
    rows = [store.typed_row(r) for r in store.merge(out_dir, spec, manifest)]
    if spec.grid.axis(SEED) is not None:
        summary, summary_cols = seeds_summary(rows, spec)
        store.write_seeds_summary(out_dir, summary, summary_cols, float_format=spec.metric_format())
    return rows
