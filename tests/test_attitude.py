"""Attitude loop: error map, symmetry, and closed-loop recovery on the rigid-body model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import actuation, attitude, dynamics, metrics, quat, state
from dash_jax.attitude import AttitudeGains


def test_error_is_rotation_vector_for_small_angles():
    axis = jnp.array([0.3, -0.5, 0.8]) / jnp.linalg.norm(jnp.array([0.3, -0.5, 0.8]))
    qd = quat.from_axis_angle(jnp.array([0.0, 0.0, 1.0]), 0.4)
    q = quat.multiply(qd, quat.from_axis_angle(axis, 1e-3))
    np.testing.assert_allclose(attitude.attitude_error(q, qd), 1e-3 * axis, atol=1e-9)


def test_error_is_the_same_for_both_quaternion_signs():
    q = quat.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), 2.5)
    qd = quat.from_axis_angle(jnp.array([0.0, 1.0, 0.0]), -0.3)
    np.testing.assert_allclose(attitude.attitude_error(q, qd), attitude.attitude_error(-q, qd),
                               atol=1e-12)
    assert np.linalg.norm(attitude.attitude_error(q, qd)) <= np.pi + 1e-9


def test_gains_rejected():
    with pytest.raises(ValueError):
        AttitudeGains(natural_frequency=-1.0)


def test_recovers_from_30_degree_tilt_in_hover(params):
    """Hover thrust, vanes from the loop, full 7-DoF dynamics in free flight: upright
    within 1 degree after 1.5 s, never more than the initial tilt."""
    dt = 0.0025
    thrust = params.total_mass * params.gravity
    gains = AttitudeGains()
    upright = jnp.array([1.0, 0.0, 0.0, 0.0])

    def step(x, _):
        q, _ = state.split(x)
        vanes = attitude.vane_angles(params, thrust, state.quaternion(x), state.body_rate(x),
                                     upright, jnp.zeros(3), gains)
        w = actuation.thrust_wrench(params, thrust, vanes)
        tau = dynamics.generalized_force(params, q, w.force, w.moment)
        x = dynamics.free_step(params, x, tau, dt)
        return x, x

    x0 = state.make_state((0.0, 0.0, 2.0), quat.from_axis_angle(
        jnp.array([1.0, 1.0, 0.0]) / np.sqrt(2), np.radians(30)))
    _, X = jax.lax.scan(step, x0, None, length=int(1.5 / dt))
    tilt = np.degrees(metrics.tilt(np.asarray(X)))
    assert tilt[-1] < 1.0
    assert tilt.max() <= 30.0 + 1e-6


def test_nan_measurement_gives_the_feedforward_vanes(params):
    """A NaN orientation or rate must not reach the servos: the loop falls back on the
    MPC's feedforward moment (or none)."""
    thrust = float(params.total_mass * params.gravity)
    upright = jnp.array([1.0, 0.0, 0.0, 0.0])
    ff = jnp.array([0.01, -0.02, 0.0])
    nan_q = jnp.array([jnp.nan, 0.0, 0.0, 0.0])
    gains = attitude.AttitudeGains()
    vanes = attitude.vane_angles(params, thrust, nan_q, jnp.zeros(3), upright, jnp.zeros(3),
                                 gains, feedforward=ff)
    expected = actuation.allocate(params, thrust, ff).vane_angles
    np.testing.assert_allclose(vanes, expected, atol=1e-12)
    vanes = attitude.vane_angles(params, thrust, upright, jnp.full(3, jnp.inf), upright,
                                 jnp.zeros(3), gains)
    np.testing.assert_allclose(vanes, 0.0, atol=1e-12)
