"""Monte Carlo harness: reproducible draws, honest rates, sharded = unsharded.

A small controller (N = 5, 2 iterations) keeps the compiles short; the rates it gives
are not the real controller's (benchmarks and the CLI run that)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dash_jax import DashParams, montecarlo, mpc, scenarios, sim, state
from dash_jax import task as task_lib

SMALL = mpc.Controller(mpc.MPCConfig(horizon=5, iterations=2))


def test_draws_are_reproducible_and_in_range():
    dist = montecarlo.Distributions()
    a = montecarlo.draw(7, "traverse", 14.0, dist)
    assert a == montecarlo.draw(7, "traverse", 14.0, dist)
    assert a != montecarlo.draw(8, "traverse", 14.0, dist)
    for seed in range(50):
        f = montecarlo.draw(seed, "traverse", 14.0, dist).factors
        assert 0.9 <= f["mass_scale"] <= 1.1 and 0.4 <= f["friction"] <= 1.2
        assert 0.0 <= f["latency"] <= 0.015 and 0.0 <= f["state_delay"] <= 0.04
        assert np.linalg.norm(f["start_velocity"]) <= 0.3 + 1e-12
        assert np.linalg.norm(f["push_velocity"]) <= 0.5 + 1e-12
        assert 1.0 <= f["push_time"] <= 0.6 * 14.0
        assert 0.1 <= f["speed"] <= 0.5 and 0.2 <= f["strip_length"] <= 1.0
        assert all(0 <= n <= m for n, m in zip(f["noise"], dist.noise_max, strict=True))
    assert "speed" not in montecarlo.draw(0, "hop", 10.0, dist).factors


def test_build_applies_the_plant_errors_not_the_controllers(params):
    trial = montecarlo.draw(3, "traverse", 2.0, montecarlo.Distributions())
    sc, pl, cond, x0 = montecarlo.build(trial, "traverse", 2.0, params)
    f = trial.factors
    assert float(sc.task.params.body_mass) == float(params.body_mass)
    assert float(pl.params.body_mass) == pytest.approx(float(params.body_mass)
                                                       * f["mass_scale"])
    assert float(pl.params.c4) == pytest.approx(float(params.c4) * f["vane_scale"])
    assert float(cond.state_delay) == f["state_delay"]
    np.testing.assert_allclose(state.velocity(x0), f["start_velocity"])
    assert np.asarray(sc.task.terrain.box_half_size)[0, 0] == pytest.approx(
        f["strip_length"] / 2)


def test_factor_arms_draw_one_group_each():
    dist = montecarlo.Distributions()
    arms = montecarlo.factor_arms(dist)
    assert arms["all"] == dist and set(arms) == {"mean", "all", *montecarlo.FACTOR_GROUPS}
    mean = montecarlo.draw(5, "traverse", 14.0, arms["mean"]).factors
    assert mean["latency"] == pytest.approx(0.0075) and mean["state_delay"] == 0.0
    assert mean["mass_scale"] == 1.0 and np.linalg.norm(mean["push_velocity"]) == 0.0
    every = [f for fields in montecarlo.FACTOR_GROUPS.values() for f in fields]
    for group, fields in montecarlo.FACTOR_GROUPS.items():
        arm = arms[group]
        for f in every:  # the group's fields come from dist, every other one from "mean"
            assert getattr(arm, f) == getattr(dist if f in fields else arms["mean"], f)
    push = montecarlo.draw(5, "traverse", 14.0, arms["push"]).factors
    assert np.linalg.norm(push["push_velocity"]) > 0 and push["mass_scale"] == 1.0


def test_run_refuses_a_runner_of_another_length():
    runner = montecarlo.Runner(SMALL, montecarlo.loop_config(), ticks=10)
    with pytest.raises(ValueError, match="runner was built"):
        montecarlo.run("hop", 1, duration=0.6, config=runner.config, controller=SMALL,
                       runner=runner)


def test_wilson_interval():
    lo, hi = montecarlo.wilson(95, 100)
    assert 0.88 < lo < 0.9 and 0.97 < hi < 0.99
    assert montecarlo.wilson(0, 10)[0] == 0.0 and montecarlo.wilson(10, 10)[1] == 1.0


def test_paired_counts_seeds_and_gives_the_exact_sign_test():
    def rep(flags):
        return {"results": [{"seed": s, "success": ok, "crashed": not ok}
                            for s, ok in enumerate(flags)]}

    # 9 seeds only b passes, 1 only a, 2 both, 3 neither: p = 2 (C(10,0) + C(10,1)) / 2^10
    a = rep([True] * 3 + [False] * 12)
    b = rep([True, True, False] + [True] * 9 + [False] * 3)
    out = montecarlo.paired(a, b)
    assert out["trials"] == 15
    assert out["success"] == {"both": 2, "only_a": 1, "only_b": 9, "neither": 3,
                              "sign_test_p": 22 / 1024}
    assert out["crashed"]["only_a"] == 9 and out["crashed"]["only_b"] == 1
    assert montecarlo.paired(a, a)["success"]["sign_test_p"] == 1.0
    # the independent reference: scipy's exact binomial test over the discordant seeds
    from scipy.stats import binomtest

    for only_a, only_b in ((1, 9), (3, 15), (5, 1), (0, 2), (7, 7)):
        flags_a = [True] * only_a + [False] * only_b
        flags_b = [False] * only_a + [True] * only_b
        got = montecarlo.paired(rep(flags_a), rep(flags_b))["success"]["sign_test_p"]
        assert got == pytest.approx(binomtest(only_a, only_a + only_b).pvalue, rel=1e-12)
    with pytest.raises(ValueError, match="same seeds"):
        montecarlo.paired(a, rep([True]))


@pytest.fixture(scope="module")
def small_runner():
    """One compiled batch of 3 hop trials of 0.6 s, shared by the runs below."""
    return montecarlo.Runner(SMALL, montecarlo.loop_config(), ticks=20)


@pytest.fixture(scope="module")
def small_report(tmp_path_factory, small_runner):
    out = tmp_path_factory.mktemp("mc")
    rep = montecarlo.run("hop", 3, seed=11, duration=0.6, controller=SMALL, batch=3,
                         out_dir=str(out), runner=small_runner)
    return rep, out


def test_weights_variants_run_side_by_side(small_report, small_runner):
    """A list of weights runs every seed once with each, in the same batches; a variant
    with the default weights repeats the plain run's trial, another weighting changes
    it, and `split_variants` gives each variant's rates."""
    rep, _ = small_report
    variants = [None, task_lib.Weights.default(), task_lib.Weights.tuned(att=40.0, tatt=1.0)]
    both = montecarlo.run("hop", 1, seed=12, duration=0.6, controller=SMALL, batch=3,
                          runner=small_runner, weights=variants)
    assert [(r["seed"], r["variant"]) for r in both["results"]] == [(12, 0), (12, 1),
                                                                    (12, 2)]
    plain = rep["results"][1]["metrics"]
    for r in both["results"][:2]:
        for k, v in plain.items():
            assert r["metrics"][k] == (v if v is None else pytest.approx(v, rel=1e-9)), k
    assert both["results"][2]["metrics"] != plain
    parts = montecarlo.split_variants(both, 3)
    assert [p["trials"] for p in parts] == [1, 1, 1]
    assert [p["results"][0]["variant"] for p in parts] == [0, 1, 2]


def test_listed_seeds_rerun_those_trials(small_report, small_runner):
    """`seeds` runs the listed seeds, in their order, each as the contiguous run gave it
    (another lane of another batch)."""
    rep, _ = small_report
    listed = montecarlo.run("hop", 3, duration=0.6, controller=SMALL, batch=3,
                            runner=small_runner, seeds=[13, 11, 20])
    assert [r["seed"] for r in listed["results"]] == [13, 11, 20]
    plain = {r["seed"]: r["metrics"] for r in rep["results"]}
    for r in listed["results"][:2]:
        for k, v in plain[r["seed"]].items():
            assert r["metrics"][k] == (v if v is None else pytest.approx(v, rel=1e-9)), k


def test_a_small_monte_carlo_reports_every_trial(small_report):
    rep, out = small_report
    assert rep["trials"] == 3 and [r["seed"] for r in rep["results"]] == [11, 12, 13]
    ok = sum(r["success"] for r in rep["results"])
    assert rep["success_rate"] == ok / 3
    assert rep["success_ci95"] == montecarlo.wilson(ok, 3)
    assert len(rep["failed"]) == 3 - ok
    for r in rep["results"]:
        assert r["success"] == (not r["failed_checks"])
        assert r["crashed"] == ("no crash" in r["failed_checks"])
    saved = json.loads((out / "montecarlo_hop.json").read_text())
    assert saved["trials"] == 3


def test_a_batched_trial_equals_its_replay(params, small_report):
    """The trial of a seed run alone through `sim.simulate`, in the harness's loop
    (`montecarlo.loop_config`), gives the batch's result."""
    rep, _ = small_report
    row = rep["results"][1]
    trial = montecarlo.draw(row["seed"], "hop", 0.6, montecarlo.Distributions())
    sc, pl, cond, x0 = montecarlo.build(trial, "hop", 0.6, DashParams.default())
    res = sim.simulate(SMALL, sc.task, pl, x0, 0.6, montecarlo.loop_config(),
                       seed=row["seed"], conditions=cond)
    one = montecarlo.evaluate("hop", trial, sc, res)
    for k in ("hops_per_s", "max_tilt_deg", "horizontal_drift_m"):
        assert one["metrics"][k] == pytest.approx(row["metrics"][k], rel=1e-6, abs=1e-9)
    assert one["success"] == row["success"]


SHARDED = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
from dash_jax import montecarlo, mpc
ctrl = mpc.Controller(mpc.MPCConfig(horizon=5, iterations=2))
rep = montecarlo.run("hop", 3, seed=11, duration=0.6, controller=ctrl, batch=3)
print(json.dumps({"devices": len(jax.local_devices()),
                  "metrics": [r["metrics"] for r in rep["results"]]}))
"""


def test_sharding_over_four_host_devices_changes_no_trial(small_report, small_runner):
    """The batch sharded over 4 (forced) CPU devices, in a process of its own, gives
    each trial the result it has on this process's one CPU device: `small_report`'s run
    (same seeds, controller and duration; its 3 trials padded to 4 there, one a
    device). Skipped where this process's run is not on one CPU device (a GPU, or
    devices forced here too)."""
    devices = small_runner.devices
    if len(devices) != 1 or devices[0].platform != "cpu":
        pytest.skip(f"the one-device reference needs one CPU device here, not {devices}")
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    env = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    run = subprocess.run([sys.executable, "-c", SHARDED], env=env, capture_output=True,
                         text=True, timeout=900, check=True)
    sharded = json.loads(run.stdout.strip().splitlines()[-1])
    assert sharded["devices"] == 4
    one = [r["metrics"] for r in small_report[0]["results"]]
    assert len(one) == len(sharded["metrics"]) == 3
    for a, b in zip(one, sharded["metrics"], strict=True):
        for k, v in a.items():
            assert b[k] == pytest.approx(v, rel=1e-9, abs=1e-12) if v is not None else \
                b[k] is None, k


def test_bad_arguments(params):
    with pytest.raises(ValueError, match="scenario"):
        montecarlo.run("cartwheel", 1)
    with pytest.raises(ValueError, match="trials"):
        montecarlo.run("hop", 0)
    with pytest.raises(ValueError, match="seeds"):
        montecarlo.run("hop", 2, seeds=[1, 2, 3])
    with pytest.raises(ValueError, match="distinct"):
        montecarlo.run("hop", 2, seeds=[4, 4])
    assert set(scenarios.DURATIONS) == set(scenarios.SCENARIOS)


def test_host_plant_runs_trials_one_by_one():
    """MuJoCo (C) steps on the host: `run` takes its trials one after another with the
    draws of their seeds, and reports them as a batch would."""
    from dash_jax import plants

    config = montecarlo.loop_config(plant_kind=plants.MuJoCoPlant())
    rep = montecarlo.run("hop", 2, seed=5, duration=0.3, config=config, controller=SMALL)
    assert [r["seed"] for r in rep["results"]] == [5, 6]
    assert rep["trials"] == 2 and rep["results"][0]["factors"] == montecarlo.draw(
        5, "hop", 0.3, montecarlo.Distributions()).factors
    assert all(np.isfinite(r["metrics"]["max_tilt_deg"]) for r in rep["results"])
