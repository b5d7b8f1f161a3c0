"""Programs kept on disk as exported StableHLO (``jax.export``), in front of JAX's persistent compilation cache,
so that a later process skips tracing and lowering the closed loop, not only XLA's compile.

JAX's persistent compilation cache (``--compile-cache``, :mod:`quadload_jax.commands.compile_cache`) saves
XLA's compile, but a process finds a program there only after tracing and lowering it (the cache's key is the
lowered module): on the paper sweep ~1.7 s for PD and ~6.5 s for the MPC.  This store keeps each program's
lowered form, ``jax.export.Exported.serialize()`` -- a flatbuffer of StableHLO bytecode and the inputs' and
outputs' tree structures, no pickle and no machine code -- under a key made of everything that defines the
program.  A later process deserializes it, lowers the small wrapper ``jax.jit(exported.call)`` and compiles
it, which JAX's cache answers with its stored executable.  :class:`~quadload_jax.sweep.runner.ChunkRunner`
(:func:`compiled_program`) and ``quadload simulate`` (:func:`call`) use it.  With the cache on, the program
run is always ``jax.jit(exported.call)``, the one stored or the one just exported, so a first and a second
run give the same results bit for bit; with it off, the jitted function is run as it is (the same numbers:
``tests/test_compile_cache.py``).

The key (a SHA-256) covers: the caller's description of the program (the runner's: controller, options,
config, episodes, batch shape, precision, devices, plant and mission structure), the inputs' tree
structure, shapes, dtypes and shardings, the package's source files (any edit of the code is a new key),
JAX's and jaxlib's versions and configuration, ``XLA_FLAGS``, the devices (platform, kind, ids, platform
version) and the CPU's model and instruction-set flags.

An entry is ``MAGIC``, one line of JSON (format, key, size and SHA-256 of the payload), then the payload.
Nothing is deserialized before the header parses, the key is the one asked for, and the payload has the size
and the hash written: a truncated, edited, renamed or stale entry is removed and the program compiled, never
a failed run (the hash catches damage and stale entries, not an attacker, who could recompute it: the trust
boundary is the directory, :func:`untrusted_reason`).  Anything else that fails -- a program ``jax.export``
cannot serialize (one with a host callback), a payload that does not deserialize or compile, a full disk --
runs the jitted function without this layer.

Where: ``programs/`` inside the compilation cache's directory (``--compile-cache off`` turns both off;
deleting the directory empties both), created ``0700``, entries ``0600``; at most :data:`MAX_ENTRIES`, the
least recently used removed first; temporary files a killed save left behind are removed.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import stat
import sys
from functools import lru_cache

import jax
import numpy as np

from ..io import atomic_write, remove_stale_temporaries

#: Format of an entry; a different one is never loaded.
FORMAT = 2
#: The first line of every entry.
MAGIC = b"quadload_jax exported program\n"
#: Most entries kept (an entry is 0.1-2 MB); the least recently used go first.
MAX_ENTRIES = 64
#: An entry larger than this is not read (bytes).
MAX_ENTRY_BYTES = 512 * 2**20
SUFFIX = ".exported"
#: A temporary file older than this (s) is a killed save's and is removed.
STALE_TMP_S = 600.0


# --------------------------------------------------------------------------------------------------------
# The trust boundary: the directory.


def untrusted_reason(path: str) -> str | None:
    """Why the directory ``path`` cannot hold programs this process runs (None when it can): it must be a
    directory owned by this user and writable by nobody else."""
    try:
        st = os.stat(path)
    except OSError as e:
        return f"{path}: {e.strerror}"
    if not stat.S_ISDIR(st.st_mode):
        return f"{path} is not a directory"
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        return f"{path} is owned by another user (uid {st.st_uid})"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return f"{path} is writable by its group or by others (chmod go-w {path})"
    return None


def private_dir(path: str) -> str | None:
    """Create ``path`` (mode 0700) when it is missing; the reason it cannot be used (None when it can)."""
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
    except OSError as e:
        return f"{path}: {e.strerror}"
    reason = untrusted_reason(path)
    if reason is None and not os.access(path, os.W_OK | os.X_OK):
        reason = f"{path} is not writable"
    return reason


def store_dir() -> str | None:
    """``<compilation cache>/programs``, or None when JAX's persistent compilation cache is off or that
    directory cannot be trusted (a one-line note, once per process)."""
    base = jax.config.jax_compilation_cache_dir
    return _checked_store(os.path.join(base, "programs")) if base else None


@lru_cache(maxsize=8)
def _checked_store(path: str) -> str | None:
    reason = private_dir(path)
    if reason is not None:
        print(f"quadload: compiled programs not stored ({reason})", file=sys.stderr)
        return None
    try:
        remove_stale_temporaries(path, STALE_TMP_S)
    except OSError:
        pass
    return path


# --------------------------------------------------------------------------------------------------------
# The key.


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


# --------------------------------------------------------------------------------------------------------
# Compiling through the store.


def memory_bytes(compiled) -> int | None:
    """Arguments + outputs + temporaries of ``compiled`` (bytes per device), None where the backend does not
    analyse it."""
    try:
        ma = compiled.memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - memory analysis is optional on some backends
        return None


def compiled_program(parts, jitted, args: tuple, kwargs: dict, static: dict, devices, *, store: bool = True):
    """``(compiled, memory_bytes, loaded)``: ``jitted(*args, **static, **kwargs)``'s program compiled, to be
    called as ``compiled(*args, **kwargs)``.

    With the store on, the program is the exported one: loaded from the store when it holds a verified entry
    (``loaded`` True; XLA's compile then comes from JAX's cache), else exported and stored (an entry that
    fails to compile is dropped first).  A program that cannot be exported is compiled from ``jitted`` as it
    is.  ``parts``
    describes the program (:func:`program_key`) and must cover everything ``static`` does; ``store=False``
    compiles ``jitted`` without the store.
    """
    if store and store_dir() is not None:
        key = program_key(parts, (args, kwargs), devices)
        exported = load(key)
        if exported is not None:
            try:
                compiled = jax.jit(exported.call).lower(*args, **kwargs).compile()
                return compiled, memory_bytes(compiled), True
            except Exception:  # noqa: BLE001 - a stored program that does not compile: dropped
                drop(key)
        exported = export(jitted, args, kwargs, static)
        if exported is not None:
            compiled = jax.jit(exported.call).lower(*args, **kwargs).compile()
            save(key, exported)
            return compiled, memory_bytes(compiled), False
    compiled = jitted.lower(*args, **static, **kwargs).compile()
    return compiled, memory_bytes(compiled), False


def call(jitted, parts, args: tuple, kwargs: dict, static: dict, devices=None):
    """``jitted(*args, **static, **kwargs)``, its program from the store when it holds it.

    With the store off (the compilation cache off) this is the plain call, and jit's in-process cache
    applies.  A stored program that fails when run is dropped and the call made again from ``jitted``.
    ``devices``: where it runs (default: the default device).
    """
    if store_dir() is None:
        return jitted(*args, **static, **kwargs)
    devices = list(devices) if devices is not None else jax.devices()[:1]
    compiled, _, loaded = compiled_program(parts, jitted, args, kwargs, static, devices)
    if not loaded:
        return compiled(*args, **kwargs)
    try:
        return jax.block_until_ready(compiled(*args, **kwargs))
    except Exception:  # noqa: BLE001 - a stored program that cannot run: never a failed run
        drop_program(parts, (args, kwargs), devices)
        return jitted(*args, **static, **kwargs)


def drop_program(parts, args, devices) -> None:
    """Remove the stored entry of the program ``parts`` for the inputs ``args`` on ``devices``."""
    drop(program_key(parts, args, devices))


def export(jitted, args: tuple, kwargs: dict, static: dict):
    """``jax.export`` of ``jitted`` for these inputs, or None where it cannot be exported or serialized (a
    host callback, a pytree node that has no serialized name)."""
    try:
        register_namedtuples((args, kwargs))
        exported = jax.export.export(jitted)(*args, **static, **kwargs)
        register_namedtuples_of(exported.out_tree)
        exported.serialize()  # raises where it cannot be stored
        return exported
    except Exception:  # noqa: BLE001 - not exportable: run without this layer
        return None


# --------------------------------------------------------------------------------------------------------
# Pytree nodes in the serialized trees: the package's NamedTuples, registered by their qualified names.

_REGISTERED: set = set()


def _register(cls) -> None:
    if cls in _REGISTERED:
        return
    _REGISTERED.add(cls)
    try:
        jax.export.register_namedtuple_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}")
    except ValueError:  # registered already (by name)
        pass


def register_namedtuples(tree) -> None:
    """Register every NamedTuple node of ``tree`` (nested ones too) for ``jax.export``'s serialization."""
    stack = [tree]
    while stack:
        x = stack.pop()
        if isinstance(x, tuple) and hasattr(type(x), "_fields"):
            _register(type(x))
            stack.extend(x)
        elif isinstance(x, (tuple, list)):
            stack.extend(x)
        elif isinstance(x, dict):
            stack.extend(x.values())


def register_namedtuples_of(treedef) -> None:
    """Register the NamedTuple nodes of an exported function's output tree (of its placeholders)."""
    register_namedtuples(jax.tree_util.tree_unflatten(treedef, [0] * treedef.num_leaves))


def register_package_namedtuples() -> None:
    """Register every NamedTuple class defined in the loaded modules of this package, so that a stored
    program's output tree deserializes before anything has been traced."""
    for name, module in list(sys.modules.items()):
        if module is None or not (name == __package__ or name.startswith(__package__ + ".")):
            continue
        for value in list(vars(module).values()):
            if (isinstance(value, type) and issubclass(value, tuple) and hasattr(value, "_fields")
                    and getattr(value, "__module__", "") == name):
                _register(value)


# --------------------------------------------------------------------------------------------------------
# Entries.


def _path(key: str) -> str | None:
    d = store_dir()
    return None if d is None else os.path.join(d, key + SUFFIX)


def _header(key: str, payload: bytes) -> bytes:
    return json.dumps({"format": FORMAT, "key": key, "size": len(payload),
                       "sha256": hashlib.sha256(payload).hexdigest()}, sort_keys=True).encode() + b"\n"


def read_entry(path: str, key: str) -> bytes | None:
    """The payload of the entry at ``path`` when it is a private regular file whose header names ``key`` and
    whose payload has the size and SHA-256 the header gives; else None.  Nothing is deserialized here."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return None
    with os.fdopen(fd, "rb") as fh:
        st = os.fstat(fh.fileno())
        if (not stat.S_ISREG(st.st_mode) or st.st_size > MAX_ENTRY_BYTES
                or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
                or (hasattr(os, "getuid") and st.st_uid != os.getuid())):
            return None
        blob = fh.read(MAX_ENTRY_BYTES + 1)
    if not blob.startswith(MAGIC):
        return None
    end = blob.find(b"\n", len(MAGIC))
    if end < 0:
        return None
    try:
        header = json.loads(blob[len(MAGIC):end].decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        return None
    payload = blob[end + 1:]
    if (not isinstance(header, dict) or header.get("format") != FORMAT or header.get("key") != key
            or header.get("size") != len(payload)
            or header.get("sha256") != hashlib.sha256(payload).hexdigest()):
        return None
    return payload


def load(key: str):
    """The ``jax.export.Exported`` stored under ``key``, or None when there is no usable entry (a bad one is
    removed)."""
    path = _path(key)
    if path is None or not os.path.lexists(path):
        return None
    payload = read_entry(path, key)
    if payload is not None:
        try:
            register_package_namedtuples()
            exported = jax.export.deserialize(bytearray(payload))
            os.utime(path)  # recently used
            return exported
        except Exception:  # noqa: BLE001 - verified but unusable (another jaxlib's format): compile instead
            pass
    drop(key)
    return None


def drop(key: str) -> None:
    """Remove the entry of ``key`` (if any)."""
    path = _path(key)
    if path is not None:
        try:
            os.remove(path)
        except OSError:
            pass


def save(key: str, exported) -> bool:
    """Store ``exported`` under ``key`` (written whole, 0600, then renamed into place:
    :func:`quadload_jax.io.atomic_write`); False when it cannot be (the store off, a write error)."""
    path = _path(key)
    if path is None:
        return False
    try:
        payload = bytes(exported.serialize())
        atomic_write(path, MAGIC + _header(key, payload) + payload, mode=0o600)
    except Exception:  # noqa: BLE001 - not storable: the next run exports it again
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
