"""Devices and memory of a sweep's batched calls: the local devices, the memory one device can still give,
and the batch shape (members per call) that memory allows (:class:`~quadload_jax.sweep.runner.ChunkRunner`
sizes its chunks with them).  Sizes in bytes.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from ..simulation.logfiles import FLOATS_PER_SAMPLE

#: Default largest batch per device (members in one call).  On CPU the throughput peaks near 256 members
#: (their working set stays in L2; benchmarks/bench_sweep.py, section sizes) and smaller chunks lose less
#: on a kill; on accelerators larger batches pay.
DEFAULT_CAP_PER_DEVICE = {"cpu": 256}
DEFAULT_CAP_ACCEL = 16384
#: Fraction of the available memory one batched call may use by default.
DEFAULT_MEMORY_FRACTION = 0.5
#: Lane multiple the per-device batch is rounded up to (vector width; keeps members in vector code).
LANES = 8


def local_devices():
    return list(jax.local_devices())


def available_memory_per_device(devices) -> int:
    """Bytes one device can still give: the accelerator's free memory, or (CPU) MemAvailable shared."""
    d = devices[0]
    if d.platform != "cpu":
        try:
            st = d.memory_stats() or {}
        except Exception:  # noqa: BLE001 - not every backend has it
            st = {}
        if "bytes_limit" in st:
            return int(st["bytes_limit"] - st.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024 // len(devices)
    except OSError:
        pass
    return (2 << 30) // len(devices)


def round_up(n: int, k: int) -> int:
    return -(-int(n) // int(k)) * int(k)


def auto_batch_shape(n_members: int, per_member_bytes: float, budget_per_device: float, n_devices: int,
                     platform: str) -> int:
    """Members per batched call: as many as the memory budget allows, capped per device, a multiple of the
    device count (and, per device, of :data:`LANES`), never more than the sweep needs.  ``per_member_bytes``
    may be a function giving it, called only when the sweep needs more than :data:`LANES` per device."""
    need = round_up(-(-n_members // n_devices), LANES)
    if need <= LANES:  # the smallest batch: memory does not choose
        return n_devices * LANES
    per_member_bytes = per_member_bytes() if callable(per_member_bytes) else per_member_bytes
    cap = DEFAULT_CAP_PER_DEVICE.get(platform, DEFAULT_CAP_ACCEL)
    by_memory = int(budget_per_device // max(per_member_bytes, 1.0))
    per_dev = max(LANES, min(cap, by_memory))
    per_dev = 1 << int(math.floor(math.log2(per_dev)))  # powers of two: the same shapes run to run
    return n_devices * max(1, min(per_dev, need))


def log_bytes(n_log: int, dtype) -> float:
    """Bytes a member's kept log of ``n_log`` samples in ``dtype`` costs a call: the program's stacked
    output and its copy on the host (2 x ``n_log`` x :data:`FLOATS_PER_SAMPLE` values)."""
    return 2.0 * n_log * FLOATS_PER_SAMPLE * np.dtype(dtype).itemsize


def size_text(n: float) -> str:
    """Bytes as ``12.3 KiB``."""
    for unit, k in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{int(n)} B"
