"""Tests run in JAX's float32 default, as users do.  A test that needs float64 (precision checks, finite
differences, agreement with the NumPy reference) says so: ``@pytest.mark.x64``, or
``pytestmark = pytest.mark.x64`` for a whole module.  The precision of each test is restored after it, so a
command run in-process with ``--x64`` does not leak into the next test.  A module- or session-scoped
fixture is built before this per-test switch: one that needs float64 builds its inputs inside
``with jax.enable_x64(True):``.

One compile cache serves the whole session: a fresh private directory (``0700``, removed at the end) that the
test processes, the commands they run in-process and the CLI subprocesses they start all use, so a program
that several tests build (the paper's PD loop, a sweep's chunk) is compiled once per session.  The cache
stores the executable that would be compiled (JAX's persistent compilation cache and the verified exported
programs of :mod:`quadload_jax.simulation.executables`): results are the same bit for bit.  The tests of the
cache itself (``tests/test_compile_cache.py``) name their own directories.  ``QUADLOAD_TEST_CACHE=off``
compiles every program afresh."""

import os
import shutil
import tempfile

import jax
import pytest


def pytest_configure(config):
    config.addinivalue_line("markers", "x64: run this test with jax_enable_x64 on (float64)")
    jax.config.update("jax_enable_x64", False)  # whatever JAX_ENABLE_X64 says: module fixtures too
    if not hasattr(config, "workerinput"):  # the controlling process: one directory for the session
        choice = os.environ.get("QUADLOAD_TEST_CACHE", "").strip().lower()
        config._quadload_cache = None if choice == "off" else tempfile.mkdtemp(prefix="quadload-test-cache-")
        os.environ["QUADLOAD_COMPILE_CACHE"] = config._quadload_cache or "off"  # inherited by workers, subprocesses
    cache = os.environ["QUADLOAD_COMPILE_CACHE"]
    if cache != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def pytest_unconfigure(config):
    if getattr(config, "_quadload_cache", None):
        shutil.rmtree(config._quadload_cache, ignore_errors=True)


@pytest.fixture(autouse=True)
def _precision(request):
    before = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", request.node.get_closest_marker("x64") is not None)
    yield
    jax.config.update("jax_enable_x64", before)
