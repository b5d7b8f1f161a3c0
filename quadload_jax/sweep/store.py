"""A sweep's folder: the manifest, one CSV file per finished chunk, and the merged results.

Layout of ``OUT``: ``manifest.json`` (spec, its SHA-256, batch shape and device count per controller, the
chunk ids done), ``chunks/<controller>-<index>.csv``, and at the end ``results.csv`` (+ ``results.json``
up to :data:`JSON_MAX_ROWS` rows; + ``seeds_summary.csv`` when the grid has a ``seed`` axis).  Every file
is written atomically (:func:`quadload_jax.io.atomic_write`): a chunk file first, then the manifest that
lists it, so a kill loses at most the chunk in flight and ``--resume`` trusts what the manifest lists.
"""

from __future__ import annotations

import json
import os
import time

from ..io import atomic_write, csv_text, read_csv, remove_stale_temporaries
from .spec import MANIFEST_VERSION, SweepSpec, columns

MANIFEST = "manifest.json"
CHUNK_DIR = "chunks"
RESULTS = "results.csv"
RESULTS_JSON = "results.json"
SEEDS_SUMMARY = "seeds_summary.csv"
#: results.json is written besides results.csv up to this many rows.
JSON_MAX_ROWS = 100_000

_INT_COLS = ("member_id", "status", "seed")
_STR_COLS = ("controller", "plant", "load_estimate", "status_text")


class SweepError(Exception):
    """A sweep that cannot go on (a manifest of another sweep, an unfinished one, failed chunks)."""


def chunk_id(controller: str, index: int) -> str:
    return f"{controller}-{index:06d}"


def chunk_path(out_dir: str, cid: str) -> str:
    return os.path.join(out_dir, CHUNK_DIR, cid + ".csv")


def plan_chunks(n_members: int, batch_shape: int) -> list:
    """``[(index, start, stop)]``: members ``0..n_members-1`` in chunks of ``batch_shape`` (the last shorter)."""
    return [(k, s, min(s + batch_shape, n_members)) for k, s in enumerate(range(0, n_members, batch_shape))]


def rows_text(rows, cols, *, float_format: str | None = None) -> str:
    """A chunk's or the results' CSV text (``\\n`` line ends; floats in ``float_format``, strings as given)."""
    return csv_text(rows, cols, float_format=float_format, lineterminator="\n")


def typed_row(row: dict) -> dict:
    """A results.csv row (strings) as Python values (ints, floats, None for empty cells)."""
    out = {}
    for k, v in row.items():
        if k in _STR_COLS:
            out[k] = v
        elif v == "" or v is None:
            out[k] = None
        elif k in _INT_COLS:
            out[k] = int(v)
        else:
            out[k] = float(v)
    return out


# --------------------------------------------------------------------------------------------------------
# The manifest.


def read_manifest(out_dir: str) -> dict | None:
    path = os.path.join(out_dir, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError) as e:
        raise SweepError(f"cannot read the manifest {path}: {e}") from None


def write_manifest(out_dir: str, manifest: dict) -> None:
    manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    atomic_write(os.path.join(out_dir, MANIFEST), json.dumps(manifest, indent=1))


def controller_entry(manifest: dict, name: str, n_members: int, batch_shape: int, n_devices: int) -> dict:
    """The manifest's entry of controller ``name``, created with this batch shape if it has none."""
    entry = manifest["controllers"].get(name)
    if entry is None:
        entry = {"n_members": n_members, "batch_shape": batch_shape, "devices": n_devices,
                 "chunks_total": len(plan_chunks(n_members, batch_shape)), "fatal": 0}
        manifest["controllers"][name] = entry
    return entry


def prepare(out_dir: str, spec: SweepSpec, *, resume: bool, restart: bool, err) -> dict:
    """Create the folder and return the manifest to continue (a fresh one unless resuming the same spec).

    A finished sweep in ``out_dir`` is replaced quietly; an unfinished one only with ``restart`` (``resume``
    continues it, and refuses one of other settings).  Chunks the manifest lists but the folder lacks are
    dropped from it, so they run again.
    """
    os.makedirs(os.path.join(out_dir, CHUNK_DIR), exist_ok=True)
    remove_stale_temporaries(os.path.join(out_dir, CHUNK_DIR))
    digest = spec.digest()
    old = read_manifest(out_dir)
    if old is not None and not restart:
        same = old.get("spec_hash") == digest
        if resume and not same:
            theirs = old.get("spec_hash", "?")[:12]
            raise SweepError(f"{out_dir} holds a sweep with other settings (spec hash {theirs}, this one "
                             f"{digest[:12]}): resume it with its own options, or use another --out")
        if resume and same:
            old["chunks_done"] = [c for c in old["chunks_done"] if os.path.exists(chunk_path(out_dir, c))]
            return old
        if not old.get("complete", False):
            n_done = len(old.get("chunks_done", []))
            raise SweepError(f"{out_dir} holds an unfinished sweep ({n_done} chunks done): pass --resume to "
                             f"continue it or --restart to discard it")
    if old is not None:
        for cid in old.get("chunks_done", []):
            p = chunk_path(out_dir, cid)
            if os.path.exists(p):
                os.unlink(p)
        if old.get("complete") is False or restart:
            print(f"quadload: starting over in {out_dir} (the earlier sweep there is discarded)", file=err)
    for name in (RESULTS, RESULTS_JSON, SEEDS_SUMMARY):
        p = os.path.join(out_dir, name)
        if os.path.exists(p):
            os.unlink(p)
    manifest = {"version": MANIFEST_VERSION, "spec_hash": digest, "spec": spec.to_json(), "controllers": {},
                "chunks_done": [], "complete": False, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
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
    """Write a finished chunk (a :class:`~quadload_jax.sweep.runner.ChunkResult`) atomically, then list it
    in the manifest (atomically).  ``float_format``: of its metric cells (:meth:`SweepSpec.metric_format`)."""
    cid = chunk_id(result.controller, result.index)
    atomic_write(chunk_path(out_dir, cid), rows_text(result.rows, cols, float_format=float_format))
    done = manifest["chunks_done"]
    if cid not in done:
        done.append(cid)
    entry = manifest["controllers"][result.controller]
    entry["fatal"] = entry.get("fatal", 0) + result.n_fatal
    write_manifest(out_dir, manifest)


def merge(out_dir: str, spec: SweepSpec, manifest: dict) -> list:
    """Merge the finished chunks into results.csv (and results.json), sorted by controller (in the spec's
    order) and member id; returns the rows as strings.

    Raises SweepError if a chunk is missing or a member appears twice or not at all."""
    cols = columns(spec)
    rows = []
    done = set(manifest["chunks_done"])
    for name in spec.controllers:
        entry = manifest["controllers"][name]
        got = []
        for k in range(entry["chunks_total"]):
            cid = chunk_id(name, k)
            if cid not in done:
                raise SweepError(f"chunk {cid} is not done")
            got.extend(read_csv(chunk_path(out_dir, cid)))
        ids = [int(r["member_id"]) for r in got]
        if sorted(ids) != list(range(entry["n_members"])):
            raise SweepError(f"the chunks of {name} do not hold members 0..{entry['n_members'] - 1} exactly once")
        got.sort(key=lambda r: int(r["member_id"]))
        rows.extend(got)
    atomic_write(os.path.join(out_dir, RESULTS), rows_text(rows, cols))
    if len(rows) <= JSON_MAX_ROWS:
        atomic_write(os.path.join(out_dir, RESULTS_JSON), json.dumps([typed_row(r) for r in rows], indent=1))
    manifest["complete"] = True
    write_manifest(out_dir, manifest)
    return rows


def write_seeds_summary(out_dir: str, rows, cols, *, float_format: str) -> str:
    """Write the seeds summary (:func:`quadload_jax.sweep.report.seeds_summary`) to ``OUT/seeds_summary.csv``
    atomically (floats in ``float_format``, :meth:`SweepSpec.metric_format`); returns its path."""
    path = os.path.join(out_dir, SEEDS_SUMMARY)
    atomic_write(path, rows_text(rows, cols, float_format=float_format))
    return path
