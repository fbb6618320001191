"""The thrust gain estimate: converges to a robot's true gain in flight, and holds still
where the prediction error is not the gain's (stance, a thrust step, unusable input); the
flight controller's attitude filter follows the gyro and removes the attitude noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import contact, dynamics, estimation, quat, state, terrain

DT = 0.03
LIMITS = (0.8, 1.25)


@pytest.fixture(scope="module")
def update(params):
    """(gain, x_start, u_sent (2, 5), true gain, ok, rate) -> new gain, after one tick of
    a robot whose rotors give `true gain` times the model's thrust, the model at `gain`."""
    ground = terrain.flat()

    def one(gain, x, sent, true_gain, ok, rate):
        u = sent[0]
        planned, _ = contact.actuated_step(params, x, estimation.scaled_control(u, gain),
                                           DT, ground)
        actual, _ = contact.actuated_step(params, x,
                                          estimation.scaled_control(u, true_gain), DT, ground)
        return estimation.update_thrust_gain(params, ground, gain, planned, x, actual, sent,
                                             DT, rate, LIMITS, ok)

    return jax.jit(one)


def _hover_sent(params, factor=1.0):
    u = jnp.zeros(5).at[0].set(factor * params.total_mass * params.gravity)
    return jnp.stack([u, u])


def test_scaled_control_scales_the_whole_wrench(params):
    from dash_jax import actuation
    u = jnp.array([20.0, 0.1, -0.2, 0.05, 0.3])
    w = actuation.control_wrench(params, u)
    w_scaled = actuation.control_wrench(params, estimation.scaled_control(u, 1.1))
    np.testing.assert_allclose(np.asarray(w_scaled), 1.1 * np.asarray(w), rtol=1e-12)


def test_one_update_moves_the_predicted_fraction_of_the_way(params, update):
    """With rate 1 one step lands at k + (k* - k) s.s / (s.s + floor) (the error is
    linear in the gain in flight)."""
    x = state.make_state((0.0, 0.0, 1.0))
    sent = _hover_sent(params)
    s = np.asarray(estimation.command_acceleration(params, x, sent[0])) * DT
    ss, floor = s @ s, (estimation.S_FLOOR * float(params.gravity) * DT) ** 2
    new = float(update(1.0, x, sent, 1.1, True, 1.0))
    assert new == pytest.approx(1.0 + 0.1 * ss / (ss + floor), rel=2e-3)


@pytest.mark.parametrize("true_gain", [0.85, 1.12])
def test_repeated_updates_converge_to_the_true_gain(params, update, true_gain):
    """A heavier (or weaker) robot, tilted and thrusting: 60 flight ticks at the default
    rate bring the estimate to within 1 % of the true gain, monotonically."""
    x = state.replace(state.make_state((0.0, 0.0, 1.0)),
                      quaternion=jnp.array([np.cos(0.1), np.sin(0.1), 0.0, 0.0]))
    sent = _hover_sent(params, 1.2)
    gain, errors = 1.0, []
    for _ in range(60):
        gain = float(update(gain, x, sent, true_gain, True, 0.1))
        errors.append(abs(gain - true_gain))
    assert errors[-1] < 0.01 * true_gain
    assert all(b <= a + 1e-12 for a, b in zip(errors, errors[1:], strict=False))


def test_no_update_in_stance_on_a_thrust_step_or_unusable_input(params, update):
    standing = state.make_state((0.0, 0.0, float(dynamics.standing_height(params))))
    flying = state.make_state((0.0, 0.0, 1.0))
    sent = _hover_sent(params)
    assert not bool(estimation.in_flight(params, terrain.flat(), standing))
    assert float(update(1.0, standing, sent, 1.1, True, 0.1)) == 1.0
    step = sent.at[0, 0].multiply(1.5)  # thrust changed by half the weight
    assert float(update(1.0, flying, step, 1.1, True, 0.1)) == 1.0
    assert float(update(1.0, flying, sent, 1.1, False, 0.1)) == 1.0
    assert float(update(1.0, flying, sent, 1.1, True, 0.0)) == 1.0


def test_gain_is_clipped_and_never_non_finite(params, update):
    x = state.make_state((0.0, 0.0, 1.0))
    sent = _hover_sent(params)
    assert float(update(1.2, x, sent, 2.0, True, 1.0)) == LIMITS[1]
    assert float(update(0.85, x, sent, 0.3, True, 1.0)) == LIMITS[0]
    ground = terrain.flat()
    bad = x.at[8].set(jnp.nan)  # a non-finite velocity
    new = estimation.update_thrust_gain(params, ground, 1.0, x, x, bad, sent, DT, 0.1,
                                        LIMITS, True)
    assert float(new) == 1.0


def test_blend_moves_the_measurement_towards_the_model_in_flight_only(params):
    ground = terrain.flat()
    measured = state.replace(state.make_state((0.0, 0.0, 1.0)),
                             velocity=jnp.array([0.1, 0.0, 0.0]))
    model = state.replace(measured, velocity=jnp.array([0.3, 0.0, -0.2]))
    w = state.tangent(velocity=0.5)
    out = estimation.blend_prediction(params, ground, measured, model, w, True)
    np.testing.assert_allclose(np.asarray(state.velocity(out)), [0.2, 0.0, -0.1], atol=1e-12)
    np.testing.assert_allclose(np.asarray(state.position(out)), [0.0, 0.0, 1.0], atol=1e-12)
    keep = [estimation.blend_prediction(params, ground, measured, model, w, False),
            estimation.blend_prediction(params, ground, measured,
                                        model.at[9].set(jnp.nan), w, True)]
    standing = state.make_state((0.0, 0.0, float(dynamics.standing_height(params))))
    keep_stance = estimation.blend_prediction(params, ground, standing,
                                              state.replace(standing, velocity=jnp.ones(3)),
                                              w, True)
    for out in keep:
        np.testing.assert_array_equal(np.asarray(out), np.asarray(measured))
    np.testing.assert_array_equal(np.asarray(keep_stance), np.asarray(standing))


@pytest.fixture(scope="module")
def fuse():
    return jax.jit(estimation.fuse_attitude, static_argnums=(3, 4))


def test_attitude_filter_follows_the_gyro_and_removes_attitude_noise(fuse):
    """A body turning at a constant rate, measured with white attitude and gyro noise:
    the filter's error is the predicted ((sigma_g dt)^2 + k^2 sigma_a^2) / (2 k) within
    25 % and under a fifth of the measurement's; without noise it tracks exactly, and a
    wrong start decays as (1 - k)^n."""
    dt, tau, sigma_a, sigma_g = 0.005, 0.2, np.radians(0.5), 0.02
    k = dt / (tau + dt)
    omega = jnp.array([0.3, -0.5, 1.0])
    rng = np.random.default_rng(0)
    q_true = jnp.array([1.0, 0.0, 0.0, 0.0])
    prior = q_true
    errors = []
    for i in range(1500):
        q_meas = quat.retract(q_true, jnp.asarray(rng.normal(size=3) * sigma_a))
        w_meas = omega + jnp.asarray(rng.normal(size=3) * sigma_g)
        q, prior = fuse(prior, q_meas, w_meas, dt, tau)
        if i >= 300:
            errors.append(np.asarray(quat.difference(q, q_true)))
        q_true = quat.integrate(q_true, omega, dt)
    std = float(np.sqrt(np.mean(np.square(errors))))
    predicted = np.sqrt(((sigma_g * dt) ** 2 + k ** 2 * sigma_a ** 2) / (2 * k))
    assert std == pytest.approx(predicted, rel=0.25)
    assert std < 0.2 * sigma_a

    start = quat.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), 0.2)
    prior, q_true = start, jnp.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(40):
        q, prior = fuse(prior, q_true, omega, dt, tau)
        q_true = quat.integrate(q_true, omega, dt)
    left = float(np.linalg.norm(quat.difference(prior, q_true)))
    assert left == pytest.approx(0.2 * (1 - k) ** 40, rel=1e-3)


def test_attitude_filter_off_and_unusable_inputs(fuse):
    """time_constant 0 gives the measurement; a NaN attitude keeps the prior and a NaN
    rate holds the estimate, so no NaN reaches the attitude loop."""
    prior = quat.from_axis_angle(jnp.array([0.0, 1.0, 0.0]), 0.1)
    q_meas = quat.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), 0.05)
    omega = jnp.array([0.0, 0.0, 1.0])
    q, _ = fuse(prior, q_meas, omega, 0.005, 0.0)
    np.testing.assert_allclose(q, q_meas, atol=1e-15)
    q, nxt = fuse(prior, jnp.full(4, jnp.nan), omega, 0.005, 0.2)
    np.testing.assert_allclose(q, prior, atol=1e-15)
    assert np.all(np.isfinite(nxt))
    q, nxt = fuse(prior, q_meas, jnp.full(3, jnp.nan), 0.005, 0.2)
    assert np.all(np.isfinite(q))
    np.testing.assert_allclose(nxt, q, atol=1e-15)
