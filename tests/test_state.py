"""The state layout: named parts, tangent space, validity."""

import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import quat, state


def _random_state(rng):
    q = quat.normalize(jnp.asarray(rng.normal(size=4)))
    return state.make_state(rng.normal(size=3), q, 0.05, rng.normal(size=3),
                            rng.normal(size=3), -0.3)


def test_parts_are_mujoco_qpos_qvel_order():
    """x = [qpos (p, quat w-x-y-z, s), qvel (p_dot, omega, s_dot)]."""
    x = state.make_state((1, 2, 3), (0.5, 0.5, 0.5, 0.5), 0.07, (4, 5, 6), (7, 8, 9), 0.1)
    np.testing.assert_array_equal(x, [1, 2, 3, 0.5, 0.5, 0.5, 0.5, 0.07, 4, 5, 6, 7, 8, 9, 0.1])
    assert x.shape == (state.NX,) and state.NQ + state.NV == state.NX
    np.testing.assert_array_equal(state.position(x), [1, 2, 3])
    np.testing.assert_array_equal(state.quaternion(x), [0.5] * 4)
    assert float(state.leg(x)) == 0.07 and float(state.leg_rate(x)) == 0.1
    np.testing.assert_array_equal(state.velocity(x), [4, 5, 6])
    np.testing.assert_array_equal(state.body_rate(x), [7, 8, 9])
    q, v = state.split(x)
    assert q.shape == (8,) and v.shape == (7,)
    np.testing.assert_array_equal(state.join(q, v), x)
    np.testing.assert_array_equal(q[state.Q_QUATERNION], [0.5] * 4)
    assert float(v[state.V_LEG]) == 0.1


def test_accessors_work_on_batches_and_replace_keeps_the_rest():
    X = jnp.stack([state.make_state((0, 0, z)) for z in (1.0, 2.0, 3.0)])
    np.testing.assert_array_equal(state.position(X)[:, 2], [1, 2, 3])
    x = state.make_state((0, 0, 1.0), velocity=(1, 0, 0))
    y = state.replace(x, velocity=(0, 2, 0), leg=0.01)
    np.testing.assert_array_equal(state.velocity(y), [0, 2, 0])
    assert float(state.leg(y)) == 0.01
    np.testing.assert_array_equal(state.position(y), state.position(x))


def test_tangent_names_the_entries():
    d = state.tangent(position=1.0, rotation=(2, 3, 4), leg=5, velocity=6, body_rate=7,
                      leg_rate=8)
    np.testing.assert_array_equal(d, [1, 1, 1, 2, 3, 4, 5, 6, 6, 6, 7, 7, 7, 8])
    assert d.shape == (state.NDX,)


def test_difference_and_retract_are_inverse():
    rng = np.random.default_rng(3)
    for _ in range(5):
        x0 = _random_state(rng)
        d = jnp.asarray(rng.normal(size=state.NDX) * 0.3)
        x1 = state.retract(x0, d)
        np.testing.assert_allclose(state.difference(x1, x0), d, atol=1e-12)
        np.testing.assert_allclose(jnp.linalg.norm(state.quaternion(x1)), 1.0, atol=1e-12)
    # a body-frame rotation about z by 0.2 rad shows up in the rotation entries only
    x0 = state.make_state()
    x1 = state.replace(x0, quaternion=quat.from_axis_angle(jnp.array([0.0, 0, 1]), 0.2))
    np.testing.assert_allclose(state.difference(x1, x0),
                               state.tangent(rotation=(0.0, 0.0, 0.2)), atol=1e-14)


@pytest.mark.parametrize("bad, ok", [
    (lambda x: x, True),
    (lambda x: state.replace(x, velocity=(np.nan, 0, 0)), False),
    (lambda x: state.replace(x, leg=np.inf), False),
    (lambda x: state.replace(x, quaternion=(1.0, 0.2, 0, 0)), False),
    (lambda x: state.replace(x, quaternion=(np.nan, 0, 0, 0)), False),
])
def test_validity(bad, ok):
    assert bool(state.is_valid(bad(state.make_state()))) is ok


def test_shape_check_names_the_layout():
    with pytest.raises(ValueError, match="15 entries"):
        state.check_shape(np.zeros(14))
    state.check_shape(np.zeros((3, 15)))
