"""iLQR/FDDP against independent references: Riccati, a dense QP, scipy, vmap."""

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
    cfg = ilqr.ILQRConfig(max_iterations=1, tolerance=0.0, mu_init=0.0, mu_min=0.0)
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


def test_augmented_lagrangian_keeps_obstacle_distance():
    """A point mass from (0,0) to (2,0) must keep 0.5 m from an obstacle at (1, 0.05)."""
    dt, radius = 0.1, 0.5
    obstacle = jnp.array([1.0, 0.05])

    def dynamics(x, u, k, d):
        v = x[2:] + dt * u
        return jnp.concatenate([x[:2] + dt * v, v])

    goal = jnp.array([2.0, 0.0, 0.0, 0.0])
    problem = ilqr.Problem(
        dynamics=dynamics,
        running_cost=lambda x, u, k, d: 0.1 * u @ u + 0.1 * jnp.sum((x - goal) ** 2),
        terminal_cost=lambda x, d: 100.0 * jnp.sum((x - goal) ** 2),
        constraints=lambda x, u, k, d: jnp.array([radius**2 - jnp.sum((x[:2] - d) ** 2)]),
        horizon=30, nx=4, nu=2)
    cfg = ilqr.ILQRConfig(max_iterations=100, tolerance=1e-10, al_iterations=6,
                          al_penalty=10.0, al_penalty_factor=5.0)
    sol = jax.jit(lambda x0, U, d: ilqr.solve(problem, x0, U, d, cfg))(
        jnp.zeros(4), jnp.zeros((30, 2)).at[:, 1].set(0.01), obstacle)
    dist = jnp.linalg.norm(sol.X[:-1, :2] - obstacle, axis=1)
    assert float(jnp.min(dist)) >= radius - 1e-4, float(jnp.min(dist))
    assert float(sol.max_violation) <= 1e-4
    assert float(jnp.linalg.norm(sol.X[-1, :2] - goal[:2])) < 0.05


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
