"""dash_jax.linalg against numpy's LAPACK, in float64: values, pivoting, gradients, vmap,
and the failure signals the solver relies on (NaN for a non-PD Cholesky)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import linalg

jax.config.update("jax_enable_x64", True)


def _rng():
    return np.random.default_rng(7)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_solve_matches_lapack_with_a_zero_diagonal(n):
    rng = _rng()
    A = rng.normal(size=(n, n))
    if n > 1:
        A[0, 0] = 0.0  # needs a row exchange (the LCP's slack row has one)
    b, B = rng.normal(size=n), rng.normal(size=(n, 4))
    np.testing.assert_allclose(linalg.solve(A, b), np.linalg.solve(A, b), rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(linalg.solve(A, B), np.linalg.solve(A, B), rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(linalg.inv(A), np.linalg.inv(A), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("n", [2, 7])
def test_cholesky_and_spd_solve_match_lapack(n):
    rng = _rng()
    A = rng.normal(size=(n, n))
    S = A @ A.T + n * np.eye(n)
    B = rng.normal(size=(n, 3))
    np.testing.assert_allclose(linalg.cholesky(S), np.linalg.cholesky(S), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(linalg.spd_solve(S, B), np.linalg.solve(S, B), rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(linalg.cho_solve(np.linalg.cholesky(S), B[:, 0]),
                               np.linalg.solve(S, B[:, 0]), rtol=1e-10, atol=1e-12)


def test_failures_are_not_finite():
    assert not np.all(np.isfinite(linalg.cholesky(-np.eye(3))))
    assert not np.all(np.isfinite(linalg.cholesky(np.diag([1.0, 0.0, 1.0]))))
    assert not np.all(np.isfinite(linalg.solve(np.zeros((3, 3)), np.ones(3))))


@pytest.mark.parametrize("fn,ref,spd", [(linalg.solve, jnp.linalg.solve, False),
                                        (linalg.spd_solve, jnp.linalg.solve, True)])
def test_gradients_match_lapack_and_finite_differences(fn, ref, spd):
    rng = _rng()
    n = 5
    A = rng.normal(size=(n, n))
    A = A @ A.T + n * np.eye(n) if spd else A + n * np.eye(n)
    b = rng.normal(size=n)

    def loss(f):
        return lambda A, b: jnp.sum(jnp.sin(f(A, b)) * jnp.arange(1.0, n + 1))

    g = jax.grad(loss(fn), argnums=(0, 1))(A, b)
    g_ref = list(jax.grad(loss(ref), argnums=(0, 1))(A, b))
    if spd:  # spd_solve reads the symmetric part of A only
        g_ref[0] = 0.5 * (g_ref[0] + g_ref[0].T)
    for a, r in zip(g, g_ref, strict=True):
        np.testing.assert_allclose(a, r, rtol=1e-9, atol=1e-12)
    J = jax.jacfwd(fn, argnums=1)(A, b)
    np.testing.assert_allclose(J, np.linalg.inv(A), rtol=1e-9, atol=1e-12)
    # central differences in one entry of A
    E = np.zeros((n, n))
    E[1, 2] = 1e-6
    fd = (loss(fn)(A + E, b) - loss(fn)(A - E, b)) / 2e-6
    np.testing.assert_allclose(g[0][1, 2], fd, rtol=1e-6)


def test_vmap_equals_one_at_a_time():
    rng = _rng()
    As = rng.normal(size=(6, 4, 4)) + 4 * np.eye(4)
    bs = rng.normal(size=(6, 4))
    batched = jax.jit(jax.vmap(linalg.solve))(As, bs)
    for A, b, x in zip(As, bs, batched, strict=True):
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)


def test_pick_and_put_equal_indexing_under_vmap_and_jit():
    """pick / put are v[i] and v.at[i].set(value), exactly, for batched indices (the
    case they exist for), matrices and integer vectors, with inf and NaN in the rows
    not picked."""
    rng = _rng()
    V = rng.normal(size=(6, 5, 3))
    V[:, 1, 0] = np.inf
    V[:, 2, 2] = np.nan
    idx = np.array([0, 3, 4, 0, 3, 4])
    picked = jax.jit(jax.vmap(linalg.pick))(V, idx)
    np.testing.assert_array_equal(picked, V[np.arange(6), idx])
    values = rng.normal(size=(6, 3))
    put = jax.jit(jax.vmap(linalg.put))(V, idx, values)
    expected = V.copy()
    expected[np.arange(6), idx] = values
    np.testing.assert_array_equal(put, expected)
    basis = np.tile(np.arange(8), (6, 1))
    rows = np.array([7, 0, 5, 2, 2, 1])
    np.testing.assert_array_equal(jax.vmap(linalg.pick)(basis, rows), rows)
    assert jax.vmap(linalg.pick)(basis, rows).dtype == basis.dtype
    np.testing.assert_array_equal(jax.vmap(linalg.put)(basis, rows, 20 + rows),
                                  np.where(np.arange(8) == rows[:, None], 20 + rows[:, None],
                                           basis))
