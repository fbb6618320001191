import dataclasses

import numpy as np
import pytest

from dash_jax import sysid


def test_recovers_coefficients_from_noisy_stand_data(params, tmp_path):
    truth = dataclasses.replace(params, c1=9.1e-6, c2=6.4e-6, c3=1.5e-7, c4=48.0)
    logs = sysid.synthetic_stand_data(truth, seed=3, n=150, noise=0.03)
    paths = []
    for name, cols, data in zip(("thrust", "yaw", "vane"),
                                (sysid.THRUST_COLUMNS, sysid.YAW_COLUMNS, sysid.VANE_COLUMNS),
                                logs, strict=True):
        path = str(tmp_path / f"{name}.csv")
        sysid.save_log(path, cols, data)
        paths.append(path)
    # start from the default coefficients, not the truth
    estimated, fits = sysid.identify(params, *paths)
    for name in ("c1", "c2", "c3", "c4"):
        rel = abs(float(getattr(estimated, name)) / float(getattr(truth, name)) - 1)
        assert rel < 0.02, (name, rel)
    for fit in fits:
        assert fit.r_squared > 0.99 and fit.n_samples == 150
    # the residual is the injected noise level (3 % of the signal RMS), not the fit error
    rms_thrust = np.sqrt(np.mean(logs[0][:, 2] ** 2))
    assert 0.02 < fits[0].residual_rms / rms_thrust < 0.04


def test_equal_speed_runs_cannot_separate_c1_c2():
    w = np.linspace(500, 1800, 20)
    data = np.column_stack([w, w, 1.5e-5 * w**2])
    with pytest.raises(ValueError, match="unequal motor speeds"):
        sysid.fit_thrust(data)


def test_csv_errors(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("speed_upper,thrust\n1,2\n")
    with pytest.raises(ValueError, match="missing columns"):
        sysid.load_log(str(path), sysid.THRUST_COLUMNS)
    path.write_text("speed_upper,speed_lower,thrust\n1,nan,2\n")
    with pytest.raises(ValueError, match="non-finite"):
        sysid.load_log(str(path), sysid.THRUST_COLUMNS)


# ---- trajectory identification ------------------------------------------------------
SLIDE_FRICTION = 0.35  # the test floor: slippery enough that the first touchdown slides


@pytest.fixture(scope="module")
def bounce_log(params):
    """1.5 s of a robot dropped 0.25 m with 1 m/s forward speed onto a slippery floor
    (friction 0.35: its first touchdown slides, v_t / v_n = 0.45), its rotors commanded
    between 0.6 and 1.1 times the weight in 0.15 s phases, logged with motion-capture and
    IMU noise (`sysid.LOG_NOISE`). The robot is 10 % heavier than the model, its spring
    20 % softer, its c1, c2 5 % weaker and its rotors lag 40 ms (nominal 30 ms)."""
    import jax
    import jax.numpy as jnp

    from dash_jax import actuation, contact, dynamics, state, terrain

    truth = dataclasses.replace(
        sysid.apply_parameters(params, ("mass_scale", "spring_stiffness", "thrust_scale"),
                               np.log([1.10, 0.80, 0.95])), friction=SLIDE_FRICTION)
    tau, dt, n = 0.04, 0.005, 300
    weight = float(params.total_mass * params.gravity)
    k = np.arange(n)
    command = np.sqrt(np.where((k * dt // 0.15) % 2 == 0, 0.6, 1.1) * weight
                      / float(params.thrust_coefficient))
    thrust = np.asarray(sysid.rotor_thrust(truth, jnp.asarray(command), tau, dt))
    U = np.column_stack([thrust, np.zeros((n, 4))])
    ground = terrain.flat(0.0)
    x0 = state.make_state((0.0, 0.0, float(dynamics.standing_height(truth)) + 0.25),
                          velocity=(1.0, 0.0, 0.0))

    wrenches = jax.vmap(lambda u: actuation.control_wrench(truth, u))(jnp.asarray(U))
    X = np.asarray(jax.jit(lambda x, w: contact.rollout(truth, x, w, dt, ground)[0])(
        x0, wrenches))
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(X.shape[0], state.NDX)) * state.tangent(**sysid.LOG_NOISE)
    Xn = np.asarray(jax.vmap(state.retract)(jnp.asarray(X), jnp.asarray(noise)))
    # the logged thrust column is the model's inversion, as a robot would log it: the
    # fit must use the speed commands instead
    logged = np.column_stack([np.asarray(actuation.propeller_thrust(
        params, jnp.stack([command, command]))), np.zeros((n, 4))])
    return truth, tau, X, sysid.TrajectoryLog(Xn, logged, dt, ground, command)


def test_rotor_model_is_the_simulators(params):
    """sysid.rotor_thrust steps the rotors as sim.actuate does (first-order lag of the
    speed command, T_p = (c1 + c2) W^2), and sim records the command it sent."""
    import jax.numpy as jnp

    from dash_jax import mpc, scenarios, sim, state

    tau, dt = 0.04, 0.005
    config = sim.SimConfig(plant_dt=dt, inner_loop=False)
    sc = scenarios.hover(params)
    cond = sim.Conditions(np.asarray(0.0), np.asarray(0.0), np.zeros(5), np.asarray(tau),
                          np.asarray(np.inf))
    weight = float(params.total_mass * params.gravity)
    start = float(np.sqrt(0.5 * weight / params.thrust_coefficient))
    act = sim.Actuators(jnp.asarray(start), jnp.zeros(4), jnp.asarray(start))
    commands, produced = [], []
    for ratio in np.linspace(0.5, 1.4, 12):
        cmd = mpc.Command(jnp.asarray(ratio * weight), jnp.zeros(4), jnp.zeros(2),
                          jnp.zeros(2), jnp.array([1.0, 0, 0, 0]), jnp.zeros(3))
        u, act = sim.actuate(sc.task, sc.plant, cond, act, cmd, state.make_state(), config)
        commands.append(float(act.speed_command))
        produced.append(float(u[0]))
    np.testing.assert_allclose(commands[1:], np.sqrt(np.linspace(0.5, 1.4, 12)[1:] * weight
                                                     / float(params.thrust_coefficient)))
    model = np.asarray(sysid.rotor_thrust(params, jnp.asarray([start] + commands), tau,
                                          dt))[1:]
    np.testing.assert_allclose(model, produced, rtol=1e-9)


def test_trajectory_fit_recovers_the_robot(params, bounce_log):
    """Anchored by c1 + c2 from the thrust stand (within 0.5 %, prior 1 %), the fit
    recovers the mass, the spring, the rotor lag and the friction of the slide from a
    1.5 s log, each inside 4 sigma of its reported uncertainty."""
    truth, tau, X, log = bounce_log
    from dash_jax import state

    leg = X[:, state.LEG]
    assert leg.max() > 0.02 and (leg < 1e-9).mean() > 0.2  # stance and flight both logged
    stand = sysid.apply_parameters(params, ("thrust_scale",), np.log([0.95 * 1.005]))
    names = ("mass_scale", "spring_stiffness", "friction", "thrust_scale",
             "motor_time_constant")
    fit = sysid.fit_trajectory(stand, log, names, prior_sigma={"thrust_scale": 0.01})
    assert fit.cost_history[-1] < fit.cost_history[0]
    expected = {"mass_scale": (float(truth.total_mass), 0.02),
                "spring_stiffness": (float(truth.spring_stiffness), 0.05),
                "friction": (SLIDE_FRICTION, 0.10),
                "thrust_scale": (float(truth.thrust_coefficient), 0.03),
                "motor_time_constant": (tau, 0.10)}
    for name, (value, tolerance) in expected.items():
        assert abs(fit.values[name] / value - 1) < tolerance, (name, fit.values[name])
        assert abs(fit.values[name] - value) < 4 * fit.sigma[name], name
    # c1 and c2 keep the stand's ratio
    assert float(fit.params.c1 / fit.params.c2) == pytest.approx(
        float(params.c1 / params.c2))
    # the fitted model predicts the log to its noise level
    assert fit.prediction_rms_after < 1.3 < fit.prediction_rms_before


def test_mass_and_force_scale_are_one_direction(params, bounce_log):
    """Without an anchor, the mass and c1 + c2 are one direction of the problem (every
    force scales with the mass): the fit reports them correlated near +1 and their
    ratio, the thrust per kilogram, is still right."""
    truth, _, _, log = bounce_log
    names = ("mass_scale", "thrust_scale", "spring_stiffness")
    fit = sysid.fit_trajectory(params, log, names, iterations=8)
    assert fit.correlation[0, 1] > 0.9
    per_kg = fit.values["thrust_scale"] / fit.values["mass_scale"]
    assert per_kg == pytest.approx(float(truth.thrust_coefficient / truth.total_mass),
                                   rel=0.03)


def test_parameter_file_round_trip(params, tmp_path, bounce_log):
    from dash_jax import DashParams

    truth = bounce_log[0]
    path = str(tmp_path / "p.json")
    truth.save(path, note="test")
    back = DashParams.load(path)
    assert float(back.total_mass) == pytest.approx(float(truth.total_mass))
    np.testing.assert_allclose(back.body_inertia, truth.body_inertia)
    (tmp_path / "bad.json").write_text('{"params": {"body_mas": 3.0}}')
    with pytest.raises(ValueError, match="unknown DashParams fields"):
        DashParams.load(str(tmp_path / "bad.json"))
    (tmp_path / "neg.json").write_text('{"body_mass": -1.0}')
    with pytest.raises(ValueError, match="body_mass must be positive"):
        DashParams.load(str(tmp_path / "neg.json"))


def test_trajectory_fit_rejects_bad_input(params):
    from dash_jax import terrain

    log = sysid.TrajectoryLog(np.zeros((10, 15)), np.zeros((9, 5)), 0.005, terrain.flat())
    with pytest.raises(ValueError, match="trajectory parameters must be"):
        sysid.fit_trajectory(params, log, ("mass",))
    with pytest.raises(ValueError, match="shorter than one window"):
        sysid.fit_trajectory(params, log, ("mass_scale",), window_steps=20)
    bad = log._replace(U=np.zeros((9, 4)))
    with pytest.raises(ValueError, match=r"X \[T, 15\] and U \[T-1, 5\]"):
        sysid.fit_trajectory(params, bad, ("mass_scale",), window_steps=4)
    with pytest.raises(ValueError, match="needs speed_command"):
        sysid.fit_trajectory(params, log, ("thrust_scale",), window_steps=4)
    with pytest.raises(ValueError, match="solver must be"):
        sysid.fit_trajectory(params, log, ("mass_scale",), window_steps=4, solver="adam")
    with pytest.raises(ValueError, match="prior_sigma"):
        sysid.fit_trajectory(params, log, ("mass_scale",), window_steps=4,
                             prior_sigma={"friction": 0.1})


def test_identify_command_writes_a_parameter_file_the_commands_load(params, tmp_path,
                                                                    bounce_log):
    """`dash-jax identify LOG --out DIR`: params.json (DashParams.load, --params of the
    scenario commands), identify.json with the table and the prediction error before
    and after, the plot."""
    import json

    from dash_jax import DashParams, cli, sim

    truth, _, _, log = bounce_log
    n = log.X.shape[0]
    zeros = np.zeros(n)
    result = sim.SimResult(
        t=np.arange(1, n + 1) * log.dt, X=log.X, thrust=np.r_[log.U[0, 0], log.U[:, 0]],
        vanes=np.zeros((n, 4)), mode=zeros.astype(np.int32),
        step_status=zeros.astype(np.int32), body_clearance=zeros + 1.0, energy=zeros,
        reference=np.zeros((n, 3)), reference_velocity=np.zeros((n, 3)),
        status=np.zeros(1, np.int32), solver_status=np.zeros(1, np.int32),
        iterations=np.ones(1), cost=np.zeros(1), solve_time=np.zeros(1),
        predicted_contact=np.zeros((1, 2), np.int32), keep_out=np.zeros((n, 0)),
        obstacles=np.zeros((0, 7)), thrust_min=float(params.thrust_min),
        plant_dt=log.dt, mpc_dt=0.03,
        speed_command=np.r_[log.speed_command[0], log.speed_command])
    path = str(tmp_path / "bounce.npz")
    result.save(path)
    out = tmp_path / "id"
    assert cli.main(["identify", path, "--out", str(out), "--names", "mass_scale",
                     "spring_stiffness", "--iterations", "4", "--quiet"]) == 0
    fitted = DashParams.load(str(out / "params.json"))
    # 4 % off: the force scale is free here (c1 + c2 nominal, 5 % above the truth's)
    assert abs(float(fitted.total_mass / truth.total_mass) - 1) < 0.1
    assert abs(float(fitted.total_mass / truth.total_mass) - 1) < abs(
        float(params.total_mass / truth.total_mass) - 1)
    report = json.loads((out / "identify.json").read_text())
    assert report["prediction_after"]["position_rms"] < report["prediction_before"][
        "position_rms"]
    assert (out / "prediction_error.png").stat().st_size > 0
    with pytest.raises(SystemExit, match="a log is a .npz"):
        cli.main(["identify", str(tmp_path / "log.csv"), "--out", str(out)])
