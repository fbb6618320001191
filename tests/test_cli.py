"""The command line's options reach the controller and the loop: one source for each
default (MPCConfig, SimConfig, montecarlo.loop_config), overridden only by an option."""

from unittest import mock

import pytest

from dash_jax import DashParams, cli, montecarlo, mpc, scenarios, sim


def _parsed(argv):
    captured = {}

    def keep(args):
        captured["args"] = args
        return 0

    with mock.patch.object(cli, "_montecarlo", keep), mock.patch.object(cli, "_scenario",
                                                                        keep):
        cli.main(argv)
    return captured["args"]


def test_defaults_come_from_the_configs():
    args = _parsed(["hop"])
    assert cli.mpc_config(args) == mpc.MPCConfig()
    assert cli.sim_config(args).rotor_lead == sim.SimConfig().rotor_lead == 0.0
    args = _parsed(["montecarlo", "hop"])
    dist = montecarlo.Distributions()
    assert cli._montecarlo_controller(args, dist) == montecarlo.harness_controller(dist)
    assert montecarlo.harness_controller(dist).config.actuation_latency == pytest.approx(
        0.5 * sum(dist.latency))
    assert cli._montecarlo_config(args).rotor_lead == montecarlo.loop_config().rotor_lead
    assert cli.sim_config(_parsed(["hop", "--actuator-dynamics"])).rotor_lead == (
        sim.MOTOR_TIME_CONSTANT)
    # the attitude filter: off in the ideal loop, on with sensor noise and in montecarlo
    assert cli.sim_config(_parsed(["hop"])).attitude_filter == 0.0
    noisy = _parsed(["hop", "--noise", "0", "0.01", "0", "0", "0"])
    assert cli.sim_config(noisy).attitude_filter == sim.ATTITUDE_FILTER > 0
    assert (cli._montecarlo_config(args).attitude_filter
            == montecarlo.loop_config().attitude_filter == sim.ATTITUDE_FILTER)


def test_controller_and_loop_options_override():
    args = _parsed(["montecarlo", "traverse", "--no-delay-compensation",
                    "--latency-estimate-ms", "5", "--rotor-lead-ms", "0", "--iterations",
                    "3"])
    config = cli._montecarlo_controller(args, montecarlo.Distributions()).config
    assert (config.compensate_delay, config.actuation_latency, config.iterations) == (
        False, pytest.approx(0.005), 3)
    assert cli._montecarlo_config(args).rotor_lead == 0.0
    filtered = _parsed(["montecarlo", "hop", "--attitude-filter-ms", "0"])
    assert cli._montecarlo_config(filtered).attitude_filter == 0.0
    with pytest.raises(ValueError, match="attitude_filter"):
        cli.sim_config(_parsed(["hop", "--attitude-filter-ms", "-5"]))
    with pytest.raises(ValueError, match="actuation_latency"):
        cli.mpc_config(_parsed(["hop", "--latency-estimate-ms", "40"]))


def test_parameter_files_set_the_model_and_the_plant(tmp_path):
    import dataclasses

    model = dataclasses.replace(DashParams.default(), spring_stiffness=1234.0)
    robot = dataclasses.replace(DashParams.default(), body_mass=3.5)
    model.save(str(tmp_path / "model.json"))
    robot.save(str(tmp_path / "robot.json"))
    args = _parsed(["montecarlo", "hop", "--params", str(tmp_path / "model.json"),
                    "--plant-params", str(tmp_path / "robot.json"),
                    "--plant-spring-scale", "0.5"])
    loaded = cli.model_params(args)
    assert float(loaded.spring_stiffness) == 1234.0
    plant = cli.plant_params(args, loaded)
    assert float(plant.body_mass) == 3.5
    assert float(plant.spring_stiffness) == pytest.approx(0.5 * 1500.0)
    assert float(cli.model_params(_parsed(["hop"])).spring_stiffness) == float(
        DashParams.default().spring_stiffness)


def test_accel_reaches_the_traverse_reference():
    kwargs = cli.scenario_kwargs(_parsed(["traverse", "--accel", "0.4"]), "traverse")
    assert kwargs["accel"] == 0.4
    sc = scenarios.traverse(DashParams.default(), **kwargs)
    assert sc.task.reference.times.shape == (4,)  # the ramp's knots (task.velocity_command)
    assert float(sc.task.reference.times[2]) == pytest.approx(0.3 / 0.4)
    default = scenarios.traverse(DashParams.default())
    assert default.task.reference.times.shape == (
        2 if scenarios.TRAVERSE_ACCEL == 0 else 4,)
    assert "accel" not in cli.scenario_kwargs(_parsed(["hop", "--accel", "0.4"]), "hop")


def test_traverse_layout_follows_the_speed():
    # the default traverse as before: the strip at 2 m, 14 s
    kwargs = cli.scenario_kwargs(_parsed(["traverse"]), "traverse")
    assert kwargs == {"duration": scenarios.DURATIONS["traverse"]}
    assert scenarios.traverse_layout(0.3) == (pytest.approx(2.0), 14.0)
    # a slower command keeps the lead (the keep-out begins after the same hopping time)
    # and lasts until HOPS_AFTER_TIME after the keep-out at that speed
    for speed, length in ((0.1, 1.0), (0.15, 0.3), (0.5, 0.2)):
        kwargs = cli.scenario_kwargs(
            _parsed(["traverse", "--speed", str(speed), "--strip-length", str(length)]),
            "traverse")
        keep_out_start = kwargs["obstacle_x"] - length / 2 - scenarios.STRIP_REACH
        assert keep_out_start / speed == pytest.approx(scenarios.TRAVERSE_LEAD)
        end = (keep_out_start + length + 2 * scenarios.STRIP_REACH) / speed
        assert kwargs["duration"] >= end + scenarios.HOPS_AFTER_TIME
        # room for speed windows once the body is SPEED_MARGIN past the strip
        past = (kwargs["obstacle_x"] + length / 2 + scenarios.SPEED_MARGIN) / speed
        assert kwargs["duration"] >= past + scenarios.SPEED_WINDOW + 1.0 - 1e-9
        assert kwargs["duration"] >= scenarios.DURATIONS["traverse"]
    # what the command line gives is kept
    kwargs = cli.scenario_kwargs(
        _parsed(["traverse", "--speed", "0.15", "--obstacle-x", "3", "--duration", "9"]),
        "traverse", 9.0)
    assert (kwargs["obstacle_x"], kwargs["duration"]) == (3.0, 9.0)
    # the Monte Carlo places its strips the same way
    trial = montecarlo.draw(3, "traverse", 22.0, montecarlo.Distributions())
    f = trial.factors
    assert f["obstacle_x"] == scenarios.traverse_layout(f["speed"], f["strip_length"],
                                                        f["traverse_lead"])[0]
    with pytest.raises(ValueError, match="speed"):
        scenarios.traverse_layout(0.0)
