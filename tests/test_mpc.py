"""MPC: references, costs, constraints, and the controller's answers to bad input."""

import dataclasses
import inspect
import io
import tokenize

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import DashParams, dynamics, ilqr, mpc, quat, terrain
from dash_jax.mpc import ControlStatus


@pytest.fixture(scope="module")
def controller():
    return mpc.Controller(mpc.MPCConfig())


@pytest.fixture(scope="module")
def step(controller):
    return jax.jit(controller.step)


def _hover_task(params, spheres=(), position=(0.0, 0.0, 1.5)):
    ref = mpc.position_hold(position, mpc.rest_energy(params, position[2]))
    return mpc.Task(ref, mpc.obstacles(spheres), terrain.flat(), mpc.Weights.default(),
                    params)


def test_reference_path_interpolates_and_holds():
    ref = mpc.waypoints([0.0, 1.0, 3.0], [[0, 0, 1], [1, 0, 1], [1, 2, 1]], 10.0)
    p, v = mpc.reference_position(ref, 0.5)
    np.testing.assert_allclose(p, [0.5, 0, 1])
    np.testing.assert_allclose(v, [1, 0, 0])
    p, v = mpc.reference_position(ref, 2.0)
    np.testing.assert_allclose(p, [1, 1, 1])
    np.testing.assert_allclose(v, [0, 1, 0])
    p, v = mpc.reference_position(ref, 5.0)
    np.testing.assert_allclose(p, [1, 2, 1])
    np.testing.assert_allclose(v, 0.0)
    X = mpc.reference_states(ref, 0.0, 4, 0.25)
    np.testing.assert_allclose(X[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    with pytest.raises(ValueError):
        mpc.waypoints([0.0, 0.0], [[0, 0, 0], [1, 0, 0]], 1.0)


def test_cost_is_the_papers_objective(params, controller):
    """l(x, u) = ||x - x_ref||_Q^2 + Q_E (E(x) - E_ref)^2 + ||u - u_idle||_R^2, and the
    terminal term is the state part with each entry times its terminal factor."""
    task = _hover_task(params)
    data = controller._data(task, 0.0, jnp.float64)
    x = dynamics.make_state((0.1, -0.2, 1.3), quat.normalize(jnp.array([1.0, 0.1, -0.2, 0.3])),
                            0.01, (0.3, 0.1, -0.2), (0.2, -0.1, 0.4), 0.1)
    u = jnp.array([20.0, 0.1, -0.2, 0.05, 0.3])
    w = task.weights
    dx = np.asarray(dynamics.state_difference(x, data.X_ref[3]))
    q, v = dynamics.split(x)
    E = float(dynamics.mechanical_energy(params, q, v))
    state_part = np.sum(w.state * dx**2) + w.energy * (E - float(task.reference.energy))**2
    du = np.asarray(u) - np.r_[float(params.thrust_min), 0, 0, 0, 0]
    expected = state_part + np.sum(w.control * du**2)
    prob = controller.problem
    assert float(prob.running(x, u, 3, data)) == pytest.approx(expected, rel=1e-12)
    dxN = np.asarray(dynamics.state_difference(x, data.X_ref[-1]))
    termN = np.sum(w.terminal[:-1] * w.state * dxN**2) + w.terminal[-1] * w.energy * (
        E - float(task.reference.energy))**2
    assert float(prob.terminal(x, data)) == pytest.approx(termN, rel=1e-12)


def test_keep_out_matches_geometry(params):
    obs = mpc.obstacles([((0.5, 0.0, 0.2), 0.4)])
    x = dynamics.make_state((0.0, 0.0, 1.0))
    g = np.asarray(mpc.keep_out(params, obs, x))
    foot = np.asarray(dynamics.foot_position(params, x[:dynamics.NQ]))
    body = np.array([0.0, 0.0, 1.0])
    c = np.array([0.5, 0.0, 0.2])
    np.testing.assert_allclose(g[[0, 2]], [0.4 - np.linalg.norm(body - c),
                                           0.4 - np.linalg.norm(foot - c)], atol=1e-9)
    np.testing.assert_allclose(g[[1, 3]], -1.0)  # the unused slot


def test_validation_errors(params, controller):
    task = _hover_task(params)
    with pytest.raises(ValueError, match="body_mass"):
        controller.validate(mpc.Task(task.reference, task.obstacles, task.terrain,
                                     task.weights,
                                     dataclasses.replace(DashParams.default(), body_mass=-1.0)))
    with pytest.raises(ValueError, match="state"):
        controller.validate(task, np.zeros(14))
    bad = mpc.Weights(-np.ones(14), np.asarray(1.0), np.ones(5), np.ones(15))
    with pytest.raises(ValueError, match="Weights.state"):
        controller.validate(mpc.Task(task.reference, task.obstacles, task.terrain, bad,
                                     params))
    scalar_terminal = dataclasses.replace(task.weights, terminal=np.asarray(10.0))
    with pytest.raises(ValueError, match="terminal"):
        controller.validate(mpc.Task(task.reference, task.obstacles, task.terrain,
                                     scalar_terminal, params))
    with pytest.raises(ValueError):
        mpc.obstacles([((0, 0, 0), -0.1)])
    with pytest.raises(ValueError):
        mpc.MPCConfig(horizon=1)


def _assert_safe(params, command):
    lower, upper = mpc.control_bounds(params)
    u = np.r_[float(command.thrust), np.asarray(command.vane_angles)]
    for leaf in jax.tree_util.tree_leaves(command):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(u >= np.asarray(lower) - 1e-9) and np.all(u <= np.asarray(upper) + 1e-9)


def test_hover_tick_is_ok_and_holds_weight(params, controller, step):
    task = _hover_task(params)
    x = dynamics.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    for i in range(5):
        command, cs, info = step(task, x, 0.03 * i, cs)
    assert int(info.status) == ControlStatus.OK
    assert int(info.solver_status) != ilqr.ILQRStatus.NONFINITE
    weight = float(params.total_mass * params.gravity)
    assert float(command.thrust) == pytest.approx(weight, rel=0.05)
    assert not np.any(np.asarray(info.contact))
    _assert_safe(params, command)


@pytest.mark.parametrize("case", ["nan", "quaternion", "stale", "reference"])
def test_bad_input_gives_the_shifted_plan(params, controller, step, case):
    task = _hover_task(params)
    x = dynamics.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    _, cs, _ = step(task, x, 0.0, cs)
    state_time = 0.03
    if case == "nan":
        x = x.at[9].set(jnp.nan)
    elif case == "quaternion":
        x = x.at[3:7].set(jnp.array([1.0, 0.2, 0.0, 0.0]))
    elif case == "stale":
        state_time = 0.03 - 2 * controller.config.max_state_age
    else:
        ref = task.reference
        task = mpc.Task(mpc.Reference(ref.times, np.full((2, 3), np.nan), ref.yaw,
                                      ref.energy), task.obstacles, task.terrain,
                        task.weights, params)
    command, cs2, info = step(task, x, 0.03, cs, state_time)
    expected = {"nan": ControlStatus.BAD_STATE, "quaternion": ControlStatus.BAD_STATE,
                "stale": ControlStatus.STALE_STATE,
                "reference": ControlStatus.BAD_REFERENCE}[case]
    assert int(info.status) == expected
    assert ControlStatus.uses_fallback(info.status)
    np.testing.assert_allclose(np.asarray(info.U[0]), np.asarray(cs.U[1]))  # shifted plan
    _assert_safe(params, command)
    assert int(cs2.age) == 1


def test_persistent_bad_state_ends_in_gentle_descent(params, controller, step):
    task = _hover_task(params)
    x = dynamics.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    bad = x.at[0].set(jnp.inf)
    for i in range(controller.config.horizon + 2):
        command, cs, info = step(task, bad, 0.03 * i, cs)
        _assert_safe(params, command)
    descent = params.total_mass * (params.gravity - controller.config.fallback_descent)
    assert float(command.thrust) == pytest.approx(float(descent))
    np.testing.assert_allclose(np.asarray(command.vane_angles), 0.0)


def test_unreachable_reference_is_limited(params, controller, step):
    task = _hover_task(params, position=(80.0, -40.0, 30.0))
    x = dynamics.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    command, cs, info = step(task, x, 0.0, cs)
    assert int(info.status) == ControlStatus.REFERENCE_LIMITED
    _assert_safe(params, command)
    assert np.all(np.isfinite(np.asarray(info.X)))
    # the plan heads for the reference but no further than the governor allows
    moved = np.asarray(info.X[-1, :3] - x[:3])
    assert moved @ np.array([80.0, -40.0, 28.5]) > 0
    assert np.linalg.norm(moved) < controller.config.max_reference_distance


def test_obstacle_on_the_robot_is_reported(params, controller, step):
    task = _hover_task(params, spheres=[((0.0, 0.0, 1.5), 0.5)])
    x = dynamics.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    command, cs, info = step(task, x, 0.0, cs)
    assert int(info.status) == ControlStatus.INFEASIBLE
    assert float(info.max_violation) > controller.config.violation_tolerance
    _assert_safe(params, command)


def test_controller_has_no_mode_logic():
    """The contact schedule is not an input or a branch of the controller: no name in
    mpc.py's code (docstrings and comments excluded) refers to modes or phases."""
    src = inspect.getsource(mpc)
    names = {tok.string for tok in tokenize.generate_tokens(io.StringIO(src).readline)
             if tok.type == tokenize.NAME}
    parts = {p.lower() for n in names for p in n.split("_")}
    assert "ContactMode" not in names
    for word in ("mode", "modes", "schedule", "stance", "phase", "phases", "flight", "gait"):
        assert word not in parts, word
