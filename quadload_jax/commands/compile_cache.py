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
The cache is trusted code (JAX's warning): keep it in a directory only you can write.  Entries are a few KB to
~0.25 MB (the paper sweep leaves 60, 0.7 MB in all); delete the directory to empty it.

A sweep also keeps each chunk's compiled program whole in the directory's ``programs/``
(:mod:`quadload_jax.executables`, 0.3-0.6 MB each, at most 64): a later sweep with the same program
loads it without tracing or lowering the closed loop, which JAX's cache alone still does (the paper sweep's
second run: 9.6 s against 21.1 s).
"""

from __future__ import annotations

import os
import sys

import jax

#: Environment variable naming the cache directory (or ``off``) when ``--compile-cache`` is not given.
ENV = "QUADLOAD_COMPILE_CACHE"

#: Programs that compile faster than this (s) are not written.  JAX's default is 1 s; 0 also keeps the
#: dozens of small programs that building a sweep's inputs compiles (10-30 ms each, ~3 s per controller
#: together; measured on the paper sweep: PD's "compiled in" 11.3 s cold, 7.9 s warm with 0.5 s, 3.7 s
#: warm with 0).
MIN_COMPILE_TIME_S = 0.0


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
    at the directory :func:`resolve` gives; returns it, or None where the cache is off or the directory
    cannot be made (then a one-line note on stderr and the run goes on, compiling as usual)."""
    path = resolve(option)
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        if not os.access(path, os.W_OK):
            raise PermissionError(f"{path} is not writable")
    except OSError as e:
        print(f"quadload: compile cache off ({e})", file=sys.stderr)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path  # Ray workers and other child processes
    return path
