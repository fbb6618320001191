import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import dynamics, quat, state


def qdot(q, v):
    """Configuration rate: p_dot, 0.5 quat * (0, w), s_dot."""
    dquat = 0.5 * quat.multiply(q[state.Q_QUATERNION],
                                jnp.concatenate([jnp.zeros(1), v[state.V_ANGULAR]]))
    return jnp.concatenate([v[:3], dquat, v[6:]])


def random_state(rng, params):
    quat0 = rng.normal(size=4)
    q = np.concatenate([rng.normal(size=3), quat0 / np.linalg.norm(quat0),
                        [rng.uniform(0, float(params.leg_travel))]])
    return jnp.asarray(q), jnp.asarray(rng.normal(size=7))


def test_power_balance(params):
    """dE/dt along the continuous dynamics = v . u_r - b s_dot^2 (independent of M, h form)."""
    rng = np.random.default_rng(0)
    for _ in range(10):
        q, v = random_state(rng, params)
        tau = dynamics.generalized_force(params, q, jnp.asarray(rng.normal(size=3)),
                                         jnp.asarray(rng.normal(size=3)))
        vdot = dynamics.forward_dynamics(params, q, v, tau)
        _, dE = jax.jvp(lambda q, v: dynamics.mechanical_energy(params, q, v), (q, v),
                        (qdot(q, v), vdot))
        expected = v @ tau - params.spring_damping * v[6] ** 2
        np.testing.assert_allclose(dE, expected, rtol=1e-10, atol=1e-10)


def test_energy_conserved_in_free_flight_without_damping(params):
    """RK4 (0.25 ms) on the continuous dynamics, damping off, no input: E constant to 1e-8 J."""
    p = dataclasses.replace(params, spring_damping=0.0, spring_rest=0.06)

    def f(x):
        q, v = state.split(x)
        return jnp.concatenate([qdot(q, v), dynamics.forward_dynamics(p, q, v, jnp.zeros(7))])

    def rk4(x, _):
        h = 2.5e-4
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        x = state.normalized(x)
        q, v = state.split(x)
        return x, dynamics.mechanical_energy(p, q, v)

    x0 = state.make_state((0, 0, 2), quat.from_axis_angle([1, 1, 0], 0.4), 0.03,
                             (0.5, 0, 2.0), (1.0, -2.0, 3.0), 0.5)
    _, E = jax.jit(lambda x: jax.lax.scan(rk4, x, None, length=2000))(x0)
    assert float(jnp.max(E) - jnp.min(E)) < 1e-8
    # with damping the energy only decreases
    p_damped = dataclasses.replace(p, spring_damping=5.0)
    q, v = state.split(x0)
    vdot = dynamics.forward_dynamics(p_damped, q, v, jnp.zeros(7))
    _, dE = jax.jvp(lambda q, v: dynamics.mechanical_energy(p_damped, q, v), (q, v),
                    (qdot(q, v), vdot))
    assert float(dE) < 0


def test_mass_matrix_symmetric_positive_definite(params):
    rng = np.random.default_rng(1)
    for _ in range(10):
        q, _ = random_state(rng, params)
        M = np.asarray(dynamics.mass_matrix(params, q))
        np.testing.assert_allclose(M, M.T, atol=1e-14)
        assert np.linalg.eigvalsh(M).min() > 0
        # total mass in the translational block
        np.testing.assert_allclose(M[:3, :3], float(params.total_mass) * np.eye(3))


def test_impact_map_vertical_touchdown(params):
    """Upright vertical drop: the prismatic leg carries no impulse, the foot alone stops.

    Analytic: body velocity unchanged, foot velocity zero, energy loss 1/2 m_leg vz^2.
    """
    vz = -2.4
    q = state.split(state.make_state((0, 0, 1.0), leg=0.0, velocity=(0, 0, vz)))[0]
    v = jnp.array([0, 0, vz, 0, 0, 0, 0.0])
    J = dynamics.foot_jacobian(params, q)
    out = dynamics.impact_map(params, q, v, J)
    np.testing.assert_allclose(J @ out.v_plus, 0, atol=1e-12)
    np.testing.assert_allclose(out.v_plus[2], vz, atol=1e-12)
    np.testing.assert_allclose(out.v_plus[6], -vz, atol=1e-12)
    loss = dynamics.mechanical_energy(params, q, v) - dynamics.mechanical_energy(
        params, q, out.v_plus)
    np.testing.assert_allclose(loss, 0.5 * float(params.leg_mass) * vz**2, rtol=1e-12)


def test_impact_map_energy_formula(params):
    rng = np.random.default_rng(2)
    for _ in range(5):
        q, v = random_state(rng, params)
        J = dynamics.foot_jacobian(params, q)
        out = dynamics.impact_map(params, q, v, J)
        M = dynamics.mass_matrix(params, q)
        Jv = J @ v
        expected = 0.5 * Jv @ jnp.linalg.solve(J @ jnp.linalg.solve(M, J.T), Jv)
        loss = 0.5 * v @ M @ v - 0.5 * out.v_plus @ M @ out.v_plus
        np.testing.assert_allclose(loss, expected, rtol=1e-10)
        assert float(loss) >= 0


def test_state_difference_retract(params):
    rng = np.random.default_rng(3)
    q0, v0 = random_state(rng, params)
    x0 = jnp.concatenate([q0, v0])
    d = jnp.asarray(rng.normal(size=14) * 0.3)
    x1 = state.retract(x0, d)
    np.testing.assert_allclose(state.difference(x1, x0), d, atol=1e-12)


def test_integrate_configuration_matches_rotation_rate(params):
    q = state.split(state.make_state())[0]
    v = jnp.array([1.0, 0, 0, 0, 0, 2.0, 0.1])
    q1 = dynamics.integrate_configuration(q, v, 0.1)
    np.testing.assert_allclose(q1[0], 0.1)
    np.testing.assert_allclose(quat.log(q1[state.Q_QUATERNION]), [0, 0, 0.2], atol=1e-14)
    np.testing.assert_allclose(q1[7], 0.01)


def test_jit_vmap_and_float32(params):
    rng = np.random.default_rng(4)
    qs = jnp.stack([random_state(rng, params)[0] for _ in range(16)])
    vs = jnp.asarray(rng.normal(size=(16, 7)))
    M = jax.jit(jax.vmap(dynamics.mass_matrix, (None, 0)))(params, qs)
    assert M.shape == (16, 7, 7)
    p32 = params.astype(jnp.float32)
    h = dynamics.bias_forces(p32, qs[0].astype(jnp.float32), vs[0].astype(jnp.float32))
    assert h.dtype == jnp.float32
    np.testing.assert_allclose(h, dynamics.bias_forces(params, qs[0], vs[0]), rtol=1e-4,
                               atol=1e-4)
