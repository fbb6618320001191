import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import quat


def random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_matrix_matches_mujoco():
    import mujoco

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = random_quat(rng)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        np.testing.assert_allclose(quat.to_matrix(jnp.asarray(q)), R.reshape(3, 3), atol=1e-14)


def test_integrate_matches_mujoco():
    import mujoco

    rng = np.random.default_rng(1)
    for _ in range(20):
        q = random_quat(rng)
        w = rng.normal(size=3) * 3
        ref = q.copy()
        mujoco.mju_quatIntegrate(ref, w, 0.01)
        np.testing.assert_allclose(quat.integrate(jnp.asarray(q), jnp.asarray(w), 0.01), ref,
                                   atol=1e-14)


def test_exp_log_roundtrip_and_small_angles():
    rng = np.random.default_rng(2)
    for scale in (1e-9, 1e-4, 0.5, 3.0):
        phi = rng.normal(size=3)
        phi = phi / np.linalg.norm(phi) * scale
        np.testing.assert_allclose(quat.log(quat.exp(jnp.asarray(phi))), phi, rtol=1e-10,
                                   atol=1e-16)
    # gradient at zero is finite and equals the identity/2 on the vector part
    J = jax.jacfwd(quat.exp)(jnp.zeros(3))
    np.testing.assert_allclose(J[1:], 0.5 * np.eye(3), atol=1e-15)
    assert np.all(np.isfinite(jax.jacfwd(quat.log)(jnp.array([1.0, 0, 0, 0]))))


def test_difference_retract_inverse():
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(random_quat(rng))
    q1 = jnp.asarray(random_quat(rng))
    d = quat.difference(q1, q0)
    q1b = quat.retract(q0, d)
    assert min(np.linalg.norm(q1b - q1), np.linalg.norm(q1b + q1)) < 1e-12


def test_tilt():
    q = quat.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), 0.3)
    np.testing.assert_allclose(quat.tilt(q), 0.3, atol=1e-12)


def test_heading_keeps_the_yaw_and_drops_the_tilt():
    # R = Rz(yaw) Ry(pitch) Rx(roll): its ZYX yaw is 0.7 exactly
    yaw = quat.from_axis_angle(jnp.array([0.0, 0.0, 1.0]), 0.7)
    pitch = quat.from_axis_angle(jnp.array([0.0, 1.0, 0.0]), 0.2)
    roll = quat.from_axis_angle(jnp.array([1.0, 0.0, 0.0]), -0.3)
    tilted = quat.multiply(yaw, quat.multiply(pitch, roll))
    h = quat.heading(tilted)
    np.testing.assert_allclose(np.asarray(h), np.asarray(yaw), atol=1e-12)
    assert float(quat.tilt(h)) < 1e-12
