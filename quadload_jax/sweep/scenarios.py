"""Scenario sweeps: pickup, set-down and release (:mod:`quadload_jax.missions.load_handling`) over load mass x scenario
parameter (climb rate, or release time) x cable length x seed, batched, chunked and resumable.

Every member is one closed loop of its own scenario: its mission (the vertical profile, or the square),
its start (the load resting on the ground below the vehicle, slack; or hanging taut) and, for ``release``,
its release time, all batched in one jitted, vmapped :func:`~quadload_jax.simulation.batch.batched_rollout` per chunk.
Each run is reduced in the same call to :func:`~quadload_jax.missions.load_handling.scenario_metrics` (peak tension,
peak jerk impulse, lift-off, touchdown, peak swing, slack share, load height), the tracking error and the
status; the logged series are not kept.  World frame z up, ground z = 0, SI units.

The folder: ``scenario_spec.json`` (what is computed), ``scenario_manifest.json`` (the spec's SHA-256, the
chunk size, the plan's shape, each finished chunk's SHA-256 and row count), ``chunks/<controller>-<k>.csv``
written atomically as each chunk finishes (then the manifest that lists it), and ``results.csv``
(:data:`SCENARIO_COLUMNS`, one row per controller x member) when all are done, assembled from chunk bytes
checked against the manifest.  An interrupted sweep resumes from the chunks on disk (``resume=True``) and
loses nothing that had finished.

What a sweep computes and one chunk's batched call are :mod:`quadload_jax.sweep.scenario_runs`'s (re-exported
here); this module keeps the folder.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time

import jax

from ..model import plant as plant_mod
from ..io import csv_text
from .scenario_runs import (SCENARIO_AXIS, SCENARIO_COLUMNS, ScenarioSweep, controller_setup,  # noqa: F401
                            member_scenario, run_chunk, run_duration)  # (the runs' names, re-exported)
from .store import MANIFEST as SWEEP_MANIFEST
from .store import (SweepError, bad_chunk, check_chunk_file, checked_write, chunk_folder, file_record, hold_lock,
                    is_chunk_id, parse_chunk, precheck, refuse_foreign_outputs, remove_listed)

SPEC_FILE = "scenario_spec.json"
#: The scenario sweep's manifest: spec SHA-256, chunk size and plan, each chunk's SHA-256 and row count.
MANIFEST = "scenario_manifest.json"
SCENARIO_MANIFEST_VERSION = 1
FLOAT_FORMAT = ".9g"  # float32's every digit (float64 sweeps keep 17)
RESULTS = "results.csv"
CHUNKS = "chunks"


_TEXT = ("controller", "scenario", "plant", "cable", "status_text")
_INT = ("member_id", "seed", "status")


def _typed(row: dict) -> dict:
    """A chunk file's row (strings) as the values :func:`run_chunk` made."""
    return {k: v if k in _TEXT else int(v) if k in _INT else float(v) for k, v in row.items()}


def chunk_file(out_dir: str, controller: str, k: int) -> str:
    return os.path.join(out_dir, CHUNKS, f"{controller}-{k:05d}.csv")


def _chunk_id(controller: str, k: int) -> str:
    return f"{controller}-{k:05d}"


def _plan(sweep: ScenarioSweep, chunk_size: int) -> list:
    """``[(controller, k, first member id, stop)]`` of every chunk."""
    n = len(sweep.members())
    return [(c, k, s, min(s + chunk_size, n)) for c in sweep.controllers for k, s in enumerate(range(0, n, chunk_size))]


def _write_manifest(out_dir: str, manifest: dict) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    checked_write(os.path.join(out_dir, MANIFEST), json.dumps(manifest, indent=1))


def _manifest_problem(m) -> str | None:
    """What is wrong with a scenario manifest's structure (None: nothing)."""
    if not isinstance(m, dict):
        return "not a JSON object"
    for key, kind in (("version", int), ("spec_sha256", str), ("chunk_size", int), ("batch_shape", int),
                      ("n_members", int), ("controllers", list), ("chunks", dict), ("outputs", list),
                      ("complete", bool)):
        if not isinstance(m.get(key), kind) or isinstance(m.get(key), bool) is not (kind is bool):
            return f"no {key}" if key not in m else f"{key} is not a {kind.__name__}"
    if m["chunk_size"] < 1:
        return "chunk_size < 1"
    if m["version"] != SCENARIO_MANIFEST_VERSION:
        return f"version {m['version']}, this program's is {SCENARIO_MANIFEST_VERSION}"
    return None


def _listed(m) -> tuple:
    """``(chunk ids, outputs)`` a scenario manifest lists (leniently: what a damaged one still lists)."""
    if not isinstance(m, dict):
        return (), ()
    ids = m.get("chunks")
    ids = tuple(c for c in ids if is_chunk_id(c)) if isinstance(ids, dict) else ()
    outs = m.get("outputs")
    outs = tuple(n for n in outs if n in (RESULTS,)) if isinstance(outs, list) else ()
    return ids, outs


def _prepare(sweep: ScenarioSweep, out_dir: str, spec_text: str, chunk_size: int, *, resume: bool,
             restart: bool) -> dict:
    """The manifest to continue (the folder's, its chunks checked) or a fresh one (only the files the
    folder's manifest lists are removed).  Call it holding the folder's lock."""
    chunks = chunk_folder(out_dir, CHUNKS)
    precheck(out_dir, (MANIFEST,), (), (SWEEP_MANIFEST,))
    digest = hashlib.sha256(spec_text.encode()).hexdigest()
    mpath, spec_path = os.path.join(out_dir, MANIFEST), os.path.join(out_dir, SPEC_FILE)
    old = problem = None
    if os.path.lexists(mpath):
        try:
            with open(mpath, "rb") as fh:
                old = json.loads(fh.read().decode("utf-8"))
            problem = _manifest_problem(old)
        except (OSError, ValueError) as e:
            problem = f"unreadable: {type(e).__name__}"
        if problem is not None and not restart:
            raise SweepError(f"{mpath} cannot be used ({problem}): --restart redoes the sweep")
    elif os.path.lexists(spec_path) and not restart:
        raise SweepError(f"{out_dir} holds a scenario sweep without {MANIFEST} (an older version's: its chunks "
                         f"cannot be verified): --restart redoes it")
    if problem is None and old is not None and not restart:
        if old["spec_sha256"] != digest:
            raise SweepError(f"{out_dir} holds another scenario sweep: give another --out, or --restart")
        if not resume:
            raise SweepError(f"{out_dir} holds this sweep already: --resume to continue it, --restart to redo it")
        return _resumable(sweep, out_dir, spec_text, old, chunk_size)
    ids, outs = _listed(old)
    if old is None and os.path.lexists(spec_path):
        outs = (RESULTS,)  # an older version's folder: its results.csv is the sweep's
    refuse_foreign_outputs(out_dir, (RESULTS,), outs)
    remove_listed([os.path.join(chunks, c + ".csv") for c in ids] + [os.path.join(out_dir, n) for n in outs])
    n = len(sweep.members())
    manifest = {"version": SCENARIO_MANIFEST_VERSION, "spec_sha256": digest, "chunk_size": int(chunk_size),
                "batch_shape": min(int(chunk_size), n), "n_members": n, "controllers": list(sweep.controllers),
                "platform": jax.default_backend(), "chunks": {}, "outputs": [], "complete": False,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    _write_manifest(out_dir, manifest)
    checked_write(spec_path, spec_text)
    return manifest


def _resumable(sweep: ScenarioSweep, out_dir: str, spec_text: str, old: dict, chunk_size: int) -> dict:
    """The folder's manifest, checked against this sweep (the spec file, the chunking) and its listed chunks
    against their records; a listed chunk whose file is missing is dropped, so it runs again."""
    spec_path = os.path.join(out_dir, SPEC_FILE)
    n = len(sweep.members())
    size = old["chunk_size"]
    if (old["n_members"] != n or old["batch_shape"] != min(size, n)
            or old["controllers"] != list(sweep.controllers)):
        raise SweepError(f"{os.path.join(out_dir, MANIFEST)} does not plan the chunks of this sweep: "
                         f"--restart redoes it")
    try:
        with open(spec_path, "rb") as fh:
            on_disk = fh.read()
    except FileNotFoundError:
        on_disk = None
    except OSError as e:
        raise SweepError(f"cannot read {spec_path}: {e.strerror or e}") from None
    if on_disk is None:
        checked_write(spec_path, spec_text)  # the manifest's own file (a kill before it was written)
    elif on_disk != spec_text.encode():
        raise SweepError(f"{spec_path} does not match the sweep's manifest (edited or damaged): --restart redoes "
                         f"the sweep")
    if size != chunk_size:
        print(f"quadload: resuming with the sweep's chunk size {size} (not {chunk_size})", file=sys.stderr)
    if old.get("platform") not in (None, jax.default_backend()):
        print(f"quadload: this sweep was started on {old['platform']}, resumed on {jax.default_backend()}: its "
              f"rows may differ from an uninterrupted run in the last digits", file=sys.stderr)
    planned = {_chunk_id(c, k): e - s for c, k, s, e in _plan(sweep, size)}
    records = {}
    for cid, rec in old["chunks"].items():
        path = os.path.join(out_dir, CHUNKS, f"{cid}.csv")
        if cid not in planned:
            raise SweepError(f"{os.path.join(out_dir, MANIFEST)} lists a chunk {cid!r} the sweep does not plan: "
                             f"--restart redoes it")
        if not os.path.lexists(path):
            continue
        check_chunk_file(path, cid, rec, planned[cid])
        records[cid] = rec
    if len(records) != len(old["chunks"]):
        old["complete"] = False
    old["chunks"] = records
    return old


def run_scenario_sweep(sweep: ScenarioSweep, out_dir: str, *, chunk_size: int = 256, resume: bool = False,
                       restart: bool = False, progress: bool = True) -> list:
    """Run (or resume) ``sweep`` into ``out_dir``: one batched call per chunk of at most ``chunk_size``
    members and controller, each chunk's rows written as it finishes; returns every row (and writes
    ``results.csv``).

    The folder holds ``scenario_manifest.json``: the spec's SHA-256, the chunk size, the plan's shape and
    every finished chunk's SHA-256 and row count.  A resumed sweep keeps the manifest's chunk size, checks
    each chunk on disk against it, and ``results.csv`` is assembled from chunk bytes checked again; the run
    holds the folder's lock (:func:`~quadload_jax.sweep.folder.hold_lock`) throughout.  Only the files the
    manifest lists are ever removed.

    Raises:
      SweepError (one line): ``out_dir`` holds another sweep (or this one without ``resume``/``restart``),
        is in use by another run, or holds a chunk or spec file that does not match the manifest, or a
        ``results.csv`` no manifest lists; a write failed (a full disk: free space, then ``resume``).
    """
    if chunk_size < 1:
        raise SweepError(f"chunk size must be >= 1, got {chunk_size}")
    out_dir = os.path.abspath(out_dir)
    precheck(out_dir, (MANIFEST, SPEC_FILE), (RESULTS,), (SWEEP_MANIFEST,))
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise SweepError(f"cannot create {out_dir}: {e.strerror or e}") from None
    spec_text = json.dumps(sweep.to_json(), sort_keys=True) + "\n"
    with hold_lock(out_dir):
        manifest = _prepare(sweep, out_dir, spec_text, chunk_size, resume=resume, restart=restart)
        return _run(sweep, out_dir, manifest, progress)


def _run(sweep: ScenarioSweep, out_dir: str, manifest: dict, progress: bool) -> list:
    fmt = ".17g" if sweep.x64 else FLOAT_FORMAT
    members = sweep.members()
    plan = _plan(sweep, manifest["chunk_size"])
    batch_shape = manifest["batch_shape"]
    setups = {}
    t0 = time.perf_counter()
    for n, (controller, k, first, stop) in enumerate(plan):
        cid = _chunk_id(controller, k)
        if cid in manifest["chunks"]:
            continue
        t1 = time.perf_counter()
        if controller not in setups:
            setups[controller] = controller_setup(sweep, controller)
        chunk = members[first:stop]
        rows = run_chunk(sweep, controller, chunk, first, batch_shape, setups[controller])
        data = csv_text(rows, SCENARIO_COLUMNS, float_format=fmt).encode()
        checked_write(chunk_file(out_dir, controller, k), data)
        manifest["chunks"][cid] = file_record(data, len(rows))
        _write_manifest(out_dir, manifest)
        if progress:
            fatal = sum(1 for r in rows if int(r["status"]) & plant_mod.STATUS_FATAL)
            print(f"[{controller}] chunk {n + 1}/{len(plan)}: {len(chunk)} runs in {time.perf_counter() - t1:.1f} s"
                  f" ({fatal} fatal; {time.perf_counter() - t0:.0f} s so far)", flush=True)
    rows = []
    for controller, k, first, stop in plan:  # every chunk checked against the manifest, then parsed
        cid = _chunk_id(controller, k)
        path = chunk_file(out_dir, controller, k)
        got = parse_chunk(check_chunk_file(path, cid, manifest["chunks"].get(cid), stop - first), path, cid,
                          SCENARIO_COLUMNS)
        try:
            typed = [_typed(r) for r in got]
        except ValueError:
            raise bad_chunk(path, cid, "holds a cell that is not a number") from None
        if [r["member_id"] for r in typed] != list(range(first, stop)) or any(
                r["controller"] != controller for r in typed):
            raise bad_chunk(path, cid, f"does not hold members {first}..{stop - 1} of {controller} in order")
        rows.extend(typed)
    if RESULTS not in manifest["outputs"]:
        manifest["outputs"].append(RESULTS)
        _write_manifest(out_dir, manifest)  # listed before it is written: a rerun may replace it
    checked_write(os.path.join(out_dir, RESULTS), csv_text(rows, SCENARIO_COLUMNS, float_format=fmt))
    manifest["complete"] = True
    _write_manifest(out_dir, manifest)
    return rows
