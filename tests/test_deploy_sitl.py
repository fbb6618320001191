"""The whole stack as real processes on loopback UDP: `dash_jax.deploy.sitl` and
`dash-jax deploy` (via `dash_jax.deploy.stack`). The stack hops; every injected fault
ends in the documented failsafe (fallback, landing, disarm) within its deadline, with
the reason in the log, nothing non-finite or out of range sent, and a log that replays.

One compilation cache serves every run of the module, so only the first deploy process
compiles the controller."""

import json
import os

import numpy as np
import pytest

from dash_jax import cli, metrics, sim
from dash_jax.deploy import log as log_lib
from dash_jax.deploy import stack

ATTITUDE_PERIOD_MS = 5.0
# [ms] scheduling slack of a watchdog on a loaded 2-core machine, beyond its one tick
SLACK_MS = 25.0
# relaxed limits: the emulator and the test runner share the 2 CPU cores with the
# controller here, so a tick can take a few periods and the emulator can stall for
# 100 ms; the robot's own limits (30 / 60 / 100 ms) are what examples/sitl.toml and
# benchmarks/deploy_loop.py use. Each fault below exceeds these by far.
LIMITS = {"tick_budget_ms": 200.0, "max_tick_ms": 400.0, "max_state_age_ms": 250.0,
          "warmup_ticks": 10}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("xla_cache"))


def _run(tmp_path, cache, duration=3.0, deploy=None, sitl=(), **kw):
    sections = {"limits": dict(LIMITS), "task": {"duration_s": duration},
                "failsafe": {"landing_timeout_s": 2.0}}
    for section, table in (deploy or {}).items():
        sections.setdefault(section, {}).update(table)
    # the first run compiles the exported controller cold: 197 s once on this 2-core
    # machine with the emulator running (the same program jit-compiles in about 60 s
    # alone), so the stack gets room for that on top of the hop
    run = stack.run(str(tmp_path), deploy=sections, sitl=list(sitl), cache=cache,
                    timeout=480.0, **kw)
    assert run.deploy_log is not None, run.deploy_output
    return run


def _events(data):
    return [(e["event"], e["reason"]) for e in data.events]


def _check_sent(data):
    """Everything the deploy loop sent: finite, inside [-1, 1]."""
    controls = data.att["controls"]
    assert controls.shape[1] == 8
    assert np.all(np.isfinite(controls)) and np.all(np.abs(controls) <= 1.0)


def _check_received(run):
    """Everything the emulator received (when it lived to write its files)."""
    path = os.path.join(run.sitl_folder, "sitl_actuators.npz")
    if os.path.exists(path):
        controls = np.load(path, allow_pickle=True)["controls"]
        assert np.all(np.isfinite(controls)) and np.all(np.abs(controls) <= 1.0)


def _check_failsafe(run, reason):
    """The failsafe of `reason`, then landing and disarm, with a complete log that
    replays; returns the failsafe event."""
    assert run.deploy_code == 3, run.deploy_output
    data = log_lib.read(run.deploy_log)
    assert data.footer is not None and data.footer["fault"]["reason"] == reason
    events = _events(data)
    i = events.index(("failsafe", reason))
    assert [e for e, _ in events[i + 1:]] in (["landing", "touchdown", "disarmed"],
                                              ["landing", "disarmed"]), events
    _check_sent(data)
    _check_received(run)
    # the fallback is what is sent from the failsafe's own attitude tick on
    fail = data.events[i]
    after = data.att["t"] >= fail["t"]
    assert data.att["phase"][after][0] == "FALLBACK"
    assert "NOMINAL" not in set(data.att["phase"][after])
    out = os.path.join(os.path.dirname(run.deploy_log), "replay")
    assert cli.main(["replay", run.deploy_log, "--out", out, "--no-plots"]) in (0, 1)
    return fail


def _within_deadline(fail):
    detail = fail["detail"]
    assert detail["age_ms"] - detail["limit_ms"] <= ATTITUDE_PERIOD_MS + SLACK_MS, detail


def test_stack_hops_then_lands_and_disarms(tmp_path, cache):
    run = _run(tmp_path, cache, duration=4.0, sitl=["--leg-sensor"],
               deploy={"leg": {"sensor": "LEG"}})
    assert run.deploy_code == 0, run.deploy_output
    data = log_lib.read(run.deploy_log)
    assert _events(data)[-4:] == [("armed", None), ("landing", "done"),
                                  ("touchdown", None), ("disarmed", "landed")]
    _check_sent(data)
    _check_received(run)
    # the plant's truth over the armed window: hopping, upright, in place
    result = sim.SimResult.load(os.path.join(run.sitl_folder, "sitl_result.npz"))
    summary = metrics.summarize(result.window(result.t <= 4.0))
    assert not summary["crashed"]
    assert summary["hops"] >= 3, summary["hops"]
    assert summary["max_tilt_deg"] < 20.0
    assert summary["horizontal_drift_m"] < 0.2
    # the footer counts Python's collections (few: 3 in a 60 s hop) and their pauses
    gc = data.footer["gc"]
    assert len(gc["collections"]) == 3 and min(gc["collections"]) >= 0
    assert 0.0 <= gc["max_ms"] <= gc["total_ms"] and (gc["max_ms"] > 0) == (
        sum(gc["collections"]) > 0)
    # the MPC kept ticking all along the armed window (back to back when a tick is over
    # its period, as on a loaded 2-core machine): no gap over the overrun limit from the
    # window's start to its end. Not a tick count: that is a rate, which a loaded 2-core
    # machine does not promise (65 ticks in 4 s once, against the 67 of half the rate).
    # The replay's summary is the same kind as a sim's.
    t_ticks = data.ticks["t"][data.ticks["t"] <= 4.0]
    gaps = np.diff(np.concatenate([[0.0], t_ticks, [4.0]]))
    assert np.max(gaps) < LIMITS["max_tick_ms"] * 1e-3, gaps.max()
    out = str(tmp_path / "replay")
    cli.main(["replay", run.deploy_log, "--out", out, "--no-plots"])
    stem = os.path.splitext(os.path.basename(run.deploy_log))[0]
    with open(os.path.join(out, stem, f"{stem}.json")) as f:
        replay = json.load(f)
    assert replay["hops"] >= 3 and "checks" in replay


def test_partial_mocap_loss_is_ridden_through(tmp_path, cache):
    run = _run(tmp_path, cache, duration=3.0,
               sitl=["--fault-after", "1.0", "--drop-mocap", "0.5"])
    assert run.deploy_code == 0, run.deploy_output
    data = log_lib.read(run.deploy_log)
    assert ("failsafe", None) not in [(e, None) for e, _ in _events(data)]
    _check_sent(data)


def test_lost_mocap_is_stale_state(tmp_path, cache):
    run = _run(tmp_path, cache, sitl=["--fault-after", "1.0", "--drop-mocap", "1.0"])
    _within_deadline(_check_failsafe(run, "stale_state"))


def test_delayed_mocap_is_stale_state(tmp_path, cache):
    run = _run(tmp_path, cache, sitl=["--fault-after", "1.0", "--mocap-delay-ms", "800"])
    _within_deadline(_check_failsafe(run, "stale_state"))


def test_nan_in_the_state(tmp_path, cache):
    run = _run(tmp_path, cache, sitl=["--fault-after", "1.0", "--nan-mocap"])
    fail = _check_failsafe(run, "nan_state")
    data = log_lib.read(run.deploy_log)
    bad = ~np.all(np.isfinite(data.att["x"]), axis=1)
    # the failsafe is taken in the first attitude tick that sees the NaN
    assert fail["t"] == pytest.approx(data.att["t"][np.argmax(bad)])


def test_heartbeat_lost(tmp_path, cache):
    run = _run(tmp_path, cache, duration=5.0, sitl=["--fault-after", "0.5",
                                                    "--stop-heartbeat"])
    _within_deadline(_check_failsafe(run, "heartbeat_lost"))


def test_emulator_killed(tmp_path, cache):
    run = _run(tmp_path, cache, duration=5.0, kill_sitl_after=1.0)
    fail = _check_failsafe(run, "stale_state")
    _within_deadline(fail)


def test_slow_tick_is_an_overrun(tmp_path, cache):
    run = _run(tmp_path, cache, deploy={"debug": {"slow_tick_ms": 1500.0,
                                                  "slow_tick_after_s": 1.0}})
    _within_deadline(_check_failsafe(run, "tick_overrun"))


def test_controller_exception(tmp_path, cache):
    run = _run(tmp_path, cache, deploy={"debug": {"raise_after_s": 1.0}})
    fail = _check_failsafe(run, "controller_exception")
    assert "injected controller fault" in fail["detail"]["message"]


def test_sigint_lands_and_disarms(tmp_path, cache):
    run = _run(tmp_path, cache, duration=5.0, sigint_after=1.0)
    _check_failsafe(run, "sigint")


def test_refuses_to_arm_over_the_tick_budget(tmp_path, cache):
    run = _run(tmp_path, cache, deploy={"limits": {"tick_budget_ms": 0.5,
                                                   "max_tick_ms": 0.5}})
    assert run.deploy_code == 2, run.deploy_output
    assert "refusing to arm" in run.deploy_output
    data = log_lib.read(run.deploy_log)
    assert ("refused", "tick_budget") in _events(data)
    assert "armed" not in [e for e, _ in _events(data)]
    assert data.footer is not None
