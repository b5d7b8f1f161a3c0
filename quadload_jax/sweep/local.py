"""The local runner: every chunk of a sweep in this process on all local devices, each written as it
finishes (:func:`quadload_jax.sweep.store.record_chunk`), a failed chunk retried."""

from __future__ import annotations

import time

from . import store
from .runner import ChunkRunner, size_text
from .spec import SweepSpec
from .store import SweepError, chunk_id, controller_entry, plan_chunks, write_manifest


def with_retries(fn, max_retries: int, what: str, err):
    """``fn()``, tried again up to ``max_retries`` times when it raises; then a one-line :class:`SweepError`."""
    for attempt in range(max_retries + 1):
        try:
            return fn()
        except Exception as e:  # noqa: BLE001 - a failed chunk is retried, then reported
            why = f"chunk {what} failed {attempt + 1} time(s) ({store.one_line(e)})"
            if attempt == max_retries:
                raise SweepError(f"{why}; --resume runs it again") from e
            print(f"quadload: {why}; retrying", file=err, flush=True)


def run_local(spec: SweepSpec, out_dir: str, manifest: dict, cols, *, chunk_size=None, memory_limit=None,
              max_retries: int = 2, progress, file, err) -> None:
    """Run every chunk of ``spec`` the manifest does not list, in this process on all local devices,
    writing each as it finishes (:func:`quadload_jax.sweep.store.record_chunk`).

    A controller the manifest already has keeps its batch shape (the chunks of a resumed sweep are the
    same); a new one is sized to the memory unless ``chunk_size`` is given.  With the manifest's log
    settings (``logs``) each chunk also writes its log file.
    """
    done = set(manifest["chunks_done"])
    fmt = spec.metric_format()
    every = (manifest.get("logs") or {}).get("every", {})
    for name in spec.controllers:
        n_members = spec.grid.size(name)
        save = {"save_every": every[name]} if name in every else {}
        entry = manifest["controllers"].get(name)
        if entry is not None:
            todo = [c for c in plan_chunks(entry["n_members"], entry["batch_shape"])
                    if chunk_id(name, c[0]) not in done]
            if not todo:
                continue
            if chunk_size is not None and chunk_size != entry["batch_shape"]:
                print(f"quadload: resuming {name} with the manifest's chunk size {entry['batch_shape']}", file=err)
            runner = ChunkRunner(spec, name, entry["batch_shape"], memory_budget=memory_limit, **save)
            if runner.batch_shape != entry["batch_shape"]:
                print(f"quadload: {name}: the manifest's chunk size {entry['batch_shape']} is padded to "
                      f"{runner.batch_shape} for {runner.n_dev} devices (results may differ in the last digits)",
                      file=err)
            if entry.get("devices", runner.n_dev) != runner.n_dev:
                print(f"quadload: {name} was started on {entry['devices']} device(s), resumed on {runner.n_dev}: "
                      f"its rows may differ from an uninterrupted run in the last digits", file=err)
            runner.compile(shrink=False)
        else:
            runner = ChunkRunner(spec, name, chunk_size, memory_budget=memory_limit, fit=True, **save)
            runner.compile(shrink=chunk_size is None)
            entry = controller_entry(manifest, name, n_members, runner.batch_shape, runner.n_dev)
            write_manifest(out_dir, manifest)
            todo = plan_chunks(n_members, runner.batch_shape)
        mem = f", {size_text(runner.memory_bytes)} per call and device" if runner.memory_bytes else ""
        print(f"[{name}] {n_members} members x {spec.duration:g} s in chunks of {runner.batch_shape} on "
              f"{runner.n_dev} {runner.devices[0].platform} device(s){mem}; compiled in {runner.compile_s:.1f} s"
              f"{' (loaded from the compile cache)' if runner.loaded else ''}",
              file=file, flush=True)
        progress.start(name)
        t0 = time.perf_counter()
        for k, s, e in todo:
            res = with_retries(lambda: runner.rows(s, e, k), max_retries, chunk_id(name, k), err)
            store.record_chunk(out_dir, manifest, res, cols, float_format=fmt)
            progress.update(e - s)
        el = time.perf_counter() - t0
        n_run = sum(e - s for _, s, e in todo)
        print(f"[{name}] {n_run} closed loops in {el:.1f} s ({n_run * spec.duration / max(el, 1e-9):.1f} simulated "
              f"s per s); {entry.get('fatal', 0)} with fatal status", file=file, flush=True)
