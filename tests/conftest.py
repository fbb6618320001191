"""Accuracy tests run in float64; the library itself never touches JAX's config."""

import gc

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def params():
    from dash_jax import DashParams

    return DashParams.default().validate()


@pytest.fixture(scope="module", autouse=True)
def _free_compiled_programs():
    """Frees every compiled program once a test file is done.

    Each XLA CPU executable holds memory maps of its own (code, read-only and writable
    data) until JAX's caches drop it: about seven for a small program, 6k to 7k for one
    compiled controller tick. A pytest worker runs many files one after another; keeping
    them, a worker reached 63.7k maps in a full run, against the kernel's
    `vm.max_map_count` of 65530 on these machines (past it, the next compile cannot map
    its code and the worker dies with a segfault or an abort and no message; with this
    fixture the largest was 47.1k, `benchmarks/results/test_suite_profile_cpu.json`).
    Files compile different programs (a suite-wide persistent cache hit 2 of 315
    compiles), so clearing costs almost nothing. Autouse and module-scoped, this is torn
    down after the file's own module fixtures.
    """
    yield
    jax.clear_caches()
    gc.collect()
