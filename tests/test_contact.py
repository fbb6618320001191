"""Contact time stepping: gradients through the LCP, physics, MuJoCo events, bad input."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dash_jax import contact, dynamics, mjx_model, quat, state, terrain

FD_RTOL = 1e-5
FLAT = terrain.flat()


def make_rollout(config):
    return jax.jit(lambda p, x0, U, dt: contact.rollout(p, x0, U, dt, FLAT, config))


ROLLOUT = make_rollout(contact.ContactConfig())


def energies(p, X):
    return np.asarray(jax.vmap(lambda x: dynamics.mechanical_energy(p, *state.split(x)))(X))


# --------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------
DT = 0.01


def standing(params, leg=0.03, vz=-0.5, vx=0.0):
    """Upright robot, foot on the ground and at rest vertically (the leg compresses as
    fast as the body descends), body moving at vx."""
    x = state.make_state((0, 0, 0), leg=leg, velocity=(vx, 0.02, vz),
                            angular_velocity=(0.1, -0.2, 0.05), leg_rate=-vz)
    foot = dynamics.foot_position(params, state.split(x)[0])
    return x.at[2].add(-foot[2])


CASES = {
    "flight": (lambda p: standing(p).at[2].add(0.08), contact.ContactMode.FLIGHT),
    "clamping": (lambda p: standing(p), contact.ContactMode.STICK),
    "sliding": (lambda p: standing(p, vx=2.0), contact.ContactMode.SLIDE),
}
U0 = jnp.array([0.3, -0.2, 12.0, 0.05, -0.03, 0.01])


def _next(p, x, u, rho):
    return contact.step(p, x, u, DT, FLAT, contact.ContactConfig(rho=rho))


@pytest.fixture(scope="module")
def step_fns():
    f = jax.jit(lambda p, x, u, rho: _next(p, x, u, rho)[0], static_argnums=3)
    jac = jax.jit(jax.jacrev(lambda p, x, u, rho: _next(p, x, u, rho)[0], argnums=(1, 2)),
                  static_argnums=3)
    mode = jax.jit(jax.vmap(lambda p, x, u: _next(p, x, u, 0.0)[1].mode, (None, 0, 0)))
    return f, jac, mode


def fd_jacobians(f, p, x, u, eps=1e-6):
    n, m = x.size, u.size
    Ex, Eu = eps * jnp.eye(n), eps * jnp.eye(m)
    fx = jax.vmap(lambda e: (f(p, x + e, u, 1e-8) - f(p, x - e, u, 1e-8)) / (2 * eps))(Ex)
    fu = jax.vmap(lambda e: (f(p, x, u + e, 1e-8) - f(p, x, u - e, 1e-8)) / (2 * eps))(Eu)
    return fx.T, fu.T


@pytest.mark.parametrize("case", list(CASES))
def test_step_gradient_matches_finite_differences_inside_mode(params, step_fns, case):
    f, jac, mode = step_fns
    make, expected = CASES[case]
    x = make(params)
    # the mode holds at the point and at every finite-difference probe
    probes = jnp.concatenate([x + 1e-6 * jnp.eye(15), x - 1e-6 * jnp.eye(15)])
    modes = mode(params, probes, jnp.broadcast_to(U0, (30, 6)))
    assert np.all(np.asarray(modes) == expected), (case, modes)
    Jx, Ju = jac(params, x, U0, 1e-8)
    Fx, Fu = fd_jacobians(f, params, x, U0)
    for J, F in ((Jx, Fx), (Ju, Fu)):
        err = float(jnp.linalg.norm(J - F) / jnp.linalg.norm(F))
        assert err < FD_RTOL, (case, err)


def test_relaxed_gradient_tends_to_exact(params, step_fns):
    f, jac, _ = step_fns
    x = CASES["clamping"][0](params)
    # the exact gradient (rho = 0) was checked against finite differences above
    Jx0, Ju0 = jac(params, x, U0, 0.0)
    errors = []
    for rho in (1e-2, 1e-4, 1e-6, 1e-8):
        Jx, Ju = jac(params, x, U0, rho)
        errors.append(float(jnp.linalg.norm(Ju - Ju0) / jnp.linalg.norm(Ju0)
                            + jnp.linalg.norm(Jx - Jx0) / jnp.linalg.norm(Jx0)))
    assert all(b < 0.1 * a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[0] > 1e-6 and errors[-1] < 1e-8


def test_gradient_finite_and_continuous_across_lift_off(params):
    """Sweep the foot's upward speed through the value at which it leaves the ground.
    With rho > 0 the Jacobian stays finite and changes smoothly; with rho = 0 it jumps.
    (The sweep starts past the stick-slip change near 3.5 m/s: friction is not relaxed.)"""
    rates = jnp.linspace(3.6, 6.0, 241)  # compression rate = foot speed upwards
    X = jax.vmap(lambda r: standing(params, vz=0.0).at[14].set(r))(rates)

    def sweep(rho):
        J = jax.vmap(jax.jacrev(lambda x: _next(params, x, U0, rho)[0]))(X)
        lam = jax.vmap(lambda x: _next(params, x, U0, rho)[1].normal_impulse)(X)
        return J, lam

    J_relaxed, lam = map(np.asarray, jax.jit(lambda: sweep(1e-3))())
    J_exact = np.asarray(jax.jit(lambda: sweep(0.0))()[0])
    assert lam[0] > 0 and lam[-1] == 0  # the sweep crosses the boundary
    assert np.all(np.isfinite(J_relaxed))
    assert np.abs(J_relaxed).max() < 2 * np.abs(J_exact).max()
    k = int(np.flatnonzero(lam == 0)[0])  # first sample past lift-off
    jump_exact = np.linalg.norm(J_exact[k] - J_exact[k - 1])
    jump_relaxed = np.linalg.norm(J_relaxed[k] - J_relaxed[k - 1])
    assert jump_exact > 10.0  # the exact gradient jumps at lift-off...
    assert jump_relaxed < 0.01 * jump_exact, (jump_relaxed, jump_exact)  # ...the relaxed not


def test_jacobians_finite_on_10000_random_states(params):
    rng = np.random.default_rng(0)
    n = int(os.environ.get("DASH_JAC_STATES", 10_000))
    axes = rng.normal(size=(n, 3))
    angles = rng.uniform(0, 0.6, n)
    quats = jax.vmap(quat.from_axis_angle)(jnp.asarray(axes), jnp.asarray(angles))
    legs = rng.choice([0.0, float(params.leg_travel)], n)
    legs = np.where(rng.uniform(size=n) < 0.5, rng.uniform(0, float(params.leg_travel), n),
                    legs)
    vel = rng.normal(size=(n, 7)) * np.array([1, 1, 2, 2, 2, 2, 1])
    X = jnp.concatenate([jnp.zeros((n, 3)), quats, jnp.asarray(legs)[:, None],
                         jnp.asarray(vel)], axis=1)
    feet = jax.vmap(lambda x: dynamics.foot_position(params, state.split(x)[0]))(X)
    X = X.at[:, 2].set(-feet[:, 2] + jnp.asarray(rng.uniform(-0.01, 0.05, n)))
    U = jnp.asarray(np.column_stack([rng.normal(size=(n, 2)), rng.uniform(0, 60, n),
                                     rng.normal(size=(n, 3))]))

    def one(x, u):
        jx, ju = jax.jacrev(lambda x, u: _next(params, x, u, 1e-6)[0], argnums=(0, 1))(x, u)
        info = _next(params, x, u, 1e-6)[1]
        return jx, ju, info.mode, info.limit_impulse, info.status

    # vmapped over chunks of 250 states: on jaxlib 0.10 a vmapped batch of >= 1000 of
    # these while-loop programs stalls XLA's CPU runtime (threads idle, no progress);
    # chunks of 250 run the 10,000 states in about a second
    batched = jax.jit(jax.vmap(one))
    chunks = [batched(X[i:i + 250], U[i:i + 250]) for i in range(0, n, 250)]
    Jx, Ju, mode, limit, status = (jnp.concatenate(parts) for parts in zip(*chunks,
                                                                          strict=True))
    assert np.all(np.isfinite(np.asarray(Jx))) and np.all(np.isfinite(np.asarray(Ju)))
    mode = np.asarray(mode)
    assert np.all(np.asarray(status) == contact.StepStatus.OK)
    for m in contact.ContactMode:  # every mode is well represented
        assert np.sum(mode == m) > n // 10, (m, np.bincount(mode))
    assert np.sum(np.asarray(limit).max(axis=1) > 0) > n // 10


# --------------------------------------------------------------------------------------
# physics
# --------------------------------------------------------------------------------------
def test_dropped_robot_settles(params):
    # damping ratio ~0.1 instead of the tubing's 0.02 so the stance oscillation dies out
    # within the 5 s; what is tested is the contact (penetration, drift, equilibrium)
    p = dataclasses.replace(params, spring_damping=15.0)
    x0 = state.make_state((0, 0, dynamics.standing_height(p) + 0.05))
    dt, n = 1e-3, 5000
    X, info = ROLLOUT(p, x0, jnp.zeros((n, 6)), dt)
    feet = np.asarray(jax.vmap(lambda x: dynamics.foot_position(p, state.split(x)[0]))(X))
    assert feet[:, 2].min() > -1e-3  # penetration below 1 mm, always
    assert np.abs(np.asarray(X)[:, :2]).max() < 1e-9  # no horizontal drift
    assert np.all(np.asarray(info.mode)[-1000:] != contact.ContactMode.FLIGHT)
    # static equilibrium: the spring carries the rigid body's weight
    s_eq = float(p.body_mass * p.gravity / p.spring_stiffness + p.spring_rest)
    assert abs(float(X[-1, 7]) - s_eq) < 2e-4
    assert abs(float(X[-1, 10])) < 1e-3


def test_sliding_foot_decelerates_at_mu_g(params):
    # a huge body inertia keeps the robot upright against the friction moment
    p = dataclasses.replace(params, body_inertia=params.body_inertia * 1e4)
    s_eq = float(p.body_mass * p.gravity / p.spring_stiffness + p.spring_rest)
    x0 = state.make_state((0, 0, 0), leg=s_eq, velocity=(1.0, 0, 0))
    x0 = x0.at[2].set(-dynamics.foot_position(p, state.split(x0)[0])[2])
    dt, n = 1e-3, 100
    X, info = ROLLOUT(p, x0, jnp.zeros((n, 6)), dt)
    assert np.all(np.asarray(info.mode) == contact.ContactMode.SLIDE)
    vx = np.asarray(X[:, 8])
    decel = -np.polyfit(np.arange(n + 1) * dt, vx, 1)[0]
    mu_g = float(p.friction * p.gravity)
    assert abs(decel / mu_g - 1) < 0.02, decel / mu_g


def bounce_losses(p, X, info, count):
    """Per bounce: (simulated loss between apexes, impact-map prediction)."""
    X = np.asarray(X)
    E = energies(p, jnp.asarray(X))
    lam = np.asarray(info.normal_impulse)
    lim = np.asarray(info.limit_impulse)[:, 0]
    z = X[:, 2]
    apex = [i for i in range(1, len(z) - 1) if z[i - 1] < z[i] >= z[i + 1]]
    apex = [0] + apex
    out = []
    for k in range(count):
        a, b = apex[k], apex[k + 1]
        td = a + np.flatnonzero(lam[a:b] > 0)[0]  # first stance step
        lo = td + np.flatnonzero(lim[td:b] > 0)[0]  # leg reaches its extension stop
        pred = 0.0
        for i, J in ((td, dynamics.foot_jacobian(p, jnp.asarray(X[td, :8]))),
                     (lo, dynamics.leg_limit_jacobian()[:1])):
            q, v = jnp.asarray(X[i, :8]), jnp.asarray(X[i, 8:])
            v_plus = dynamics.impact_map(p, q, v, J).v_plus
            pred += float(dynamics.mechanical_energy(p, q, v)
                          - dynamics.mechanical_energy(p, q, v_plus))
        out.append((E[a] - E[b], pred))
    return out


def test_passive_drop_loses_the_impact_map_energy(params):
    """Spring on, damping off: apex energy falls only by the touchdown and lift-off
    impacts, as the impact map predicts (within 2 %), bounce after bounce."""
    p = dataclasses.replace(params, spring_damping=0.0)
    x0 = state.make_state((0, 0, dynamics.standing_height(p) + 0.3))
    # semi-implicit Euler under gravity loses 1/2 m g^2 dt per second of flight
    # (E+ - E = -g^2 dt^2 / 2 per step, per unit mass): 0.1 ms keeps that drift below
    # 1 % of the impact losses
    dt, n = 1e-4, 20000
    X, info = ROLLOUT(p, x0, jnp.zeros((n, 6)), dt)
    losses = bounce_losses(p, X, info, 3)
    # the first touchdown alone is 1/2 m_leg v^2 with v from a 0.3 m fall
    for sim, pred in losses:
        assert abs(sim / pred - 1) < 0.02, losses
    # between impacts nothing is lost: the flight energy is flat up to the O(dt) offset
    # of semi-implicit Euler under gravity
    E = energies(p, X)
    drift = 0.5 * float(p.total_mass) * float(p.gravity) ** 2 * dt * 0.2
    assert np.ptp(E[10:2000]) < 1.5 * drift


def test_drop_and_bounce_matches_mujoco_events(params):
    """Touchdown times and rebound apexes of a passive 0.3 m drop, LCP vs MuJoCo.

    MuJoCo's contact and joint limits are soft (a critically damped spring of time
    constant 2 dt) where ours are rigid and plastic, so MuJoCo's foot and stop impacts
    are spread over a few ms and lose slightly different energy. Tolerances: 10 ms on
    touchdown times and 5 % on apex heights.
    """
    dt, n = 5e-4, 3000
    drop = 0.3
    h0 = float(dynamics.standing_height(params)) + drop
    X, info = ROLLOUT(params, state.make_state((0, 0, h0)), jnp.zeros((n, 6)), dt)
    lam = np.asarray(info.normal_impulse)
    ours_td = (np.flatnonzero((lam[1:] > 0) & (lam[:-1] == 0)) + 1) * dt
    z = np.asarray(X[:, 2])
    ours_apex = [z[i] for i in range(1, n) if z[i - 1] < z[i] >= z[i + 1]]

    model = mjx_model.load_model(params, timestep=dt, base_height=h0)
    data = mujoco.MjData(model)
    mj_z, mj_contact = [], []
    for _ in range(n):
        mujoco.mj_step(model, data)
        mj_z.append(data.qpos[2])
        mj_contact.append(data.ncon > 0)
    mj_contact = np.asarray(mj_contact)
    mj_td = (np.flatnonzero(mj_contact[1:] & ~mj_contact[:-1]) + 1) * dt
    mj_z = np.asarray(mj_z)
    mj_apex = [mj_z[i] for i in range(1, n - 1) if mj_z[i - 1] < mj_z[i] >= mj_z[i + 1]]
    assert len(ours_td) >= 3 and len(mj_td) >= 3
    np.testing.assert_allclose(ours_td[:3], mj_td[:3], atol=0.010)
    rise_ours = np.asarray(ours_apex[:2]) - float(dynamics.standing_height(params))
    rise_mj = np.asarray(mj_apex[:2]) - float(dynamics.standing_height(params))
    np.testing.assert_allclose(rise_ours, rise_mj, rtol=0.05)


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------
def test_bad_input_leaves_state_unchanged(params):
    step = jax.jit(lambda x, u, dt: contact.step(params, x, u, dt, FLAT))
    x = standing(params)
    cases = {
        "nan state": (x.at[9].set(jnp.nan), U0, 0.01),
        "inf input": (x, U0.at[2].set(jnp.inf), 0.01),
        "non-unit quaternion": (x.at[3].set(1.2), U0, 0.01),
        "negative traced dt": (x, U0, -0.01),
    }
    for name, (xb, ub, dt) in cases.items():
        xn, info = step(xb, ub, dt)
        assert int(info.status) == contact.StepStatus.BAD_INPUT, name
        np.testing.assert_array_equal(np.asarray(xn), np.asarray(xb), err_msg=name)
    # a quaternion slightly off the sphere is renormalised, not rejected
    xn, info = step(x.at[3].mul(1 + 1e-5), U0, 0.01)
    assert int(info.status) == contact.StepStatus.OK
    np.testing.assert_allclose(jnp.linalg.norm(state.quaternion(xn)), 1.0, atol=1e-12)


def test_static_errors(params):
    x = standing(params)
    with pytest.raises(ValueError, match="dt must be positive"):
        contact.step(params, x, U0, -0.01, FLAT)
    with pytest.raises(ValueError, match="state must have 15"):
        contact.step(params, x[:14], U0, 0.01, FLAT)
    with pytest.raises(ValueError, match="body wrench"):
        contact.step(params, x, U0[:4], 0.01, FLAT)
    with pytest.raises(ValueError, match="friction_directions"):
        contact.ContactConfig(friction_directions=3)


def test_platform_landing(params):
    """A box top is ground like any other: the foot lands on it and stays above it."""
    ter = terrain.with_boxes([((0.0, 0.0, 0.1), (0.3, 0.3, 0.1))])
    roll = jax.jit(lambda x0, U: contact.rollout(params, x0, U, 1e-3, ter))
    x0 = state.make_state((0, 0, dynamics.standing_height(params) + 0.4))
    X, info = roll(x0, jnp.zeros((800, 6)))
    feet = np.asarray(jax.vmap(lambda x: dynamics.foot_position(params, state.split(x)[0]))(X))
    assert feet[:, 2].min() > 0.2 - 1e-3
    assert np.any(np.asarray(info.mode) != contact.ContactMode.FLIGHT)
