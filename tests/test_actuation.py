import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import actuation


def test_paper_equations(params):
    w = jnp.array([1500.0, 1300.0])
    alpha = jnp.array([0.1, -0.05, 0.2, 0.03])
    wr = actuation.body_wrench(params, w, alpha)
    Tp = params.c1 * 1500.0**2 + params.c2 * 1300.0**2
    k = 0.5 * params.air_density * params.vane_area * params.c4 * Tp
    l, h = float(params.vane_arm_l), float(params.vane_arm_h)
    L = np.array([[-l, 0, l, 0], [0, -l, 0, l], [h, h, h, h]])
    tau = k * L @ np.asarray(alpha) + np.array([0, 0, params.c3 * (1500.0**2 - 1300.0**2)])
    np.testing.assert_allclose(wr.moment, tau, rtol=1e-12)
    # thrust: T_p along body z plus the four vane forces (horizontal)
    assert abs(float(wr.force[2]) - Tp) < 1e-9
    np.testing.assert_allclose(np.linalg.norm(wr.force[:2]),
                               k * np.hypot(alpha[1] - alpha[3], alpha[2] - alpha[0]),
                               rtol=1e-12)


def test_vane_moment_is_cross_product(params):
    """sum_i r_i x F_i with the explicit geometry equals the paper's matrix form."""
    rng = np.random.default_rng(0)
    pos, _ = actuation.vane_geometry(params)
    for _ in range(10):
        alpha = jnp.asarray(rng.uniform(-0.3, 0.3, 4))
        Tp = rng.uniform(5, 50)
        F = actuation.vane_forces(params, Tp, alpha)
        cross = np.sum(np.cross(np.asarray(pos), np.asarray(F)), axis=0)
        matrix = params.vane_gain * Tp * actuation.vane_moment_matrix(params) @ alpha
        np.testing.assert_allclose(cross, matrix, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(actuation.thrust_wrench(params, Tp, alpha).moment, cross,
                                   rtol=1e-12, atol=1e-14)


def test_allocation_round_trip_inside_limits(params):
    rng = np.random.default_rng(1)
    alloc = jax.jit(actuation.allocate)
    for _ in range(20):
        Tp = rng.uniform(10, 50)
        tau = rng.uniform(-1, 1, 3) * 0.008 * Tp  # well inside the vane authority
        a = alloc(params, Tp, jnp.asarray(tau))
        assert not bool(a.thrust_saturated) and not bool(a.vanes_saturated)
        np.testing.assert_allclose(a.motor_speeds[0], a.motor_speeds[1])
        wr = actuation.body_wrench(params, a.motor_speeds, a.vane_angles)
        np.testing.assert_allclose(wr.force[2], Tp, rtol=1e-10)
        np.testing.assert_allclose(wr.moment, tau, rtol=1e-9, atol=1e-12)
        assert np.all(np.abs(a.vane_angles) <= params.vane_angle_max)


def test_allocation_saturates_cleanly(params):
    a = actuation.allocate(params, 200.0, jnp.array([50.0, 0.0, 0.0]))
    assert bool(a.thrust_saturated) and bool(a.vanes_saturated)
    np.testing.assert_allclose(a.thrust, params.thrust_max, rtol=1e-12)
    assert abs(float(jnp.max(jnp.abs(a.vane_angles))) - float(params.vane_angle_max)) < 1e-12
    # direction of the moment is kept
    m = np.asarray(a.moment)
    assert m[0] > 0 and abs(m[1]) < 1e-9 and abs(m[2]) < 1e-9
    assert np.all(a.pwm <= params.pwm_max)
    low = actuation.allocate(params, 0.0, jnp.zeros(3))
    assert bool(low.thrust_saturated)
    np.testing.assert_allclose(low.thrust, params.thrust_min, rtol=1e-12)
    assert np.all(np.isfinite(low.vane_angles))


def test_esc_map(params):
    w = jnp.linspace(params.motor_speed_min, params.motor_speed_max, 7)
    np.testing.assert_allclose(actuation.esc_speed(params, actuation.esc_pwm(params, w)), w)
    assert float(actuation.esc_pwm(params, jnp.array(1e5))) == float(params.pwm_max)
    assert float(actuation.esc_pwm(params, jnp.array(-5.0))) == float(params.pwm_min)


def test_wrench_vmaps_and_differentiates(params):
    W = jnp.full((8, 2), 1400.0)
    A = jnp.zeros((8, 4))
    out = jax.vmap(actuation.body_wrench, in_axes=(None, 0, 0))(params, W, A)
    assert out.force.shape == (8, 3)
    g = jax.grad(lambda c4: actuation.thrust_wrench(
        dataclasses.replace(params, c4=c4), 30.0, jnp.ones(4) * 0.1).moment[2])(56.0)
    assert float(g) > 0


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_follows_inputs(params, dtype):
    a = actuation.thrust_wrench(params.astype(dtype), jnp.asarray(30.0, dtype),
                                jnp.zeros(4, dtype))
    assert a.force.dtype == dtype and a.moment.dtype == dtype
