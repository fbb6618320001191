"""MPC: references, costs, constraints, and the controller's answers to bad input."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import (
    DashParams,
    actuation,
    contact,
    dynamics,
    estimation,
    ilqr,
    mpc,
    quat,
    state,
    terrain,
)
from dash_jax import task as task_lib
from dash_jax.mpc import ControlStatus


@pytest.fixture(scope="module")
def controller():
    return mpc.Controller(mpc.MPCConfig())


@pytest.fixture(scope="module")
def step(controller):
    """The default controller's tick, jitted once for the whole file: the state's time is
    always passed on (t when not given), so a call with and one without it share one
    compiled program (the default's compile is the file's largest cost)."""
    jitted = jax.jit(controller.step)

    def tick(task, x, t, cs, state_time=None):
        return jitted(task, x, t, cs, t if state_time is None else state_time)

    tick.programs = jitted._cache_size
    return tick


def _hover_task(params, spheres=(), position=(0.0, 0.0, 1.5)):
    ref = task_lib.position_hold(position, task_lib.rest_energy(params, position[2]))
    return task_lib.Task(ref, task_lib.obstacles(spheres), terrain.flat(),
                         task_lib.Weights.default(), params)


def test_reference_path_interpolates_and_holds():
    ref = task_lib.waypoints([0.0, 1.0, 3.0], [[0, 0, 1], [1, 0, 1], [1, 2, 1]], 10.0)
    p, v = task_lib.reference_position(ref, 0.5)
    np.testing.assert_allclose(p, [0.5, 0, 1])
    np.testing.assert_allclose(v, [1, 0, 0])
    p, v = task_lib.reference_position(ref, 2.0)
    np.testing.assert_allclose(p, [1, 1, 1])
    np.testing.assert_allclose(v, [0, 1, 0])
    p, v = task_lib.reference_position(ref, 5.0)
    np.testing.assert_allclose(p, [1, 2, 1])
    np.testing.assert_allclose(v, 0.0)
    X = task_lib.reference_states(ref, 0.0, 4, 0.25)
    np.testing.assert_allclose(X[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    with pytest.raises(ValueError):
        task_lib.waypoints([0.0, 0.0], [[0, 0, 0], [1, 0, 0]], 1.0)


@pytest.mark.parametrize("speed, accel", [(0.4, 0.5), (0.1, 0.4)])
def test_velocity_command_ramp_follows_constant_acceleration_at_its_knots(speed, accel):
    ref = task_lib.velocity_command([1.0, 0.0, 0.5], [0.0, speed, 0.0], 60.0, 2.0,
                                    accel=accel)
    t_r = speed / accel
    assert ref.times.shape == (4,)
    for t in (0.0, t_r / 2, t_r):  # x(t) = a t^2 / 2 at the ramp's knots
        p, _ = task_lib.reference_position(ref, t)
        np.testing.assert_allclose(p, [1.0, accel * t**2 / 2, 0.5], atol=1e-12)
    for t in (t_r + 0.1, 30.0):  # then full speed, t_r / 2 behind the step's path
        p, v = task_lib.reference_position(ref, t)
        np.testing.assert_allclose(p, [1.0, speed * (t - t_r / 2), 0.5], atol=1e-12)
        np.testing.assert_allclose(v, [0.0, speed, 0.0], atol=1e-12)
    _, v = task_lib.reference_position(ref, t_r / 4)
    np.testing.assert_allclose(v[1], speed / 4)
    step = task_lib.velocity_command([1.0, 0.0, 0.5], [0.0, speed, 0.0], 60.0, 2.0)
    assert step.times.shape == (task_lib.REFERENCE_WAYPOINTS,)  # the ramp's shape
    np.testing.assert_allclose(task_lib.reference_position(step, 1.0)[0], [1.0, speed, 0.5])
    # padded after its end: held there, as a two-knot path clamps
    for t in (60.0, 61.0, 3000.0):
        p, v = task_lib.reference_position(step, t)
        np.testing.assert_allclose(p, [1.0, 60.0 * speed, 0.5])
        np.testing.assert_allclose(v, 0.0)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="accel"):
            task_lib.velocity_command([0, 0, 0], [0.3, 0, 0], 60.0, 1.0, accel=bad)
    with pytest.raises(ValueError, match="ramp"):
        task_lib.velocity_command([0, 0, 0], [0.3, 0, 0], 0.5, 1.0, accel=0.3)


def test_tuned_weights_change_only_their_knobs():
    base = task_lib.Weights.default()
    same = task_lib.Weights.tuned(**task_lib.WEIGHT_KNOBS)
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(same), strict=True):
        np.testing.assert_array_equal(a, b)
    w = task_lib.Weights.tuned(tvel=50.0, att=200.0)
    factors = state.tangent(velocity=(50.0, 50.0, 10.0))  # x-y velocity, the rest 1
    changed = np.flatnonzero(np.asarray(w.terminal) != np.asarray(base.terminal))
    np.testing.assert_array_equal(changed, np.arange(state.NDX)[state.D_VELOCITY][:2])
    assert np.asarray(w.terminal)[state.D_VELOCITY][0] == factors[state.D_VELOCITY][0]
    rot = np.asarray(w.state)[state.D_ROTATION]
    np.testing.assert_array_equal(rot, [200.0, 200.0, 2.0])
    np.testing.assert_array_equal(np.asarray(w.control), np.asarray(base.control))
    with pytest.raises(ValueError, match="unknown knobs"):
        task_lib.Weights.tuned(speed=1.0)


def test_cost_is_the_papers_objective(params, controller):
    """l(x, u) = ||x - x_ref||_Q^2 + Q_E (E(x) - E_ref)^2 + ||u - u_idle||_R^2, and the
    terminal term is the state part with each entry times its terminal factor."""
    task = _hover_task(params)
    data = controller.problem_data(task, 0.0, jnp.float64)
    x = state.make_state((0.1, -0.2, 1.3), quat.normalize(jnp.array([1.0, 0.1, -0.2, 0.3])),
                            0.01, (0.3, 0.1, -0.2), (0.2, -0.1, 0.4), 0.1)
    u = jnp.array([20.0, 0.1, -0.2, 0.05, 0.3])
    w = task.weights
    dx = np.asarray(state.difference(x, data.X_ref[3]))
    q, v = state.split(x)
    E = float(dynamics.mechanical_energy(params, q, v))
    state_part = np.sum(w.state * dx**2) + w.energy * (E - float(task.reference.energy))**2
    du = np.asarray(u) - np.r_[float(params.thrust_min), 0, 0, 0, 0]
    expected = state_part + np.sum(w.control * du**2)
    prob = controller.problem
    assert float(prob.running(x, u, 3, data)) == pytest.approx(expected, rel=1e-12)
    dxN = np.asarray(state.difference(x, data.X_ref[-1]))
    termN = np.sum(w.terminal[:-1] * w.state * dxN**2) + w.terminal[-1] * w.energy * (
        E - float(task.reference.energy))**2
    # the capture term adds weight * |p_xy + tau v_xy - (p_ref + tau v_ref)_xy|^2
    ref = np.asarray(data.X_ref[-1])
    e = lambda tau: (np.asarray(state.position(x)) - state.position(ref)
                     + tau * (np.asarray(state.velocity(x)) - state.velocity(ref)))[:2]
    weight, tau, _ = np.asarray(w.capture, float)  # the default's (along-track 1)
    assert float(prob.terminal(x, data)) == pytest.approx(
        termN + weight * e(tau) @ e(tau), rel=1e-12)
    cap = dataclasses.replace(task, weights=task_lib.Weights.tuned(cap=30.0, tau=0.4))
    data_cap = controller.problem_data(cap, 0.0, jnp.float64)
    assert float(prob.terminal(x, data_cap)) == pytest.approx(
        termN + 30.0 * e(0.4) @ e(0.4), rel=1e-12)
    # a still reference: the along-track factor changes nothing
    still = dataclasses.replace(task, weights=task_lib.Weights.tuned(capal=0.1))
    assert float(prob.terminal(x, controller.problem_data(still, 0.0, jnp.float64))
                 ) == pytest.approx(float(prob.terminal(x, data)), rel=1e-12)


def test_capture_term_weighs_the_along_track_error_by_its_factor(params, controller):
    """On a reference moving at 0.3 m/s along (0.6, 0.8), the capture term is
    weight * (a e_along^2 + e_across^2), e in the reference's frame (`task.Weights`)."""
    direction = np.array([0.6, 0.8, 0.0])
    ref = task_lib.waypoints([0.0, 10.0], [[0.0, 0.0, 1.5], list(3.0 * direction + [0, 0, 1.5])],
                             task_lib.rest_energy(params, 1.5))
    x = state.make_state((0.1, -0.2, 1.3), quat.normalize(jnp.array([1.0, 0.1, -0.2, 0.3])),
                         0.01, (0.3, 0.1, -0.2), (0.2, -0.1, 0.4), 0.1)
    terminal = {}
    for along in (1.0, 0.25, 0.0):
        task = task_lib.Task(ref, task_lib.obstacles(()), terrain.flat(),
                             task_lib.Weights.tuned(capal=along), params)
        data = controller.problem_data(task, 0.0, jnp.float64)
        terminal[along] = float(controller.problem.terminal(x, data))
        X_N = np.asarray(data.X_ref[-1])
    np.testing.assert_allclose(state.velocity(X_N), 0.3 * direction, atol=1e-12)
    weight, tau = task_lib.WEIGHT_KNOBS["cap"], task_lib.WEIGHT_KNOBS["tau"]
    e = (np.asarray(state.position(x)) - state.position(X_N)
         + tau * (np.asarray(state.velocity(x)) - state.velocity(X_N)))[:2]
    e_along = e @ direction[:2]
    e_across = e @ np.array([-0.8, 0.6])
    rest = terminal[1.0] - weight * (e_along**2 + e_across**2)
    assert terminal[0.25] == pytest.approx(
        rest + weight * (0.25 * e_along**2 + e_across**2), rel=1e-10)
    assert terminal[0.0] == pytest.approx(rest + weight * e_across**2, rel=1e-10)


def test_keep_out_matches_geometry(params):
    obs = task_lib.obstacles([((0.5, 0.0, 0.2), 0.4)])
    x = state.make_state((0.0, 0.0, 1.0))
    g = np.asarray(task_lib.keep_out(params, obs, x))
    foot = np.asarray(dynamics.foot_position(params, x[:state.NQ]))
    body = np.array([0.0, 0.0, 1.0])
    c = np.array([0.5, 0.0, 0.2])
    np.testing.assert_allclose(g[[0, 2]], [0.4 - np.linalg.norm(body - c),
                                           0.4 - np.linalg.norm(foot - c)], atol=1e-9)
    np.testing.assert_allclose(g[[1, 3]], -1.0)  # the unused slot


def test_validation_errors(params, controller):
    task = _hover_task(params)
    with pytest.raises(ValueError, match="body_mass"):
        controller.validate(task_lib.Task(task.reference, task.obstacles, task.terrain,
                                     task.weights,
                                     dataclasses.replace(DashParams.default(), body_mass=-1.0)))
    with pytest.raises(ValueError, match="state"):
        controller.validate(task, np.zeros(14))
    bad = task_lib.Weights(-np.ones(14), np.asarray(1.0), np.ones(5), np.ones(15))
    with pytest.raises(ValueError, match="Weights.state"):
        controller.validate(task_lib.Task(task.reference, task.obstacles, task.terrain, bad,
                                     params))
    scalar_terminal = dataclasses.replace(task.weights, terminal=np.asarray(10.0))
    with pytest.raises(ValueError, match="terminal"):
        controller.validate(task_lib.Task(task.reference, task.obstacles, task.terrain,
                                     scalar_terminal, params))
    with pytest.raises(ValueError):
        task_lib.obstacles([((0, 0, 0), -0.1)])
    with pytest.raises(ValueError, match="centre"):
        task_lib.obstacles([((0, np.nan, 0), 0.1)])
    nan_obstacle = dataclasses.replace(task.obstacles, center=np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="Obstacles"):
        controller.validate(dataclasses.replace(task, obstacles=nan_obstacle))


@pytest.mark.parametrize("field, value", [
    ("horizon", 1), ("horizon", 2.5), ("dt", 0.0), ("dt", float("nan")), ("iterations", 0),
    ("tolerance", -1.0), ("line_search", ()), ("contact", None), ("al_penalty", 0.0),
    ("keep_out_margin", -0.1), ("violation_tolerance", float("inf")),
    ("max_reference_distance", 0.0), ("max_state_age", -1.0), ("fallback_descent", -1.0),
    ("mu_init", 0.0), ("actuation_latency", -0.001), ("actuation_latency", 0.05),
    ("cold_starts", (-1.0,)), ("cold_starts", [1.0]), ("cold_starts", (float("nan"),)),
    ("cold_start_margin", -0.1), ("cold_start_margin", float("inf")),
    ("cold_start_clearance", -0.01), ("cold_starts_per_tick", -1),
    ("cold_starts_per_tick", 1.0), ("cold_starts_per_tick", True),
    ("thrust_gain_rate", -0.1), ("thrust_gain_rate", 1.5), ("thrust_gain_limits", (1.1, 1.2)),
    ("thrust_gain_limits", (0.9,)), ("thrust_gain_limits", (0.0, 1.2)),
    ("return_time", -1.0), ("return_speed", float("nan")), ("vane_margin", 0.0),
    ("vane_margin", float("nan"))])
def test_config_rejects_every_bad_field(field, value):
    with pytest.raises(ValueError, match=field):
        mpc.MPCConfig(**{field: value})


def _assert_safe(params, command):
    lower, upper = actuation.control_bounds(params)
    u = np.r_[float(command.thrust), np.asarray(command.vane_angles)]
    for leaf in jax.tree_util.tree_leaves(command):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(u >= np.asarray(lower) - 1e-9) and np.all(u <= np.asarray(upper) + 1e-9)


def test_controller_estimates_the_thrust_gain_in_flight(params):
    """A robot whose rotors give 10 % more thrust than the model, one tick in flight
    after `init`: the estimate stage moves the gain up by the update's fraction (rate
    0.1 of the 10 %, times s.s / (s.s + floor) ~ 0.96); not on an irregular tick, not
    with the estimate off (the default); and the plan's model integrates the scaled
    command."""
    ctrl = mpc.Controller(mpc.MPCConfig(thrust_gain_rate=0.1))
    task = _hover_task(params)
    dt = ctrl.config.dt
    x0 = state.make_state((0.0, 0.0, 1.5))
    cs = ctrl.init(task, x0, 0.0)
    x1, _ = contact.actuated_step(params, x0, estimation.scaled_control(cs.U[0], 1.1), dt,
                                  task.terrain, ctrl.config.contact)
    check = ctrl.check_inputs(task, x1, dt, dt, cs)
    gain = float(ctrl.estimate(task, check, x1, dt, cs))
    assert gain == pytest.approx(1.0 + 0.1 * 0.1 * 0.96, abs=0.002)
    assert float(ctrl.estimate(task, check, x1, 2 * dt, cs)) == 1.0
    off = mpc.Controller(mpc.MPCConfig())
    assert off.config.thrust_gain_rate == 0.0
    assert float(off.estimate(task, check, x1, dt, cs)) == 1.0
    data = ctrl.problem_data(task, 0.0)._replace(thrust_gain=jnp.asarray(1.1))
    np.testing.assert_allclose(np.asarray(ctrl.problem.dynamics(x0, cs.U[0], 0, data)),
                               np.asarray(x1), atol=1e-12)


def test_state_filter_blends_velocity_and_rate_in_flight(params, controller):
    """The default `state_filter` (0, 0, 0.5, 0.5): on a regular tick in flight the state
    the plan starts from has the velocity and body rate halfway between the measurement
    and the last plan's knot 1, the measured position and attitude; on an irregular tick
    the measurement as it is."""
    assert controller.config.state_filter == (0.0, 0.0, 0.5, 0.5)
    task = _hover_task(params)
    dt = controller.config.dt
    cs = controller.init(task, state.make_state((0.0, 0.0, 1.5)), 0.0)
    model = cs.X[1]
    dv, dw = np.array([0.1, -0.2, 0.05]), np.array([0.2, 0.0, -0.1])
    measured = state.replace(model, position=state.position(model) + 0.01,
                             velocity=state.velocity(model) + dv,
                             body_rate=state.body_rate(model) + dw)
    check = controller.check_inputs(task, measured, dt, dt, cs)
    out = controller.filter(task, check, measured, dt, cs)
    np.testing.assert_allclose(state.velocity(out), state.velocity(model) + 0.5 * dv,
                               atol=1e-12)
    np.testing.assert_allclose(state.body_rate(out), state.body_rate(model) + 0.5 * dw,
                               atol=1e-12)
    np.testing.assert_allclose(state.position(out), state.position(measured), atol=1e-12)
    np.testing.assert_allclose(state.quaternion(out), state.quaternion(measured),
                               atol=1e-12)
    late = controller.filter(task, controller.check_inputs(task, measured, 2 * dt, 2 * dt,
                                                           cs), measured, 2 * dt, cs)
    np.testing.assert_array_equal(np.asarray(late), np.asarray(measured))


def test_hover_tick_is_ok_and_holds_weight(params, controller, step):
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    for i in range(5):
        command, cs, info = step(task, x, 0.03 * i, cs)
    assert int(info.status) == ControlStatus.OK
    assert int(info.solver_status) != ilqr.ILQRStatus.NONFINITE
    weight = float(params.total_mass * params.gravity)
    assert float(command.thrust) == pytest.approx(weight, rel=0.05)
    assert not np.any(np.asarray(info.contact))
    _assert_safe(params, command)


def test_cold_start_turn_alternates_when_ticks_overrun(params, controller, step):
    """The default solves one of its two cold starts per tick, in turn. The turn is
    counted by the controller state, so ticks that each overrun to two periods (t = 0,
    2 dt, 4 dt, ...: the same start at every tick if taken from round(t / dt)) still
    alternate them, and so does a tick after a bad input."""
    assert len(controller.config.cold_starts) == 2
    assert controller.config.cold_starts_per_tick == 1
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    assert cs.turn.dtype == jnp.int32 and int(cs.turn) == 0
    turns = []
    for i in range(4):
        measured = x.at[0].set(jnp.nan) if i == 2 else x
        _, cs, _ = step(task, measured, 2 * 0.03 * i, cs)
        turns.append(int(cs.turn))
    assert turns == [1, 0, 1, 0]


@pytest.mark.parametrize("case", ["nan", "quaternion", "stale", "reference", "obstacle",
                                  "weights"])
def test_bad_input_gives_the_shifted_plan(params, controller, step, case):
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    _, cs, _ = step(task, x, 0.0, cs)
    state_time = 0.03
    if case == "nan":
        x = state.replace(x, velocity=jnp.array([0.0, jnp.nan, 0.0]))
    elif case == "quaternion":
        x = state.replace(x, quaternion=jnp.array([1.0, 0.2, 0.0, 0.0]))
    elif case == "stale":
        state_time = 0.03 - 2 * controller.config.max_state_age
    elif case == "reference":
        task = dataclasses.replace(task, reference=dataclasses.replace(
            task.reference, positions=np.full_like(task.reference.positions, np.nan)))
    elif case == "obstacle":
        obs = task.obstacles
        task = dataclasses.replace(task, obstacles=dataclasses.replace(
            obs, center=np.asarray(obs.center).copy()))
        task.obstacles.center[0, 1] = np.nan  # an obstacle with a NaN centre
    else:
        task = dataclasses.replace(task, weights=dataclasses.replace(
            task.weights, energy=np.asarray(np.inf)))
    command, cs2, info = step(task, x, 0.03, cs, state_time)
    expected = {"nan": ControlStatus.BAD_STATE, "quaternion": ControlStatus.BAD_STATE,
                "stale": ControlStatus.STALE_STATE,
                "reference": ControlStatus.BAD_REFERENCE,
                "obstacle": ControlStatus.BAD_OBSTACLES,
                "weights": ControlStatus.BAD_TASK}[case]
    assert int(info.status) == expected
    assert ControlStatus.uses_fallback(info.status)
    np.testing.assert_allclose(np.asarray(info.U[0]), np.asarray(cs.U[1]))  # shifted plan
    _assert_safe(params, command)
    assert int(cs2.age) == 1
    assert not np.isfinite(float(info.max_violation))  # never a NaN passed off as a number


def test_persistent_bad_state_ends_in_gentle_descent(params, controller, step):
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    bad = state.replace(x, position=jnp.array([jnp.inf, 0.0, 1.5]))
    for i in range(controller.config.horizon + 2):
        command, cs, info = step(task, bad, 0.03 * i, cs)
        _assert_safe(params, command)
    descent = params.total_mass * (params.gravity - controller.config.fallback_descent)
    assert float(command.thrust) == pytest.approx(float(descent))
    np.testing.assert_allclose(np.asarray(command.vane_angles), 0.0)


def test_unreachable_reference_is_limited(params, controller, step):
    task = _hover_task(params, position=(80.0, -40.0, 30.0))
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    command, cs, info = step(task, x, 0.0, cs)
    assert int(info.status) == ControlStatus.REFERENCE_LIMITED
    _assert_safe(params, command)
    assert np.all(np.isfinite(np.asarray(info.X)))
    # the plan heads for the reference but no further than the governor allows
    moved = np.asarray(state.position(info.X[-1]) - state.position(x))
    assert moved @ np.array([80.0, -40.0, 28.5]) > 0
    assert np.linalg.norm(moved) < controller.config.max_reference_distance


@pytest.mark.parametrize("offset, expected", [((0.2, 0.0), (-0.2, 0.0)),
                                              ((0.0, -0.6), (0.0, 0.3))])
def test_return_reference_heads_back_to_the_hold(params, offset, expected):
    """return_time 1 s: the reference velocity points from the robot to the hold point at
    error / return_time, at most return_speed (0.3 m/s), at every knot; off (0) it is
    the path's own (zero for a hold)."""
    task = _hover_task(params)
    x = state.make_state((offset[0], offset[1], 1.5))
    on = mpc.Controller(mpc.MPCConfig(return_time=1.0, return_speed=0.3))
    data, _ = on.govern_reference(task, x, 0.0)
    v = np.asarray(state.velocity(data.X_ref))
    np.testing.assert_allclose(v[:, :2], np.tile(expected, (v.shape[0], 1)), atol=1e-12)
    np.testing.assert_allclose(v[:, 2], 0.0)
    off, _ = mpc.Controller(mpc.MPCConfig()).govern_reference(task, x, 0.0)
    np.testing.assert_allclose(np.asarray(state.velocity(off.X_ref)), 0.0)


def test_energy_matches_mechanical_energy_in_value_and_derivatives(params):
    """`mpc.energy` (tangent from a reverse-mode gradient) against
    `dynamics.mechanical_energy`: value, forward- and reverse-mode Jacobians in the state,
    the gradient in the parameters and the Hessian, at a tilted, moving, compressed
    state, in float64."""
    x = state.make_state((0.1, -0.2, 1.1), velocity=(0.4, -0.3, 0.8))
    x = x.at[3:7].set(jnp.array([0.96, 0.1, -0.2, 0.15]) / jnp.linalg.norm(
        jnp.array([0.96, 0.1, -0.2, 0.15])))
    x = x.at[7].set(x[7] - 0.03).at[11:14].set(jnp.array([0.5, -1.0, 0.3])).at[14].set(-0.7)

    def plain(x, p=params):
        return dynamics.mechanical_energy(p, *state.split(x))

    def ours(x, p=params):
        return mpc.energy(p, *state.split(x))

    np.testing.assert_allclose(ours(x), plain(x), rtol=1e-15)
    for diff in (jax.jacfwd, jax.jacrev, jax.hessian):
        np.testing.assert_allclose(diff(ours)(x), diff(plain)(x), rtol=1e-11, atol=1e-11)
    g_ours = jax.grad(ours, argnums=1)(x, params)
    g_plain = jax.grad(plain, argnums=1)(x, params)
    for a, b in zip(jax.tree_util.tree_leaves(g_ours), jax.tree_util.tree_leaves(g_plain),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11)


def test_obstacle_on_the_robot_is_reported(params, controller, step):
    task = _hover_task(params, spheres=[((0.0, 0.0, 1.5), 0.5)])
    x = state.make_state((0.0, 0.0, 1.5))
    cs = controller.init(task, x)
    command, cs, info = step(task, x, 0.0, cs)
    assert int(info.status) == ControlStatus.INFEASIBLE
    assert float(info.max_violation) > controller.config.violation_tolerance
    _assert_safe(params, command)


def _primitives(jaxpr):
    """Every primitive name in a jaxpr and its sub-jaxprs (loops, custom rules)."""
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                sub = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr holds a Jaxpr
                if hasattr(sub, "eqns"):
                    names |= _primitives(sub)
    return names


def test_one_compiled_controller_serves_every_scenario(params, controller, step):
    """No mode logic: the controller's program has no branch (`cond`/`switch`) at all,
    and one compiled step serves hop, hover, fly and traverse, whose plans differ in
    contact (hopping plans touchdowns, flight plans none)."""
    from dash_jax import scenarios

    scs = {name: make(params) for name, make in scenarios.SCENARIOS.items()}
    sc = scs["hop"]
    cs = controller.init(sc.task, sc.x0)
    jaxpr = jax.make_jaxpr(controller.step)(sc.task, jnp.asarray(sc.x0), 0.0, cs).jaxpr
    names = _primitives(jaxpr)
    assert "while" in names and "cond" not in names and "switch" not in names
    contacts, programs = {}, []
    for name, sc in scs.items():  # the file's one jitted tick: no compile after the first
        x0 = jnp.asarray(sc.x0)
        cs = controller.init(sc.task, x0)
        for i in range(3):
            _, cs, info = step(sc.task, x0, 0.03 * i, cs)
            programs.append(step.programs())
        contacts[name] = np.asarray(info.contact)
    assert programs == [programs[0]] * len(programs), programs
    assert contacts["hop"].any() and contacts["traverse"].any()
    assert not contacts["fly"].any()


def test_delay_compensation_predicts_with_the_sent_commands(params):
    """`predict` takes a 37.5 ms old state (state age 30 ms plus the latency estimate) to
    when the command acts, with the command sent before the last one until the last one
    starts acting and the last one after: close to a fine integration of the same
    piecewise-constant commands, far closer than the measured state itself. Off, or on an
    unusable state, it returns the state unchanged."""
    from dash_jax import contact

    controller = mpc.Controller(mpc.MPCConfig(actuation_latency=0.0075))
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.5), quat.from_axis_angle(jnp.array([1.0, 0, 0]), 0.1),
                         0.0, (0.3, -0.2, 0.5), (0.5, 0.2, 0.0), 0.0)
    hover = float(params.total_mass * params.gravity)
    u_old = jnp.array([hover + 5.0, 0.1, 0.0, -0.1, 0.0])
    u_new = jnp.array([hover - 5.0, 0.0, 0.1, 0.0, -0.1])
    cs = controller.init(task, x)._replace(t=jnp.asarray(0.0), sent=jnp.stack([u_new, u_old]))
    t, state_time = 0.03, 0.0
    latency = controller.config.actuation_latency
    check = controller.check_inputs(task, x, t, state_time, cs)
    y, t_plan = controller.predict(task, check, t, state_time, cs)
    assert float(t_plan) == pytest.approx(t + latency)

    fine = jax.jit(lambda x, u, dt: contact.actuated_step(
        params, x, u, dt, task.terrain, controller.config.contact)[0])
    ref = x
    for u, span, n in ((u_old, latency, 15), (u_new, t + latency - latency, 60)):
        for _ in range(n):
            ref = fine(ref, u, span / n)
    # the rigid body's error (the leg, held at its stop by the spring, is not compared)
    body = state.tangent(position=1.0, rotation=1.0, velocity=1.0, body_rate=1.0)
    err_pred = float(jnp.linalg.norm(body * state.difference(y, ref)))
    err_none = float(jnp.linalg.norm(body * state.difference(x, ref)))
    assert err_pred < 0.2 * err_none, (err_pred, err_none)
    assert float(jnp.linalg.norm(state.position(y) - state.position(ref))) < 2e-3

    off = mpc.Controller(dataclasses.replace(controller.config, compensate_delay=False))
    y_off, t_off = off.predict(task, check, t, state_time, cs)
    np.testing.assert_array_equal(y_off, x)
    assert float(t_off) == t
    bad = controller.check_inputs(task, x.at[0].set(jnp.nan), t, state_time, cs)
    y_bad, t_bad = controller.predict(task, bad, t, state_time, cs)
    np.testing.assert_array_equal(y_bad, cs.X[1])
    assert float(t_bad) == t


def test_best_start_keeps_the_cheapest_feasible_solution():
    """Among several starts' solutions: the cheapest within the violation tolerance of
    every keep-out radius, the warm start's (first) cost discounted by the margin;
    non-finite ones never; where none is feasible, the least violating finite one."""
    controller = mpc.Controller(mpc.MPCConfig(cold_starts=(1.0, 0.5), cold_start_margin=0.0,
                                              cold_start_clearance=0.0))
    margin, tol = controller.config.keep_out_margin, controller.config.violation_tolerance
    ok, bad = ilqr.ILQRStatus.CONVERGED, ilqr.ILQRStatus.NONFINITE

    def sols(cost, violation, status):
        n = len(cost)
        z = jnp.zeros(n)
        return ilqr.ILQRSolution(z, z, z, z, jnp.asarray(cost, float),
                                 jnp.asarray(status), z, margin + jnp.asarray(violation), z,
                                 z, z, z)

    def pick(*a, controller=controller):
        return int(controller.best_start(sols(*a)))

    assert pick([5.0, 3.0, 1.0], [0.0, 0.0, tol + 0.01], [ok, ok, ok]) == 1
    assert pick([5.0, 3.0, 1.0], [0.0, 0.0, 0.5 * tol], [ok, ok, ok]) == 2
    assert pick([5.0, np.nan, 3.5], [0.0, 0.0, 0.0], [ok, bad, ok]) == 2
    sticky = mpc.Controller(mpc.MPCConfig(cold_starts=(1.0, 0.5),  # default margin
                                          cold_start_clearance=0.0))
    warm = 500.0 - sticky.config.cold_start_margin  # the warm start's score
    assert pick([500.0, warm + 0.01, 900.0], [0.0] * 3, [ok] * 3, controller=sticky) == 0
    assert pick([500.0, warm - 0.01, 900.0], [0.0] * 3, [ok] * 3, controller=sticky) == 1
    assert pick([1.0, 2.0, 3.0], [0.3, 0.1, 0.2], [ok, ok, ok]) == 1
    assert pick([1.0, 2.0, 3.0], [0.3, 0.1, 0.2], [ok, bad, ok]) == 2
    # cold_start_clearance c: a cold start must keep c of the margin (violation measured
    # against the true radius plus c), the warm start is judged by the true radius
    c = 0.05
    strict = mpc.Controller(mpc.MPCConfig(cold_starts=(1.0, 0.5), cold_start_margin=0.0,
                                          cold_start_clearance=c))
    inside = tol - c + 0.005  # this deep into the true radius: too deep for a cold start
    assert pick([5.0, 3.0, 1.0], [0.0, 0.0, inside], [ok] * 3) == 2
    assert pick([5.0, 3.0, 1.0], [0.0, -c, inside], [ok] * 3, controller=strict) == 1
    assert pick([5.0, 3.0, 1.0], [0.0, -c, inside - 0.01], [ok] * 3, controller=strict) == 2
    assert pick([5.0, 3.0, 1.0], [tol, 0.0, inside], [ok] * 3, controller=strict) == 0


# The short-horizon controller of the vane-margin and thrust-floor tests (one start, 20 ms
# of latency to predict over, vanes unmargined).
SHORT = mpc.MPCConfig(horizon=6, cold_starts=(), actuation_latency=0.02, vane_margin=1.0)


class TestShortController:
    """The vane-margin and thrust-floor tests share one jitted tick (the controller is
    static; the task, state and controller state traced), so the controller both use
    compiles once. Its programs are freed when the class is done: each holds thousands of
    memory maps (conftest's `_free_compiled_programs`), and the file's later tests
    compile their own."""

    @pytest.fixture(scope="class")
    def tick(self):
        tick = jax.jit(lambda c, task, x, cs: c.step(task, x, 0.0, cs), static_argnums=0)
        yield tick
        tick.clear_cache()

    def test_vane_margin_plans_with_weaker_vanes(self, params, tick):
        """`vane_margin` f: a tick on the task is the tick of the unmargined controller on
        the task whose c4 is f times as large (the plan, the prediction and the cold state
        use that model), and it differs from the unmargined tick on the task itself (`SHORT`,
        a tilted and turning state).
        The tick's time is a Python float, fixed at trace time: the state is fresh (the
        freshness check once read `~True`, -2, as stale)."""
        task = _hover_task(params)
        weak = dataclasses.replace(task, params=dataclasses.replace(params, c4=params.c4 * 0.8))
        margined = mpc.Controller(dataclasses.replace(SHORT, vane_margin=0.8))
        plain = mpc.Controller(SHORT)
        assert plain.planning_task(task) is task
        assert float(margined.planning_task(task).params.c4) == pytest.approx(0.8 * params.c4)
        x = state.make_state((0.0, 0.0, 1.2), quat.from_axis_angle(jnp.array([1.0, 0, 0]), 0.03),
                             0.0, (0.1, -0.05, 0.0), (0.1, 0.0, 0.0), 0.0)
        a = tick(margined, task, x, margined.init(task, x))
        b = tick(plain, weak, x, plain.init(weak, x))
        c = tick(plain, task, x, plain.init(task, x))
        for leaf_a, leaf_b in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b),
                                  strict=True):
            np.testing.assert_allclose(np.asarray(leaf_a), np.asarray(leaf_b), atol=1e-12)
        vanes_a, vanes_c = np.asarray(a[2].U[:, 1:]), np.asarray(c[2].U[:, 1:])
        assert np.max(np.abs(vanes_a - vanes_c)) > 1e-3
        assert int(a[2].status) == ControlStatus.OK

    def test_thrust_floor_bounds_the_plans_thrust(self, params, tick):
        """`thrust_floor` F: the plans' thrust bound is max(T_min, min(F, T_max)) and the
        vanes' bounds are unchanged; above its hover target and rising, the unfloored plan
        asks for less thrust than F at some knot, the floored plan and its command for at
        least F at every knot (`SHORT`: the vanes unmargined, 20 ms of latency predicted
        over, so the vane-margin test's compiled tick serves the unfloored plan). A negative
        floor is refused."""
        lower0, upper0 = actuation.control_bounds(params)
        for floor, want in ((0.0, float(params.thrust_min)), (6.0, 6.0),
                            (1e3, float(params.thrust_max))):
            c = mpc.Controller(mpc.MPCConfig(thrust_floor=floor))
            lower, upper = c.plan_bounds(params)
            assert float(lower[0]) == pytest.approx(want)
            np.testing.assert_array_equal(np.asarray(lower[1:]), np.asarray(lower0[1:]))
            np.testing.assert_array_equal(np.asarray(upper), np.asarray(upper0))
        with pytest.raises(ValueError, match="thrust_floor"):
            mpc.MPCConfig(thrust_floor=-1.0)
        task = _hover_task(params)
        x = state.make_state((0.0, 0.0, 1.8), quat.from_axis_angle(jnp.array([1.0, 0, 0]), 0.02),
                             0.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 0.0)
        floored = mpc.Controller(dataclasses.replace(SHORT, thrust_floor=8.0))
        plain = mpc.Controller(SHORT)  # the vane-margin test's, compiled once
        cmd_f, _, info_f = tick(floored, task, x, floored.init(task, x))
        _, _, info_p = tick(plain, task, x, plain.init(task, x))
        assert float(np.min(np.asarray(info_p.U[:, 0]))) < 8.0 - 1.0
        assert float(np.min(np.asarray(info_f.U[:, 0]))) >= 8.0 - 1e-9
        assert float(cmd_f.thrust) >= 8.0 - 1e-9
        assert int(info_f.status) == ControlStatus.OK


def _far_warm_start(params):
    """(config (horizon 6), task, x, controller state, jitted solve(controller, x,
    cs)): a tilted, moving robot whose warm plan is far from hover (idle thrust, vanes
    at their stops), so that the starts find different plans."""
    config = mpc.MPCConfig(horizon=6)
    task = _hover_task(params)
    x = state.make_state((0.0, 0.0, 1.2), quat.from_axis_angle(jnp.array([0.0, 1, 0]), 0.1),
                         0.0, (0.4, 0.0, -0.5), (0.0, 0.5, 0.0), 0.0)
    cs = mpc.Controller(config).init(task, x)
    vmax = float(params.vane_angle_max)
    cs = cs._replace(U=jnp.tile(jnp.array([float(params.thrust_min), vmax, vmax, -vmax, vmax]),
                                (config.horizon, 1)))
    data = mpc.Controller(config).problem_data(task, 0.0)
    solve = jax.jit(lambda c, x, cs: c.solve(x, data, cs), static_argnums=0)
    return config, task, x, cs, solve


def test_cold_starts_solve_side_by_side_and_keep_the_cheapest(params):
    """With `cold_starts`, the tick's solution is the cheapest of the warm start's
    (its cost discounted by the margin) and each cold start's solution, each equal to
    its own solve (short horizon); with `cold_starts_per_tick`, of the warm start's and
    the cold starts of that tick."""
    config, task, x, cs, solve = _far_warm_start(params)
    single = mpc.Controller(dataclasses.replace(config, cold_starts=()))
    multi = mpc.Controller(dataclasses.replace(config, cold_starts=(1.0, 0.3),
                                               cold_start_margin=0.0, cold_starts_per_tick=0))
    warm = solve(single, x, cs)
    best = solve(multi, x, cs)
    weight = params.total_mass * params.gravity
    costs = [float(warm.cost)]
    for f in (1.0, 0.3):
        U = single.constant_thrust_controls(params, f * weight, x.dtype)
        costs.append(float(solve(single, x, cs._replace(U=U)).cost))
    discounted = [costs[0] - multi.config.cold_start_margin] + costs[1:]
    assert float(best.cost) == pytest.approx(costs[int(np.argmin(discounted))], rel=1e-6)
    assert float(best.cost) < float(warm.cost), costs  # a cold start won here
    assert len(set(np.round(costs, 6))) == 3  # the starts found different plans
    # cold_starts_per_tick 1: the tick with ControllerState.turn i solves the warm
    # start and cold start i alone, so its cost is the cheaper of those two; the turn
    # advances mod 2 on each tick
    turns = mpc.Controller(dataclasses.replace(multi.config, cold_starts_per_tick=1))
    turn, seen = cs.turn, []
    for _ in range(5):
        seen.append(float(turns.start_thrusts(turn)[0]))
        turn = turns.next_turn(turn)
        assert turn.dtype == jnp.int32 and 0 <= int(turn) < 2
    assert seen == [1.0, 0.3, 1.0, 0.3, 1.0]
    np.testing.assert_array_equal(multi.start_thrusts(1), [1.0, 0.3])
    assert int(multi.next_turn(jnp.int32(1))) == 0  # every start every tick: no turn
    # as many per tick as there are starts, or more: all of them, and none where none
    many = mpc.Controller(dataclasses.replace(multi.config, cold_starts_per_tick=5))
    np.testing.assert_array_equal(many.start_thrusts(1), [1.0, 0.3])
    assert mpc.MPCConfig(cold_starts=()).cold_starts_per_tick == 1  # the default serves it
    by_turn = [float(solve(turns, x, cs._replace(turn=jnp.int32(k))).cost) for k in range(2)]
    for k in range(2):  # vmapped and single solves differ by 7e-7
        assert by_turn[k] == pytest.approx(min(costs[0], costs[1 + k]), rel=1e-7)
    # which start a turn solved: the two turns' answers differ (by 6e-3 of 8951 here)
    # by more than the check's tolerance (rel 1e-7, 9e-4), so a turn that solved the
    # other cold start would fail it
    assert abs(min(costs[0], costs[1]) - min(costs[0], costs[2])) > 3e-7 * max(costs), costs
