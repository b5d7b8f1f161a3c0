"""Compiled programs kept on disk whole (a sweep's chunk, ``quadload simulate``'s closed loop), so that a
later process skips tracing and lowering too.

JAX's persistent compilation cache (``--compile-cache``, :mod:`quadload_jax.commands.compile_cache`) saves
XLA's compile, but a process that finds a program there has still traced the closed loop and lowered it to
build the key: on the paper sweep ~1.7 s for PD and ~6.5 s for the MPC, most of what a warm run spends
before its first step.  This store keeps the compiled executable itself (``jax.experimental.
serialize_executable``) under a key made of everything that defines the program, and
:class:`~quadload_jax.sweep.runner.ChunkRunner` (:func:`compiled_program`) and ``quadload simulate``
(:func:`call`) load it without tracing anything.  The loaded executable is the compiled one: the same
results bit for bit (``tests/test_compile_cache.py``).

The key (a SHA-256) covers: the caller's description of the program (the runner's: controller, options,
config, episodes, batch shape, precision, devices, plant and mission structure), the inputs' tree structure, shapes, dtypes and
shardings, the package's source files (any edit of the code is a new key), JAX's and jaxlib's versions and
configuration, ``XLA_FLAGS``, the devices (platform, kind, ids, platform version) and the CPU's model and
instruction-set flags.  Anything that fails -- a program that cannot be serialized, an unreadable or stale
entry, a full disk -- falls back to tracing and compiling as before; a bad entry is removed.

Where: the subdirectory ``programs/`` of the compilation cache's directory (so ``--compile-cache off``
turns it off too, and deleting that directory empties both); at most :data:`MAX_ENTRIES` entries, the
least recently used removed first.  Like JAX's cache, an entry is executable code: keep the directory
writable only by you.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import platform
import zlib
from functools import lru_cache

import jax
import numpy as np

#: Format of an entry; a different one is never loaded.
FORMAT = 1
#: Most entries kept (an entry is 0.3-1 MB compressed); the least recently used go first.
MAX_ENTRIES = 64
SUFFIX = ".program"


def store_dir() -> str | None:
    """``<compilation cache>/programs``, or None when JAX's persistent compilation cache is off."""
    base = jax.config.jax_compilation_cache_dir
    return os.path.join(base, "programs") if base else None


@lru_cache(maxsize=1)
def source_digest() -> str:
    """SHA-256 over the package's ``.py`` files (their paths and contents)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for name in sorted(f for f in filenames if f.endswith(".py")):
            path = os.path.join(dirpath, name)
            h.update(os.path.relpath(path, root).encode())
            with open(path, "rb") as fh:
                h.update(hashlib.sha256(fh.read()).digest())
    return h.hexdigest()


@lru_cache(maxsize=1)
def _cpu_text() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags", "Features"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def _versions() -> str:
    try:
        import jaxlib

        jaxlib_version = jaxlib.__version__
    except (ImportError, AttributeError):
        jaxlib_version = "?"
    config = sorted((k, repr(v)) for k, v in jax.config.values.items() if "cache" not in k)
    return repr((jax.__version__, jaxlib_version, config, os.environ.get("XLA_FLAGS", ""),
                 platform.machine(), _cpu_text()))


def program_key(parts, args, devices) -> str:
    """The key of the program ``parts`` (a repr-stable description) compiles for the inputs ``args`` (any
    pytree of arrays: their structure, shapes, dtypes and shardings) on ``devices``."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    avals = [(tuple(np.shape(x)), str(getattr(x, "dtype", type(x).__name__)), str(getattr(x, "sharding", "")))
             for x in leaves]
    devs = [(d.platform, d.device_kind, d.id) for d in devices]
    text = repr((FORMAT, parts, str(tree), avals, devs, devices[0].client.platform_version, source_digest(),
                 _versions()))
    return hashlib.sha256(text.encode()).hexdigest()


def memory_bytes(compiled) -> int | None:
    """Arguments + outputs + temporaries of ``compiled`` (bytes per device), None where the backend does not
    analyse it."""
    try:
        ma = compiled.memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - memory analysis is optional on some backends
        return None


def compiled_program(parts, lower, args, kwargs, devices):
    """``(compiled, memory_bytes, loaded)``: the program ``lower(args, kwargs).compile()`` gives, loaded from
    the store when it holds it (``loaded`` True), else compiled and stored.  ``parts`` describes the program
    (see :func:`program_key`); ``args`` and ``kwargs`` are the call's inputs."""
    key = program_key(parts, (args, kwargs), devices)
    stored = load(key, devices)
    if stored is not None:
        return stored[0], stored[1], True
    compiled = lower(args, kwargs).compile()
    mem = memory_bytes(compiled)
    save(key, compiled, mem)
    return compiled, mem, False


def call(jitted, parts, args: tuple, kwargs: dict, static: dict, devices=None):
    """``jitted(*args, **static, **kwargs)``, its program loaded from the store when it holds it.

    With the store off (the compilation cache off) this is the plain call, and jit's in-process cache
    applies; with it on the program is looked up (or compiled and stored) by ``parts``, which must describe
    everything ``static`` does in repr-stable form.  ``devices``: where it runs (default: the default device).
    """
    if store_dir() is None:
        return jitted(*args, **static, **kwargs)
    devices = list(devices) if devices is not None else jax.devices()[:1]
    compiled, _, _ = compiled_program(parts, lambda a, k: jitted.lower(*a, **static, **k), args, kwargs, devices)
    return compiled(*args, **kwargs)


def _path(key: str) -> str | None:
    d = store_dir()
    return None if d is None else os.path.join(d, key + SUFFIX)


def load(key: str, devices):
    """``(compiled, memory_bytes)`` stored under ``key``, loaded onto ``devices``; None when there is no
    usable entry (a bad one is removed)."""
    path = _path(key)
    if path is None or not os.path.exists(path):
        return None
    try:
        from jax.experimental import serialize_executable

        with open(path, "rb") as fh:
            entry = pickle.loads(zlib.decompress(fh.read()))
        if entry.get("format") != FORMAT or entry.get("key") != key:
            raise ValueError("another entry")
        compiled = serialize_executable.deserialize_and_load(
            entry["payload"], entry["in_tree"], entry["out_tree"], backend=devices[0].client,
            execution_devices=list(devices))
        os.utime(path)  # recently used
        return compiled, entry.get("memory_bytes")
    except Exception:  # noqa: BLE001 - any failure: compile instead
        try:
            os.remove(path)
        except OSError:
            pass
        return None


def save(key: str, compiled, memory_bytes) -> bool:
    """Store ``compiled`` under ``key`` (written whole, then renamed into place); False when it cannot be
    (a program XLA cannot serialize, the cache off, a write error)."""
    path = _path(key)
    if path is None:
        return False
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        from jax.experimental import serialize_executable

        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        blob = zlib.compress(pickle.dumps({"format": FORMAT, "key": key, "payload": payload, "in_tree": in_tree,
                                           "out_tree": out_tree, "memory_bytes": memory_bytes}), 1)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 - not storable: the next run compiles it again
        try:
            os.remove(tmp)
        except OSError:
            pass
        return False
    _evict(os.path.dirname(path))
    return True


def _evict(directory: str) -> None:
    """Remove the least recently used entries beyond :data:`MAX_ENTRIES`."""
    try:
        entries = [os.path.join(directory, f) for f in os.listdir(directory) if f.endswith(SUFFIX)]
        entries.sort(key=lambda p: os.stat(p).st_mtime, reverse=True)
        for p in entries[MAX_ENTRIES:]:
            os.remove(p)
    except OSError:
        pass
