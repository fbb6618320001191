"""Closed-loop scenarios, shortened: behaviour (hops, tilt, tracking, effort), never time.

One controller and one compiled tick serve every scenario (same shapes), so the suite
compiles the closed loop once.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import actuation, metrics, mpc, plants, quat, scenarios, sim, state
from dash_jax import task as task_lib


@pytest.fixture(scope="module")
def loop():
    controller = mpc.Controller(mpc.MPCConfig())
    config = sim.SimConfig()
    return controller, config, jax.jit(sim.make_tick(controller, config))


@pytest.fixture(scope="module")
def runs(params, loop):
    """Shortened scenarios, run once: {name: (scenario, result, summary)}."""
    controller, config, tick = loop
    out = {}
    for name, duration in (("hop", 4.0), ("hover", 4.0), ("fly", 8.0)):
        sc = scenarios.SCENARIOS[name](params, duration=duration)
        res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration, config,
                           tick_fn=tick)
        out[name] = (sc, res, metrics.summarize(res))
    return out


def test_hop_in_place(runs):
    """10 s must give >= 15 hops; 4 s, >= 6. Upright and on the spot."""
    _, res, s = runs["hop"]
    assert s["hops"] >= 6
    assert s["max_tilt_deg"] < 20.0
    assert s["horizontal_drift_m"] < 0.2
    assert 0.1 < s["stance_fraction"] < 0.6
    assert set(s["controller_status"]) == {"OK"}
    # lift-off comes from the optimisation: the thrust drops to T_min in flight
    assert np.mean(res.thrust[res.mode == 0] < res.thrust_min + 0.5) > 0.3


def test_hover_holds_position(runs):
    _, _, s = runs["hover"]
    assert s["steady_position_error_m"] < 0.02
    assert s["hops"] == 0 and s["max_tilt_deg"] < 5.0


def test_fly_tracks_velocity(runs):
    _, _, s = runs["fly"]
    assert s["steady_velocity_rms_mps"] < 0.05
    assert s["max_tilt_deg"] < 20.0


def test_hopping_costs_less_than_a_quarter_of_hovering(runs):
    """The paper: hopping injects 26.78 % of the hovering effort. Same duration, both
    from standing."""
    ratio = runs["hop"][2]["injected_effort_Ns"] / runs["hover"][2]["injected_effort_Ns"]
    assert ratio <= 0.2678


def test_push_noise_and_latency_are_survived(params, loop):
    """Hover with measurement noise, 5 ms of actuation latency and a 0.5 m/s push at
    1 s: back within 5 cm 4 s later, upright, with a finite command throughout. The
    loop conditions are traced: the shared compiled tick serves them."""
    controller, config, tick = loop
    cond = dataclasses.replace(config.conditions(), actuation_latency=np.asarray(0.005),
                               noise=np.array([0.002, 0.002, 0.01, 0.01, 0.0]))
    sc = scenarios.hover(params, duration=5.0)
    z = scenarios.CRUISE_HEIGHT
    pl = plants.plant(params, sc.plant.terrain, [(1.0, (0.5, 0.0, 0.0))])
    res = sim.simulate(controller, sc.task, pl, state.make_state((0.0, 0.0, z)),
                       5.0, config, tick_fn=tick, conditions=cond)
    s = metrics.summarize(res)
    pushed = res.t > 1.0
    assert np.max(state.velocity(res.X[pushed])[:, 0]) > 0.4  # the push happened
    assert np.linalg.norm(state.position(res.X[-1]) - [0.0, 0.0, z]) < 0.05
    assert s["max_tilt_deg"] < 20.0
    assert np.all(np.isfinite(res.thrust))


def test_result_files_round_trip(runs, tmp_path):
    _, res, s = runs["hop"]
    res.save(str(tmp_path / "hop.npz"), str(tmp_path / "hop.json"))
    back = sim.SimResult.load(str(tmp_path / "hop.npz"))
    np.testing.assert_array_equal(back.X, res.X)
    assert metrics.summarize(back)["hops"] == s["hops"]
    assert (tmp_path / "hop.json").read_text().count("injected_effort_Ns") == 1


def test_plant_failure_reaches_the_summary(params, loop):
    """A NaN pushed into the plant's state makes its steps fail (BAD_INPUT); the result
    keeps each step's status, the summary counts them, and the controller answers the
    NaN measurement with its fallback, never a NaN command."""
    controller, config, tick = loop
    sc = scenarios.hover(params, duration=0.6)
    pl = plants.plant(params, sc.plant.terrain, [(0.3, (np.nan, 0.0, 0.0))])
    res = sim.simulate(controller, sc.task, pl, sc.x0, sc.duration, config, tick_fn=tick)
    s = metrics.summarize(res)
    assert res.step_status.shape == res.mode.shape
    assert s["plant_failures"] > 0 and "BAD_INPUT" in s["plant_step_status"]
    assert np.all(res.step_status[res.t < 0.3] == 0)
    assert s["controller_status"].get("BAD_STATE", 0) > 0
    assert np.all(np.isfinite(res.thrust)) and np.all(np.isfinite(res.vanes))


def test_bad_loop_settings_rejected(params, loop):
    with pytest.raises(ValueError, match="plant_dt"):
        sim.SimConfig(plant_dt=0.007).substeps(0.03)
    with pytest.raises(ValueError, match="noise"):
        sim.SimConfig(noise=(0.0,) * 4)
    with pytest.raises(ValueError, match="state_delay"):
        sim.SimConfig(state_delay=0.2)
    controller, config, tick = loop
    sc = scenarios.hover(params, duration=0.03)
    late = dataclasses.replace(config.conditions(), actuation_latency=np.asarray(0.05))
    with pytest.raises(ValueError, match="actuation_latency"):
        sim.simulate(controller, sc.task, sc.plant, sc.x0, 0.03, config, tick_fn=tick,
                     conditions=late)


def _short_run(params, loop, cond, duration=0.3, x0=None, name="hover"):
    controller, config, tick = loop
    sc = scenarios.SCENARIOS[name](params, duration=duration)
    x0 = sc.x0 if x0 is None else x0
    return sim.simulate(controller, sc.task, sc.plant, x0, duration, config,
                        tick_fn=tick, conditions=cond)


def test_actuation_latency_holds_the_previous_command(params, loop):
    """With 10 ms (two plant steps) of latency the first two steps of every tick apply
    the previous tick's thrust; without it each tick's thrust is constant over the
    tick (zero-order hold, instant rotors)."""
    _, config, _ = loop
    n = 6
    res0 = _short_run(params, loop, config.conditions())
    T0 = res0.thrust.reshape(-1, n)
    np.testing.assert_array_equal(T0, np.repeat(T0[:, :1], n, axis=1))
    cond = dataclasses.replace(config.conditions(), actuation_latency=np.asarray(0.01))
    T = _short_run(params, loop, cond).thrust.reshape(-1, n)
    np.testing.assert_array_equal(T[1:, 0], T[:-1, -1])
    np.testing.assert_array_equal(T[1:, 1], T[:-1, -1])
    assert np.any(T[1:, 2] != T[1:, 1])  # the new command arrives at the third step


def test_state_history_feeds_the_delay(params, loop):
    """The carry's history holds the last plant states, newest first, at plant steps;
    the tick reads the state `state_delay` old from it."""
    controller, config, tick = loop
    sc = scenarios.hover(params)
    cond = jax.tree.map(jnp.asarray, config.conditions())
    carry = sim.initial_carry(controller, config, sc.task, sc.plant, sc.x0)
    assert carry.history.shape == (config.delay_steps() + 1, state.NX)
    logs = []
    for i in range(3):
        carry, log = tick(sc.plant, sc.task, cond, carry, 0.03 * i)
        logs.append(np.asarray(log.X))
    X = np.concatenate(logs)
    np.testing.assert_array_equal(np.asarray(carry.history),
                                  X[::-1][:config.delay_steps() + 1])
    assert config.delay_steps() == 10  # 50 ms at 5 ms


def test_noise_has_the_requested_levels():
    """Each channel's measurement error has the standard deviation asked for."""
    sigma = np.array([0.001, 0.01, 0.02, 0.03, 0.002])
    x = state.make_state((0.0, 0.0, 1.0))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    Y = jax.vmap(lambda k: sim.measure(x, k, sigma))(keys)
    D = np.asarray(jax.vmap(lambda y: state.difference(y, x))(Y))
    std = D.std(axis=0)
    expected = state.tangent(position=sigma[0], rotation=sigma[1], velocity=sigma[2],
                             body_rate=sigma[3], leg=sigma[4])
    np.testing.assert_allclose(std, expected, rtol=0.06)


def test_attitude_filter_feeds_the_attitude_loop_and_the_mpc(params):
    """With `SimConfig.attitude_filter` on, the attitude loop reads the flight
    controller's estimate: at a fixed state measured with 0.5 degree of attitude noise
    the estimate's error is under a fifth of it (the measurement's own without the
    filter); the MPC's state takes its attitude from the estimates' history, at the
    state delay's row, and its other parts from the measured state."""
    sc = scenarios.hover(params)
    sigma = np.radians(0.5)
    noise = np.array([0.0, sigma, 0.0, 0.0, 0.0])
    cond = sim.Conditions(np.asarray(0.0), np.asarray(0.01), noise, np.asarray(0.0),
                          np.asarray(np.inf))
    weight = float(params.total_mass * params.gravity)
    cmd = mpc.Command(jnp.asarray(weight), jnp.zeros(4), jnp.zeros(2), jnp.zeros(2),
                      jnp.array([1.0, 0, 0, 0]), jnp.zeros(3))
    x = state.make_state((0.0, 0.0, 1.0), quaternion=quat.from_axis_angle(
        jnp.array([1.0, 1.0, 0.0]), 0.1))

    def errors(tau):
        config = sim.SimConfig(attitude_filter=tau)
        step = jax.jit(lambda act, key: sim.actuate_measured(sc.task, sc.plant, cond, act,
                                                             cmd, x, key, config))
        act = sim.Actuators(jnp.asarray(0.0), jnp.zeros(4), jnp.asarray(0.0), None,
                            state.quaternion(x))
        key, out = jax.random.PRNGKey(1), []
        for _ in range(400):
            _, act, key = step(act, key)
            out.append(np.asarray(quat.difference(act.attitude_prior, state.quaternion(x))))
        return np.sqrt(np.mean(np.square(out[100:])))

    assert errors(0.0) == 0.0  # no filter: the prior is never used, never moved
    assert errors(0.2) < 0.2 * sigma

    config = sim.SimConfig(attitude_filter=0.2)
    history = jnp.stack([state.replace(x, position=jnp.array([0.0, 0.0, z]))
                         for z in (1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0)])
    attitudes = jnp.stack([quat.from_axis_angle(jnp.array([0.0, 0.0, 1.0]), a)
                           for a in np.linspace(0.0, 0.5, history.shape[0])])
    y, age = sim.observe(config, cond, history, attitudes, jax.random.PRNGKey(2))
    assert float(age) == pytest.approx(0.01)
    np.testing.assert_allclose(y[:3], history[2, :3], atol=1e-12)
    np.testing.assert_allclose(state.quaternion(y), attitudes[2], atol=1e-12)
    y0, _ = sim.observe(sim.SimConfig(), cond, history, attitudes, jax.random.PRNGKey(2))
    rot = quat.difference(state.quaternion(y0), state.quaternion(history[2]))
    assert 0.0 < float(np.linalg.norm(rot)) < 5 * sigma


def test_actuators_lag_and_slew_with_the_plants_coefficients(params):
    """Rotors follow the commanded speed with the first-order lag, the thrust is the
    plant's (c1, c2), and the vanes move at most servo_rate dt per step; the speed
    command and the attitude loop use the controller's parameters."""
    config = sim.SimConfig(inner_loop=False)
    plant_params = dataclasses.replace(params, c1=params.c1 * 1.1, c2=params.c2 * 1.1)
    pl = plants.plant(plant_params, scenarios.hover(params).plant.terrain)
    task = scenarios.hover(params).task
    cond = sim.Conditions(np.asarray(0.0), np.asarray(0.0), np.zeros(5), np.asarray(0.03),
                          np.asarray(10.0))
    weight = float(params.total_mass * params.gravity)
    cmd = mpc.Command(jnp.asarray(weight), jnp.full(4, 0.2), jnp.zeros(2), jnp.zeros(2),
                      jnp.array([1.0, 0, 0, 0]), jnp.zeros(3))
    act = sim.Actuators(jnp.asarray(0.0), jnp.zeros(4), jnp.asarray(0.0))
    target = float(np.sqrt(weight / params.thrust_coefficient))
    speeds, vanes = [], []
    for _ in range(12):
        u, act = sim.actuate(task, pl, cond, act, cmd, state.make_state(), config)
        speeds.append(float(act.motor_speed))
        vanes.append(np.asarray(act.vanes))
    t = 0.005 * np.arange(1, 13)
    np.testing.assert_allclose(speeds, target * (1 - np.exp(-t / 0.03)), rtol=1e-12)
    assert float(u[0]) == pytest.approx(1.1 * float(params.thrust_coefficient)
                                        * speeds[-1] ** 2, rel=1e-12)
    np.testing.assert_allclose(np.stack(vanes)[:3, 0], [0.05, 0.1, 0.15], atol=1e-12)
    np.testing.assert_allclose(vanes[-1], 0.2, atol=1e-12)


def test_rotor_lead_reaches_the_target_speed_sooner_and_stays_in_range(params):
    """With the inner loop's rotor model equal to the plant's lag, the rotors reach the
    commanded speed as fast as their range allows (saturated command, then the target
    exactly), never beyond the speeds of [T_min, T_max]; without it (rotor_lead 0) they
    take the first-order lag's time. A model 30 % off still settles on the target."""
    sc = scenarios.hover(params)
    task, pl = sc.task, sc.plant
    weight = float(params.total_mass * params.gravity)
    target = float(np.sqrt(weight / params.thrust_coefficient))
    top = float(actuation.motor_speed_for_thrust(params, params.thrust_max))
    start = float(actuation.motor_speed_for_thrust(params, params.thrust_min))
    cmd = mpc.Command(jnp.asarray(weight), jnp.zeros(4), jnp.zeros(2), jnp.zeros(2),
                      jnp.array([1.0, 0, 0, 0]), jnp.zeros(3))

    def speeds(lead, plant_tau, steps=40):
        config = sim.SimConfig(inner_loop=False, rotor_lead=lead)
        cond = sim.Conditions(np.asarray(0.0), np.asarray(0.0), np.zeros(5),
                              np.asarray(plant_tau), np.asarray(np.inf))
        act = sim.Actuators(jnp.asarray(start), jnp.zeros(4), jnp.asarray(start))
        out = []
        for _ in range(steps):
            _, act = sim.actuate(task, pl, cond, act, cmd, state.make_state(), config)
            out.append(float(act.motor_speed))
        return np.array(out)

    plain, led = speeds(0.0, 0.03), speeds(0.03, 0.03)
    assert np.all(led <= top + 1e-9) and np.all(led >= start - 1e-9)
    reach = 0.98 * (target - start) + start
    assert np.argmax(led >= reach) < 0.5 * np.argmax(plain >= reach)
    np.testing.assert_allclose(led[-5:], target, rtol=1e-9)
    off = speeds(0.03 * 0.7, 0.03, steps=120)
    np.testing.assert_allclose(off[-1], target, rtol=1e-3)
    with pytest.raises(ValueError, match="rotor_lead"):
        sim.SimConfig(rotor_lead=-0.01)


def test_a_tipped_over_run_fails_its_checks(params, loop):
    """Started 70 degrees over next to the ground, the robot falls: the run is a crash
    (tilt, or the duct touches the ground) and fails its scenario's checks."""
    controller, config, tick = loop
    sc = scenarios.hop(params, duration=0.6)
    tipped = state.replace(jnp.asarray(sc.x0), quaternion=quat.from_axis_angle(
        jnp.array([1.0, 0.0, 0.0]), np.radians(70.0)))
    res = _short_run(params, loop, config.conditions(), 0.6, np.asarray(tipped), "hop")
    s = scenarios.evaluate("hop", res, sc)
    assert s["crashed"] and s["crash_reason"] in ("tilt", "body contact")
    checks = s["checks"]
    assert not checks["no crash"]["passed"]
    assert not all(c["passed"] for c in checks.values())


def test_traverse_hops_flies_over_and_hops_again(params, loop):
    """The README's first command, shortened to 11 s: hops up to the strip, flies over
    it without a foothold inside the keep-out, hops again after it."""
    controller, config, tick = loop
    sc = scenarios.traverse(params, duration=11.0)
    res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration, config,
                       tick_fn=tick)
    s = scenarios.evaluate("traverse", res, sc)
    checks = s["checks"]
    assert all(c["passed"] for c in checks.values()), checks
    assert s["speed_windows"] >= 2
    assert s["max_tilt_deg"] < 20.0


@pytest.mark.parametrize("length", [0.3, 1.0, 2.5])
def test_strip_keep_out_covers_the_strip_and_stays_low(params, length):
    """Every foothold on the strip, and on the ground within 5 cm of it, lies inside the
    keep-out; it rises no more than 0.1 m above the ground, so the robot can pass at its
    hopping apex; one slot serves a strip of any length."""
    sc = scenarios.traverse(params, strip_length=length)
    obs = sc.task.obstacles
    box_c = np.asarray(sc.task.terrain.box_center)[0]
    box_h = np.asarray(sc.task.terrain.box_half_size)[0]
    xs = np.linspace(-box_h[0] - 0.05, box_h[0] + 0.05, 41) + box_c[0]
    ys = np.linspace(-box_h[1] - 0.05, box_h[1] + 0.05, 61)
    x = state.make_state()
    for z, pad in ((2 * box_h[2], 0.0), (0.0, 0.05)):
        X, Y = np.meshgrid(xs, ys)
        on = (np.abs(X - box_c[0]) <= box_h[0] + pad) & (np.abs(Y) <= box_h[1] + pad)
        for p in np.stack([X[on], Y[on], np.full(on.sum(), z)], axis=1)[::7]:
            g = np.asarray(task_lib.keep_out(params, obs, state.replace(x, position=p)))
            assert g[0] > 0, (p, g)  # the body origin placed at the foothold is inside
    top = state.replace(x, position=(box_c[0], 0.0, 0.1 + 1e-3))
    assert np.asarray(task_lib.keep_out(params, obs, top))[0] < 0
    assert int(np.sum(np.asarray(obs.active))) == 1
    assert obs.radius.shape == (scenarios.OBSTACLE_SLOTS,)
