"""Metrics from traces alone: hops, tilt, effort, passage, summaries."""

import numpy as np
import pytest

from dash_jax import metrics, quat, state, terrain
from dash_jax.contact import StepStatus
from dash_jax.mpc import ControlStatus


def test_hops_count_touchdowns_after_long_enough_flight():
    mode = np.r_[np.zeros(20), np.ones(5), np.zeros(20), np.ones(5), np.zeros(3), np.ones(2)]
    td = metrics.contact_phases(mode, 0.005, min_flight=0.05)
    assert td.tolist() == [20, 45]  # the last contact follows only 15 ms of flight


def test_tilt_of_known_rotations():
    X = np.zeros((3, state.NX))
    X[:, state.QUATERNION] = [[1, 0, 0, 0], [np.cos(0.2), np.sin(0.2), 0, 0],
                              [np.cos(0.5), 0, 0, np.sin(0.5)]]  # yaw is no tilt
    np.testing.assert_allclose(metrics.tilt(X), [0.0, 0.4, 0.0], atol=1e-12)
    q = np.asarray(quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi))
    X[0, state.QUATERNION] = q  # upside down
    assert abs(metrics.tilt(X)[0] - np.pi) < 1e-6


def test_effort_integral():
    thrust = np.r_[np.full(100, 5.0), np.full(100, 2.0)]
    assert metrics.injected_effort(thrust, 2.0, 0.01) == 3.0  # 3 N for 1 s
    np.testing.assert_allclose(metrics.cumulative_effort(thrust, 2.0, 0.01)[-1], 3.0)


def _trace(xs, modes):
    X = np.zeros((len(xs), state.NX))
    X[:, 0] = xs
    X[:, state.QUATERNION] = [1, 0, 0, 0]
    return X, np.asarray(modes)


def test_passage_counts_hops_around_the_box_and_flight_over_it():
    ground = terrain.with_boxes([((1.0, 0.0, 0.025), (0.2, 1.0, 0.025))])
    # hop (11 steps flight, 1 contact) every 12 steps, flying from x = 0.7 to 1.3
    xs = np.linspace(0.0, 2.0, 240)
    modes = (np.arange(240) % 12 == 11).astype(int)
    over = np.abs(xs - 1.0) < 0.2
    modes[(xs > 0.7) & (xs < 1.3)] = 0
    X, mode = _trace(xs, modes)
    p = metrics.passage(X, mode, 0.01, ground)
    td = metrics.contact_phases(mode, 0.01)
    assert p["hops_before"] == int(np.sum(xs[td] < 0.8))
    assert p["hops_after"] == int(np.sum(xs[td] > 1.2))
    assert p["contacts_over_obstacle"] == 0
    assert abs(p["flight_over_obstacle_s"] - over.sum() * 0.01) < 1e-12
    # a run that stops before the box has no hops after it
    p = metrics.passage(X[:60], mode[:60], 0.01, ground)
    assert p["hops_after"] == 0 and p["flight_over_obstacle_s"] == 0.0


class _Result:
    """A record with the fields of sim.SimResult."""

    def __init__(self, T=400, ticks=60):
        self.t = (np.arange(T) + 1) * 0.005
        self.X = np.zeros((T, state.NX))
        self.X[:, state.QUATERNION] = [1, 0, 0, 0]
        self.X[:, 2] = 1.0
        self.thrust = np.full(T, 3.0)
        self.thrust_min = 1.0
        self.plant_dt, self.mpc_dt = 0.005, 0.03
        self.mode = np.zeros(T, int)
        self.step_status = np.zeros(T, int)
        self.body_clearance = np.full(T, 0.8)
        self.energy = np.ones(T)
        self.reference = self.X[:, :3].copy()
        self.reference_velocity = np.zeros((T, 3))
        self.status = np.zeros(ticks, int)
        self.iterations = np.full(ticks, 6)
        self.solve_time = np.full(ticks, 0.01)
        self.keep_out = -np.ones((T, 2))
        self.obstacles = np.array([[5.0, 0, 0, 1.0]])


def test_summary_reports_plant_failures_and_controller_status():
    r = _Result()
    r.step_status[100:103] = StepStatus.LCP_FAILED
    r.step_status[200] = StepStatus.BAD_INPUT
    r.status[5] = ControlStatus.BAD_STATE
    r.keep_out[50, 1] = 0.01  # 1 cm inside a sphere
    r.X[30, state.BODY_RATE] = [0.5, 0.2, -2.5]  # a yaw spin of 2.5 rad/s
    s = metrics.summarize(r)
    assert s["plant_failures"] == 4
    assert s["plant_step_status"] == {"OK": 396, "BAD_INPUT": 1, "LCP_FAILED": 3}
    assert s["controller_status"] == {"OK": 59, "BAD_STATE": 1}
    assert abs(s["keep_out_violation_m"] - 0.01) < 1e-12
    assert abs(s["injected_effort_Ns"] - 2.0 * 2.0) < 1e-9  # 2 N over 2 s
    assert s["hops"] == 0 and s["max_tilt_deg"] == 0.0
    assert s["max_yaw_rate_radps"] == 2.5
    assert not s["crashed"] and s["crash_time_s"] is None


def test_crash_is_the_first_of_tilt_body_contact_or_nan():
    r = _Result()
    assert not metrics.crash(r.X, r.body_clearance, 0.005)["crashed"]
    X = r.X.copy()
    X[100:, state.QUATERNION] = [np.cos(0.6), np.sin(0.6), 0, 0]  # 68.8 degrees
    c = metrics.crash(X, r.body_clearance, 0.005)
    assert c == {"crashed": True, "crash_time_s": 101 * 0.005, "crash_reason": "tilt"}
    X[100:, state.QUATERNION] = [np.cos(0.5), np.sin(0.5), 0, 0]  # 57.3: not yet
    assert not metrics.crash(X, r.body_clearance, 0.005)["crashed"]
    clearance = r.body_clearance.copy()
    clearance[50] = -0.001  # the duct touches the ground
    assert metrics.crash(X, clearance, 0.005)["crash_reason"] == "body contact"
    X[20, 0] = np.nan
    c = metrics.crash(X, clearance, 0.005)
    assert c["crash_reason"] == "non-finite state" and c["crash_time_s"] == 21 * 0.005
    r.X, r.body_clearance = X, clearance
    s = metrics.summarize(r)
    assert s["crashed"] and s["crash_reason"] == "non-finite state"


def test_yaw_rate_counts_only_up_to_the_crash():
    """The tumble after a crash spins the body: its rate is not the controller's."""
    r = _Result()
    r.X[50, state.BODY_RATE] = [0.0, 0.0, 1.5]
    r.X[300:, state.QUATERNION] = [np.cos(0.6), np.sin(0.6), 0, 0]  # tipped: crash at 300
    r.X[301:, state.BODY_RATE] = [0.0, 0.0, 9.0]  # the tumble
    s = metrics.summarize(r)
    assert s["crashed"] and s["crash_time_s"] == 301 * r.plant_dt
    assert s["max_yaw_rate_radps"] == 1.5
    r.X[300, state.BODY_RATE] = [0.0, 0.0, -4.0]  # the crash sample itself counts
    assert metrics.summarize(r)["max_yaw_rate_radps"] == 4.0


def test_recentre_error_counts_only_from_three_seconds_after_the_last_push():
    """A run pushed 0.3 m off at 1 s that is back within 5 cm from 3.5 s on: its error
    from 4 s (3 s after the push) is that 5 cm, whatever the excursion before; pushed at
    2 s instead, the window starts at 5 s. The hop check passes under 0.1 m only."""
    from dash_jax import scenarios
    r = _Result(T=2000)  # 10 s
    t = r.t
    r.X[:, 0] = np.where((t > 1.0) & (t < 3.5), 0.3, 0.0)
    r.X[t >= 3.5, 0] = 0.05
    out = scenarios.recentre(r, [1.0, np.inf])
    assert out["recentre_from_s"] == 1.0 + scenarios.RECENTRE_TIME
    assert out["recentre_error_m"] == pytest.approx(0.05)
    r.X[(t >= 3.5) & (t < 4.5), 0] = 0.3
    assert scenarios.recentre(r, [2.0])["recentre_error_m"] == pytest.approx(0.05)
    assert scenarios.recentre(r, [1.0])["recentre_error_m"] == pytest.approx(0.3)
    assert metrics.settle_error(r, 50.0) == pytest.approx(0.05)  # the last sample
    s = metrics.summarize(r)
    s.update(scenarios.recentre(r, [2.0]))
    name = f"within {scenarios.RECENTRE_RADIUS} m {scenarios.RECENTRE_TIME:g} s after a push"
    assert scenarios.check("hop", s)[name] == (pytest.approx(0.05), True)
    s.update(scenarios.recentre(r, [1.0]))
    assert not scenarios.check("hop", s)[name][1]


def test_hop_gap_after_push_is_the_longest_time_without_a_touchdown():
    """Hops every 0.6 s (0.15 s stance, 0.45 s flight), then a push at 4.0 s and 1.8 s
    of flight before the next touchdown at 6.0 s, then hops again: the gap after the push
    is 6.0 - 4.2 = 1.8 s (the touchdown at 4.2 s comes 0.2 s after the push), the gap
    over the whole run without the push the same; hovering after its touchdown at 6.6 s
    to the end (10 s), 3.4 s. A push after the run's end counts as none."""
    from dash_jax import scenarios
    r = _Result(T=2000)  # 10 s
    t = r.t
    starts = [s for s in np.arange(0.6, 10.0, 0.6) if not 4.3 < s < 6.0] + [6.0]
    for s in starts:
        r.mode[(t >= s - 1e-9) & (t < s + 0.15 - 1e-9)] = 1
    touchdowns = t[metrics.contact_phases(r.mode, r.plant_dt)]
    np.testing.assert_allclose(touchdowns[:7], [0.6, 1.2, 1.8, 2.4, 3.0, 3.6, 4.2], atol=1e-9)
    assert scenarios.hop_gap_after_push(r, [4.0, np.inf]) == pytest.approx(1.8, abs=0.006)
    assert scenarios.hop_gap_after_push(r, []) == pytest.approx(1.8, abs=0.006)
    assert scenarios.hop_gap_after_push(r, [6.5]) == pytest.approx(0.6, abs=0.006)
    # a push after the run's end is one the run did not reach (once a negative gap)
    assert scenarios.hop_gap_after_push(r, [12.0]) == pytest.approx(1.8, abs=0.006)
    assert scenarios.hop_gap_after_push(r, [4.0, 12.0]) == pytest.approx(1.8, abs=0.006)
    assert scenarios.hop_gap_after_push(r, [float(t[-1])]) == pytest.approx(1.8, abs=0.006)
    r.mode[t >= 7.15] = 0  # hovers after its touchdown at 6.6 s
    assert t[metrics.contact_phases(r.mode, r.plant_dt)][-1] == pytest.approx(6.6)
    assert scenarios.hop_gap_after_push(r, [4.0]) == pytest.approx(3.4)


def test_fly_velocity_check_starts_three_seconds_after_a_late_push():
    """An 8 s flight on its reference velocity but for a push at 4.5 s that leaves a
    0.4 m/s error for 0.5 s: the second half's RMS (0.14 m/s) fails the check, the RMS
    from 7.5 s (3 s after the push) sees 0.02 m/s of steady error and passes; pushed
    at 1 s, the window is the second half, which a steady 0.1 m/s error fails."""
    from dash_jax import scenarios
    r = _Result(T=1600)  # 8 s
    t = r.t
    r.reference_velocity[:, 0] = 0.3
    r.X[:, state.VELOCITY.start] = 0.32
    r.X[(t > 4.5) & (t <= 5.0), state.VELOCITY.start] = 0.7
    name = f"velocity RMS error < 0.05 m/s from {scenarios.RECENTRE_TIME:g} s after a push"
    s = metrics.summarize(r)
    assert s["steady_velocity_rms_mps"] == pytest.approx(np.sqrt(0.0004 + 0.16 / 8), 1e-2)
    s.update(scenarios.recentre(r, [4.5]))
    assert s["recovered_velocity_rms_mps"] == pytest.approx(0.02)
    assert scenarios.check("fly", s)[name] == (pytest.approx(0.02), True)
    r.X[:, state.VELOCITY.start] = 0.4
    s.update(scenarios.recentre(r, [1.0]))
    assert s["recovered_velocity_rms_mps"] == pytest.approx(0.1)
    assert not scenarios.check("fly", s)[name][1]
    assert metrics.velocity_rms(r, 50.0) == pytest.approx(0.1)  # the last sample


def test_speed_windows_skip_the_strip_and_measure_forward_speed():
    """Commanded 0.3 m/s along +x; the robot does 0.3 m/s except 0.6 m/s while within
    0.5 m of a strip at x = 1.5: every window away from the strip sees no error; a 0.5
    m/s stretch away from it is caught (its 2 s window means 0.4 m/s); lateral speed is
    not forward speed."""
    r = _Result(T=2400)  # 12 s
    t = r.t
    r.reference_velocity[:, 0] = 0.3
    vx = np.where(np.abs(0.3 * t - 1.5) < 0.69, 0.6, 0.3)  # inside footprint + margin
    r.X[:, state.VELOCITY.start] = vx
    r.X[:, 0] = 0.3 * t
    r.X[:, state.VELOCITY.start + 1] = 0.2  # sideways: not counted
    strip = terrain.with_boxes([((1.5, 0.0, 0.05), (0.2, 0.5, 0.05))])
    out = metrics.speed_windows(r, strip, margin=0.5)
    assert out["speed_windows"] > 5
    assert out["speed_window_error_mps"] == pytest.approx(0.0, abs=1e-12)
    r.X[(t > 9.0) & (t < 10.0), state.VELOCITY.start] = 0.5
    out = metrics.speed_windows(r, strip, margin=0.5)
    assert out["speed_window_error_mps"] == pytest.approx(0.1, abs=0.005)
