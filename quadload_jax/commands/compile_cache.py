"""The on-disk cache of compiled programs (``--compile-cache``), set at the command boundary.

Compiling the closed loop costs seconds per controller (the MPC's program the most); the numbers it runs
on change from call to call but the program does not.  JAX's persistent compilation cache stores each
compiled program on disk keyed by the program, its compile options and the backend, so a later
``quadload`` process that builds the same program (same controller, precision, device count, chunk size,
mission and plant structure -- any values) loads it instead of compiling it again.  Results are the same
bit for bit: the cached executable is the one that would be compiled.

Where: ``--compile-cache DIR``; else the environment's ``QUADLOAD_COMPILE_CACHE`` (a directory, or ``off``);
else JAX's own ``JAX_COMPILATION_CACHE_DIR`` when set; else ``$XDG_CACHE_HOME/quadload_jax/xla``
(``~/.cache/quadload_jax/xla``).  ``--compile-cache off`` compiles everything afresh and writes nothing.
The directory is the trust boundary: JAX's entries are machine code and the stored programs are code too,
so it is created ``0700`` and a directory not owned by this user, or writable by its group or by others, is
refused with a one-line note (the run goes on uncached).  Entries are a few KB to ~0.25 MB (the paper sweep
leaves ~60, under 1 MB in all); delete the directory to empty it.  A damaged JAX entry (a killed write: JAX
writes entries in place and never replaces one) is found by :func:`remove_damaged_entries` and removed, so
it is compiled and written again.

A sweep and ``quadload simulate`` also keep each closed loop's program as exported StableHLO in the
directory's ``programs/`` (:mod:`quadload_jax.simulation.executables`: verified before it is read, at most 64): a
later run with the same program skips tracing and lowering it, which JAX's cache alone still does.
"""

from __future__ import annotations

import os
import stat
import sys
import time

import jax

from ..simulation import executables

#: Environment variable naming the cache directory (or ``off``) when ``--compile-cache`` is not given.
ENV = "QUADLOAD_COMPILE_CACHE"

#: Programs that compile faster than this (s) are not written.  JAX's default is 1 s; 0 also keeps the
#: dozens of small programs that building a sweep's inputs compiles (10-30 ms each, ~3 s per controller
#: together; measured on the paper sweep: PD's "compiled in" 11.3 s cold, 7.9 s warm with 0.5 s, 3.7 s
#: warm with 0).
MIN_COMPILE_TIME_S = 0.0

#: The suffix of JAX's cache entries (``<module>-<hash>-cache``).
JAX_SUFFIX = "-cache"
#: The file whose modification time is when JAX's entries were last checked.
CHECKED = ".checked"
#: Entries modified less than this long (s) before a check are checked again next time.
WRITING_S = 1.0


def default_dir() -> str:
    """``$XDG_CACHE_HOME/quadload_jax/xla``, ``~/.cache/quadload_jax/xla`` without it."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "quadload_jax", "xla")


def resolve(option: str | None) -> str | None:
    """The cache directory ``--compile-cache`` (``option``; None: not given) selects, or None for none."""
    choice = option if option is not None else os.environ.get(ENV)
    if choice is None:
        choice = os.environ.get("JAX_COMPILATION_CACHE_DIR") or default_dir()
    choice = choice.strip()
    if choice.lower() in ("off", "none", ""):
        return None
    return os.path.abspath(os.path.expanduser(choice))


def set_compile_cache(option: str | None) -> str | None:
    """Turn the persistent compilation cache on in this process (and in the worker processes it starts)
    at the directory :func:`resolve` gives; returns it, or None where the cache is off or the directory cannot
    be trusted or made (then a one-line note on stderr and the run goes on, compiling as usual).

    The directory is created ``0700``; one that is not owned by this user or is writable by its group or by
    others is refused (:func:`quadload_jax.simulation.executables.untrusted_reason`): both JAX's entries and the stored
    programs are code this process runs.  Damaged JAX entries are removed (:func:`remove_damaged_entries`).
    """
    path = resolve(option)
    if path is None:
        return None
    reason = executables.private_dir(path)
    if reason is not None:
        print(f"quadload: compile cache off ({reason})", file=sys.stderr)
        return None
    removed = remove_damaged_entries(path)
    if removed:
        print(f"quadload: compile cache: removed {removed} damaged entr{'y' if removed == 1 else 'ies'} "
              f"(compiled again)", file=sys.stderr)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path  # Ray workers and other child processes
    return path


def _entry_intact(path: str) -> bool:
    """Whether JAX's cache entry at ``path`` decompresses (zlib's and zstd's checksums catch a truncated or
    edited entry) into an executable and its compile time."""
    try:
        from jax._src import compilation_cache as jcc
    except ImportError:  # another JAX: nothing to check with
        return True
    try:
        with open(path, "rb") as fh:
            data = jcc.decompress_executable(fh.read())
        jcc.extract_executable_and_time(data)
        return len(data) > 4
    except Exception:  # noqa: BLE001 - any failure to read it back is damage
        return False


def remove_damaged_entries(path: str) -> int:
    """Remove JAX's cache entries in ``path`` that do not decompress (a killed write, an edited file), so that
    JAX compiles and writes them again instead of warning on every run (JAX never overwrites an entry).

    Only entries changed since the last check are read: the check's time, less :data:`WRITING_S` (an entry
    being written meanwhile is read again next time), is the modification time of the file :data:`CHECKED`.
    An entry another process is still writing may be removed: it is compiled again, never run damaged.
    Entries written under a permissive umask lose their group's and others' write permission."""
    stamp = os.path.join(path, CHECKED)
    try:
        since = os.stat(stamp).st_mtime
    except OSError:
        since = 0.0
    now = time.time()
    checked_up_to = now - WRITING_S
    removed = 0
    try:
        names = os.listdir(path)
    except OSError:
        return 0
    for name in names:
        if not name.endswith(JAX_SUFFIX):
            continue
        p = os.path.join(path, name)
        try:
            st = os.lstat(p)
            if st.st_mtime >= since and st.st_mode & 0o022:  # written under a permissive umask
                os.chmod(p, stat.S_IMODE(st.st_mode) & 0o755)
        except OSError:
            continue
        if st.st_mtime >= since and not _entry_intact(p):
            for victim in (p, p[: -len(JAX_SUFFIX)] + "-atime"):
                try:
                    os.remove(victim)
                except OSError:
                    pass
            removed += 1
    try:
        with open(stamp, "a"):
            pass
        os.utime(stamp, (checked_up_to, checked_up_to))
    except OSError:
        pass
    return removed
