"""The files of a sweep's folder and their checks: the file names, chunk ids and the chunk plan, the
folder's lock, chunk files checked against their manifest records, and what a manifest lists (the manifest
itself, the chunks' writing and the merge: :mod:`quadload_jax.sweep.store`).

A chunk file counts only when its bytes match the SHA-256 and row count of its manifest record
(:func:`check_chunk_file`); a folder holding a results file that no manifest there lists is refused
(:func:`refuse_foreign_outputs`).  Every failure is a one-line :class:`SweepError`.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import io
import os
import re
import socket
import time

from ..io import csv_text, remove_stale_temporaries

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
# The lock, chunk records, the files a manifest lists.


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


def chunk_folder(out_dir: str, name: str) -> str:
    """``out_dir/name``, created, with the temporary files of killed writes removed."""
    chunks = os.path.join(out_dir, name)
    try:
        os.makedirs(chunks, exist_ok=True)
        remove_stale_temporaries(chunks)
    except OSError as e:
        raise SweepError(f"cannot prepare {chunks}: {e.strerror or e}") from None
    return chunks
