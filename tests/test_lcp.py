"""LCP solvers: complementarity residuals, Lemke vs PGS, failure statuses, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dash_jax import contact, dynamics, lcp, state, terrain

RESIDUAL_TOL = 1e-10
PGS_TOL = 1e-6
FD_RTOL = 1e-5
N = 6

solve = jax.jit(lcp.solve, static_argnums=2)


def p_matrix(rng, n=N):
    """Positive definite (not symmetric) -> a P-matrix: the LCP has one solution."""
    A = rng.normal(size=(n, n))
    S = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n) + (S - S.T)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_lemke_residual_on_random_p_matrices(seed):
    rng = np.random.default_rng(seed)
    M = p_matrix(rng)
    q = rng.normal(size=N) * rng.choice([0.1, 1.0, 10.0])
    sol = solve(jnp.asarray(M), jnp.asarray(q), lcp.LCPConfig())
    assert int(sol.status) == lcp.LCPStatus.SOLVED
    z, w = np.asarray(sol.z), np.asarray(M @ np.asarray(sol.z) + q)
    scale = 1 + np.abs(q).max()
    assert z.min() >= -RESIDUAL_TOL and w.min() >= -RESIDUAL_TOL * scale
    assert np.abs(z * w).max() <= RESIDUAL_TOL * scale


CFG = contact.ContactConfig()
# the leg at its compression stop couples the foot and stop rows strongly: GS needs up
# to ~500 sweeps there (1 in most states)
PGS_CFG = contact.ContactConfig(solver="pgs", pgs_sweeps=1000, pgs_tolerance=1e-13)


_BUILD = {}


def random_contact_problem(params, rng, dt=0.01):
    """A robot near the ground with random tilt, leg, velocity and wrench."""
    axis = rng.normal(size=3)
    from dash_jax import quat

    qt = quat.from_axis_angle(jnp.asarray(axis), rng.uniform(0, 0.4))
    leg = rng.uniform(0, float(params.leg_travel))
    x = state.make_state((0, 0, 0), qt, leg, rng.normal(size=3) * [1, 1, 2],
                            rng.normal(size=3), rng.normal())
    foot = dynamics.foot_position(params, state.split(x)[0])
    x = x.at[2].add(-foot[2] + rng.uniform(-0.005, 0.02))
    u = jnp.asarray(np.concatenate([[0, 0, rng.uniform(0, 50)], rng.normal(size=3)]))
    q, v = state.split(x)
    if dt not in _BUILD:
        _BUILD[dt] = jax.jit(lambda p, q, v, u: contact.build_lcp(p, q, v, u, dt,
                                                                   terrain.flat(), CFG))
    return _BUILD[dt](params, q, v, u)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_lemke_residual_on_contact_problems(params, seed):
    prob = random_contact_problem(params, np.random.default_rng(seed))
    sol = solve(prob.M, prob.q, CFG.lcp_config())
    assert int(sol.status) == lcp.LCPStatus.SOLVED
    scale = 1 + float(jnp.max(jnp.abs(prob.q)))
    assert float(sol.residual) <= RESIDUAL_TOL * scale


def physical(prob, z, nd=4):
    """Impulse-derived quantities that are unique even where beta is not."""
    imp = jnp.concatenate([z[:nd + 1], z[nd + 2:]])
    return np.concatenate([np.asarray(prob.v_free + prob.Minv_Gt @ imp), [z[0]],
                           np.asarray(prob.D @ z[1:nd + 1]), np.asarray(z[nd + 2:])])


def test_pgs_agrees_with_lemke_on_contact_problems(params):
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(40):
        prob = random_contact_problem(params, rng)
        a = solve(prob.M, prob.q, CFG.lcp_config())
        b = solve(prob.M, prob.q, PGS_CFG.lcp_config())
        assert int(b.status) == lcp.LCPStatus.SOLVED
        worst = max(worst, np.abs(physical(prob, a.z) - physical(prob, b.z)).max())
    assert worst < PGS_TOL, worst


def test_lemke_takes_a_solving_candidate_without_pivots():
    rng = np.random.default_rng(11)
    for _ in range(5):
        M = jnp.asarray(p_matrix(rng))
        q = jnp.asarray(rng.normal(size=N))
        plain = solve(M, q, lcp.LCPConfig())
        assert int(plain.iterations) > 0 and bool(lcp.is_solution(M, q, plain.z))
        taken = solve(M, q, lcp.LCPConfig(), warm_start=plain.z)
        assert int(taken.iterations) == 0 and int(taken.status) == lcp.LCPStatus.SOLVED
        np.testing.assert_array_equal(taken.z, plain.z)
        # a candidate that does not solve the LCP is ignored: Lemke's answer, pivots and all
        for wrong in (plain.z + 0.1, plain.z - 0.1, jnp.full(N, jnp.nan)):
            assert not bool(lcp.is_solution(M, q, wrong))
            other = solve(M, q, lcp.LCPConfig(), warm_start=wrong)
            np.testing.assert_array_equal(other.z, plain.z)
            assert int(other.iterations) == int(plain.iterations)


def test_open_contact_guess_is_lemkes_answer_whenever_it_solves(params):
    """The closed-form flight answer (`contact.open_contact_guess`): wherever the check
    accepts it, its impulses and velocity are Lemke's; it is accepted in flight (the leg
    on its extension stop) and refused in ground contact, where Lemke pivots."""
    rng = np.random.default_rng(5)
    accepted = refused = 0
    for i in range(60):
        prob = random_contact_problem(params, rng)
        if i % 2:  # lift every other robot clear of the ground: flight
            prob = prob._replace(q=prob.q.at[0].add(50.0))
        guess = contact.open_contact_guess(prob, CFG.friction_directions)
        plain = solve(prob.M, prob.q, CFG.lcp_config())
        taken = solve(prob.M, prob.q, CFG.lcp_config(), warm_start=guess)
        np.testing.assert_allclose(physical(prob, taken.z), physical(prob, plain.z),
                                   atol=1e-12)
        if bool(lcp.is_solution(prob.M, prob.q, guess)):
            accepted += 1
            assert int(taken.iterations) == 0
            np.testing.assert_array_equal(taken.z, guess)
        else:
            refused += 1
            assert float(plain.z[0]) > 0 or float(jnp.min(prob.q[CFG.friction_directions
                                                                 + 2:])) < 0
    assert accepted >= 25 and refused >= 10, (accepted, refused)


def test_pgs_scalar_rows_on_symmetric_problem():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(N, N))
    M = A @ A.T + np.eye(N)
    q = rng.normal(size=N)
    a = solve(jnp.asarray(M), jnp.asarray(q), lcp.LCPConfig())
    for omega in (1.0, 1.3):
        b = solve(jnp.asarray(M), jnp.asarray(q),
                  lcp.LCPConfig(method="pgs", sweeps=2000, tolerance=1e-13, omega=omega))
        np.testing.assert_allclose(b.z, a.z, atol=PGS_TOL)
    # warm start from the answer converges at once
    c = lcp.solve(jnp.asarray(M), jnp.asarray(q),
                  lcp.LCPConfig(method="pgs", sweeps=2000, tolerance=1e-12), warm_start=a.z)
    assert int(c.iterations) <= 2


def test_degenerate_zero_normal_force_and_cone_edge(params):
    rng = np.random.default_rng(5)
    prob = random_contact_problem(params, rng)
    nd = 4
    # zero normal force: contact exactly touching with zero approach speed
    z_star = np.zeros(nd + 4)
    w_star = np.array([0.0, 1, 1, 1, 1, 0, 1, 1])  # w_n = 0 and z_n = 0: degenerate
    q = w_star - np.asarray(prob.M) @ z_star
    sol = solve(prob.M, jnp.asarray(q), CFG.lcp_config())
    assert int(sol.status) == 0 and float(sol.residual) <= RESIDUAL_TOL
    # sticking exactly on the cone edge: |friction| = mu lam_n with zero slip
    mu = float(params.friction)
    z_star = np.array([1.0, mu, 0, 0, 0, 0, 0, 0])
    w_star = np.array([0.0, 0, 0.5, 1.0, 0.5, 0, 1, 1])
    q = w_star - np.asarray(prob.M) @ z_star
    sol = solve(prob.M, jnp.asarray(q), CFG.lcp_config())
    assert int(sol.status) == 0 and float(sol.residual) <= RESIDUAL_TOL * 10
    friction = np.asarray(prob.D @ sol.z[1:nd + 1])
    np.testing.assert_allclose(np.linalg.norm(friction), mu * float(sol.z[0]), rtol=1e-9)
    np.testing.assert_allclose(sol.z[0], 1.0, rtol=1e-9)


def test_failure_statuses():
    # no solution: w = -z - 1 < 0 for every z >= 0 -> ray termination
    sol = lcp.solve(jnp.array([[-1.0]]), jnp.array([-1.0]))
    assert int(sol.status) == lcp.LCPStatus.RAY_TERMINATION
    assert np.all(np.isfinite(sol.z))
    sol = lcp.solve(jnp.array([[1.0, 0], [0, jnp.nan]]), jnp.array([-1.0, 0]))
    assert int(sol.status) == lcp.LCPStatus.NONFINITE and np.all(sol.z == 0)
    rng = np.random.default_rng(0)
    M = p_matrix(rng)
    sol = lcp.solve(jnp.asarray(M), -jnp.ones(N), lcp.LCPConfig(max_pivots=1))
    assert int(sol.status) == lcp.LCPStatus.BUDGET_EXHAUSTED
    sol = lcp.solve(jnp.asarray(M), -jnp.ones(N), lcp.LCPConfig(method="pgs", sweeps=1))
    assert int(sol.status) == lcp.LCPStatus.BUDGET_EXHAUSTED


def test_config_errors():
    with pytest.raises(ValueError, match="method"):
        lcp.LCPConfig(method="dantzig")
    with pytest.raises(ValueError, match="omega"):
        lcp.LCPConfig(omega=2.5)
    with pytest.raises(ValueError, match="partition"):
        lcp.solve(jnp.eye(3), jnp.ones(3), lcp.LCPConfig(method="pgs", blocks=((0, 2),)))


def test_vmap_equals_loop():
    rng = np.random.default_rng(11)
    Ms = jnp.asarray(np.stack([p_matrix(rng) for _ in range(16)]))
    qs = jnp.asarray(rng.normal(size=(16, N)))
    batch = jax.jit(jax.vmap(lambda M, q: lcp.solve(M, q).z))(Ms, qs)
    for k in range(16):
        np.testing.assert_allclose(batch[k], solve(Ms[k], qs[k], lcp.LCPConfig()).z,
                                   atol=1e-13)


def _z(M, q):
    return lcp.solve(M, q).z


z_of = jax.jit(_z)
jac_q = jax.jit(jax.jacrev(_z, argnums=1))
jac_M = jax.jit(jax.jacrev(_z, argnums=0))


def central_difference(f, x, eps):
    """(out, x.size) central differences of f at x, all perturbations in one vmap."""
    E = eps * jnp.eye(x.size).reshape((x.size,) + x.shape)
    return ((jax.vmap(f)(x + E) - jax.vmap(f)(x - E)) / (2 * eps)).reshape(x.size, -1).T


def test_exact_implicit_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    checked = 0
    while checked < 10:
        M = jnp.asarray(p_matrix(rng))
        q = jnp.asarray(rng.normal(size=N))
        sol = z_of(M, q)
        w = M @ sol + q
        if float(jnp.min(jnp.maximum(sol, w))) < 1e-3:
            continue  # too close to a mode boundary for finite differences
        J = jac_q(M, q)
        Jfd = central_difference(lambda qq: z_of(M, qq), q, 1e-6)
        assert float(jnp.linalg.norm(J - Jfd) / jnp.linalg.norm(Jfd)) < FD_RTOL
        JM = jac_M(M, q).reshape(N, N * N)
        JMfd = central_difference(lambda Mf: z_of(Mf, q), M, 1e-6)
        assert float(jnp.linalg.norm(JM - JMfd) / jnp.linalg.norm(JMfd)) < FD_RTOL
        checked += 1


def test_relaxed_gradient_fades_at_breaking_contact_and_converges():
    """1-D: z = max(0, -q/m). Exact dz/dq = -1/m for q < 0; relaxed -1/(m + rho/z^2)."""
    m = 2.0
    for q0 in (-1e-2, -1e-4, -1e-6):
        g = jax.grad(lambda q: lcp.solve(jnp.array([[m]]), q[None], rho=1e-6,
                                         relax=jnp.ones(1)).z[0])(q0)
        z = -q0 / m
        np.testing.assert_allclose(g, -1.0 / (m + 1e-6 / z**2), rtol=1e-10)
        assert np.isfinite(g) and abs(g) <= 1 / m
    errors = []
    for rho in (1e-2, 1e-4, 1e-6, 1e-8):
        g = jax.grad(lambda q: lcp.solve(jnp.array([[m]]), q[None], rho=rho,
                                         relax=jnp.ones(1)).z[0])(-0.1)
        errors.append(abs(float(g) + 1.0 / m))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))
    # the error is rho / (m z)^2 to first order: a factor 100 per step
    np.testing.assert_allclose(errors[-1], 1e-8 / 0.05**2 / m**2, rtol=1e-3)
