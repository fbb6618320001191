"""Accuracy tests run in float64; the library itself never touches JAX's config.

One persistent XLA compilation cache serves the whole run: the same program (the default
controller's tick, a scenario's closed loop) is compiled by tests of several files and by
the subprocesses they start (the CLI, notebooks, the deploy stack), and a second compile of
an identical program (same HLO, flags and JAX version: JAX's cache key) then loads the
first's executable instead of running XLA again. The folder is new for each run, made
before JAX is imported, by the first process that loads this file (pytest's, or with
xdist the controller, whose environment the workers and their subprocesses inherit), and
removed when that process exits. A `JAX_COMPILATION_CACHE_DIR` already set is used as it
is and kept. Only compiles of at least `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` (JAX's
default, 1 s) are written. Tests that measure or depend on a cache of their own set their
own folder (test_notebooks, test_deploy_sitl, test_sitl, test_aot's export folder)."""

import atexit
import os
import shutil
import tempfile

if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _CACHE = tempfile.mkdtemp(prefix="dash_jax_tests_xla_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import jax  # noqa: E402  (after the cache folder is in the environment)
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def params():
    from dash_jax import DashParams

    return DashParams.default().validate()
