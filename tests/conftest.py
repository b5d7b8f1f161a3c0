"""Tests run in JAX's float32 default, as users do.  A test that needs float64 (precision checks, finite
differences, agreement with the NumPy reference) says so: ``@pytest.mark.x64``, or
``pytestmark = pytest.mark.x64`` for a whole module.  The precision of each test is restored after it, so a
command run in-process with ``--x64`` does not leak into the next test.  A module- or session-scoped
fixture is built before this per-test switch: one that needs float64 builds its inputs inside
``with jax.enable_x64(True):``."""

import os

import jax
import pytest


def pytest_configure(config):
    config.addinivalue_line("markers", "x64: run this test with jax_enable_x64 on (float64)")
    jax.config.update("jax_enable_x64", False)  # whatever JAX_ENABLE_X64 says: module fixtures too
    # commands run in-process (and the CLI subprocesses the tests start) compile afresh and write no cache,
    # unless a test names one (tests/test_compile_cache.py)
    os.environ["QUADLOAD_COMPILE_CACHE"] = "off"


@pytest.fixture(autouse=True)
def _precision(request):
    before = bool(jax.config.jax_enable_x64)
    jax.config.update("jax_enable_x64", request.node.get_closest_marker("x64") is not None)
    yield
    jax.config.update("jax_enable_x64", before)
