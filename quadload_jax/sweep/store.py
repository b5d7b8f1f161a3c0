"""A sweep's folder: the lock, the manifest, one CSV file per finished chunk, and the merged results.

Layout of ``OUT``: ``manifest.json`` (spec, its SHA-256, batch shape and device count per controller, the
chunk ids done, each chunk's SHA-256 and row count, the output files written; with ``--save-logs`` the log
settings and each chunk's log file's SHA-256, size and member count), ``chunks/<controller>-<index>.csv``
(with ``--save-logs`` also ``logs/<controller>-<index>.npz``, :mod:`quadload_jax.sweep.logs`), and at the end ``results.csv`` (+ ``results.json`` up to :data:`JSON_MAX_ROWS` rows; + ``seeds_summary.csv``
when the grid has a ``seed`` axis).  Every file is written atomically (:func:`quadload_jax.io.atomic_write`):
a chunk's log file and chunk file first, then the manifest that lists them, so a kill loses at most the chunk
in flight.

What is trusted: a run holds ``OUT/.lock`` (:func:`hold_lock`) from start to end, so one sweep at a time
writes a folder.  A chunk counts only when the manifest lists it with the SHA-256 and row count of its file:
both are checked on ``--resume`` and again, on the bytes that are parsed, before ``results.csv`` is
assembled (a chunk's log file likewise); any mismatch stops the sweep with one line naming the chunk (:class:`SweepError`).  A sweep
removes only files its own manifest lists, and refuses a folder holding a results file that no manifest
there lists.

The file names, the lock and the checks of chunk files are :mod:`quadload_jax.sweep.folder`'s (re-exported
here); this module writes the manifest and the chunks, and merges them.
"""

from __future__ import annotations

import json
import os
import time

from ..io import atomic_write
from ..simulation import logfiles
from . import logs as saved_logs
from .folder import (CHUNK_DIR, JSON_MAX_ROWS, LOCK, MANIFEST, OUTPUTS, RESULTS, RESULTS_JSON,  # noqa: F401
                     SCENARIO_FILES, SEEDS_SUMMARY, SweepError, bad_chunk, check_chunk_file, chunk_folder,
                     chunk_id, chunk_path, file_record, hold_lock, is_chunk_id, listed_files, one_line,
                     parse_chunk, plan_chunks, precheck, refuse_foreign_outputs, remove_listed, rows_text,
                     typed_row)  # (the folder's names, re-exported)
from .grid import SEED
from .spec import MANIFEST_VERSION, SweepSpec, columns


def checked_write(path: str, data) -> None:
    """:func:`~quadload_jax.io.atomic_write`, an ``OSError`` (a full disk) as a one-line :class:`SweepError`:
    the file is not replaced, so the folder stays as consistent as before."""
    try:
        atomic_write(path, data)
    except OSError as e:
        raise SweepError(f"cannot write {path}: {e.strerror or e}; the folder is consistent: free the space "
                         f"(or fix the cause), then rerun with --resume") from None


# --------------------------------------------------------------------------------------------------------
# The manifest.


def read_manifest(out_dir: str) -> dict | None:
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path, "rb") as fh:
            return json.loads(fh.read().decode("utf-8"))
    except (OSError, ValueError) as e:
        raise SweepError(f"cannot read the manifest {path}: {e}; --restart discards the sweep there") from None


def manifest_problem(m) -> str | None:
    """What is wrong with a manifest's structure (None: nothing)."""
    if not isinstance(m, dict):
        return "not a JSON object"
    for key, kind in (("version", int), ("spec_hash", str), ("controllers", dict), ("chunks_done", list),
                      ("complete", bool)):
        if not isinstance(m.get(key), kind):
            return f"no {key}" if key not in m else f"{key} is not a {kind.__name__}"
    for name, e in m["controllers"].items():
        if not isinstance(e, dict) or not all(isinstance(e.get(k), int) and not isinstance(e.get(k), bool)
                                              for k in ("n_members", "batch_shape", "chunks_total")):
            return f"the entry of controller {name!r} is incomplete"
        if e["batch_shape"] < 1 or e["n_members"] < 0 or e["chunks_total"] != len(plan_chunks(e["n_members"],
                                                                                               e["batch_shape"])):
            return f"the entry of controller {name!r} is inconsistent"
    for c in m["chunks_done"]:
        if not is_chunk_id(c):
            return f"chunks_done lists {c!r}, not a chunk id"
        name, k = c.rsplit("-", 1)
        if name not in m["controllers"] or int(k) >= m["controllers"][name]["chunks_total"]:
            return f"chunks_done lists {c}, which no controller entry plans"
    if not isinstance(m.get("chunks", {}), dict):
        return "chunks is not an object"
    if not isinstance(m.get("outputs", []), list):
        return "outputs is not a list"
    if m.get("logs") is not None and not isinstance(m["logs"].get("every") if isinstance(m["logs"], dict)
                                                    else None, dict):
        return "logs has no decimation"
    return None


def write_manifest(out_dir: str, manifest: dict) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    checked_write(os.path.join(out_dir, MANIFEST), json.dumps(manifest, indent=1))


def controller_entry(manifest: dict, name: str, n_members: int, batch_shape: int, n_devices: int) -> dict:
    """The manifest's entry of controller ``name``, created with this batch shape if it has none."""
    entry = manifest["controllers"].get(name)
    if entry is None:
        entry = {"n_members": n_members, "batch_shape": batch_shape, "devices": n_devices,
                 "chunks_total": len(plan_chunks(n_members, batch_shape)), "fatal": 0}
        manifest["controllers"][name] = entry
    return entry


def _chunk_rows(manifest: dict, cid: str) -> int:
    """The plan's row count of chunk ``cid`` (its controller entry's batch shape)."""
    name, k = cid.rsplit("-", 1)
    e = manifest["controllers"][name]
    _, s, stop = plan_chunks(e["n_members"], e["batch_shape"])[int(k)]
    return stop - s


def _resumable(out_dir: str, spec: SweepSpec, old: dict) -> dict:
    """``old`` to continue: each listed chunk's file checked against its record (SHA-256, rows); a listed
    chunk whose file is missing is dropped, so it runs again."""
    for name, e in old["controllers"].items():
        if name not in spec.controllers or e["n_members"] != spec.grid.size(name):
            raise SweepError(f"{os.path.join(out_dir, MANIFEST)} does not plan the chunks of this sweep "
                             f"({name}): --restart discards the sweep there")
    records = old.setdefault("chunks", {})
    done = []
    for cid in old["chunks_done"]:
        path = chunk_path(out_dir, cid)
        logged = old.get("logs") is not None
        if not os.path.lexists(path) or (logged and not saved_logs.has_log(out_dir, cid)):
            continue
        check_chunk_file(path, cid, records.get(cid), _chunk_rows(old, cid))
        if logged:
            saved_logs.check_log(out_dir, cid, records.get(cid), _chunk_rows(old, cid))
        done.append(cid)
    if len(done) != len(old["chunks_done"]):
        old["complete"] = False
    old["chunks_done"] = done
    old.setdefault("outputs", list(listed_files(old)[1]))
    return old


def prepare(out_dir: str, spec: SweepSpec, *, resume: bool, restart: bool, err, logs: dict | None = None) -> dict:
    """Create the folder and return the manifest to continue (a fresh one unless resuming the same spec).
    Call it holding the folder's lock (:func:`hold_lock`).  ``logs``: the log settings of a sweep saving
    its logs (:func:`quadload_jax.sweep.logs.settings`; None: none); a folder resumes only with its own.

    A finished sweep in ``out_dir`` is replaced quietly; an unfinished one only with ``restart`` (``resume``
    continues it, and refuses one of other settings).  Resuming checks every listed chunk against the
    manifest (a chunk whose file is missing is dropped from it, so it runs again).  Only the files the
    manifest there lists are removed.

    Raises:
      SweepError: one line: another or an unfinished sweep, a damaged manifest, a chunk that does not match
        the manifest, a results file no manifest lists, a scenario sweep's folder.
    """
    chunk_folder(out_dir, CHUNK_DIR)
    precheck(out_dir, (MANIFEST,), (), SCENARIO_FILES)
    digest = spec.digest()
    path = os.path.join(out_dir, MANIFEST)
    try:
        old = read_manifest(out_dir)
        problem = None if old is None else manifest_problem(old)
    except SweepError as e:
        if not restart:
            raise
        old, problem = None, str(e)
    if problem is not None and not restart:
        raise SweepError(f"{path} is damaged ({problem}): --restart discards the sweep there")
    if old is not None and problem is None and not restart:
        same = old["spec_hash"] == digest
        if resume and not same:
            theirs = old["spec_hash"][:12]
            raise SweepError(f"{out_dir} holds a sweep with other settings (spec hash {theirs}, this one "
                             f"{digest[:12]}): resume it with its own options, or use another --out")
        if resume and same:
            problem = saved_logs.settings_problem(old.get("logs"), logs, out_dir)
            if problem is not None:
                raise SweepError(problem)
            refuse_foreign_outputs(out_dir, OUTPUTS, listed_files(old)[1])
            return _resumable(out_dir, spec, old)
        if not old["complete"]:
            n_done = len(old["chunks_done"])
            raise SweepError(f"{out_dir} holds an unfinished sweep ({n_done} chunks done): pass --resume to "
                             f"continue it or --restart to discard it")
    ids, outs = listed_files(old)
    refuse_foreign_outputs(out_dir, OUTPUTS, outs)
    remove_listed([chunk_path(out_dir, c) for c in ids] + [os.path.join(out_dir, n) for n in outs]
                  + saved_logs.log_paths(out_dir, ids))
    if old is not None and (old.get("complete") is False or restart):
        print(f"quadload: starting over in {out_dir} (the earlier sweep there is discarded)", file=err)
    manifest = {"version": MANIFEST_VERSION, "spec_hash": digest, "spec": spec.to_json(), "controllers": {},
                "chunks_done": [], "chunks": {}, "outputs": [], "complete": False,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S"), **({"logs": logs} if logs is not None else {})}
    write_manifest(out_dir, manifest)
    return manifest


def members_done(spec: SweepSpec, manifest: dict) -> int:
    """Members of the chunks the manifest lists as done."""
    done = set(manifest["chunks_done"])
    n = 0
    for name in spec.controllers:
        entry = manifest["controllers"].get(name)
        if entry:
            n += sum(e - s for k, s, e in plan_chunks(entry["n_members"], entry["batch_shape"])
                     if chunk_id(name, k) in done)
    return n


# --------------------------------------------------------------------------------------------------------
# Chunks and the merge.


def record_chunk(out_dir: str, manifest: dict, result, cols, *, float_format: str) -> None:
    """Write a finished chunk (a :class:`~quadload_jax.sweep.runner.ChunkResult`) atomically, its log file
    first when it has one, then list it in the manifest with its SHA-256 and row count (and its log's
    record; atomically).  ``float_format``: of its metric cells (:meth:`SweepSpec.metric_format`)."""
    cid = chunk_id(result.controller, result.index)
    extra = {}
    if result.log is not None:
        checked_write(logfiles.log_path(out_dir, cid), result.log)
        extra["log"] = logfiles.file_record(result.log, len(result.rows))
    data = rows_text(result.rows, cols, float_format=float_format).encode()
    checked_write(chunk_path(out_dir, cid), data)
    records = manifest.setdefault("chunks", {})
    records[cid] = file_record(data, len(result.rows), fatal=int(result.n_fatal), **extra)
    done = manifest["chunks_done"]
    if cid not in done:
        done.append(cid)
    prefix = result.controller + "-"
    manifest["controllers"][result.controller]["fatal"] = sum(
        records.get(c, {}).get("fatal", 0) for c in done if c.startswith(prefix) and c[len(prefix):].isdigit())
    write_manifest(out_dir, manifest)


def merge(out_dir: str, spec: SweepSpec, manifest: dict) -> list:
    """Merge the finished chunks into results.csv (and results.json), sorted by controller (in the spec's
    order) and member id; returns the rows as strings.  Each chunk's bytes are checked against the
    manifest (SHA-256, row count) before they are parsed, and must hold the members of its place in the
    plan exactly once.

    Raises:
      SweepError: a chunk is not done, or does not match the manifest or the plan (nothing is written)."""
    cols = columns(spec)
    rows = []
    done = set(manifest["chunks_done"])
    records = manifest.get("chunks", {})
    for name in spec.controllers:
        entry = manifest["controllers"][name]
        for k, s, e in plan_chunks(entry["n_members"], entry["batch_shape"]):
            cid = chunk_id(name, k)
            if cid not in done:
                raise SweepError(f"chunk {cid} is not done: pass --resume to run it")
            path = chunk_path(out_dir, cid)
            got = parse_chunk(check_chunk_file(path, cid, records.get(cid), e - s), path, cid, cols)
            if manifest.get("logs") is not None:
                saved_logs.check_log(out_dir, cid, records.get(cid), e - s)
            try:
                ids = sorted(int(r["member_id"]) for r in got)
            except ValueError:
                ids = None
            if ids != list(range(s, e)) or any(r["controller"] != name for r in got):
                raise bad_chunk(path, cid, f"does not hold members {s}..{e - 1} of {name} exactly once")
            got.sort(key=lambda r: int(r["member_id"]))
            rows.extend(got)
    outputs = [RESULTS] + ([RESULTS_JSON] if len(rows) <= JSON_MAX_ROWS else [])
    if spec.grid.axis(SEED) is not None:
        outputs.append(SEEDS_SUMMARY)
    manifest["outputs"] = sorted(set(manifest.get("outputs", [])) | set(outputs))
    write_manifest(out_dir, manifest)  # listed before they are written: a rerun may replace them
    checked_write(os.path.join(out_dir, RESULTS), rows_text(rows, cols))
    if len(rows) <= JSON_MAX_ROWS:
        checked_write(os.path.join(out_dir, RESULTS_JSON), json.dumps([typed_row(r) for r in rows], indent=1))
    manifest["complete"] = True
    write_manifest(out_dir, manifest)
    return rows


def write_seeds_summary(out_dir: str, rows, cols, *, float_format: str) -> str:
    """Write the seeds summary (:func:`quadload_jax.sweep.report.seeds_summary`) to ``OUT/seeds_summary.csv``
    atomically (floats in ``float_format``, :meth:`SweepSpec.metric_format`); returns its path."""
    path = os.path.join(out_dir, SEEDS_SUMMARY)
    checked_write(path, rows_text(rows, cols, float_format=float_format))
    return path
