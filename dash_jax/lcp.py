"""Linear complementarity problems and their relaxed implicit gradients.

Find z with  w = M z + q,  z >= 0,  w >= 0,  z . w = 0.

Solvers (both pure, jittable and vmappable; pick one with `LCPConfig.method`):

* Lemke's complementary pivoting with covering vector e = 1, a lexicographic ratio test
  (anti-cycling) and a static pivot budget (`lax.while_loop`, forward only). The final
  active set is polished by one linear solve, so residuals reach float64 round-off. A
  candidate solution (`warm_start`) that satisfies the LCP to round-off is taken without
  pivoting or polishing (both are loops that then run no trip, also under `vmap`).
* Projected Gauss-Seidel, optionally over-relaxed and warm-started, for a fixed number of
  sweeps or until the residual is below a tolerance (`lax.while_loop`). Rows are visited
  one at a time; a static `blocks` partition groups rows that must be solved together
  (a contact's normal, friction and slack rows, whose slack row has a zero diagonal) and
  each block is then solved exactly by Lemke given the others (block Gauss-Seidel).

Gradients (`jax.custom_vjp`, Kim et al. 2025 as in the DASH paper, Sec. V-C): the
backward pass classifies each row from the forward solution as active (z_i > w_i, so
w_i = 0) or inactive (z_i = 0) and differentiates the reduced linear system
    active i:   (dM z + M dz + dq)_i = 0,      inactive i:  dz_i = 0,
the exact implicit-function gradient inside a contact mode. Rows flagged in `relax`
(normal contacts, travel stops) use the relaxed complementarity z_i w_i = rho instead,
w_i = rho / z_i, which adds rho / z_i^2 to the diagonal of the active system (the paper's
"relaxed normal-force gradient"); the gradient then fades to zero continuously as a
contact is about to break instead of jumping. Cotangents flow to M and q (and from
there, through ordinary autodiff, to the state, the input and the parameters); none
flow to rho, the relax mask or the warm start.
"""

from __future__ import annotations

import dataclasses
import enum
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dash_jax import linalg


class LCPStatus(enum.IntEnum):
    SOLVED = 0
    RAY_TERMINATION = 1  # Lemke: no blocking row; the LCP may have no solution
    BUDGET_EXHAUSTED = 2  # pivot or sweep budget reached before convergence
    NONFINITE = 3  # NaN/inf in the data


class LCPSolution(NamedTuple):
    """z (n,), w (n,) = M z + q, status (LCPStatus as int32), iterations (pivots or
    sweeps, int32), residual: max(-min z, -min w, max |z_i w_i|)."""

    z: jnp.ndarray
    w: jnp.ndarray
    status: jnp.ndarray
    iterations: jnp.ndarray
    residual: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class LCPConfig:
    """Static solver settings (changing any field recompiles).

    method: 'lemke' or 'pgs'. max_pivots: Lemke budget (None: 4 n + 10).
    sweeps: PGS sweep budget. tolerance: PGS stops when the residual is below it (0 runs
    all sweeps). omega: PGS over-relaxation in (0, 2). blocks: PGS row groups as
    ((start, stop), ...) covering 0..n; None means one row each.
    """

    method: str = "lemke"
    max_pivots: int | None = None
    sweeps: int = 50
    tolerance: float = 1e-12
    omega: float = 1.0
    blocks: tuple | None = None

    def __post_init__(self):
        if self.method not in ("lemke", "pgs"):
            raise ValueError(f"LCPConfig.method must be 'lemke' or 'pgs', got {self.method!r}")
        if self.max_pivots is not None and self.max_pivots < 1:
            raise ValueError(f"LCPConfig.max_pivots must be >= 1, got {self.max_pivots!r}")
        if self.sweeps < 1:
            raise ValueError(f"LCPConfig.sweeps must be >= 1, got {self.sweeps!r}")
        if not 0.0 < self.omega < 2.0:
            raise ValueError(f"LCPConfig.omega must lie in (0, 2), got {self.omega!r}")
        if self.tolerance < 0:
            raise ValueError(f"LCPConfig.tolerance must be >= 0, got {self.tolerance!r}")


def residual(M, q, z):
    """Complementarity residual max(-min z, -min w, max |z_i w_i|) of a candidate z."""
    w = M @ z + q
    return jnp.maximum(jnp.maximum(jnp.max(-z), jnp.max(-w)), jnp.max(jnp.abs(z * w)))


def _tie_tolerance(dtype):
    return 1e3 * jnp.finfo(dtype).eps


# --------------------------------------------------------------------------------------
# Lemke
# --------------------------------------------------------------------------------------
def _lemke(M, q, max_pivots, skip=False):
    """Lemke's method on the tableau [I, -M, -e, q]. Returns (z, status, pivots).
    skip (bool scalar): run no pivot (the caller has a solution); z is then meaningless
    and the status SOLVED. Every traced index (pivot row, entering column, basis entry)
    is applied through `linalg.pick` / `linalg.put`, so the batched solver has no
    gather or scatter."""
    n = q.shape[0]
    dtype = q.dtype
    tol = _tie_tolerance(dtype)
    scale = 1.0 + jnp.max(jnp.abs(M)) + jnp.max(jnp.abs(q))
    eye = jnp.eye(n, dtype=dtype)
    tableau = jnp.concatenate([eye, -M, -jnp.ones((n, 1), dtype), q[:, None]], axis=1)
    z0, rhs = 2 * n, 2 * n + 1

    def column(T, col):
        return linalg.pick(T.T, col)

    def pivot(T, r, col):
        row = linalg.pick(T, r)
        row = row / linalg.pick(row, col)
        return linalg.put(T - jnp.outer(column(T, col), row), r, row)

    def ratio_row(T, col):
        """Lexicographic minimum ratio test on column col; -1 if unbounded (ray)."""
        c = column(T, col)
        cand = c > tol * scale
        safe = jnp.where(cand, c, 1.0)

        def keep(key, cand):
            ratio = jnp.where(cand, key / safe, jnp.inf)
            best = jnp.min(ratio)
            kept = cand & (ratio <= best + tol * (1.0 + jnp.abs(best)))
            return jnp.where(jnp.any(kept), kept, cand)

        def refine(carry):
            k, cand = carry
            return k + 1, keep(column(T, k - 1), cand)

        def tied(carry):  # a single candidate is final: refining keeps it
            k, cand = carry
            return (k <= n) & (jnp.sum(cand) > 1)

        # the ratio on the right-hand side inline: the lexicographic loop runs only on a
        # tie, so an ordinary pivot executes no loop trip
        first = keep(T[:, rhs], cand)
        _, cand_final = jax.lax.while_loop(tied, refine, (jnp.asarray(1), first))
        r = jnp.argmax(cand_final)
        return jnp.where(jnp.any(cand), r, -1)

    # first pivot: z0 enters, the row of the most negative q leaves
    r0 = jnp.argmin(q)
    T0 = pivot(tableau, r0, z0)
    basis0 = linalg.put(jnp.arange(n), r0, z0)
    entering0 = n + r0  # complement of the leaving w_r0

    def cond(state):
        _, _, _, k, done, _ = state
        return (~done) & (k < max_pivots)

    def body(state):
        T, basis, entering, k, done, status = state
        r = ratio_row(T, entering)
        ray = r < 0
        r_safe = jnp.maximum(r, 0)
        leaving = linalg.pick(basis, r_safe)
        T_new = pivot(T, r_safe, entering)
        basis_new = linalg.put(basis, r_safe, entering)
        finished = (~ray) & (leaving == z0)
        next_entering = jnp.where(leaving < n, leaving + n, leaving - n)
        T = jnp.where(ray, T, T_new)
        basis = jnp.where(ray, basis, basis_new)
        status = jnp.where(ray, LCPStatus.RAY_TERMINATION,
                           jnp.where(finished, LCPStatus.SOLVED, status))
        return T, basis, next_entering, k + 1, ray | finished, status

    trivial = jnp.all(q >= 0) | skip
    init = (T0, basis0, entering0, jnp.int32(1), trivial,
            jnp.int32(LCPStatus.BUDGET_EXHAUSTED))
    T, basis, _, pivots, done, status = jax.lax.while_loop(cond, body, init)
    # z_i is the right-hand side of the row whose basic variable is z_i (basis entry
    # n + i), 0 where z_i is not basic: a one-hot sum over the rows (the basis entries
    # are distinct), not a scatter
    basic = basis[:, None] == n + jnp.arange(n)[None, :]
    z = jnp.sum(jnp.where(basic, T[:, rhs][:, None], 0.0), axis=0)
    z = jnp.where(trivial, jnp.zeros(n, dtype), z)
    status = jnp.where(trivial, LCPStatus.SOLVED, status)
    pivots = jnp.where(trivial, 0, pivots)
    return jnp.maximum(z, 0.0), status.astype(jnp.int32), pivots.astype(jnp.int32)


def _at_most_once(pred, fn, x):
    """fn(x) where pred (bool scalar), else x: a `while_loop` of at most one trip rather
    than `lax.cond`, because under `vmap` a cond runs both branches for every element
    while this loop runs its body only when some element of the batch needs it."""

    def body(carry):
        _, y = carry
        return jnp.asarray(False), fn(y)

    return jax.lax.while_loop(lambda carry: carry[0], body, (jnp.asarray(pred), x))[1]


def is_solution(M, q, z):
    """True where z solves the LCP to float round-off: z >= 0, and w = M z + q and
    z_i w_i within `_tie_tolerance` of the data's scale (w >= -tol s, |z_i w_i| <= tol s^2,
    s = 1 + max |M| + max |q| + max |z|)."""
    w = M @ z + q
    scale = 1.0 + jnp.max(jnp.abs(M)) + jnp.max(jnp.abs(q)) + jnp.max(jnp.abs(z))
    tol = _tie_tolerance(q.dtype)
    return (jnp.all(z >= 0) & jnp.all(w >= -tol * scale)
            & (jnp.max(jnp.abs(z * w)) <= tol * scale**2))


def _active_system(M, active, diag_extra=None):
    """K with rows i active: M_i restricted to active columns; inactive: e_i."""
    eye = jnp.eye(M.shape[0], dtype=M.dtype)
    K = jnp.where(active[:, None], jnp.where(active[None, :], M, 0.0), eye)
    if diag_extra is not None:
        K = K + jnp.diag(diag_extra)
    return K


def _polish(M, q, z):
    """Re-solve the active set of z exactly; keep the result only if still feasible."""
    active = z > 0
    K = _active_system(M, active)
    zp = linalg.solve(K, jnp.where(active, -q, 0.0))
    wp = M @ zp + q
    scale = 1.0 + jnp.max(jnp.abs(q))
    slack = 1e3 * jnp.finfo(q.dtype).eps * scale
    ok = jnp.all(jnp.isfinite(zp)) & jnp.all(zp >= -slack) & jnp.all(
        jnp.where(active, True, wp >= -slack))
    return jnp.where(ok, jnp.maximum(zp, 0.0), z)


# --------------------------------------------------------------------------------------
# Projected Gauss-Seidel
# --------------------------------------------------------------------------------------
def _pgs(M, q, z_init, config: LCPConfig):
    n = q.shape[0]
    blocks = config.blocks if config.blocks is not None else tuple((i, i + 1) for i in range(n))
    omega = config.omega

    def sweep(z):
        for start, stop in blocks:  # static: unrolled over the partition
            if stop - start == 1:
                i = start
                zi = z[i] - (M[i] @ z + q[i]) / M[i, i]
                z = z.at[i].set(jnp.maximum(0.0, (1 - omega) * z[i] + omega * zi))
            else:
                sl = slice(start, stop)
                rest = q[sl] + M[sl] @ z - M[sl, sl] @ z[sl]
                zb, _, _ = _lemke(M[sl, sl], rest, 4 * (stop - start) + 10)
                z = z.at[sl].set((1 - omega) * z[sl] + omega * zb)
        return z

    def cond(state):
        z, k, res = state
        return (k < config.sweeps) & (res > config.tolerance)

    def body(state):
        z, k, _ = state
        z = sweep(z)
        return z, k + 1, residual(M, q, z)

    z, k, res = jax.lax.while_loop(cond, body, (z_init, jnp.int32(0), jnp.asarray(jnp.inf,
                                                                                 q.dtype)))
    ok = (res <= config.tolerance) | (config.tolerance == 0)
    status = jnp.where(ok, LCPStatus.SOLVED, LCPStatus.BUDGET_EXHAUSTED)
    return z, status.astype(jnp.int32), k


# --------------------------------------------------------------------------------------
# differentiable entry point
# --------------------------------------------------------------------------------------
def _forward(config: LCPConfig, M, q, warm_start):
    n = q.shape[0]
    finite = jnp.all(jnp.isfinite(M)) & jnp.all(jnp.isfinite(q))
    M_safe = jnp.where(finite, M, jnp.eye(n, dtype=M.dtype))
    q_safe = jnp.where(finite, q, jnp.zeros_like(q))
    if config.method == "lemke":
        budget = config.max_pivots or 4 * n + 10
        guess = jnp.where(jnp.all(jnp.isfinite(warm_start)), warm_start, -1.0)
        accepted = is_solution(M_safe, q_safe, guess)
        z, status, iters = _lemke(M_safe, q_safe, budget, skip=accepted)
        z = _at_most_once((status == LCPStatus.SOLVED) & ~accepted,
                          lambda z: _polish(M_safe, q_safe, z), z)
        z = jnp.where(accepted, guess, z)
    else:
        z0 = jnp.where(jnp.all(jnp.isfinite(warm_start)), jnp.maximum(warm_start, 0.0), 0.0)
        z, status, iters = _pgs(M_safe, q_safe, z0, config)
    status = jnp.where(finite, status, LCPStatus.NONFINITE).astype(jnp.int32)
    return z, status, iters


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _solve(config, M, q, rho, relax, warm_start):
    return _forward(config, M, q, warm_start)


def _solve_fwd(config, M, q, rho, relax, warm_start):
    out = _forward(config, M, q, warm_start)
    return out, (M, q, out[0], rho, relax, warm_start)


def _solve_bwd(config, res, cotangents):
    M, q, z, rho, relax, warm_start = res
    z_bar = cotangents[0]
    w = M @ z + q
    # a row is active where z clearly dominates w; rows with z ~ w ~ 0 (e.g. unused
    # friction directions while sticking) stay inactive, else K turns singular
    floor = 10 * jnp.finfo(z.dtype).eps ** (2 / 3) * (1 + jnp.max(jnp.abs(z)))
    active = (z > w) & (z > floor)
    # an active variable whose row has no active coupling (a contact's slack eta with
    # its normal and friction rows all open: eta is then not unique) carries no
    # sensitivity; fixing it (dz_i = 0) keeps the reduced system regular
    coupling = jnp.sum(jnp.abs(jnp.where(active[None, :], M, 0.0)), axis=1)
    active = active & (coupling > floor * (1 + jnp.max(jnp.abs(M))))
    tiny = jnp.finfo(z.dtype).tiny ** 0.25
    extra = jnp.where(active & (relax > 0), rho / jnp.maximum(z, tiny) ** 2, 0.0)
    K = _active_system(M, active, extra)
    y = linalg.solve(K.T, z_bar)
    q_bar = jnp.where(active, -y, 0.0)
    q_bar = jnp.where(jnp.all(jnp.isfinite(q_bar)), q_bar, 0.0)
    M_bar = jnp.outer(q_bar, z)
    return (M_bar, q_bar, jnp.zeros_like(rho), jnp.zeros_like(relax),
            jnp.zeros_like(warm_start))


_solve.defvjp(_solve_fwd, _solve_bwd)


def solve(M, q, config: LCPConfig = LCPConfig(), *, rho=0.0, relax=None,
          warm_start=None) -> LCPSolution:
    """Solve the LCP (M (n, n), q (n,)) with `config.method`; differentiable in M and q.

    rho: relaxation of the rows flagged by `relax` ((n,) 0/1 mask, default none) in the
    backward pass, see the module docstring. warm_start: (n,) initial z for PGS; for
    Lemke a candidate that is returned as it is, with no pivot, when it solves the LCP
    (`is_solution`), e.g. a contact's closed-form answer when it is open.
    A NaN/inf in M or q gives status NONFINITE and z = 0, never NaN.
    """
    n = q.shape[-1]
    if M.shape[-2:] != (n, n):
        raise ValueError(f"LCP shapes: M {M.shape} does not match q {q.shape}")
    if config.blocks is not None:
        covered = [i for a, b in config.blocks for i in range(a, b)]
        if covered != list(range(n)):
            raise ValueError(f"LCPConfig.blocks {config.blocks} must partition 0..{n - 1}")
    dtype = jnp.result_type(M, q, float)
    M = jnp.asarray(M, dtype)
    q = jnp.asarray(q, dtype)
    relax = jnp.zeros(n, dtype) if relax is None else jnp.asarray(relax, dtype)
    warm = jnp.zeros(n, dtype) if warm_start is None else jnp.asarray(warm_start, dtype)
    z, status, iters = _solve(config, M, q, jnp.asarray(rho, dtype), relax, warm)
    w = M @ z + q
    return LCPSolution(z, w, status, iters, residual(M, q, jax.lax.stop_gradient(z)))
