"""The deploy stack's parts: configuration, MAVLink frames and actuator encoding, clock
mapping, the leg estimate, the log and its replay."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dash_jax import dynamics, quat, scenarios, state, terrain
from dash_jax.deploy import config, protocol, runtime
from dash_jax.deploy import log as log_lib

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "examples", "sitl.toml")


# ---- configuration ----------------------------------------------------------------------
def test_example_config_loads_and_defaults_come_from_mpc_config():
    from dash_jax import mpc

    cfg = config.load(EXAMPLE)
    assert cfg.scenario == "hop" and cfg.attitude_hz == 200.0
    assert cfg.mpc_period == mpc.MPCConfig().dt
    assert cfg.mpc_config.actuation_latency == pytest.approx(7.5e-3)
    assert config.DeployConfig().max_state_age_ms == mpc.MPCConfig().max_state_age * 1e3
    assert os.path.isabs(cfg.log_folder)


@pytest.mark.parametrize("data, words", [
    ({"tsk": {}}, "unknown section [tsk]"),
    ({"task": {"scenari": "hop"}}, "unknown key task.scenari"),
    ({"task": {"scenario": "swim"}}, "task.scenario must be one of"),
    ({"rates": {"attitude_hz": "fast"}}, "rates.attitude_hz must be a finite float"),
    ({"rates": {"attitude_hz": 5000}}, "rates.attitude_hz must be in [50, 1000]"),
    ({"limits": {"max_tick_ms": 10}}, "limits.max_tick_ms (10) must be >="),
    ({"limits": {"warmup_ticks": 2.5}}, "limits.warmup_ticks must be a finite int"),
    ({"controller": {"actuation_latency_ms": 45}}, "at most one MPC tick"),
    ({"controller": {"float32": 1}}, "controller.float32 must be a finite bool"),
    ({"link": {"heartbeat_timeout_s": float("nan")}}, "link.heartbeat_timeout_s"),
])
def test_bad_config_names_the_key(data, words):
    with pytest.raises(config.ConfigError) as e:
        config.from_dict(data, "f.toml")
    assert words in str(e.value) and "f.toml" in str(e.value)


def test_config_file_errors(tmp_path):
    with pytest.raises(config.ConfigError, match="not found"):
        config.load(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[task\nscenario = 1")
    with pytest.raises(config.ConfigError, match="not valid TOML"):
        config.load(str(bad))


# ---- protocol ---------------------------------------------------------------------------
def test_frames_are_a_half_turn_about_x_and_their_own_inverse():
    rng = np.random.default_rng(0)
    q = quat.normalize(jnp.asarray(rng.normal(size=4)))
    v = rng.normal(size=3)
    q_ned = protocol.quaternion_to_mavlink(q)
    F = np.diag([1.0, -1.0, -1.0])
    R = np.asarray(quat.to_matrix(q))
    np.testing.assert_allclose(np.asarray(quat.to_matrix(jnp.asarray(q_ned))), F @ R @ F,
                               atol=1e-12)
    np.testing.assert_allclose(protocol.quaternion_from_mavlink(q_ned), q, atol=1e-15)
    np.testing.assert_allclose(protocol.vector_to_mavlink(v), F @ v)
    # up in our world is -z (down) in NED
    assert protocol.vector_to_mavlink([0, 0, 1.0])[2] == -1.0


def test_actuator_encoding_round_trips_clips_and_rejects_nan(params):
    amax = float(params.vane_angle_max)
    pwm, vanes = np.array([1200.0, 1800.0]), np.array([0.1, -0.2, 0.0, 0.3])
    u = protocol.encode_actuators(pwm, vanes, amax)
    assert u.shape == (protocol.CHANNELS,) and np.all(np.abs(u) <= 1)
    p2, v2 = protocol.decode_actuators(u, amax)
    np.testing.assert_allclose(p2, pwm)
    np.testing.assert_allclose(v2, vanes)
    u = protocol.encode_actuators([2500.0, 500.0], [1.0, -1.0, 0, 0], amax)
    np.testing.assert_allclose(u[:4], [1, -1, 1, -1])
    with pytest.raises(ValueError, match="non-finite"):
        protocol.encode_actuators([np.nan, 1500.0], np.zeros(4), amax)
    np.testing.assert_allclose(protocol.decode_actuators(protocol.disarmed_actuators(),
                                                         amax)[0], [1000.0, 1000.0])


def test_px4_mode_words():
    assert protocol.px4_custom_mode("OFFBOARD") == 6 << 16
    for name, sub in (("OFFBOARD", None), ("MANUAL", None), ("AUTO", "LAND")):
        word = protocol.px4_custom_mode(name, sub)
        assert protocol.px4_mode_name(word) == (name if sub is None else f"AUTO.{sub}")
    assert protocol.is_armed(protocol.mavlink.MAV_MODE_FLAG_SAFETY_ARMED | 1)
    assert not protocol.is_armed(protocol.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


# ---- clocks -----------------------------------------------------------------------------
def test_sender_clock_sees_a_delayed_packet_as_old():
    clock = runtime.SenderClock()
    # packets sent at 10.0, 10.01, ... arriving 2 ms later on our clock (offset 100 s)
    for i in range(10):
        local = clock.local(10.0 + 0.01 * i, 110.002 + 0.01 * i)
        assert local == pytest.approx(110.0 + 0.01 * i + 0.002)
    # the next packet arrives 50 ms late: its time stays that of its sending
    local = clock.local(10.1, 110.152)
    assert local == pytest.approx(110.102, abs=1e-5)
    assert 110.152 - local == pytest.approx(0.05, abs=1e-5)


def test_gc_pauses_counts_each_collection_by_generation():
    import gc

    pauses = runtime.GcPauses()
    gc.callbacks.append(pauses)
    try:
        gc.collect(0)
        gc.collect(2)
        gc.collect(2)
    finally:
        gc.callbacks.remove(pauses)
    # a collection the interpreter starts on its own may land in between: at least these
    counts = pauses.summary()["collections"]
    assert counts[0] >= 1 and counts[2] >= 2
    assert 0.0 < pauses.max_ms <= pauses.total_ms


# ---- the leg estimate -------------------------------------------------------------------
@pytest.fixture(scope="module")
def leg_estimate():
    return jax.jit(runtime.leg_estimate)


@pytest.mark.parametrize("tilt, s_true", [(0.0, 0.04), (0.15, 0.06), (0.0, 0.0)])
def test_leg_estimate_recovers_compression_and_rate(params, leg_estimate, tilt, s_true):
    """A state with the foot on the ground (placed there by construction) and moving so
    that the foot stays put: the estimate must give back s and s_dot."""
    ground = terrain.flat(0.0)
    q = quat.from_axis_angle(jnp.array([1.0, 0.3, 0.0]) / np.hypot(1, 0.3), tilt)
    x = state.make_state((0.1, -0.2, 1.0), q, s_true)
    foot = dynamics.foot_position(params, state.split(x)[0])
    x = state.replace(x, position=state.position(x) - jnp.array([0, 0, foot[2]]))
    q8 = state.split(x)[0]
    assert abs(float(dynamics.foot_position(params, q8)[2])) < 1e-12
    s_dot_true = -0.3 if s_true > 0 else 0.0
    J = dynamics.foot_jacobian(params, q8)
    # choose a body rate, then the base velocity that keeps the foot still
    omega = jnp.array([0.2, -0.1, 0.3])
    v = -jnp.linalg.solve(J[:, :3], J[:, 3:6] @ omega + J[:, 6] * s_dot_true)
    s, s_dot = leg_estimate(params, ground, state.position(x), q, v, omega)
    assert float(s) == pytest.approx(s_true, abs=1e-10)
    assert float(s_dot) == pytest.approx(s_dot_true, abs=1e-9)


def test_leg_estimate_in_flight_is_the_extension_stop(params, leg_estimate):
    s, s_dot = leg_estimate(params, terrain.flat(0.0), jnp.array([0.0, 0.0, 2.0]),
                            jnp.array([1.0, 0, 0, 0]), jnp.array([0.0, 0.0, -1.0]),
                            jnp.zeros(3))
    assert float(s) == 0.0 and float(s_dot) == 0.0


# ---- the log ----------------------------------------------------------------------------
def _synthetic_log(path, params, n=400, dt=0.005):
    """A log of a standing-then-hopping vertical motion, written with LogWriter."""
    w = log_lib.LogWriter(path)
    cfg = config.DeployConfig()
    w.write("header", config=dict(vars(cfg)), scenario="hop", mpc_dt=cfg.mpc_period,
            attitude_dt=dt, params=log_lib.params_record(params))
    z0 = float(dynamics.standing_height(params))
    for i in range(n):
        t = (i - 10) * dt
        s = max(0.0, 0.03 * np.sin(2 * np.pi * t)) if t >= 0 else 0.0
        x = np.asarray(state.make_state((0.0, 0.0, z0 - s), leg=s))
        w.write("att", t=t, phase="NOMINAL" if t >= 0 else "PREARM", x=x, age_ms=3.0,
                thrust=20.0, vanes=np.zeros(4), controls=protocol.disarmed_actuators(),
                period_ms=5.0, latency_att_ms=0.4, latency_mpc_ms=np.nan)
        if i % 6 == 0 and t >= 0:
            w.write("tick", t=t, state_time=t - 0.003, x=x, thrust=20.0, vanes=np.zeros(4),
                    orientation=np.array([1.0, 0, 0, 0]), status=0, solver_status=0,
                    iterations=3, cost=1.0, predicted_contact=np.zeros(21), solve_ms=20.0,
                    tick_ms=21.0, late=False)
    w.write("event", t=0.1, event="failsafe", reason="stale_state", detail="x", phase="X")
    return w


def test_log_reads_back_even_when_cut_off(tmp_path, params):
    path = str(tmp_path / "run.jsonl")
    w = _synthetic_log(path, params)
    w.close()
    with open(path, "a") as f:
        f.write('{"kind": "att", "t": 1.0, "x": [1, 2')  # killed mid-line
    data = log_lib.read(path)
    assert data.footer is None and data.header["scenario"] == "hop"
    assert data.att["x"].shape == (400, state.NX) and data.ticks["solve_ms"].shape[0] > 10
    assert data.events[0]["reason"] == "stale_state"
    assert log_lib.header_params(data.header).total_mass == pytest.approx(
        float(params.total_mass))
    with open(tmp_path / "other.jsonl", "w") as f:
        f.write(json.dumps({"kind": "att"}) + "\n")
    with pytest.raises(ValueError, match="no header"):
        log_lib.read(str(tmp_path / "other.jsonl"))


def test_log_replays_as_a_sim_result(tmp_path, params):
    path = str(tmp_path / "run.jsonl")
    _synthetic_log(path, params).close()
    data = log_lib.read(path)
    sc = scenarios.hop(params)
    result = log_lib.to_result(data, sc.task, data.header["mpc_dt"])
    assert result.t[0] == 0.0 and result.X.shape[0] == 390  # the armed part only
    summary = scenarios.evaluate("hop", result, sc)
    # stance, flight, stance, flight: one touchdown after a flight
    assert summary["hops"] == 1
    assert summary["max_tilt_deg"] == pytest.approx(0.0, abs=1e-6)
    assert summary["solve_time_median_ms"] == pytest.approx(20.0)
    assert not summary["crashed"]


def test_cli_replay_of_a_log(tmp_path, params):
    from dash_jax import cli

    path = str(tmp_path / "run.jsonl")
    _synthetic_log(path, params).close()
    code = cli.main(["replay", path, "--out", str(tmp_path / "out"), "--no-plots"])
    with open(tmp_path / "out" / "run" / "run.json") as f:
        summary = json.load(f)
    assert summary["deploy"]["events"][0]["reason"] == "stale_state"
    assert code == (0 if all(c["passed"] for c in summary["checks"].values()) else 1)


def test_deploy_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.DeployConfig().scenario = "fly"
