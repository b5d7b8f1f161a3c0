"""``--compile-cache``: where the cache goes, that a later process loads what an earlier one compiled (the
same results bit for bit), and that ``off`` writes nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from quadload_jax.commands import compile_cache


def test_the_directory_is_chosen_in_order_option_env_jax_default(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV, raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve(None) == str(tmp_path / "xdg" / "quadload_jax" / "xla")
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert compile_cache.resolve(None) == str(tmp_path / "jax")
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "env"))
    assert compile_cache.resolve(None) == str(tmp_path / "env")
    assert compile_cache.resolve(str(tmp_path / "opt")) == str(tmp_path / "opt")
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.resolve(None) is None
    assert compile_cache.resolve("OFF") is None and compile_cache.resolve("none") is None


def _run(cache: str, *argv, env_cache: str | None = None) -> subprocess.CompletedProcess:
    """``quadload ARGV --compile-cache cache`` in a fresh process (exit 0 asserted)."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV)}
    if env_cache is not None:
        env[compile_cache.ENV] = env_cache
    proc = subprocess.run([sys.executable, "-m", "quadload_jax.cli", *argv, "--compile-cache", cache],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc


def _simulate(cache: str, env_cache: str | None = None, duration: str = "2") -> tuple:
    """``quadload simulate`` (PD, ``duration`` s) in a fresh process with ``--compile-cache cache``; its
    metrics and the names of the cache's entries after it."""
    proc = _run(cache, "simulate", "--duration", duration, "--json", env_cache=env_cache)
    entries = sorted(os.listdir(cache)) if os.path.isdir(cache) else []
    return json.loads(proc.stdout), entries


def test_a_second_process_loads_the_programs_the_first_compiled(tmp_path):
    cache = str(tmp_path / "cache")
    first, after_first = _simulate(cache)
    assert after_first, "the first run wrote no compiled program"
    programs = os.listdir(os.path.join(cache, "programs"))
    assert len(programs) == 1, programs  # the closed loop's whole program (quadload_jax/simulation/executables.py)
    second, after_second = _simulate(cache)
    assert second == first  # the cached executable is the compiled one: the same numbers
    assert after_second == after_first  # every program was found: nothing new compiled and written
    assert os.listdir(os.path.join(cache, "programs")) == programs


def test_off_writes_nothing(tmp_path):
    env_dir = tmp_path / "from_env"
    metrics, _ = _simulate("off", env_cache=str(env_dir))
    assert "e_max_m" in metrics
    assert not env_dir.exists()


def _sweep(cache: str, out) -> tuple:
    """``quadload sweep`` (the MPC, two masses, 0.5 s) in a fresh process: its stdout and results.csv."""
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV)}
    proc = subprocess.run([sys.executable, "-m", "quadload_jax.cli", "sweep", "--controllers", "mpc",
                           "--masses", "0.1,0.4", "--duration", "0.5", "--no-progress", "--out", str(out),
                           "--compile-cache", cache], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout, (out / "results.csv").read_bytes()


@pytest.mark.slow
def test_a_later_sweep_loads_its_compiled_programs_whole(tmp_path):
    """The sweep keeps each controller's compiled program on disk (``quadload_jax/simulation/executables.py``): a
    second process loads it without tracing or compiling -- the MPC's, whose program holds no sort and no
    host callback (PD's path is the same code: ``quadload simulate`` above) -- and writes the same
    results.csv byte for byte."""
    cache = str(tmp_path / "cache")
    first, csv_first = _sweep(cache, tmp_path / "a")
    assert "loaded from the compile cache" not in first
    stored = sorted(os.listdir(os.path.join(cache, "programs")))
    assert len(stored) == 1, stored
    second, csv_second = _sweep(cache, tmp_path / "b")
    assert second.count("(loaded from the compile cache)") == 1, second
    assert csv_second == csv_first
    assert sorted(os.listdir(os.path.join(cache, "programs"))) == stored


def test_the_program_key_covers_the_program_its_inputs_and_the_code(monkeypatch, tmp_path):
    """A different description, input shape, dtype or source tree is another key; a bad entry is not loaded
    but removed; with the compilation cache off nothing is stored."""
    import jax
    import jax.numpy as jnp

    from quadload_jax.simulation import executables

    devs = jax.devices()[:1]
    args = ({"a": jnp.zeros(4)}, {})
    key = executables.program_key("pd", args, devs)
    assert key == executables.program_key("pd", args, devs)
    assert key != executables.program_key("mpc", args, devs)
    assert key != executables.program_key("pd", ({"a": jnp.zeros(5)}, {}), devs)
    assert key != executables.program_key("pd", ({"a": jnp.zeros(4, jnp.int32)}, {}), devs)
    assert key != executables.program_key("pd", ({"b": jnp.zeros(4)}, {}), devs)
    monkeypatch.setattr(executables, "source_digest", lambda: "edited")
    assert key != executables.program_key("pd", args, devs)
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert executables.store_dir() is None and executables.load(key) is None
        assert executables.save(key, None) is False
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    monkeypatch.setattr(executables, "store_dir", lambda: str(tmp_path))
    bad = tmp_path / (key + executables.SUFFIX)
    bad.write_bytes(b"not a program")
    assert executables.load(key) is None and not bad.exists()


# --------------------------------------------------------------------------------------------------------
# Faults: the store never poisons itself, never runs what it has not verified, and the directory is trusted
# only when it is private.


def _programs(cache) -> list:
    d = os.path.join(cache, "programs")
    return sorted(os.path.join(d, f) for f in os.listdir(d) if f.endswith(".exported"))


def test_a_deleted_entry_is_stored_again_and_every_later_run_succeeds(tmp_path):
    """The program's entry deleted while JAX's cache keeps its compile: the next runs export it again from
    the traced closed loop (never re-serialize an executable JAX loaded from its cache) and all agree."""
    cache = str(tmp_path / "cache")
    first, _ = _simulate(cache)
    for p in _programs(cache):
        os.remove(p)
    third, _ = _simulate(cache)
    assert len(_programs(cache)) == 1
    fourth, _ = _simulate(cache)
    assert third == first and fourth == first


def test_a_damaged_or_planted_entry_is_dropped_and_never_unpickled(tmp_path):
    """An entry is loaded only when its header names the key asked for and its payload has the size and
    SHA-256 written there; nothing is unpickled: a planted pickle that would create a marker file never
    runs.  An entry of another program copied under this key (a 2 s run's program under a 3 s run's name)
    is refused: the run's log is its own.  Each damaged entry is replaced by a good one."""
    import pickle
    import zlib

    cache = str(tmp_path / "cache")
    marker = tmp_path / "marker"
    _simulate(cache, duration="2")
    (short,) = _programs(cache)
    first, _ = _simulate(cache, duration="3")
    (entry,) = set(_programs(cache)) - {short}
    good = open(entry, "rb").read()

    class Planted:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    damaged = {"truncated": good[: len(good) // 2], "edited payload": good[:-100] + bytes(100),
               "another key": open(short, "rb").read(), "pickle": zlib.compress(pickle.dumps(Planted()))}
    for damage, blob in damaged.items():
        with open(entry, "wb") as fh:
            fh.write(blob)
        again, _ = _simulate(cache, duration="3")
        assert again == first, damage
        assert not marker.exists(), damage
        assert open(entry, "rb").read() != blob, damage  # replaced by a good one
    loaded, _ = _simulate(cache, duration="3")
    assert loaded == first


def test_a_shared_directory_is_refused_with_one_line_and_the_run_goes_on_uncached(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir()
    os.chmod(cache, 0o777)
    proc = _run(str(cache), "simulate", "--duration", "1", "--json")
    notes = [ln for ln in proc.stderr.splitlines() if ln.startswith("quadload:")]
    assert len(notes) == 1 and "compile cache off" in notes[0] and "writable" in notes[0], proc.stderr
    assert "e_max_m" in json.loads(proc.stdout)
    assert os.listdir(cache) == []  # nothing written where others can write


def test_the_directory_is_made_private_and_stray_temporaries_are_removed(tmp_path):
    import stat
    import time

    from quadload_jax.simulation import executables

    cache = tmp_path / "cache"
    os.makedirs(cache / "programs")
    os.chmod(cache, 0o700)
    os.chmod(cache / "programs", 0o700)
    from quadload_jax.io import TMP_PREFIX

    stray = cache / "programs" / (TMP_PREFIX + "killed.exported")
    stray.write_bytes(b"half a program")
    old = time.time() - 2 * executables.STALE_TMP_S
    os.utime(stray, (old, old))
    fresh_cache = tmp_path / "fresh"
    old_umask = os.umask(0o002)
    try:
        assert executables.private_dir(str(fresh_cache)) is None
    finally:
        os.umask(old_umask)
    assert stat.S_IMODE(os.stat(fresh_cache).st_mode) == 0o700
    _run(str(cache), "simulate", "--duration", "1", "--json")
    assert not stray.exists()
    (entry,) = _programs(str(cache))
    assert stat.S_IMODE(os.stat(entry).st_mode) == 0o600


def test_read_entry_checks_the_file_the_header_the_size_and_the_hash(tmp_path):
    """The verification itself, without compiling: each damage is refused before anything is parsed."""
    from quadload_jax.simulation import executables

    key, payload = "k" * 64, b"\x00payload bytes\n" * 10
    good = executables.MAGIC + executables._header(key, payload) + payload

    def entry(blob, mode=0o600):
        p = tmp_path / "e"
        p.write_bytes(blob)
        os.chmod(p, mode)
        return str(p)

    assert executables.read_entry(entry(good), key) == payload
    assert executables.read_entry(entry(good), "j" * 64) is None
    assert executables.read_entry(entry(good[:-1]), key) is None
    assert executables.read_entry(entry(good[:-1] + b"X"), key) is None
    assert executables.read_entry(entry(good[1:]), key) is None
    assert executables.read_entry(entry(good, 0o620), key) is None
    assert executables.read_entry(entry(good.replace(b'"format": 2', b'"format": 1')), key) is None


def test_a_program_that_cannot_be_exported_runs_without_the_layer(monkeypatch, tmp_path):
    """A host callback cannot be serialized: the program is compiled from the jitted function and runs."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.simulation import executables

    monkeypatch.setattr(executables, "store_dir", lambda: str(tmp_path))

    @jax.jit
    def f(x):
        y = jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
        return y + 1

    compiled, _, loaded = executables.compiled_program("cb", f, (jnp.arange(3.0),), {}, {}, jax.devices()[:1])
    assert not loaded and os.listdir(tmp_path) == []
    np.testing.assert_array_equal(compiled(jnp.arange(3.0)), [1.0, 3.0, 5.0])


def test_a_damaged_jax_entry_is_removed_once_and_written_again(tmp_path):
    """JAX writes its entries in place and never replaces one: a truncated entry would warn on every later
    run.  The command boundary removes it (one line), the run compiles and writes it again."""
    cache = str(tmp_path / "cache")
    first, _ = _simulate(cache)
    jax_entries = [os.path.join(cache, f) for f in os.listdir(cache) if f.endswith("-cache")]
    victim = max(jax_entries, key=os.path.getsize)
    size = os.path.getsize(victim)
    with open(victim, "r+b") as fh:
        fh.truncate(size // 3)
    for p in _programs(cache):  # the program is exported again: its compile is looked up in JAX's cache
        os.remove(p)
    proc = _run(cache, "simulate", "--duration", "2", "--json")
    assert json.loads(proc.stdout) == first
    assert "Error reading persistent compilation cache" not in proc.stderr
    notes = [ln for ln in proc.stderr.splitlines() if "damaged" in ln]
    assert len(notes) == 1 and notes[0].startswith("quadload:"), proc.stderr
    assert os.path.getsize(victim) > size // 2 and compile_cache._entry_intact(victim)  # written again, whole
    again = _run(cache, "simulate", "--duration", "2", "--json")
    assert "damaged" not in again.stderr and json.loads(again.stdout) == first


def _sweep_devices(cache: str, out, devices: str, *runner) -> bytes:
    _run(cache, "sweep", "--controllers", "pd", "--masses", "0.1,0.3", "--duration", "1", "--no-progress",
         "--out", str(out), "--cpu-devices", devices, *runner)
    return (out / "results.csv").read_bytes()


@pytest.mark.slow
def test_a_device_count_change_then_ray_workers_load_a_good_program(tmp_path):
    """A local sweep on one device, then two Ray sweeps whose workers compile for their own devices: the
    programs they store and load are good ones, and all three agree."""
    pytest.importorskip("ray")
    cache = str(tmp_path / "cache")
    local = _sweep_devices(cache, tmp_path / "a", "1")
    first = _sweep_devices(cache, tmp_path / "b", "1", "--runner", "ray")
    second = _sweep_devices(cache, tmp_path / "c", "1", "--runner", "ray")
    assert local == first == second


def test_a_verified_entry_that_does_not_fit_is_dropped_and_the_program_compiled(monkeypatch, tmp_path):
    """An entry whose header and hash check out but whose program does not fit the call (another input
    shape) fails to compile: it is removed and the jitted function compiled and run, never a failed run."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from quadload_jax.simulation import executables

    monkeypatch.setattr(executables, "store_dir", lambda: str(tmp_path))
    f = jax.jit(lambda x: jnp.cumsum(x) * 2.0)
    x4 = jnp.arange(4.0)
    devs = jax.devices()[:1]
    key = executables.program_key("f", ((x4,), {}), devs)
    assert executables.save(key, executables.export(f, (jnp.arange(3.0),), {}, {}))
    assert executables.load(key) is not None
    out = executables.call(f, "f", (x4,), {}, {}, devs)
    np.testing.assert_array_equal(out, [0.0, 2.0, 6.0, 12.0])
    stored = executables.load(key)  # dropped, then the right program exported and stored
    assert stored is not None and stored.in_avals[0].shape == (4,)
