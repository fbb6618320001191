"""iLQR/FDDP against independent references: Riccati, a dense QP, scipy, vmap."""

import dataclasses
import functools
import math
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from dash_jax import ilqr

N = 20
A = np.array([[1.0, 0.1, 0.0, 0.0], [0.0, 1.0, 0.1, 0.0], [0.0, 0.0, 1.0, 0.1],
              [0.0, 0.0, 0.0, 0.95]])
B = np.array([[0.0, 0.0], [0.0, 0.1], [0.1, 0.0], [0.05, 0.1]])
Q = np.diag([1.0, 0.5, 0.2, 0.1])
R = np.diag([0.1, 0.3])
QN = 10 * Q


def lq_problem():
    return ilqr.Problem(
        dynamics=lambda x, u, k, d: jnp.asarray(A) @ x + jnp.asarray(B) @ u,
        running_cost=lambda x, u, k, d: 0.5 * x @ jnp.asarray(Q) @ x + 0.5 * u @ jnp.asarray(R) @ u,
        terminal_cost=lambda x, d: 0.5 * x @ jnp.asarray(QN) @ x,
        horizon=N, nx=4, nu=2)


def lq_residual_problem():
    """The same LQ problem as least-squares residuals (the fast path)."""
    sq, sr, sn = (jnp.asarray(np.sqrt(np.diag(W))) for W in (Q, R, QN))
    return ilqr.Problem(
        dynamics=lambda x, u, k, d: jnp.asarray(A) @ x + jnp.asarray(B) @ u,
        running_cost=None, terminal_cost=None, horizon=N, nx=4, nu=2,
        running_residual=lambda x, u, k, d: jnp.concatenate([sq * x, sr * u]),
        terminal_residual=lambda x, d: sn * x)


def riccati(x0):
    P = QN
    gains = []
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        gains.append(K)
    gains = gains[::-1]
    x, U = x0, []
    for K in gains:
        u = -K @ x
        U.append(u)
        x = A @ x + B @ u
    return np.array(U), 0.5 * x0 @ P @ x0


X0 = np.array([1.0, -0.5, 0.3, 0.2])


@pytest.mark.parametrize("make", [lq_problem, lq_residual_problem])
def test_one_iteration_reaches_lqr(make):
    problem = make()
    # mu far below Quu's scale (mu > 0 is required): the exact Riccati step to round-off
    cfg = ilqr.ILQRConfig(max_iterations=1, tolerance=0.0, mu_init=1e-15, mu_min=1e-15)
    sol = jax.jit(lambda x0, U: ilqr.solve(problem, x0, U, None, cfg))(jnp.asarray(X0),
                                                                      jnp.zeros((N, 2)))
    U_ref, J_ref = riccati(X0)
    np.testing.assert_allclose(sol.U, U_ref, atol=1e-9)
    np.testing.assert_allclose(sol.cost, J_ref, rtol=1e-9)


def dense_qp(lower, upper):
    """The same LQ problem as one QP in U, solved by scipy (SLSQP/trust-constr ref)."""
    nx, nu = 4, 2
    # x_k = Phi_k x0 + Gamma_k U
    Phi = [np.eye(nx)]
    for _ in range(N):
        Phi.append(A @ Phi[-1])
    Gam = np.zeros((N + 1, nx, N * nu))
    for k in range(1, N + 1):
        Gam[k] = A @ Gam[k - 1]
        Gam[k][:, (k - 1) * nu:k * nu] += B
    H = np.zeros((N * nu, N * nu))
    g = np.zeros(N * nu)
    for k in range(N + 1):
        W = QN if k == N else Q
        H += Gam[k].T @ W @ Gam[k]
        g += Gam[k].T @ W @ Phi[k] @ X0
    H += np.kron(np.eye(N), R)
    bounds = [(lower[i % nu], upper[i % nu]) for i in range(N * nu)]
    res = scipy.optimize.minimize(lambda u: 0.5 * u @ H @ u + g @ u, np.zeros(N * nu),
                                  jac=lambda u: H @ u + g, bounds=bounds, method="L-BFGS-B",
                                  options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000})
    return res.x.reshape(N, nu)


def test_box_constrained_lq_matches_qp():
    problem = lq_problem()
    lower, upper = np.array([-0.5, -0.3]), np.array([0.5, 0.3])
    cfg = ilqr.ILQRConfig(max_iterations=30, tolerance=1e-14)
    sol = jax.jit(lambda x0, U: ilqr.solve_box(problem, x0, U, lower, upper, None, cfg))(
        jnp.asarray(X0), jnp.zeros((N, 2)))
    U_qp = dense_qp(lower, upper)
    assert np.any(np.isclose(np.abs(U_qp), [0.5, 0.3]))  # bounds are active
    np.testing.assert_allclose(sol.U, U_qp, atol=1e-6)
    assert np.all(sol.U >= lower - 1e-12) and np.all(sol.U <= upper + 1e-12)


def pendulum_problem(horizon=40):
    dt = 0.05

    def dynamics(x, u, k, d):
        th, om = x
        om_next = om + dt * (-9.81 * jnp.sin(th) - 0.1 * om + u[0])
        return jnp.array([th + dt * om_next, om_next])

    target = jnp.array([jnp.pi, 0.0])
    return ilqr.Problem(
        dynamics=dynamics,
        running_cost=lambda x, u, k, d: 0.01 * jnp.sum((x - target) ** 2) + 0.01 * u @ u,
        terminal_cost=lambda x, d: 50.0 * jnp.sum((x - target) ** 2),
        horizon=horizon, nx=2, nu=1), dt


def test_pendulum_swing_up_matches_scipy():
    problem, _ = pendulum_problem()
    x0 = jnp.zeros(2)
    cfg = ilqr.ILQRConfig(max_iterations=200, tolerance=1e-12)
    U0 = 0.5 * jnp.ones((40, 1))
    sol = jax.jit(lambda x0, U: ilqr.solve(problem, x0, U, None, cfg))(x0, U0)
    assert int(sol.status) == ilqr.ILQRStatus.CONVERGED

    def objective(u):
        U = jnp.asarray(u).reshape(40, 1)
        return ilqr.total_cost(problem, ilqr.rollout(problem, x0, U, None), U, None)

    f = jax.jit(jax.value_and_grad(objective))
    res = scipy.optimize.minimize(lambda u: tuple(map(np.asarray, f(u))), np.asarray(U0).ravel(),
                                  jac=True, method="BFGS", options={"gtol": 1e-10,
                                                                    "maxiter": 5000})
    np.testing.assert_allclose(float(sol.cost), res.fun, rtol=1e-4)
    assert float(jnp.abs(sol.X[-1, 0] - jnp.pi)) < 0.05


class Scene(NamedTuple):
    """Problem data of the point mass: keep-out centre (2,) m, goal state (4,), damping 1/s."""

    centre: jnp.ndarray
    goal: jnp.ndarray
    damping: jnp.ndarray


def point_mass_problem(horizon, radius=0.5, dt=0.1):
    """Planar double integrator x = [p (2), v (2)], u = acceleration (2,), which must keep
    `radius` from the scene's centre: g = radius^2 - |p - centre|^2 <= 0."""

    def dynamics(x, u, k, d):
        v = x[2:] + dt * (u - d.damping * x[2:])
        return jnp.concatenate([x[:2] + dt * v, v])

    return ilqr.Problem(
        dynamics=dynamics,
        running_cost=lambda x, u, k, d: 0.1 * u @ u + 0.1 * jnp.sum((x - d.goal) ** 2),
        terminal_cost=lambda x, d: 100.0 * jnp.sum((x - d.goal) ** 2),
        constraints=lambda x, u, k, d: jnp.array([radius**2 - jnp.sum((x[:2] - d.centre)
                                                                       ** 2)]),
        horizon=horizon, nx=4, nu=2)


def point_mass_residual_problem(horizon, radius=0.5, dt=0.1, linear=False):
    """`point_mass_problem` with its costs as residuals (the fast path of
    `ilqr.cost_terms`); linear: the half-plane g = radius - (p_x - centre_x) instead."""
    base = point_mass_problem(horizon, radius, dt)

    def constraints(x, u, k, d):
        if linear:
            return jnp.array([radius - (x[0] - d.centre[0])])
        return base.constraints(x, u, k, d)

    return dataclasses.replace(
        base, running_cost=None, terminal_cost=None, constraints=constraints,
        running_residual=lambda x, u, k, d: jnp.concatenate(
            [jnp.sqrt(0.2) * u, jnp.sqrt(0.2) * (x - d.goal)]),
        terminal_residual=lambda x, d: jnp.sqrt(200.0) * (x - d.goal))


@pytest.mark.parametrize("linear", [False, True], ids=["disc", "half_plane"])
def test_residual_cost_terms_are_exact_gradients_and_gauss_newton_hessians(linear):
    """Gradients of the augmented cost equal jax.grad of it; the Hessians equal
    J_r^T J_r + penalty J_g^T J_g over the rows with lam + penalty g > 0 (computed here
    from jax.jacobian of the residual and the constraint), which for a linear constraint
    is jax.hessian of the augmented cost; inactive rows add nothing."""
    horizon, penalty = 4, 7.0
    scene = Scene(jnp.array([1.0, 0.05]), jnp.array([2.0, 0.0, 0.0, 0.0]), jnp.asarray(0.0))
    problem = point_mass_residual_problem(horizon, linear=linear)
    X = jnp.array([[0.6, 0.0, 1.0, 0.0], [0.8, 0.1, 1.0, 0.2], [1.0, 0.3, 0.5, 0.1],
                   [1.6, 0.0, 0.3, 0.0], [2.0, 0.0, 0.0, 0.0]])
    U = jnp.array([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2], [0.0, 0.1]])
    lam = jnp.array([[0.5], [0.0], [0.0], [0.5]])  # knot 3: lam > 0, lam + penalty g < 0
    terms = ilqr.cost_terms(problem, X, U, scene, lam, penalty)
    active = []
    for k in range(horizon):
        def aug(x, u, k=k):
            return ilqr._augmented_running(problem, x, u, k, scene, lam[k], penalty)

        gx, gu = jax.grad(aug, argnums=(0, 1))(X[k], U[k])
        np.testing.assert_allclose(terms[0][k], gx, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(terms[1][k], gu, rtol=1e-12, atol=1e-12)
        Jr = jax.jacobian(lambda z: problem.running_residual(z[:4], z[4:], k, scene))(
            jnp.concatenate([X[k], U[k]]))
        Jg = jax.jacobian(lambda z: problem.constraints(z[:4], z[4:], k, scene))(
            jnp.concatenate([X[k], U[k]]))
        on = float(lam[k, 0] + penalty * problem.constraints(X[k], U[k], k, scene)[0]) > 0
        active.append(on)
        H = Jr.T @ Jr + (penalty * Jg.T @ Jg if on else 0.0)
        np.testing.assert_allclose(terms[2][k], H[:4, :4], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(terms[3][k], H[4:, 4:], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(terms[4][k], H[4:, :4], rtol=1e-12, atol=1e-12)
        if linear:
            exact = jax.hessian(lambda z: aug(z[:4], z[4:]))(jnp.concatenate([X[k], U[k]]))
            np.testing.assert_allclose(H, exact, rtol=1e-12, atol=1e-12)
    assert any(active) and not all(active), active  # both kinds of row were met


@pytest.mark.parametrize("make", [point_mass_problem, point_mass_residual_problem],
                         ids=["exact_hessian", "gauss_newton"])
def test_augmented_lagrangian_keeps_obstacle_distance(make):
    """A point mass from (0,0) to (2,0) must keep 0.5 m from an obstacle at (1, 0.05),
    with the costs as functions (exact Hessians) or as residuals (Gauss-Newton Hessians
    of the residuals and of the penalty)."""
    radius = 0.5
    scene = Scene(jnp.array([1.0, 0.05]), jnp.array([2.0, 0.0, 0.0, 0.0]), jnp.asarray(0.0))
    problem = make(30, radius)
    cfg = ilqr.ILQRConfig(max_iterations=100, tolerance=1e-10, al_iterations=6,
                          al_penalty=10.0, al_penalty_factor=5.0)
    sol = jax.jit(lambda x0, U, d: ilqr.solve(problem, x0, U, d, cfg))(
        jnp.zeros(4), jnp.zeros((30, 2)).at[:, 1].set(0.01), scene)
    dist = jnp.linalg.norm(sol.X[:-1, :2] - scene.centre, axis=1)
    assert float(jnp.min(dist)) >= radius - 1e-4, float(jnp.min(dist))
    assert float(sol.max_violation) <= 1e-4
    assert float(jnp.linalg.norm(sol.X[-1, :2] - scene.goal[:2])) < 0.05


def test_vmap_equals_separate_solves():
    problem, _ = pendulum_problem(horizon=20)
    cfg = ilqr.ILQRConfig(max_iterations=30, tolerance=1e-10)
    rng = np.random.default_rng(0)
    X0 = jnp.asarray(rng.normal(size=(64, 2)) * 0.5)
    U0 = jnp.zeros((20, 1))
    one = jax.jit(lambda x0: ilqr.solve_box(problem, x0, U0, -3.0, 3.0, None, cfg))
    batch = jax.jit(jax.vmap(lambda x0: ilqr.solve_box(problem, x0, U0, -3.0, 3.0, None,
                                                        cfg)))(X0)
    for i in range(64):
        s = one(X0[i])
        np.testing.assert_allclose(batch.U[i], s.U, atol=1e-10)
        assert int(batch.status[i]) == int(s.status)


def test_fddp_accepts_infeasible_warm_start():
    problem, _ = pendulum_problem()
    cfg = ilqr.ILQRConfig(max_iterations=200, tolerance=1e-12)
    X_guess = jnp.stack([jnp.linspace(0, jnp.pi, 41), jnp.zeros(41)], axis=1)  # gaps
    sol = jax.jit(lambda: ilqr.solve(problem, jnp.zeros(2), jnp.zeros((40, 1)), None, cfg,
                                     X_init=X_guess))()
    assert int(sol.status) == ilqr.ILQRStatus.CONVERGED
    assert float(sol.defect) < 1e-8
    assert float(jnp.abs(sol.X[-1, 0] - jnp.pi)) < 0.05


def test_nonfinite_input_is_reported():
    problem = lq_problem()
    sol = ilqr.solve(problem, jnp.asarray(X0).at[0].set(jnp.nan), jnp.zeros((N, 2)))
    assert int(sol.status) == ilqr.ILQRStatus.NONFINITE
    assert np.all(np.isnan(sol.U)) and np.isnan(float(sol.cost))
    with pytest.raises(ValueError, match="U_init"):
        ilqr.solve(problem, jnp.asarray(X0), jnp.zeros((N - 1, 2)))
    with pytest.raises(ValueError, match="exactly one of running"):
        ilqr.Problem(lambda x, u, k, d: x, None, lambda x, d: 0.0, horizon=2, nx=1, nu=1)
    with pytest.raises(ValueError, match="line_search"):
        ilqr.ILQRConfig(line_search=(2.0,))


# --------------------------------------------------------------------------------------
# non-finite inputs and data
# --------------------------------------------------------------------------------------
NF_HORIZON = 15
NF_CONFIG = ilqr.ILQRConfig(max_iterations=10, tolerance=1e-10, al_iterations=4)


def nominal_inputs():
    """Finite inputs: the straight path to the goal crosses the keep-out disc."""
    scene = Scene(jnp.array([1.0, 0.05]), jnp.array([2.0, 0.0, 0.0, 0.0]), jnp.asarray(0.1))
    return dict(x0=jnp.zeros(4), U=jnp.zeros((NF_HORIZON, 2)).at[:, 1].set(0.01),
                lower=-jnp.full(2, 5.0), upper=jnp.full(2, 5.0), scene=scene,
                multipliers=jnp.zeros((NF_HORIZON, 1)))


@functools.cache
def nf_solver():
    """One jitted solve_box for all cases, every input traced (X_init=None retraces)."""
    problem = point_mass_problem(NF_HORIZON)
    return jax.jit(lambda x0, U, lower, upper, scene, multipliers, X_init=None:
                   ilqr.solve_box(problem, x0, U, lower, upper, scene, NF_CONFIG,
                                  X_init=X_init, multipliers=multipliers))


def nf_inputs(with_X_init: bool):
    args = nominal_inputs()
    if with_X_init:  # a defect-free warm start
        args["X_init"] = ilqr.rollout(point_mass_problem(NF_HORIZON), args["x0"], args["U"],
                                      args["scene"])
    return args


NAN = float("nan")
NONFINITE_CASES = {  # case: (input replaced, its non-finite value from the nominal inputs)
    "x0_nan": ("x0", lambda a: a["x0"].at[1].set(NAN)),
    "x0_inf": ("x0", lambda a: a["x0"].at[2].set(jnp.inf)),
    "U_init_nan": ("U", lambda a: a["U"].at[3, 0].set(NAN)),
    "lower_nan": ("lower", lambda a: a["lower"].at[0].set(NAN)),
    "upper_minus_inf": ("upper", lambda a: a["upper"].at[1].set(-jnp.inf)),
    "multipliers_nan": ("multipliers", lambda a: a["multipliers"].at[4, 0].set(NAN)),
    "X_init_nan": ("X_init", lambda a: a["X_init"].at[5, 2].set(NAN)),
    # data: NaN only in the constraints, the cost, or the dynamics (with X_init: the gaps)
    "centre_nan": ("scene", lambda a: a["scene"]._replace(centre=jnp.array([NAN, 0.05]))),
    "goal_nan": ("scene", lambda a: a["scene"]._replace(goal=a["scene"].goal.at[0].set(NAN))),
    "damping_nan": ("scene", lambda a: a["scene"]._replace(damping=jnp.asarray(NAN))),
}


@pytest.mark.parametrize(("case", "with_X_init"), [
    (case, with_X_init) for case in NONFINITE_CASES for with_X_init in (False, True)
    if with_X_init or case != "X_init_nan"])
def test_nonfinite_input_or_data_gives_nonfinite(case, with_X_init):
    """Regression: a NaN keep-out centre gave LINE_SEARCH_FAILED, the initial guess and a
    finite cost."""
    args = nf_inputs(with_X_init)
    key, make = NONFINITE_CASES[case]
    args[key] = make(args)
    sol = nf_solver()(**args)
    assert int(sol.status) == ilqr.ILQRStatus.NONFINITE
    assert int(sol.iterations) == 0  # nothing to iterate on
    assert np.all(np.isnan(sol.X)) and np.all(np.isnan(sol.U)) and np.isnan(float(sol.cost))


@pytest.mark.parametrize("with_X_init", [False, True], ids=["rollout", "X_init"])
def test_finite_data_solves_and_batch_lanes_are_independent(with_X_init):
    """Finite data solves (cost decreases, iterations run); in a vmapped batch a lane with
    a NaN centre is NONFINITE while the finite lane equals its own solve."""
    args = nf_inputs(with_X_init)
    problem = point_mass_problem(NF_HORIZON)
    solver = nf_solver()
    sol = solver(**args)
    assert int(sol.status) in (ilqr.ILQRStatus.CONVERGED, ilqr.ILQRStatus.MAX_ITERATIONS)
    assert int(sol.iterations) > 0
    X_guess = ilqr.rollout(problem, args["x0"], args["U"], args["scene"])
    assert float(sol.cost) < 0.5 * float(ilqr.total_cost(problem, X_guess, args["U"],
                                                          args["scene"]))
    assert 0.0 <= float(sol.max_violation) < 1e-2  # 4 AL rounds: nearly feasible

    scenes = jax.tree.map(lambda a, b: jnp.stack([a, b]), args["scene"],
                          args["scene"]._replace(centre=jnp.array([NAN, 0.05])))
    rest = {key: value for key, value in args.items() if key != "scene"}
    batch = jax.vmap(lambda scene: solver(scene=scene, **rest))(scenes)
    assert int(batch.status[0]) == int(sol.status)
    assert int(batch.status[1]) == ilqr.ILQRStatus.NONFINITE
    np.testing.assert_allclose(batch.U[0], sol.U, atol=1e-10)


# --------------------------------------------------------------------------------------
# configuration validation
# --------------------------------------------------------------------------------------
BAD_CONFIG = [
    ("max_iterations", 0), ("max_iterations", 2.5), ("max_iterations", True),
    ("tolerance", -1e-3), ("tolerance", math.nan), ("tolerance", math.inf),
    ("tolerance", "1e-9"),
    ("mu_init", 1e-12), ("mu_init", 1e9), ("mu_init", math.nan),  # outside [mu_min, mu_max]
    ("mu_min", 0.0), ("mu_min", -1.0), ("mu_min", math.nan),
    ("mu_max", 1e-10), ("mu_max", math.inf),
    ("mu_factor", 1.0), ("mu_factor", 0.5), ("mu_factor", math.inf),
    ("line_search", ()), ("line_search", (2.0,)), ("line_search", (0.0,)),
    ("line_search", (0.5, 1.0)), ("line_search", (1.0, 1.0)), ("line_search", [1.0, 0.5]),
    ("line_search", (math.nan,)), ("line_search", ("1",)),
    ("accept_ratio", 0.0), ("accept_ratio", 1.0), ("accept_ratio", math.nan),
    ("box_iterations", 0), ("box_iterations", 1.5),
    ("al_iterations", 0), ("al_iterations", 2.0),
    ("al_penalty", 0.0), ("al_penalty", -1.0), ("al_penalty", math.inf),
    ("al_penalty_factor", 0.5), ("al_penalty_factor", math.nan),
]


def test_every_config_field_has_a_rejection_case():
    assert {f.name for f in dataclasses.fields(ilqr.ILQRConfig)} == {f for f, _ in BAD_CONFIG}


@pytest.mark.parametrize(("field", "value"), BAD_CONFIG,
                         ids=[f"{f}={v!r}" for f, v in BAD_CONFIG])
def test_config_rejects_bad_field(field, value):
    with pytest.raises(ValueError, match=rf"^ILQRConfig\.{field} must be .*got "
                                         rf"{re.escape(repr(value))}$"):
        ilqr.ILQRConfig(**{field: value})


def test_config_accepts_edge_values():
    ilqr.ILQRConfig()
    ilqr.ILQRConfig(max_iterations=1, tolerance=0.0, mu_init=1e-9, mu_min=1e-9, mu_max=1e-9,
                    line_search=(1,), accept_ratio=0.5, box_iterations=1, al_iterations=1,
                    al_penalty=1e-3, al_penalty_factor=1.0)
    ilqr.ILQRConfig(max_iterations=np.int64(3), tolerance=np.float64(1e-6))
