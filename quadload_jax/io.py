"""Files, once: atomic writes, CSV tables, output-path checks.

Every file the project writes goes through :func:`atomic_write`: the data goes to a temporary file beside
the target, is flushed and fsynced, and is renamed into place (``os.replace``), then the directory is
fsynced, so a reader sees the old file or the new one, never half of one, and a crash leaves no partial
output.  A temporary file of an interrupted write is removed (or, after a kill, swept by
:func:`remove_stale_temporaries`).
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
import time

#: Prefix of the temporary files of :func:`atomic_write`.
TMP_PREFIX = ".tmp-"


class OutputError(ValueError):
    """An output path that cannot be written (the command line turns it into one line and exit code 2)."""


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: The process's umask, read once (reading it means setting it, which is not thread-safe).
_UMASK = _read_umask()


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, data, *, mode: int | None = None) -> str:
    """Write ``data`` to ``path`` atomically; returns the absolute path.

    Args:
      path: the target file (its directory must exist).
      data: ``bytes``, ``str`` (UTF-8), or a callable ``write(fh)`` that writes to a binary file object
        (e.g. ``lambda fh: np.savez(fh, **arrays)`` or a Matplotlib ``savefig``).
      mode: the file's permissions (default: an ordinary file's, ``0666`` less the umask).
    """
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=TMP_PREFIX, suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as fh:
            if callable(data):
                data(fh)
            else:
                fh.write(data.encode() if isinstance(data, str) else data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK if mode is None else mode)  # mkstemp makes it private
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(parent)
    return path


def remove_stale_temporaries(directory, max_age_s: float | None = None) -> int:
    """Delete the temporary files that killed :func:`atomic_write` calls left in ``directory`` (only those
    older than ``max_age_s`` where given: a directory other processes write too); returns how many."""
    n = 0
    now = time.time()
    for name in os.listdir(directory):
        if name.startswith(TMP_PREFIX):
            p = os.path.join(directory, name)
            try:
                if max_age_s is None or now - os.lstat(p).st_mtime > max_age_s:
                    os.unlink(p)
                    n += 1
            except FileNotFoundError:  # another process's, renamed or removed meanwhile
                pass
    return n


def csv_text(rows, columns, *, float_format: str | None = None, lineterminator: str = "\r\n") -> str:
    """Dict rows as CSV text with a header line.

    Args:
      rows: iterable of dicts; keys outside ``columns`` are ignored, missing ones are empty cells.
      columns: the column names, in order.
      float_format: ``format`` spec applied to Python floats (e.g. ``'.9g'``); None writes ``str(v)``
        (shortest round-trip repr).  Other values are written with ``str``.
      lineterminator: ``'\\r\\n'`` (the csv module's default) or ``'\\n'``.
    """
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", restval="",
                       lineterminator=lineterminator)
    w.writeheader()
    for r in rows:
        if float_format is not None:
            r = {k: (format(v, float_format) if isinstance(v, float) else v) for k, v in r.items()}
        w.writerow(r)
    return buf.getvalue()


def write_csv(path, rows, columns=None, *, float_format: str | None = None, lineterminator: str = "\r\n") -> str:
    """Write dict rows to ``path`` atomically (see :func:`csv_text`; ``columns`` default: the first row's
    keys).  Returns the absolute path."""
    rows = list(rows)
    columns = tuple(columns) if columns is not None else (tuple(rows[0]) if rows else ())
    return atomic_write(path, csv_text(rows, columns, float_format=float_format, lineterminator=lineterminator))


def read_csv(path) -> list:
    """Rows of a CSV file with a header line, as dicts of strings."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def check_output_dir(path, flag: str = "--out") -> str:
    """Absolute path of an output directory that exists and is writable, or can be created.

    Raises:
      OutputError: it exists and is not a directory, its parent is missing or read-only, or it is read-only.
    """
    out = os.path.abspath(os.fspath(path))
    if os.path.exists(out) and not os.path.isdir(out):
        raise OutputError(f"{flag} {out} exists and is not a directory")
    parent = os.path.dirname(out)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        raise OutputError(f"cannot create output directory {out}")
    if os.path.isdir(out) and not os.access(out, os.W_OK):
        raise OutputError(f"output directory {out} is not writable")
    return out


def check_output_file(path, what: str = "output", suffixes: tuple | None = None) -> str:
    """Absolute path of a file that can be written (its directory exists and is writable; the file, if it
    exists, is writable; its name ends with one of ``suffixes`` when given).  Raises :class:`OutputError`."""
    path = os.path.abspath(os.fspath(path))
    if os.path.isdir(path):
        raise OutputError(f"{what} {path} is a directory")
    parent = os.path.dirname(path)
    if os.path.exists(parent) and not os.path.isdir(parent):
        raise OutputError(f"cannot write {what} {path}: {parent} is not a directory")
    if not os.path.isdir(parent):
        raise OutputError(f"cannot write {what} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"cannot write {what} {path}: directory {parent} is not writable")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise OutputError(f"cannot write {what} {path}: file is not writable")
    if suffixes and not path.lower().endswith(suffixes):
        raise OutputError(f"{what} {path} must end with one of {', '.join(suffixes)}")
    return path
