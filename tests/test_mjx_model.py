"""Cross-checks of dynamics.py against MuJoCo (C) and MJX on the same robot."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dash_jax import dynamics, mjx_model

M_RTOL = 1e-9  # relative, on the Frobenius norm of M
H_RTOL = 1e-9  # relative, on the norm of h
JAC_ATOL = 1e-12  # [m per unit velocity]
FLIGHT_ATOL = 1e-6  # [m] position after 1 s of free flight at a 1 ms step
N_SAMPLES = 50


def random_states(params, n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        q = np.concatenate([rng.normal(size=3), quat, [rng.uniform(0, params.leg_travel)]])
        v = rng.normal(size=7) * np.array([1, 1, 1, 3, 3, 3, 1])
        out.append((q, v))
    return out


@pytest.fixture(scope="module")
def mj(params):
    model = mjx_model.load_model(params, contact=False)
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def jitted():
    return (jax.jit(dynamics.mass_matrix), jax.jit(dynamics.bias_forces),
            jax.jit(dynamics.foot_jacobian), jax.jit(dynamics.foot_position))


def mj_forward(model, data, q, v):
    data.qpos[:] = q
    data.qvel[:] = v
    mujoco.mj_forward(model, data)


def test_mass_matrix_and_bias_match_mujoco(params, mj, jitted):
    model, data = mj
    mass, bias, _, _ = jitted
    worst_m = worst_h = 0.0
    for q, v in random_states(params, N_SAMPLES):
        mj_forward(model, data, q, v)
        Mref = np.zeros((7, 7))
        mujoco.mj_fullM(model, data, Mref)
        href = data.qfrc_bias - data.qfrc_spring - data.qfrc_damper
        M = np.asarray(mass(params, jnp.asarray(q)))
        h = np.asarray(bias(params, jnp.asarray(q), jnp.asarray(v)))
        worst_m = max(worst_m, np.linalg.norm(M - Mref) / np.linalg.norm(Mref))
        worst_h = max(worst_h, np.linalg.norm(h - href) / np.linalg.norm(href))
    assert worst_m < M_RTOL, worst_m
    assert worst_h < H_RTOL, worst_h


def test_foot_kinematics_match_mujoco(params, mj, jitted):
    model, data = mj
    _, _, jac, pos = jitted
    leg = model.body("leg").id
    for q, v in random_states(params, N_SAMPLES, seed=1):
        mj_forward(model, data, q, v)
        p = np.asarray(pos(params, jnp.asarray(q)))
        np.testing.assert_allclose(p, data.site("foot").xpos, atol=1e-12)
        jacp = np.zeros((3, 7))
        mujoco.mj_jac(model, data, jacp, None, p, leg)
        np.testing.assert_allclose(np.asarray(jac(params, jnp.asarray(q))), jacp, atol=JAC_ATOL)


def test_free_flight_under_body_wrench_matches_mujoco(params):
    """1 s under a constant body-frame wrench, 1 ms Euler steps, both simulators."""
    # spring rest inside the travel so the leg oscillates freely, limits removed
    p = dataclasses.replace(params, spring_rest=0.05)
    model = mjx_model.load_model(p, contact=False, leg_limits=False)
    data = mujoco.MjData(model)
    force = np.array([1.5, -0.8, 34.0])
    moment = np.array([0.02, -0.03, 0.01])
    q0 = np.array([0, 0, 2.0, 1, 0, 0, 0, 0.02])
    v0 = np.array([0.3, 0, 0.5, 0.5, -0.2, 1.0, 0.3])
    data.qpos[:] = q0
    data.qvel[:] = v0
    base = model.body("base").id
    dt, n = 0.001, 1000

    def step(x, _):
        q, _ = dynamics.split(x)
        tau = dynamics.generalized_force(p, q, jnp.asarray(force), jnp.asarray(moment))
        return dynamics.free_step(p, x, tau, dt), None

    x = jax.jit(lambda x: jax.lax.scan(step, x, None, length=n)[0])(
        jnp.concatenate([q0, v0]))
    for _ in range(n):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, data.qpos[3:7])
        R = R.reshape(3, 3)
        # xfrc_applied acts at the body COM (the base origin), world frame
        data.xfrc_applied[base, :3] = R @ force
        data.xfrc_applied[base, 3:] = R @ moment
        mujoco.mj_step(model, data)
    err = np.max(np.abs(np.asarray(x[:3]) - data.qpos[:3]))
    assert err < FLIGHT_ATOL, err
    assert np.max(np.abs(np.asarray(x[7]) - data.qpos[7])) < FLIGHT_ATOL
    assert abs(data.qpos[2] - 2.0) > 0.1  # it really moved


def test_mjx_matches_mujoco(params):
    from mujoco import mjx

    # MJX 3.17 fails to trace a model whose contacts are all disabled: keep the ground
    # and lift the robot well above it instead
    model, mx = mjx_model.load_mjx(params)
    (q, v), = random_states(params, 1, seed=4)
    q[2] = 5.0
    q[7] = 0.05
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(q), qvel=jnp.asarray(v))
    dx = jax.jit(mjx.forward)(mx, dx)
    M = np.asarray(dynamics.mass_matrix(params, jnp.asarray(q)))
    Mx = np.asarray(mjx.full_m(mx, dx)) if hasattr(mjx, "full_m") else None
    if Mx is not None:
        np.testing.assert_allclose(Mx, M, rtol=1e-8, atol=1e-10)
    h = np.asarray(dynamics.bias_forces(params, jnp.asarray(q), jnp.asarray(v)))
    hx = np.asarray(dx.qfrc_bias - dx.qfrc_passive)
    np.testing.assert_allclose(hx, h, rtol=1e-8, atol=1e-9)


def test_mjcf_rejects_bad_options(params):
    with pytest.raises(ValueError, match="timestep"):
        mjx_model.make_mjcf(params, timestep=-1.0)
    with pytest.raises(ValueError, match="body_mass"):
        mjx_model.make_mjcf(dataclasses.replace(params, body_mass=-3.0))
