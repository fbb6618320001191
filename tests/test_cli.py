"""The command line's options reach the controller and the loop: one source for each
default (MPCConfig, SimConfig, montecarlo.loop_config), overridden only by an option."""

from unittest import mock

import pytest

from dash_jax import cli, montecarlo, mpc, sim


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


def test_controller_and_loop_options_override():
    args = _parsed(["montecarlo", "traverse", "--no-delay-compensation",
                    "--latency-estimate-ms", "5", "--rotor-lead-ms", "0", "--iterations",
                    "3"])
    config = cli._montecarlo_controller(args, montecarlo.Distributions()).config
    assert (config.compensate_delay, config.actuation_latency, config.iterations) == (
        False, pytest.approx(0.005), 3)
    assert cli._montecarlo_config(args).rotor_lead == 0.0
    with pytest.raises(ValueError, match="actuation_latency"):
        cli.mpc_config(_parsed(["hop", "--latency-estimate-ms", "40"]))
