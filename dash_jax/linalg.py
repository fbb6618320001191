"""Small dense linear algebra (n <= ~16) in plain jnp operations, without LAPACK.

The contact step, the LCP and the solver's backward pass solve many 5x5 to 8x8 systems.
Through `jnp.linalg` each one is a LAPACK custom call: it cannot be fused with the
arithmetic around it and, vmapped on the CPU, it runs in XLA's batched LAPACK path,
where both threads of a 2-thread intra-op pool can wait on each other for ever (the
"batched-LU deadlock" of the real-time issue). Here the factorizations are unrolled
over the static size into ordinary element-wise operations, which XLA fuses, batches
under `vmap` like any arithmetic and runs on any backend.

- `solve(A, b)`: LU with partial pivoting (row exchanges chosen by `argmax`, so a zero
  diagonal such as the LCP's slack row is fine); a singular A gives inf/NaN, as LAPACK.
- `spd_solve(A, b)`: Cholesky, for symmetric positive definite A (the mass matrix);
  `cholesky(A)` alone is NaN where A is not positive definite, which the solver's
  regularisation loop uses as its test.
- `inv(A)` = solve(A, I).
- `pick(v, i)`, `put(v, i, value)`: v[i] and v.at[i].set(value) for a traced index, as
  selects, which stay element-wise under `vmap` (a batched index makes a gather or a
  scatter, which XLA's CPU backend runs as ops of their own).

`solve` and `spd_solve` have a `custom_jvp`: d x = A^-1 (d b - d A x), applied with
the same factors (`spd_solve`: as a product with A^-1, formed by the same substitutions
as x), so reverse mode (jacrev through the contact step) transposes a triangular solve
or a matrix product instead of differentiating the elimination.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _as_matrix(b):
    b = jnp.asarray(b)
    return (b[:, None], True) if b.ndim == 1 else (b, False)


def pick(v, i):
    """v[i] along axis 0 for a traced index i, as a one-hot sum. Under `vmap` an index
    that is batched makes `v[i]` a gather and `v.at[i].set` a scatter, ops that XLA's
    CPU backend runs one at a time; this is element-wise arithmetic that it fuses.
    Exact: the other terms are zeros."""
    hit = jnp.arange(v.shape[0]) == i
    return jnp.sum(jnp.where(hit.reshape(hit.shape + (1,) * (v.ndim - 1)), v, 0), axis=0)


def put(v, i, value):
    """v with v[i] = value along axis 0 (traced i), by a select (see `pick`)."""
    hit = jnp.arange(v.shape[0]) == i
    return jnp.where(hit.reshape(hit.shape + (1,) * (v.ndim - 1)), value, v)


def lu_factor(A):
    """(LU, perm): P A = L U with unit-lower L and upper U packed into LU (n, n), and the
    row order perm (n,) int (P A = A[perm])."""
    T = jnp.asarray(A)
    n = T.shape[0]
    rows = jnp.arange(n)
    perm = rows
    for k in range(n):
        # pivot: the largest |T[i, k]| among rows i >= k
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(T[:, k]), -1.0))
        # rows k and p exchanged, and the elimination, by selects: a gather or a scatter
        # would be an op of its own that XLA does not fuse with the arithmetic
        T = jnp.where((rows == k)[:, None], pick(T, p)[None, :],
                      jnp.where((rows == p)[:, None], T[k][None, :], T))
        perm = jnp.where(rows == k, pick(perm, p), jnp.where(rows == p, perm[k], perm))
        factors = jnp.where(rows > k, T[:, k] / T[k, k], 0.0)
        eliminated = T - factors[:, None] * jnp.where(rows[None, :] > k, T[k][None, :], 0.0)
        T = jnp.where((rows == k)[None, :], jnp.where(rows > k, factors, T[:, k])[:, None],
                      eliminated)
    return T, perm


def _forward(L, rows, unit: bool):
    """y with L y = rows (lower triangular L, rows a list of n right-hand-side rows)."""
    ys = []
    for i, yi in enumerate(rows):
        for j in range(i):
            yi = yi - L[i, j] * ys[j]
        ys.append(yi if unit else yi / L[i, i])
    return ys


def _backward(U, ys):
    """x with U x = y (upper triangular U, ys a list of n rows), as an (n, ...) array."""
    n = len(ys)
    xs = [None] * n
    for i in reversed(range(n)):
        xi = ys[i]
        for j in range(i + 1, n):
            xi = xi - U[i, j] * xs[j]
        xs[i] = xi / U[i, i]
    return jnp.stack(xs)


def lu_solve(lu, perm, b):
    """x with A x = b from `lu_factor(A)`; b (n,) or (n, m). Linear in b."""
    B, vector = _as_matrix(b)
    B = B[perm]
    ys = _forward(lu, list(B), unit=True)  # L y = P b (unit diagonal)
    X = _backward(lu, ys)  # U x = y
    return X[:, 0] if vector else X


@jax.custom_jvp
def solve(A, b):
    """x = A^-1 b for a square A (n, n) and b (n,) or (n, m), by `lu_factor`."""
    lu, perm = lu_factor(A)
    return lu_solve(lu, perm, b)


@solve.defjvp
def _solve_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    lu, perm = lu_factor(A)
    x = lu_solve(lu, perm, b)
    return x, lu_solve(lu, perm, db - dA @ x)


def inv(A):
    """A^-1 of a square A (n, n), by `solve`."""
    return solve(A, jnp.eye(A.shape[0], dtype=A.dtype))


def cholesky(A):
    """Lower L with A = L L^T for a symmetric A (only its lower triangle is read); NaN
    where A is not positive definite."""
    A = jnp.asarray(A)
    n = A.shape[0]
    rows = jnp.arange(n)
    cols = []
    for j in range(n):
        # column j of L: L[i, j] = (A[i, j] - sum_k<j L[i, k] L[j, k]) / L[j, j]
        c = A[:, j]
        for k in range(j):
            c = c - cols[k] * cols[k][j]
        d = jnp.sqrt(c[j])  # NaN when c[j] < 0: not positive definite
        # selects, not `.at[j].set`: a scatter is an op of its own that XLA does not fuse
        cols.append(jnp.where(rows > j, c / d, jnp.where(rows == j, d, 0.0)))
    return jnp.stack(cols, axis=1)


def cho_solve(L, b):
    """x with L L^T x = b; b (n,) or (n, m). Linear in b."""
    B, vector = _as_matrix(b)
    X = _backward(L.T, _forward(L, list(B), unit=False))
    return X[:, 0] if vector else X


@jax.custom_jvp
def spd_solve(A, b):
    """x = A^-1 b for a symmetric positive definite A (n, n), by `cholesky` of
    (A + A^T) / 2: the result, and so its derivative in A, depends on A's symmetric part
    only (for the symmetric matrices it is meant for, the same as `solve`)."""
    return cho_solve(cholesky(_symmetric(A)), b)


def _symmetric(A):
    A = jnp.asarray(A)
    return 0.5 * (A + A.T)


@spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    A, b = primals
    dA, db = tangents
    L = cholesky(_symmetric(A))
    B, vector = _as_matrix(b)
    n = B.shape[0]
    both = cho_solve(L, jnp.concatenate([B, jnp.eye(n, dtype=B.dtype)], axis=1))
    X, A_inv = both[:, :-n], both[:, -n:]
    x = X[:, 0] if vector else X
    # the tangent through the explicit inverse: one matrix product, whose transpose
    # (reverse mode) is one product too, where the substitutions' transposes would be
    # a chain of slices and pads per row
    return x, A_inv @ (db - _symmetric(dA) @ x)


__all__ = ["solve", "spd_solve", "inv", "cholesky", "cho_solve", "lu_factor", "lu_solve",
           "pick", "put"]
