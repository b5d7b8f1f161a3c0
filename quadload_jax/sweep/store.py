"""A sweep's folder: the lock, the manifest, one CSV file per finished chunk, and the merged results.

Layout of ``OUT``: ``manifest.json`` (spec, its SHA-256, batch shape and device count per controller, the
chunk ids done, each chunk's SHA-256 and row count, the output files written), ``chunks/<controller>-<index>.csv``,
and at the end ``results.csv`` (+ ``results.json`` up to :data:`JSON_MAX_ROWS` rows; + ``seeds_summary.csv``
when the grid has a ``seed`` axis).  Every file is written atomically (:func:`quadload_jax.io.atomic_write`):
a chunk file first, then the manifest that lists it, so a kill loses at most the chunk in flight.

What is trusted: a run holds ``OUT/.lock`` (:func:`hold_lock`) from start to end, so one sweep at a time
writes a folder.  A chunk counts only when the manifest lists it with the SHA-256 and row count of its file:
both are checked on ``--resume`` and again, on the bytes that are parsed, before ``results.csv`` is
assembled; any mismatch stops the sweep with one line naming the chunk (:class:`SweepError`).  A sweep
removes only files its own manifest lists, and refuses a folder holding a results file that no manifest
there lists.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import json
import os
import re
import socket
import time

from ..io import atomic_write, csv_text, remove_stale_temporaries
from .grid import SEED
from .spec import MANIFEST_VERSION, SweepSpec, columns

MANIFEST = "manifest.json"
CHUNK_DIR = "chunks"
RESULTS = "results.csv"
RESULTS_JSON = "results.json"
SEEDS_SUMMARY = "seeds_summary.csv"
#: The lock file of a sweep's folder (its holder's pid and host inside).
LOCK = ".lock"
#: results.json is written besides results.csv up to this many rows.
JSON_MAX_ROWS = 100_000
#: The files of a sweep besides its chunks (the manifest's ``outputs`` name some of them).
OUTPUTS = (RESULTS, RESULTS_JSON, SEEDS_SUMMARY)
#: Files of a scenario sweep (:mod:`quadload_jax.sweep.scenarios`): a plain sweep refuses a folder holding one.
SCENARIO_FILES = ("scenario_manifest.json", "scenario_spec.json")

_INT_COLS = ("member_id", "status", "seed")
_STR_COLS = ("controller", "plant", "load_estimate", "status_text")
_CHUNK_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*-[0-9]{5,6}\Z")
_SHA256 = re.compile(r"[0-9a-f]{64}\Z")


class SweepError(Exception):
    """A sweep that cannot go on (a manifest of another sweep, an unfinished one, failed chunks, a chunk
    that does not match the manifest, a folder in use)."""


def is_chunk_id(cid) -> bool:
    """A chunk id (``<controller>-<index>``, a plain file name): what a manifest may list."""
    return isinstance(cid, str) and _CHUNK_ID.match(cid) is not None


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


_ANSI = re.compile(r"\x1b\[[0-9;?]*[ -/]*[@-~]")


def one_line(e: BaseException) -> str:
    """An exception as one line: its type and the first non-empty line of its message, without terminal
    colour codes."""
    first = next((line.strip() for line in str(e).splitlines() if line.strip()), "")
    return _ANSI.sub("", f"{type(e).__name__}: {first}").replace("\x1b", "")[:300]


# --------------------------------------------------------------------------------------------------------
# The lock, checked writes, chunk records.


def _holder(fd: int) -> str:
    """``pid N`` (``on host H`` when another host's) of the lock file's holder, as it wrote them."""
    for _ in range(20):  # the holder writes its pid right after taking the lock
        words = os.pread(fd, 256, 0).decode("ascii", "replace").split()
        if words:
            break
        time.sleep(0.05)
    pid = words[0] if words and words[0].isdigit() else "unknown"
    host = words[1] if len(words) > 1 else None
    return f"pid {pid}" + (f" on host {host}" if host and host != socket.gethostname() else "")


@contextlib.contextmanager
def hold_lock(out_dir: str):
    """Hold ``OUT/.lock`` (``flock``, exclusive) for the ``with`` block; the operating system releases it
    when the process ends, killed or not.  The holder's pid and host are written into it.

    Raises:
      SweepError: another process holds it (the message names the folder and the holder's pid), or it
        cannot be opened or locked.
    """
    path = os.path.join(out_dir, LOCK)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as e:
        raise SweepError(f"cannot open the lock file {path}: {e.strerror or e}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SweepError(f"{out_dir} is in use by another sweep ({_holder(fd)}): wait for it to end, "
                             f"or use another --out") from None
        except OSError as e:
            raise SweepError(f"cannot lock {path}: {e.strerror or e}") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        except OSError:
            pass  # the lock holds without its note (a full disk)
        yield
    finally:
        os.close(fd)


def checked_write(path: str, data) -> None:
    """:func:`~quadload_jax.io.atomic_write`, an ``OSError`` (a full disk) as a one-line :class:`SweepError`:
    the file is not replaced, so the folder stays as consistent as before."""
    try:
        atomic_write(path, data)
    except OSError as e:
        raise SweepError(f"cannot write {path}: {e.strerror or e}; the folder is consistent: free the space "
                         f"(or fix the cause), then rerun with --resume") from None


def file_record(data: bytes, n_rows: int, **extra) -> dict:
    """A chunk's manifest record: the SHA-256 of its bytes and its row count."""
    return {"sha256": hashlib.sha256(data).hexdigest(), "rows": int(n_rows), **extra}


def bad_chunk(path: str, cid: str, what: str) -> SweepError:
    return SweepError(f"chunk {cid} ({path}) {what}: pass --restart to start the sweep over, or delete that file "
                      f"and pass --resume to run the chunk again")


def check_chunk_file(path: str, cid: str, record, n_rows: int) -> bytes:
    """The bytes of a chunk file once they match its manifest ``record`` (SHA-256 and row count, which must
    be ``n_rows``, the plan's); a :class:`SweepError` naming the chunk otherwise."""
    if not isinstance(record, dict):
        raise bad_chunk(path, cid, "has no SHA-256 in the manifest (it cannot be verified)")
    if record.get("rows") != n_rows:
        raise bad_chunk(path, cid, f"has {record.get('rows')} rows in the manifest, the plan {n_rows}")
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise bad_chunk(path, cid, f"cannot be read ({e.strerror or e})") from None
    if hashlib.sha256(data).hexdigest() != record.get("sha256"):
        raise bad_chunk(path, cid, "does not match its SHA-256 in the manifest (edited, truncated or replaced)")
    return data


def parse_chunk(data: bytes, path: str, cid: str, cols) -> list:
    """Rows (dicts of strings) of verified chunk bytes with exactly the header ``cols``."""
    try:
        reader = csv.DictReader(io.StringIO(data.decode("utf-8"), newline=""))
        rows = list(reader)
        header = reader.fieldnames
    except (UnicodeDecodeError, csv.Error) as e:
        raise bad_chunk(path, cid, f"is not CSV text ({type(e).__name__})") from None
    if list(header or ()) != list(cols) or any(None in r or None in r.values() for r in rows):
        raise bad_chunk(path, cid, "does not have the sweep's columns")
    return rows


def listed_files(manifest) -> tuple:
    """``(chunk ids, output names)`` a manifest lists, taken leniently (a damaged one lists what it still
    can; an id that is not a chunk id, or a name that is not an output, is ignored).  A manifest without
    ``outputs`` lists the outputs a finished sweep writes (a folder of an older version)."""
    if not isinstance(manifest, dict):
        return (), ()
    ids = manifest.get("chunks_done")
    ids = tuple(c for c in ids if is_chunk_id(c)) if isinstance(ids, list) else ()
    outs = manifest.get("outputs")
    if outs is None:
        outs = OUTPUTS if manifest.get("complete") is True else ()
    outs = tuple(n for n in outs if n in OUTPUTS) if isinstance(outs, (list, tuple)) else ()
    return ids, outs


def refuse_foreign_outputs(out_dir: str, names: tuple, listed) -> None:
    """Refuse a folder holding one of ``names`` that its manifest does not list (the user's own file)."""
    for name in names:
        p = os.path.join(out_dir, name)
        if os.path.lexists(p) and name not in listed:
            raise SweepError(f"{out_dir} holds {name}, which no sweep manifest there lists: move it away, or "
                             f"use another --out")


def precheck(out_dir: str, manifests: tuple, outputs: tuple, others: tuple) -> None:
    """Before a run creates anything in ``out_dir`` (its lock file included): refuse a folder that holds a
    file of the other kind of sweep (``others``), or one of ``outputs`` while none of ``manifests`` is there
    (the user's own results).  Checked again, holding the lock, when the run prepares the folder."""
    if not os.path.isdir(out_dir):
        return
    for name in others:
        if os.path.lexists(os.path.join(out_dir, name)):
            raise SweepError(f"{out_dir} holds another kind of sweep ({name}): use another --out")
    if not any(os.path.lexists(os.path.join(out_dir, m)) for m in manifests):
        refuse_foreign_outputs(out_dir, outputs, ())


def remove_listed(paths) -> None:
    """Delete these files (a manifest's own) where they exist."""
    for p in paths:
        try:
            os.unlink(p)
        except FileNotFoundError:
            pass
        except OSError as e:
            raise SweepError(f"cannot remove {p}: {e.strerror or e}") from None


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
        if not os.path.lexists(path):
            continue
        check_chunk_file(path, cid, records.get(cid), _chunk_rows(old, cid))
        done.append(cid)
    if len(done) != len(old["chunks_done"]):
        old["complete"] = False
    old["chunks_done"] = done
    old.setdefault("outputs", list(listed_files(old)[1]))
    return old


def chunk_folder(out_dir: str, name: str) -> str:
    """``out_dir/name``, created, with the temporary files of killed writes removed."""
    chunks = os.path.join(out_dir, name)
    try:
        os.makedirs(chunks, exist_ok=True)
        remove_stale_temporaries(chunks)
    except OSError as e:
        raise SweepError(f"cannot prepare {chunks}: {e.strerror or e}") from None
    return chunks


def prepare(out_dir: str, spec: SweepSpec, *, resume: bool, restart: bool, err) -> dict:
    """Create the folder and return the manifest to continue (a fresh one unless resuming the same spec).
    Call it holding the folder's lock (:func:`hold_lock`).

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
            refuse_foreign_outputs(out_dir, OUTPUTS, listed_files(old)[1])
            return _resumable(out_dir, spec, old)
        if not old["complete"]:
            n_done = len(old["chunks_done"])
            raise SweepError(f"{out_dir} holds an unfinished sweep ({n_done} chunks done): pass --resume to "
                             f"continue it or --restart to discard it")
    ids, outs = listed_files(old)
    refuse_foreign_outputs(out_dir, OUTPUTS, outs)
    remove_listed([chunk_path(out_dir, c) for c in ids] + [os.path.join(out_dir, n) for n in outs])
    if old is not None and (old.get("complete") is False or restart):
        print(f"quadload: starting over in {out_dir} (the earlier sweep there is discarded)", file=err)
    manifest = {"version": MANIFEST_VERSION, "spec_hash": digest, "spec": spec.to_json(), "controllers": {},
                "chunks_done": [], "chunks": {}, "outputs": [], "complete": False,
                "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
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
    in the manifest with its SHA-256 and row count (atomically).  ``float_format``: of its metric cells
    (:meth:`SweepSpec.metric_format`)."""
    cid = chunk_id(result.controller, result.index)
    data = rows_text(result.rows, cols, float_format=float_format).encode()
    checked_write(chunk_path(out_dir, cid), data)
    records = manifest.setdefault("chunks", {})
    records[cid] = file_record(data, len(result.rows), fatal=int(result.n_fatal))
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
