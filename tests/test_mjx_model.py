"""Cross-checks on the MuJoCo twin: dynamics.py against MuJoCo (C), and MJX against C."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dash_jax import dynamics, mjx_model, state

M_RTOL = 1e-9  # relative, on the Frobenius norm of M
H_RTOL = 1e-9  # relative, on the norm of h
JAC_ATOL = 1e-12  # [m per unit velocity]
FOOT_ATOL = 1e-12  # [m] same rigid-body transform in both
FLIGHT_ATOL = 1e-6  # [m] position after 1 s of free flight at a 1 ms step
N_SAMPLES = 50
# MJX against C on the same MjModel, float64, same algorithms (CRB, RNE, Euler with
# implicit damping): only rounding differs (observed ~1e-16 relative)
MJX_M_RTOL = 1e-12  # relative, max |M - M_c| / max |M_c| per state
MJX_FORCE_RTOL = 1e-12  # relative, same norm, on qfrc_bias and qfrc_passive
MJX_XPOS_ATOL = 1e-12  # [m] body origins, world frame, a few metres from the origin
MJX_STEP_ATOL = 1e-12  # [m, -, m/s, rad/s] qpos and qvel after one 1 ms step
MJX_LIFT = 4.0  # [m] added to the base height: the foot (< 1.2 m away) clears the ground
N_MJX_STATES = 8  # vmapped: one compilation whatever the number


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
        np.testing.assert_allclose(p, data.site("foot").xpos, atol=FOOT_ATOL)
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
        q, _ = state.split(x)
        tau = dynamics.generalized_force(p, q, jnp.asarray(force), jnp.asarray(moment))
        return dynamics.free_step(p, x, tau, dt), None

    x = jax.jit(lambda x: jax.lax.scan(step, x, None, length=n)[0])(
        jnp.concatenate([q0, v0]))
    for _ in range(n):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, state.quaternion(data.qpos))
        R = R.reshape(3, 3)
        # xfrc_applied acts at the body COM (the base origin), world frame
        data.xfrc_applied[base, :3] = R @ force
        data.xfrc_applied[base, 3:] = R @ moment
        mujoco.mj_step(model, data)
    err = np.max(np.abs(np.asarray(x[:3]) - data.qpos[:3]))
    assert err < FLIGHT_ATOL, err
    assert np.max(np.abs(np.asarray(x[7]) - data.qpos[7])) < FLIGHT_ATOL
    assert abs(data.qpos[2] - 2.0) > 0.1  # it really moved


class Fields(NamedTuple):
    """What is compared between MJX and C, for a batch of states [N, ...]."""

    M: np.ndarray  # [N, 7, 7] dense joint-space inertia
    qfrc_bias: np.ndarray  # [N, 7] gravity + Coriolis/centrifugal
    qfrc_passive: np.ndarray  # [N, 7] spring + damper on the leg
    xpos: np.ndarray  # [N, nbody, 3] [m] body frame origins, world
    qpos_next: np.ndarray  # [N, 8] after one step
    qvel_next: np.ndarray  # [N, 7] after one step


class Comparison(NamedTuple):
    mjx: Fields
    c: Fields
    qpos: np.ndarray  # [N, 8] the starting states
    qvel: np.ndarray  # [N, 7]


@pytest.fixture(scope="module")
def mjx_vs_c(params):
    """`Fields` of MuJoCo C and of MJX on the same model and the same random states.

    The states are in free flight (no contact, leg between its stops), which the C side
    confirms with ncon = nefc = 0. MJX runs once, vmapped over the states, under one jit.
    """
    from mujoco import mjx

    # the shipped twin, ground included: MJX 3.17 cannot trace a model with contacts
    # disabled and an elliptic cone (solver._update_constraint indexes with an empty float
    # array), so the robot is lifted clear of the ground instead
    model = mjx_model.load_model(params)
    data = mujoco.MjData(model)
    states = random_states(params, N_MJX_STATES, seed=4)
    qs = np.array([q + [0, 0, MJX_LIFT, 0, 0, 0, 0, 0] for q, _ in states])
    vs = np.array([v for _, v in states])

    c = []
    for q, v in zip(qs, vs, strict=True):
        mj_forward(model, data, q, v)
        assert data.ncon == 0 and data.nefc == 0, (data.ncon, data.nefc)
        M = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, M)
        forward = (M, data.qfrc_bias.copy(), data.qfrc_passive.copy(), data.xpos.copy())
        mujoco.mj_step(model, data)
        c.append(Fields(*forward, data.qpos.copy(), data.qvel.copy()))
    c = Fields(*map(np.array, zip(*c, strict=True)))

    mx = mjx.put_model(model)
    dx = mjx.put_data(model, mujoco.MjData(model))

    def one(q, v):
        # mjx.step, like mj_step with the Euler integrator, runs the forward pass at the
        # starting state and then integrates: M, qfrc_* and xpos belong to (q, v)
        d = mjx.step(mx, dx.replace(qpos=q, qvel=v))
        return Fields(mjx.full_m(mx, d), d.qfrc_bias, d.qfrc_passive, d.xpos, d.qpos, d.qvel)

    x = jax.jit(jax.vmap(one))(jnp.asarray(qs), jnp.asarray(vs))
    assert x.M.dtype == jnp.float64  # tests/conftest.py enables x64
    return Comparison(Fields(*map(np.asarray, x)), c, qs, vs)


def _worst_relative(a, b):
    """max over states of max|a - b| / max|b|."""
    axes = tuple(range(1, a.ndim))
    return float(np.max(np.max(np.abs(a - b), axis=axes) / np.max(np.abs(b), axis=axes)))


def test_mjx_mass_matrix_matches_c(mjx_vs_c):
    x, c = mjx_vs_c.mjx, mjx_vs_c.c
    assert _worst_relative(x.M, c.M) < MJX_M_RTOL
    np.testing.assert_array_equal(x.M, np.swapaxes(x.M, 1, 2))


def test_mjx_bias_and_passive_forces_match_c(mjx_vs_c):
    x, c = mjx_vs_c.mjx, mjx_vs_c.c
    assert _worst_relative(x.qfrc_bias, c.qfrc_bias) < MJX_FORCE_RTOL
    assert _worst_relative(x.qfrc_passive, c.qfrc_passive) < MJX_FORCE_RTOL


def test_mjx_body_positions_match_c(mjx_vs_c):
    x, c, qs = mjx_vs_c.mjx, mjx_vs_c.c, mjx_vs_c.qpos
    np.testing.assert_allclose(x.xpos, c.xpos, rtol=0, atol=MJX_XPOS_ATOL)
    np.testing.assert_allclose(c.xpos[:, 1], qs[:, :3])  # body 1 is the base, at q[:3]


def test_mjx_step_matches_c_in_free_flight(mjx_vs_c):
    x, c, qs, vs = mjx_vs_c
    np.testing.assert_allclose(x.qpos_next, c.qpos_next, rtol=0, atol=MJX_STEP_ATOL)
    np.testing.assert_allclose(x.qvel_next, c.qvel_next, rtol=0, atol=MJX_STEP_ATOL)
    # the step moved the state by far more than the tolerance (g dt alone is 1e-2 m/s)
    assert np.min(np.max(np.abs(c.qvel_next - vs), axis=1)) > 1e6 * MJX_STEP_ATOL
    assert np.min(np.max(np.abs(c.qpos_next - qs), axis=1)) > 1e6 * MJX_STEP_ATOL


def test_mjcf_rejects_bad_options(params):
    with pytest.raises(ValueError, match="timestep"):
        mjx_model.make_mjcf(params, timestep=-1.0)
    with pytest.raises(ValueError, match="body_mass"):
        mjx_model.make_mjcf(dataclasses.replace(params, body_mass=-3.0))


def test_mjcf_terrain_boxes_and_body_geoms(params):
    """Defaults keep the three geoms of the cross-checks; terrain= adds the plane at the
    ground height and one box geom per active box; body_collision= adds the duct-wall
    capsules and the top sphere, which collide with the terrain only; MJX accepts the
    result (mjx.put_model rejects geom pairs it has no collision function for)."""
    from mujoco import mjx

    from dash_jax import terrain

    default = mjx_model.load_model(params)
    assert [default.geom(i).name for i in range(default.ngeom)] == ["ground", "duct", "foot"]

    world = terrain.with_boxes([((1.0, 0.5, 0.2), (0.3, 0.2, 0.1)),
                                ((-2.0, 0.0, 0.1), (0.5, 0.5, 0.1))], height=0.05)
    world = dataclasses.replace(world, box_active=np.array([1.0, 0.0]))
    model = mjx_model.load_model(params, terrain=world, body_collision=True)
    np.testing.assert_array_equal(model.geom("ground").pos, [0, 0, 0.05])
    boxes = [i for i in range(model.ngeom) if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(boxes) == 1  # the inactive slot is left out
    np.testing.assert_allclose(model.geom_pos[boxes[0]], [1.0, 0.5, 0.2])
    np.testing.assert_allclose(model.geom_size[boxes[0]], [0.3, 0.2, 0.1])
    base = model.body("base").id
    body = [i for i in range(model.ngeom)
            if model.geom_bodyid[i] == base and model.geom_contype[i]]
    capsules = [i for i in body if model.geom_type[i] == mujoco.mjtGeom.mjGEOM_CAPSULE]
    assert len(capsules) == mjx_model.RIM_POINTS and len(body) == mjx_model.RIM_POINTS + 1
    np.testing.assert_allclose(model.geom_friction[body, 0], params.friction)
    # robot geoms never collide with each other, terrain geoms neither
    robot = body + [model.geom("foot").id]
    for i in robot:
        for j in robot:
            assert not (model.geom_contype[i] & model.geom_conaffinity[j])
    assert model.geom_contype[boxes[0]] & model.geom_conaffinity[model.geom("foot").id]
    mjx.put_model(model)
