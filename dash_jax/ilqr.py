"""Generic iLQR / DDP trajectory optimisation in JAX (knows nothing of DASH).

    min_U  sum_k l(x_k, u_k, k) + l_N(x_N)
    s.t.   x_{k+1} = f(x_k, u_k, k),  x_0 given,  lb <= u_k <= ub,  g(x_k, u_k, k) <= 0

Algorithm (one jittable function, vmappable over x0, the problem `data` and U):

* Linearisation of all knots at once: `vmap` of one `jax.vjp` of the dynamics per knot,
  its pullback vmapped over the tangent rows (reverse mode, so dynamics with a
  `custom_vjp` such as the LCP work); its values are the defects' f(X_k, U_k), so no
  step is evaluated twice. Costs by autodiff: exact gradients; Hessians exact for a
  general cost and Gauss-Newton for residual costs and the constraints' penalty (one
  forward-mode Jacobian of both); the dynamics' second derivatives are dropped
  (Gauss-Newton / iLQR).
* Riccati backward pass with Levenberg-Marquardt regularisation mu on Quu, raised when
  a Quu is not positive definite and lowered after successful steps.
* Control bounds by a projected-Newton box QP at each knot (Tassa et al. 2014, as
  Crocoddyl's BoxDDP): the feedback acts only on the free controls.
* Feasibility-driven multiple shooting (FDDP, Mastalli et al. 2020): the trajectory may
  carry defects f(x_k, u_k) (-) x_{k+1}; a step of length alpha closes a fraction alpha of
  them, so warm starts with gaps are accepted. The line search evaluates all step
  lengths in parallel (`vmap`) and takes the longest that passes the acceptance test.
* Inequalities through an augmented-Lagrangian outer loop (multipliers and penalty),
  reporting the largest violation.
* Stops on expected improvement below `tolerance`, or after a fixed budget
  (`tolerance=0` for real-time use). The inner loop is a `lax.while_loop` (forward only).

A state space other than R^n (e.g. quaternions) is given by `difference(x1, x0) -> dx`
and `retract(x, dx) -> x`; derivatives live in the tangent space of size `ndx`.

Conventions: X: [N+1, nx], U: [N, nu], K: [N, nu, ndx], k: [N, nu].
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import itertools
import math
import numbers
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dash_jax import linalg

# Fixed thresholds of the algorithm (the tunable ones are ILQRConfig fields).
# FDDP step with a negative expected change (gaps being closed): accept a cost increase up
# to this multiple of the predicted one, as Crocoddyl's SolverFDDP (th_acceptnegstep = 2).
FDDP_NEGATIVE_STEP_RATIO = 2.0
# Largest gap norm (tangent units) that counts as dynamically feasible: well above the
# float64 round-off of a rollout, far below a physical defect (and below float32 eps).
FEASIBLE_GAP = 1e-10
# Box QP: projected-Newton step lengths, tried in parallel, from the full Newton step down
# to 1 % for when the projection bends the path far from the Newton direction.
BOX_QP_STEPS = (1.0, 0.5, 0.25, 0.1, 0.01)
# Box QP: a control this close to a bound (control units) counts as on it when the final
# free set is formed, so a round-off away from the bound does not free it.
BOX_QP_ACTIVE_TOL = 1e-12


class ILQRStatus(enum.IntEnum):
    CONVERGED = 0
    MAX_ITERATIONS = 1  # budget reached (the normal outcome of a real-time solve)
    LINE_SEARCH_FAILED = 2  # no step length was accepted at the largest regularisation
    NONFINITE = 3  # NaN/inf in an input, at the initial guess or in the result (see solve)


def _euclidean_difference(x1, x0):
    return x1 - x0


def _euclidean_retract(x, dx):
    return x + dx


@dataclasses.dataclass(frozen=True)
class Problem:
    """Description of an optimal control problem (static: the functions are hashed).

    dynamics(x, u, k, data) -> x+; running_cost(x, u, k, data) -> scalar;
    terminal_cost(x, data) -> scalar. Least-squares costs may instead be given as
    residuals, running_residual(x, u, k, data) -> r and terminal_residual(x, data) -> r,
    for cost 1/2 |r|^2: the fast path (one residual Jacobian per knot, Gauss-Newton
    Hessian J^T J, exact for quadratic costs). constraints(x, u, k, data) -> (nc,), g <= 0
    wanted, evaluated at k = 0..N-1 (None for none). `data` is any pytree (references,
    parameters, obstacles): it is traced, so it can be vmapped without recompiling.
    horizon N; nx, nu sizes; ndx tangent size (default nx).
    """

    dynamics: Callable
    running_cost: Callable | None
    terminal_cost: Callable | None
    horizon: int
    nx: int
    nu: int
    ndx: int | None = None
    constraints: Callable | None = None
    difference: Callable = _euclidean_difference
    retract: Callable = _euclidean_retract
    running_residual: Callable | None = None
    terminal_residual: Callable | None = None

    def __post_init__(self):
        for name in ("running", "terminal"):
            if (getattr(self, f"{name}_cost") is None) == (
                    getattr(self, f"{name}_residual") is None):
                raise ValueError(f"Problem: give exactly one of {name}_cost and "
                                 f"{name}_residual")

    def running(self, x, u, k, data):
        """Running cost l(x, u, k): the given function or 1/2 |r|^2 of the residual."""
        if self.running_residual is not None:
            r = self.running_residual(x, u, k, data)
            return 0.5 * r @ r
        return self.running_cost(x, u, k, data)

    def terminal(self, x, data):
        if self.terminal_residual is not None:
            r = self.terminal_residual(x, data)
            return 0.5 * r @ r
        return self.terminal_cost(x, data)

    @property
    def tangent_size(self) -> int:
        return self.nx if self.ndx is None else self.ndx


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    """A finite Python/NumPy real number (not a bool, not a traced array)."""
    return (isinstance(value, numbers.Real) and not isinstance(value, bool)
            and math.isfinite(value))


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
    """Static settings (changing one recompiles), all validated at construction.

    max_iterations: inner iterations per augmented-Lagrangian round; tolerance: stop when
    the expected improvement and the defects are below it (0: run the whole budget);
    mu_init/mu_min/mu_max/mu_factor: regularisation schedule (mu is multiplied by
    mu_factor when a Quu is not positive definite or no step is accepted, divided by it
    after an accepted step, kept >= mu_min; the solve fails once it passes mu_max);
    line_search: step lengths tried in parallel, largest first; accept_ratio: Armijo
    fraction of the expected improvement; box_iterations: projected-Newton iterations of
    the box QP; al_iterations: outer rounds (1 = no constraints handling beyond penalty 0);
    al_penalty, al_penalty_factor: initial penalty and its growth.
    """

    max_iterations: int = 50
    tolerance: float = 1e-9  # Crocoddyl's th_stop
    mu_init: float = 1e-6  # small enough not to slow a well-posed Newton step
    mu_min: float = 1e-9  # Crocoddyl's reg_min
    mu_max: float = 1e8  # Quu = O(mu) then: the step is negligible, so give up
    mu_factor: float = 10.0  # Crocoddyl's reg_incfactor
    line_search: tuple = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.01)
    accept_ratio: float = 0.1  # Crocoddyl's th_acceptstep
    box_iterations: int = 10  # projected Newton finds the active set in a few steps
    al_iterations: int = 1
    al_penalty: float = 10.0
    al_penalty_factor: float = 10.0

    def __post_init__(self):
        def require(name, ok, rule):
            if not ok:
                raise ValueError(f"ILQRConfig.{name} must be {rule}, got "
                                 f"{getattr(self, name)!r}")

        require("max_iterations", _is_int(self.max_iterations) and self.max_iterations >= 1,
                "an int >= 1")
        require("tolerance", _is_real(self.tolerance) and self.tolerance >= 0,
                "a finite float >= 0")
        # mu_min > 0: from mu = 0, mu * mu_factor stays 0 and the PD loop never ends
        require("mu_min", _is_real(self.mu_min) and self.mu_min > 0, "a finite float > 0")
        require("mu_max", _is_real(self.mu_max) and self.mu_max >= self.mu_min,
                f"a finite float >= mu_min = {self.mu_min!r}")
        require("mu_init", _is_real(self.mu_init) and self.mu_min <= self.mu_init
                <= self.mu_max, f"a float in [mu_min, mu_max] = [{self.mu_min!r}, "
                f"{self.mu_max!r}]")
        require("mu_factor", _is_real(self.mu_factor) and self.mu_factor > 1,
                "a finite float > 1")
        steps = self.line_search
        require("line_search", isinstance(steps, tuple) and len(steps) > 0
                and all(_is_real(a) and 0 < a <= 1 for a in steps)
                and all(a > b for a, b in itertools.pairwise(steps)),
                "a non-empty tuple of floats in (0, 1], strictly decreasing (the first "
                "accepted step is taken)")
        require("accept_ratio", _is_real(self.accept_ratio) and 0 < self.accept_ratio < 1,
                "a float in (0, 1)")
        require("box_iterations", _is_int(self.box_iterations) and self.box_iterations >= 1,
                "an int >= 1")
        require("al_iterations", _is_int(self.al_iterations) and self.al_iterations >= 1,
                "an int >= 1")
        require("al_penalty", _is_real(self.al_penalty) and self.al_penalty > 0,
                "a finite float > 0")
        require("al_penalty_factor", _is_real(self.al_penalty_factor)
                and self.al_penalty_factor >= 1, "a finite float >= 1")


class ILQRSolution(NamedTuple):
    """X [N+1, nx], U [N, nu], K [N, nu, ndx] feedback and k [N, nu] feed-forward of the
    last backward pass; cost (objective without penalties); status (ILQRStatus, int32);
    iterations (inner iterations in all); max_violation of g <= 0 (0 without
    constraints); defect (largest remaining gap norm: (1 - alpha) times the last
    linearisation's, a step alpha closing that fraction); expected_improvement of the last
    step; multipliers [N, nc] of the constraints; mu (final regularisation).

    With status NONFINITE, X, U, K, k and cost are NaN and the other fields are not
    measurements: max_violation, defect and multipliers may be NaN (max_violation is NaN
    when the constraints are), so test `status`, never `max_violation <= tol` alone."""

    X: jnp.ndarray
    U: jnp.ndarray
    K: jnp.ndarray
    k: jnp.ndarray
    cost: jnp.ndarray
    status: jnp.ndarray
    iterations: jnp.ndarray
    max_violation: jnp.ndarray
    defect: jnp.ndarray
    expected_improvement: jnp.ndarray
    multipliers: jnp.ndarray
    mu: jnp.ndarray


# --------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------
def linearize(problem: Problem):
    """A function (X, U, data) -> (F [N, nx], A [N, ndx, ndx], B [N, ndx, nu]): the
    dynamics' values F_k = f(X_k, U_k) and their tangent-space Jacobians at every knot.

    One `jax.vjp` of the dynamics per knot (reverse mode, so dynamics with a
    `custom_vjp` such as the LCP work) gives the value and a pullback; the pullback is
    vmapped over the rows of the Jacobian of `difference(., F_k)` at F_k, which is
    `jax.jacrev` of `difference(f(x (+) dx, u + du), F_k)` without a second evaluation
    of f. The values also give the FDDP defects (`gaps_from_values`)."""

    def one(x, u, k, data):
        def f(dx, du):
            return problem.dynamics(problem.retract(x, dx), u + du, k, data)

        dx0 = jnp.zeros(problem.tangent_size, x.dtype)
        y, pullback = jax.vjp(f, dx0, jnp.zeros_like(u))
        y_ref = jax.lax.stop_gradient(y)
        rows = jax.jacrev(lambda yy: problem.difference(yy, y_ref))(y_ref)  # [ndx, nx]
        A, B = jax.vmap(pullback)(rows)
        return y, A, B

    def all_knots(X, U, data):
        ks = jnp.arange(problem.horizon)
        return jax.vmap(one, (0, 0, 0, None))(X[:-1], U, ks, data)

    return all_knots


def gaps_from_values(problem: Problem, x0, X, F):
    """Defects [N+1, ndx] from the dynamics' values F [N, nx] at the knots of X:
    gap_0 = x0 (-) X_0, gap_k+1 = F_k (-) X_k+1."""
    g = jax.vmap(problem.difference)(F, X[1:])
    return jnp.concatenate([problem.difference(x0, X[0])[None], g])


def _num_constraints(problem: Problem, x, u, data) -> int:
    if problem.constraints is None:
        return 0
    return jax.eval_shape(lambda: problem.constraints(x, u, 0, data)).shape[0]


def _penalty(problem: Problem, x, u, k, data, lam, penalty):
    """Augmented-Lagrangian term of g(x, u, k) <= 0 (0 without constraints)."""
    if problem.constraints is None:
        return jnp.zeros((), x.dtype)
    g = problem.constraints(x, u, k, data)
    shifted = jnp.maximum(0.0, lam + penalty * g)
    return (jnp.sum(shifted**2) - jnp.sum(lam**2)) / (2.0 * penalty)


def _augmented_running(problem: Problem, x, u, k, data, lam, penalty):
    return problem.running(x, u, k, data) + _penalty(problem, x, u, k, data, lam, penalty)


def cost_terms(problem: Problem, X, U, data, lam, penalty):
    """Derivatives of the augmented cost at every knot in the tangent space (the
    quadratic model of the backward pass), for multipliers lam [N, nc] and penalty.

    With residuals (the fast path) the Hessians are Gauss-Newton, for the residuals
    (J_r^T J_r) and for the penalty of the constraints alike (penalty J_g^T J_g over
    the rows with lam + penalty g > 0), from one `jax.jacfwd` of both together: the
    constraints' own curvature is dropped, as Crocoddyl's Gauss-Newton solvers drop
    it. The gradients are exact. Without residuals, exact autodiff Hessians of the
    whole augmented cost. On the MPC's problem the Gauss-Newton penalty cost the same
    closed loop as the exact Hessian: traverse, Monte Carlo, 24 seeds, default
    distributions, 3 successes and 8 crashes against 1 and 10 (benchmarks/results/
    montecarlo_lcp_gauss_newton_keep_out_cpu.json against montecarlo_lcp_speed_check_cpu
    .json); hop and fly have no active keep-out, so their plans are unchanged."""
    ks = jnp.arange(problem.horizon)

    def second_order(f, z):
        grads = jax.grad(f, argnums=(0, 1))(*z)
        H = jax.hessian(f, argnums=(0, 1))(*z)
        return grads[0], grads[1], H[0][0], H[1][1], H[1][0]

    def running(x, u, k, lam_k):
        z = (jnp.zeros(problem.tangent_size, x.dtype), jnp.zeros_like(u))
        if problem.running_residual is None:
            return second_order(lambda dx, du: _augmented_running(
                problem, problem.retract(x, dx), u + du, k, data, lam_k, penalty), z)
        # fast path: one forward-mode Jacobian of the residual and the constraints
        # together; Gauss-Newton Hessians for both (`cost_terms` docstring)
        def residual_and_constraints(dx, du):
            xx, uu = problem.retract(x, dx), u + du
            g = (jnp.zeros(0, x.dtype) if problem.constraints is None
                 else problem.constraints(xx, uu, k, data))
            return jnp.concatenate([problem.running_residual(xx, uu, k, data), g])

        values = residual_and_constraints(*z)
        Jx, Ju = jax.jacfwd(residual_and_constraints, argnums=(0, 1))(*z)
        nr = values.shape[0] - _num_constraints(problem, x, u, data)
        # penalty (1 / 2 penalty) |max(0, lam + penalty g)|^2: gradient s^T J_g with
        # s = max(0, lam + penalty g); Gauss-Newton Hessian penalty J_g^T diag(s > 0) J_g
        s = jnp.maximum(0.0, lam_k + penalty * values[nr:])
        weight = jnp.concatenate([values[:nr], s])  # gradient: J^T [r; s]
        scale = jnp.concatenate([jnp.ones(nr, x.dtype),
                                 jnp.where(s > 0, penalty, 0.0)])  # Hessian: J^T W J
        WJx, WJu = scale[:, None] * Jx, scale[:, None] * Ju
        return (Jx.T @ weight, Ju.T @ weight, Jx.T @ WJx, Ju.T @ WJu, Ju.T @ WJx)

    lx, lu, lxx, luu, lux = jax.vmap(running)(X[:-1], U, ks, lam)
    dx0 = jnp.zeros(problem.tangent_size, X.dtype)
    if problem.terminal_residual is None:
        def terminal(dx):
            return problem.terminal_cost(problem.retract(X[-1], dx), data)

        return lx, lu, lxx, luu, lux, jax.grad(terminal)(dx0), jax.hessian(terminal)(dx0)
    rN = problem.terminal_residual(X[-1], data)
    JN = jax.jacfwd(lambda dx: problem.terminal_residual(problem.retract(X[-1], dx),
                                                         data))(dx0)
    return lx, lu, lxx, luu, lux, JN.T @ rN, JN.T @ JN


def total_cost(problem: Problem, X, U, data, lam=None, penalty=1.0):
    """Objective (with the augmented-Lagrangian terms where lam is given)."""
    ks = jnp.arange(problem.horizon)
    if lam is None:
        run = jax.vmap(lambda x, u, k: problem.running(x, u, k, data))(X[:-1], U, ks)
    else:
        run = jax.vmap(lambda x, u, k, l: _augmented_running(problem, x, u, k, data, l,
                                                             penalty))(X[:-1], U, ks, lam)
    return jnp.sum(run) + problem.terminal(X[-1], data)


def rollout(problem: Problem, x0, U, data):
    """Single-shooting rollout X [N+1, nx] of U from x0."""

    def body(x, uk):
        u, k = uk
        x_next = problem.dynamics(x, u, k, data)
        return x_next, x_next

    _, X = jax.lax.scan(body, x0, (U, jnp.arange(problem.horizon)))
    return jnp.concatenate([x0[None], X])


def box_qp(H, g, lower, upper, x0, iterations: int):
    """min 1/2 x^T H x + g^T x  s.t. lower <= x <= upper, by projected Newton.

    Returns (x, free mask, H_ff^-1 restricted to the free set as a dense matrix with zero
    rows/cols on clamped entries). At most `iterations` projected-Newton steps in a
    `lax.while_loop` that stops at the first step that no trial length improves: the
    iterate is then a fixed point (the next step would be the same), so stopping there
    gives the result of the full budget. Not reverse-differentiable (a while_loop); the
    solver never differentiates it.
    """
    n = g.shape[0]
    eye = jnp.eye(n, dtype=H.dtype)

    def objective(x):
        return 0.5 * x @ H @ x + g @ x

    def free_inverse(free):
        Hf = jnp.where(free[:, None] & free[None, :], H, eye)
        inv = linalg.cho_solve(linalg.cholesky(Hf), eye)  # Hf is positive definite
        return jnp.where(free[:, None] & free[None, :], inv, 0.0)

    def cond(carry):
        _, i, moved = carry
        return moved & (i < iterations)

    def body(carry):
        x, i, _ = carry
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        step = -free_inverse(free) @ grad
        candidates = jnp.asarray(BOX_QP_STEPS, H.dtype)
        trial = jnp.clip(x[None] + candidates[:, None] * step[None], lower, upper)
        values = jax.vmap(objective)(trial)
        best = jnp.argmin(values)
        improved = linalg.pick(values, best) < objective(x)
        return jnp.where(improved, linalg.pick(trial, best), x), i + 1, improved

    x, _, _ = jax.lax.while_loop(cond, body, (jnp.clip(x0, lower, upper), jnp.asarray(0),
                                              jnp.asarray(True)))
    grad = g + H @ x
    clamped = (((x <= lower + BOX_QP_ACTIVE_TOL) & (grad > 0))
               | ((x >= upper - BOX_QP_ACTIVE_TOL) & (grad < 0)))
    free = ~clamped
    return x, free, free_inverse(free)


# --------------------------------------------------------------------------------------
# backward and forward passes
# --------------------------------------------------------------------------------------
class _Backward(NamedTuple):
    K: jnp.ndarray
    k: jnp.ndarray
    Vx: jnp.ndarray  # [N+1, ndx]
    Vxx: jnp.ndarray  # [N+1, ndx, ndx]
    Qu: jnp.ndarray
    Quu: jnp.ndarray
    ok: jnp.ndarray


def _backward(A, B, terms, gaps, U, lower, upper, mu, k_prev, box_iterations, boxed):
    lx, lu, lxx, luu, lux, lNx, lNxx = terms
    nu = U.shape[1]

    def step(carry, inputs):
        Vx, Vxx, ok = carry
        a, b, qx, qu, qxx, quu, qux, gap, u, k_warm = inputs
        Vx_gap = Vx + Vxx @ gap
        Qx = qx + a.T @ Vx_gap
        Qu = qu + b.T @ Vx_gap
        Qxx = qxx + a.T @ Vxx @ a
        Quu = quu + b.T @ Vxx @ b
        Qux = qux + b.T @ Vxx @ a
        Quu_reg = 0.5 * (Quu + Quu.T) + mu * jnp.eye(nu, dtype=Quu.dtype)
        chol = linalg.cholesky(Quu_reg)
        pd = jnp.all(jnp.isfinite(chol))
        if boxed:
            kk, _, inv = box_qp(Quu_reg, Qu, lower - u, upper - u, k_warm, box_iterations)
            KK = -inv @ Qux
        else:  # unbounded: one Cholesky solve for k and K together
            sol = linalg.cho_solve(chol, jnp.concatenate([Qu[:, None], Qux], axis=1))
            kk, KK = -sol[:, 0], -sol[:, 1:]
        Vx_new = Qx + KK.T @ Quu @ kk + KK.T @ Qu + Qux.T @ kk
        Vxx_new = Qxx + KK.T @ Quu @ KK + KK.T @ Qux + Qux.T @ KK
        Vxx_new = 0.5 * (Vxx_new + Vxx_new.T)
        return (Vx_new, Vxx_new, ok & pd), (KK, kk, Vx_new, Vxx_new, Qu, Quu)

    inputs = (A, B, lx, lu, lxx, luu, lux, gaps[1:], U, k_prev)
    (Vx0, Vxx0, ok), (K, k, Vx, Vxx, Qu, Quu) = jax.lax.scan(
        step, (lNx, lNxx, jnp.asarray(True)), inputs, reverse=True)
    Vx = jnp.concatenate([Vx, lNx[None]])
    Vxx = jnp.concatenate([Vxx, lNxx[None]])
    ok = ok & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(k))
    return _Backward(K, k, Vx, Vxx, Qu, Quu, ok)


def forward_pass(problem: Problem, X, U, K, k, gaps, alpha, lower, upper, data):
    """FDDP forward pass (trial) of step length alpha, as the solver's line search runs it.

    From the iterate X [N+1, nx], U [N, nu] with feedback K [N, nu, ndx], feed-forward
    k [N, nu] and defects gaps [N+1, ndx] (gap_0 = x0 (-) X_0, gap_k+1 = f(X_k, U_k) (-)
    X_k+1): u_k = clip(U_k + alpha k_k + K_k (x_k (-) X_k), lower, upper) and
    x_k+1 = f(x_k, u_k) (+) (alpha - 1) gap_k+1 from x_0 = X_0 (+) alpha gap_0, so a step
    alpha closes that fraction of every gap (Mastalli et al. 2020). lower, upper (nu,).
    Returns (X_try [N+1, nx], U_try [N, nu])."""
    x0 = problem.retract(X[0], alpha * gaps[0])

    def body(x, inputs):
        x_old, u, K, k, gap_next, kk = inputs
        dx = problem.difference(x, x_old)
        u_new = jnp.clip(u + alpha * k + K @ dx, lower, upper)
        x_next = problem.retract(problem.dynamics(x, u_new, kk, data), (alpha - 1.0) * gap_next)
        return x_next, (x_next, u_new)

    inputs = (X[:-1], U, K, k, gaps[1:], jnp.arange(problem.horizon))
    _, (Xn, Un) = jax.lax.scan(body, x0, inputs)
    return jnp.concatenate([x0[None], Xn]), Un


def _gaps(problem: Problem, x0, X, U, data):
    """Defects [N+1, ndx]: gap_0 = x0 (-) X_0, gap_k+1 = f(X_k, U_k) (-) X_k+1."""
    ks = jnp.arange(problem.horizon)
    F = jax.vmap(lambda x, u, k: problem.dynamics(x, u, k, data))(X[:-1], U, ks)
    return gaps_from_values(problem, x0, X, F)


def _expected(bw: _Backward, gaps, X, X_try, problem: Problem, alpha):
    """Expected cost decrease (> 0 is good) of an FDDP step alpha (Mastalli et al. 2020,
    as Crocoddyl's SolverFDDP), with k = -Quu^-1 Qu and gaps f(x_k, u_k) (-) x_k+1."""
    qu_k = jnp.sum(jnp.einsum("ki,ki->k", bw.Qu, bw.k))
    k_quu_k = jnp.sum(jnp.einsum("ki,kij,kj->k", bw.k, bw.Quu, bw.k))
    vx_gap = jnp.sum(jnp.einsum("ki,ki->k", bw.Vx, gaps))
    gap_vxx_gap = jnp.sum(jnp.einsum("ki,kij,kj->k", gaps, bw.Vxx, gaps))
    dX = jax.vmap(problem.difference)(X_try, X)
    gap_vxx_dx = jnp.sum(jnp.einsum("ki,kij,kj->k", gaps, bw.Vxx, dX))
    first = -qu_k - vx_gap - gap_vxx_dx
    second = -k_quu_k + gap_vxx_gap + 2.0 * gap_vxx_dx
    return alpha * first + 0.5 * alpha**2 * second


class _State(NamedTuple):
    X: jnp.ndarray
    U: jnp.ndarray
    K: jnp.ndarray
    k: jnp.ndarray
    cost: jnp.ndarray
    mu: jnp.ndarray
    iteration: jnp.ndarray
    done: jnp.ndarray
    failed: jnp.ndarray
    expected: jnp.ndarray
    defect: jnp.ndarray  # largest gap norm of the iterate X, U


def _inner(problem: Problem, config: ILQRConfig, x0, state: _State, data, lam, penalty,
           lower, upper, boxed, valid):
    """One augmented-Lagrangian round: FDDP iterations (lax.while_loop) from `state`;
    none where `valid` (scalar bool) is False."""
    lin = linearize(problem)
    alphas = jnp.asarray(config.line_search, x0.dtype)

    def merit(X, U):
        return total_cost(problem, X, U, data, lam, penalty)

    def cond(s: _State):
        return (~s.done) & (s.iteration < config.max_iterations)

    def body(s: _State):
        F, A, B = lin(s.X, s.U, data)
        gaps = gaps_from_values(problem, x0, s.X, F)
        terms = cost_terms(problem, s.X, s.U, data, lam, penalty)

        def backward(mu):
            return _backward(A, B, terms, gaps, s.U, lower, upper, mu, s.k,
                             config.box_iterations, boxed)

        # the backward pass at s.mu, then at mu * mu_factor while a Quu is not positive
        # definite: one loop, so the pass is traced (and compiled) once
        def try_mu(carry):
            mu, _, _ = carry
            bw = backward(mu)
            return jnp.where(bw.ok, mu, mu * config.mu_factor), bw, jnp.asarray(True)

        def need_more(carry):
            mu, bw, started = carry
            return (~started) | ((~bw.ok) & (mu < config.mu_max))

        N, nu = s.U.shape
        ndx = problem.tangent_size
        zeros = functools.partial(jnp.zeros, dtype=s.X.dtype)
        bw_none = _Backward(zeros((N, nu, ndx)), zeros((N, nu)), zeros((N + 1, ndx)),
                            zeros((N + 1, ndx, ndx)), zeros((N, nu)), zeros((N, nu, nu)),
                            jnp.asarray(False))
        mu, bw, _ = jax.lax.while_loop(need_more, try_mu,
                                       (s.mu, bw_none, jnp.asarray(False)))

        trials = jax.vmap(lambda a: forward_pass(problem, s.X, s.U, bw.K, bw.k, gaps, a,
                                                 lower, upper, data))(alphas)
        costs = jax.vmap(merit)(*trials)
        expected = jax.vmap(lambda a, Xt: _expected(bw, gaps, s.X, Xt, problem, a))(
            alphas, trials[0])
        decrease = s.cost - costs
        feasible = jnp.max(jnp.linalg.norm(gaps, axis=1)) <= FEASIBLE_GAP
        accept = jnp.isfinite(costs) & jnp.where(
            expected >= 0, decrease >= config.accept_ratio * expected,
            (~feasible) & (decrease >= FDDP_NEGATIVE_STEP_RATIO * expected))
        accept = accept & bw.ok
        any_ok = jnp.any(accept)
        best = jnp.argmax(accept)  # alphas are ordered largest first
        X_new = jnp.where(any_ok, trials[0][best], s.X)
        U_new = jnp.where(any_ok, trials[1][best], s.U)
        cost_new = jnp.where(any_ok, costs[best], s.cost)
        exp_full = expected[0]
        converged = bw.ok & feasible & (jnp.abs(exp_full) <= config.tolerance) & (
            config.tolerance > 0)
        mu_next = jnp.where(any_ok, jnp.maximum(mu / config.mu_factor, config.mu_min),
                            mu * config.mu_factor)
        failed = (~any_ok) & (mu_next > config.mu_max) & ~converged
        # a step alpha leaves (1 - alpha) of every gap (the trial closes the rest), so the
        # new iterate's defects need no second evaluation of the dynamics
        gap_norm = jnp.max(jnp.linalg.norm(gaps, axis=1))
        defect = jnp.where(any_ok, (1.0 - alphas[best]) * gap_norm, gap_norm)
        return _State(X_new, U_new, bw.K, bw.k, cost_new, mu_next, s.iteration + 1,
                      converged | failed, failed, exp_full, defect)

    state = state._replace(done=~valid, failed=jnp.asarray(False),
                           cost=merit(state.X, state.U))
    return jax.lax.while_loop(cond, body, state)


def solve(problem: Problem, x0, U_init, data=None, config: ILQRConfig = ILQRConfig(),
          X_init=None, multipliers=None) -> ILQRSolution:
    """Optimise from x0 (nx,) with initial controls U_init [N, nu], unbounded controls.

    X_init [N+1, nx]: optional initial state trajectory, which may have defects (FDDP
    warm start); without it U_init is rolled out. multipliers [N, nc]: warm start of
    the augmented-Lagrangian multipliers. Use `solve_box` for bounded controls.

    Status NONFINITE (no iteration is run) when an input holds a NaN/inf (x0, U_init,
    X_init, multipliers; a NaN bound or a bound infinite on the wrong side) or when the
    initial guess has a non-finite cost, constraint value, state or gap (e.g. a NaN in
    `data`); also when the result is non-finite. See ILQRSolution for the fields then.
    """
    inf = jnp.full((problem.nu,), jnp.inf, jnp.result_type(U_init))
    return _solve(problem, x0, U_init, -inf, inf, data, config, X_init, multipliers,
                  boxed=False)


def solve_box(problem: Problem, x0, U_init, lower, upper, data=None,
              config: ILQRConfig = ILQRConfig(), X_init=None,
              multipliers=None) -> ILQRSolution:
    """`solve` with control bounds lower <= u_k <= upper ((nu,) arrays, may be traced)."""
    return _solve(problem, x0, U_init, lower, upper, data, config, X_init, multipliers,
                  boxed=True)


def _solve(problem, x0, U_init, lower, upper, data, config, X_init, multipliers, boxed):
    N = problem.horizon
    if U_init.shape != (N, problem.nu):
        raise ValueError(f"U_init must have shape {(N, problem.nu)}, got {U_init.shape}")
    if x0.shape != (problem.nx,):
        raise ValueError(f"x0 must have shape {(problem.nx,)}, got {x0.shape}")
    if X_init is not None and jnp.shape(X_init) != (N + 1, problem.nx):
        raise ValueError(f"X_init must have shape {(N + 1, problem.nx)}, got "
                         f"{jnp.shape(X_init)}")
    dtype = jnp.result_type(x0, U_init)
    x0 = jnp.asarray(x0, dtype)
    lower = jnp.broadcast_to(jnp.asarray(lower, dtype), (problem.nu,))
    upper = jnp.broadcast_to(jnp.asarray(upper, dtype), (problem.nu,))
    # Non-finite inputs are zeroed so that no NaN enters the (then skipped) iterations.
    # A bound may be infinite on its own side only; a NaN bound fails both comparisons.
    finite_in = (jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(U_init))
                 & jnp.all(lower < jnp.inf) & jnp.all(upper > -jnp.inf))
    U0 = jnp.clip(jnp.where(jnp.isfinite(U_init), U_init, 0.0), lower, upper)
    x0_safe = jnp.where(finite_in, x0, jnp.zeros_like(x0))
    if X_init is None:
        X0 = rollout(problem, x0_safe, U0, data)
    else:
        X_init = jnp.asarray(X_init, dtype)
        finite_in = finite_in & jnp.all(jnp.isfinite(X_init))
        X0 = jnp.where(jnp.isfinite(X_init), X_init, 0.0)
    nc = _num_constraints(problem, X0[0], U0[0], data)
    if multipliers is None:
        lam = jnp.zeros((N, nc), dtype)
    else:
        lam = jnp.asarray(multipliers, dtype)
        finite_in = finite_in & jnp.all(jnp.isfinite(lam))
        lam = jnp.where(jnp.isfinite(lam), lam, 0.0)
    ndx = problem.tangent_size
    state = _State(X0, U0, jnp.zeros((N, problem.nu, ndx), dtype),
                   jnp.zeros((N, problem.nu), dtype), jnp.asarray(jnp.inf, dtype),
                   jnp.asarray(config.mu_init, dtype), jnp.asarray(0), jnp.asarray(False),
                   jnp.asarray(False), jnp.asarray(0.0, dtype), jnp.asarray(0.0, dtype))

    def violations(X, U):
        if problem.constraints is None:
            return jnp.zeros((N, 0), dtype)
        return jax.vmap(lambda x, u, k: problem.constraints(x, u, k, data))(
            X[:-1], U, jnp.arange(N))

    # Non-finite data (a NaN obstacle centre, reference, parameter) shows at the initial
    # guess: in its states (a rollout), gaps (an X_init), cost or constraint values.
    valid = (finite_in & jnp.all(jnp.isfinite(X0))
             & jnp.isfinite(total_cost(problem, X0, U0, data))
             & jnp.all(jnp.isfinite(violations(X0, U0))))
    if X_init is not None:  # a rollout's gaps are zero wherever its states are finite
        gaps0 = _gaps(problem, x0_safe, X0, U0, data)
        valid = valid & jnp.all(jnp.isfinite(gaps0))
        state = state._replace(defect=jnp.max(jnp.linalg.norm(gaps0, axis=1)))

    def outer(carry, _):
        state, lam, penalty, total = carry
        state = _inner(problem, config, x0_safe, state, data, lam, penalty, lower, upper,
                       boxed, valid)
        g = violations(state.X, state.U)
        lam = jnp.maximum(0.0, lam + penalty * g)
        penalty = penalty * config.al_penalty_factor
        total = total + state.iteration
        state = state._replace(iteration=jnp.asarray(0))
        return (state, lam, penalty, total), None

    carry = (state, lam, jnp.asarray(config.al_penalty, dtype), jnp.asarray(0))
    (state, lam, _, iterations), _ = jax.lax.scan(outer, carry, None,
                                                  length=config.al_iterations)
    g = violations(state.X, state.U)
    max_violation = jnp.max(jnp.maximum(g, 0.0), initial=0.0)
    defect = state.defect
    cost = total_cost(problem, state.X, state.U, data)
    finite_out = (jnp.all(jnp.isfinite(state.X)) & jnp.all(jnp.isfinite(state.U))
                  & jnp.isfinite(cost) & jnp.isfinite(max_violation) & jnp.isfinite(defect))
    ok = valid & finite_out
    status = jnp.where(~ok, ILQRStatus.NONFINITE,
                       jnp.where(state.failed, ILQRStatus.LINE_SEARCH_FAILED,
                                 jnp.where(state.done, ILQRStatus.CONVERGED,
                                           ILQRStatus.MAX_ITERATIONS)))
    nan = jnp.asarray(jnp.nan, dtype)
    return ILQRSolution(
        X=jnp.where(ok, state.X, nan), U=jnp.where(ok, state.U, nan),
        K=jnp.where(ok, state.K, nan), k=jnp.where(ok, state.k, nan),
        cost=jnp.where(ok, cost, nan), status=status.astype(jnp.int32),
        iterations=iterations.astype(jnp.int32), max_violation=max_violation,
        defect=defect, expected_improvement=state.expected, multipliers=lam,
        mu=state.mu)


__all__ = ["Problem", "ILQRConfig", "ILQRSolution", "ILQRStatus", "solve", "solve_box",
           "linearize", "gaps_from_values", "rollout", "forward_pass", "cost_terms",
           "total_cost", "box_qp"]
