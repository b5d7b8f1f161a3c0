"""Run a sweep's chunks as Ray tasks (optional extra: ``pip install 'quadload_jax[ray]'``).

The grid is split into the same chunks as the local runner (:mod:`quadload_jax.sweep.runner`); each chunk
is one Ray task that runs one batched, jitted JAX call on the worker's local devices and returns the
chunk's rows.  Ray retries a task whose worker dies or that raises (``max_retries``); the driver writes
each returned chunk atomically into the same ``OUT/chunks/`` files and manifest as the local runner, so a
Ray sweep can be resumed locally and the other way round, and the merged ``results.csv`` is the same.

The tasks run with the spec's precision: their ``runtime_env`` sets ``JAX_ENABLE_X64`` (1 for a float64
spec, 0 otherwise), so a worker's JAX starts in that mode and the library sets no global configuration.
Workers keep their compiled program between tasks (one per controller and batch shape per worker
process).  Pointing it at a cluster: docs/sweeps.md.

A local instance this driver starts ends with it: ``ray.shutdown`` on a normal end, and, should the driver
be killed, a small watcher process (:data:`_REAPER`) that ends the instance's agents and workers within
seconds (Ray's own agents would linger about a minute).  A failed chunk is reported by its task's own exception,
without Ray's terminal colour codes.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import subprocess
import sys
import time
import warnings

from . import store
from .runner import ChunkRunner
from .spec import SweepSpec
from .store import SweepError, chunk_id, controller_entry, plan_chunks, write_manifest

INSTALL_HINT = "pip install 'quadload_jax[ray]', or pip install ray"
#: Test hook: a folder; the first attempt of every chunk task creates a marker file in it and fails, so
#: that the retry path runs.  Never set it outside tests.
FAIL_ONCE_ENV = "QUADLOAD_SWEEP_FAIL_ONCE"

_RUNNERS: dict = {}  # per worker process: (spec digest, controller, batch shape) -> compiled ChunkRunner


def available() -> bool:
    """True when the ``ray`` package can be imported."""
    return importlib.util.find_spec("ray") is not None


def _require_ray():
    if not available():
        raise ImportError(f"the Ray runner needs the optional package ray: {INSTALL_HINT}")
    import ray

    return ray


def _maybe_fail(controller: str, index: int) -> None:
    folder = os.environ.get(FAIL_ONCE_ENV)
    if not folder:
        return
    try:
        fd = os.open(os.path.join(folder, f"{chunk_id(controller, index)}.failed"),
                     os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    raise RuntimeError(f"injected failure of chunk {chunk_id(controller, index)} (first attempt, {FAIL_ONCE_ENV})")


#: The watcher of a local Ray instance: while its stdin is open it notes the raylet's children (the
#: agents, the workers: pid and start time) every 0.5 s; at the end of its stdin (the driver's end, however
#: it ended) it waits for the raylet to die (Ray ties it to the driver) and kills its orphans: the noted
#: children still alive, and those started since the last look (their environment names the raylet, as
#: ``RAY_RAYLET_PID``).  argv: the raylet's pid and start time (/proc/PID/stat field 22).
_REAPER = r"""
import os, select, signal, sys, time
raylet, start = int(sys.argv[1]), int(sys.argv[2])
def stat(pid):
    with open("/proc/%s/stat" % pid, "rb") as fh:
        return fh.read().rsplit(b")", 1)[1].split()
def children():
    out = set()
    for name in os.listdir("/proc"):
        try:
            f = stat(name) if name.isdigit() else None
            if f and int(f[1]) == raylet and int(f[19]) >= start:
                out.add((int(name), int(f[19])))
        except (OSError, ValueError, IndexError):
            pass
    return out
def raylet_alive():
    try:
        f = stat(raylet)
        return f[0] != b"Z" and int(f[19]) == start
    except (OSError, ValueError, IndexError):
        return False
seen = set()
while True:
    seen |= children()
    if select.select([sys.stdin], [], [], 0.5)[0] and not os.read(sys.stdin.fileno(), 1):
        break
for _ in range(100):
    if not raylet_alive():
        break
    time.sleep(0.05)
mark = ("RAY_RAYLET_PID=%d" % raylet).encode()
for name in os.listdir("/proc"):
    try:
        f = stat(name) if name.isdigit() else None
        if not f or int(f[19]) < start or int(f[1]) == raylet or f[0] == b"Z":
            continue
        if (int(name), int(f[19])) not in seen:  # started since the last look: known by its environment
            with open("/proc/%s/environ" % name, "rb") as fh:
                if mark not in fh.read().split(b"\0"):
                    continue
        os.kill(int(name), signal.SIGKILL)
    except (OSError, ValueError, IndexError):
        pass
"""


def _proc_stat(pid: int) -> list:
    """Fields 3.. of /proc/PID/stat (index 1: the parent's pid, 19: the start time)."""
    with open(f"/proc/{pid}/stat", "rb") as fh:
        return fh.read().rsplit(b")", 1)[1].split()


def _start_reaper():
    """The watcher (:data:`_REAPER`) of the local instance this process started, or None (no /proc, no
    raylet child found)."""
    if not os.path.isdir("/proc"):
        return None
    me = os.getpid()
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            fields = _proc_stat(int(name))
            if int(fields[1]) != me:
                continue
            with open(f"/proc/{name}/cmdline", "rb") as fh:
                argv0 = fh.read().split(b"\0", 1)[0]
        except (OSError, ValueError, IndexError):
            continue
        if os.path.basename(argv0) == b"raylet":
            return subprocess.Popen([sys.executable, "-c", _REAPER, name, fields[19].decode()], stdin=subprocess.PIPE,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    return None


def failure_text(exc: BaseException) -> str:
    """One line on a task that failed: its own exception (a ``RayTaskError``'s cause), its first line,
    without terminal colour codes."""
    cause = getattr(exc, "cause", None)
    return store.one_line(cause if isinstance(cause, BaseException) else exc)


def task_runtime_env(spec: SweepSpec) -> dict:
    """The ``runtime_env`` of the chunk tasks: JAX's precision as the spec's."""
    return {"env_vars": {"JAX_ENABLE_X64": "1" if spec.x64 else "0"}}


def run_chunk_task(spec_json: dict, controller: str, index: int, start: int, stop: int, batch_shape: int):
    """One chunk, in a worker: returns a :class:`~quadload_jax.sweep.runner.ChunkResult`."""
    _maybe_fail(controller, index)
    spec = SweepSpec.from_json(spec_json)
    key = (spec.digest(), controller, int(batch_shape))
    runner = _RUNNERS.get(key)
    if runner is None:
        runner = ChunkRunner(spec, controller, int(batch_shape))
        runner.compile(shrink=False)
        _RUNNERS.clear()  # one compiled program per worker at a time
        _RUNNERS[key] = runner
    return runner.rows(start, stop, index)


def _submit(remote, spec_ref, spec: SweepSpec, manifest: dict, chunk_size, memory_limit) -> dict:
    """Submit a task of ``remote`` for every chunk not done in ``manifest`` (a controller without an entry is
    planned first, its entry added); returns {task ref: (controller, index, start, stop)}."""
    done = set(manifest["chunks_done"])
    pending = {}
    for name in spec.controllers:
        entry = manifest["controllers"].get(name)
        if entry is None:
            # Plan on the driver (no compile): the batch shape is fixed before any task runs.
            planner = ChunkRunner(spec, name, chunk_size, memory_budget=memory_limit, fit=True)
            entry = controller_entry(manifest, name, spec.grid.size(name), planner.batch_shape, 1)
        for k, s, e in plan_chunks(entry["n_members"], entry["batch_shape"]):
            if chunk_id(name, k) not in done:
                ref = remote.remote(spec_ref, name, k, s, e, entry["batch_shape"])
                pending[ref] = (name, k, s, e)
    return pending


def run_ray(spec: SweepSpec, out_dir: str, manifest: dict, cols, *, chunk_size=None, memory_limit=None,
            address=None, max_retries: int = 2, num_cpus: float = 1, num_gpus: float | None = None,
            progress=None, file=None) -> None:
    """Run every chunk of ``spec`` not yet in ``manifest`` as a Ray task; write each result as it arrives.

    Args:
      address: Ray cluster address (``auto``, ``HOST:6379`` or ``ray://HOST:10001``); None joins the instance
        this process already started, or starts a local one.
      chunk_size: members per task (default: sized to this machine's memory, as the local runner does).
      max_retries: Ray retries of a task that fails or whose worker dies.
      num_cpus, num_gpus: resources per task (num_gpus default: 1 if the cluster has GPUs, else 0).
      progress: a :class:`~quadload_jax.sweep.progress.Progress` (or None).

    Raises:
      SweepError: if some chunks still failed after their retries (the others are written; ``--resume``
        runs the rest again).
    """
    ray = _require_ray()
    started_here = False
    reaper = None
    if not ray.is_initialized():
        with warnings.catch_warnings():  # Ray starts its processes with fork+exec: harmless for JAX here
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            ray.init(address=address, include_dashboard=False, ignore_reinit_error=True,
                     logging_level=logging.WARNING)
        started_here = True
        if address is None:
            reaper = _start_reaper()
    try:
        if num_gpus is None:
            num_gpus = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
        remote = ray.remote(max_retries=max_retries, retry_exceptions=True, num_cpus=num_cpus, num_gpus=num_gpus,
                            runtime_env=task_runtime_env(spec))(run_chunk_task)
        pending = _submit(remote, ray.put(spec.to_json()), spec, manifest, chunk_size, memory_limit)
        write_manifest(out_dir, manifest)
        if file is not None:
            print(f"ray: {len(pending)} chunk tasks on {ray.cluster_resources().get('CPU', 0):g} CPUs, "
                  f"{ray.cluster_resources().get('GPU', 0):g} GPUs", file=file, flush=True)
        if progress is not None:
            progress.start("ray")
        failed = []
        fmt = spec.metric_format()
        t0 = time.perf_counter()
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            name, k, s, e = pending.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 - RayTaskError after the retries
                failed.append(f"{chunk_id(name, k)}: {failure_text(exc)}")
                continue
            store.record_chunk(out_dir, manifest, res, cols, float_format=fmt)
            if progress is not None:
                progress.update(e - s)
        if file is not None:
            print(f"ray: done in {time.perf_counter() - t0:.1f} s", file=file, flush=True)
        if failed:
            raise SweepError(f"{len(failed)} chunk(s) failed after {max_retries} retries (rerun with --resume): "
                             + "; ".join(failed[:3]))
    finally:
        if started_here:
            ray.shutdown()
        if reaper is not None:
            reaper.stdin.close()  # the watcher ends what shutdown left
            try:
                reaper.wait(10)
            except subprocess.TimeoutExpired:
                reaper.kill()
