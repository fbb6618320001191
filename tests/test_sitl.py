"""The SITL emulator as a real process on loopback UDP, driven by a pymavlink client.

Two emulator processes (`python -m dash_jax.deploy.sitl`), both started when the module
starts (their start-up overlaps the in-process tests), each shared by its checks:
- flight (LCP plant, hop scenario, leg sensor): the telemetry of the standing start,
  message intervals, OFFBOARD denied without and accepted with a setpoint stream,
  arming, hover and climb commands, offboard loss -> AUTO.LAND -> land-detector disarm,
  then SIGTERM and its result files. Its stages run once, in order, on demand
  (`Flight.stage`), so any of its tests alone still works.
- faults (MuJoCo plant, every fault flag, position noise): what the client sees before
  and after fault_after, then SIGINT and its files.
Each has a long --duration as a safety net only. The client's thread drains both links
every millisecond (no socket buffer overflows) and streams setpoints at 50 Hz while
`controls` is set, whatever the test is doing. Python's cyclic garbage collector is off
for the module: a full collection walks every message kept (0.4 s for 200k of them on an
idle core here, longer on a loaded one), a pause that can outlast the offboard loss
timeout, after which the emulator leaves OFFBOARD (the likely cause of a CI run in
which the robot did not climb and no AUTO.LAND came in time). Every message is freed
by reference counting; nothing here needs the collector. Rates are checked on the
packets' own time stamps (the emulator's plant clock: exact) and, generously, on the
wall clock. One XLA compilation cache serves both processes.
"""

import gc
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dash_jax import DashParams, actuation, dynamics, quat, scenarios, sim, state
from dash_jax.deploy import protocol, sitl

mav = protocol.mavlink
REPO = Path(sitl.__file__).resolve().parents[2]
PLANT_DT = 0.005  # [s] the emulator's default plant step
SETPOINT_RATE = 50.0  # [Hz] the client's actuator stream
MIN_RATE = 50.0  # [Hz] wall-clock rate floor of a 200 Hz stream on a loaded 2-core CPU
STARTUP_TIMEOUT = 120.0  # [s] import and compile on a loaded machine
FLOAT32_ATOL = 1e-6  # [m] a float32 field (ODOMETRY, NAMED_VALUE_FLOAT) near 1 m
LOSS_TIMEOUT = 0.3  # [s] the flight process's offboard_loss_timeout
PASSIVE_SAMPLES = 200  # plant steps (1 s at 5 ms) the passive stage lasts at least
HEARTBEAT_RATE = 5.0  # [Hz] both processes: mode changes show within 0.2 s


class Client:
    """The onboard computer's side: a udpin link per emulator link (ports picked by the
    OS). A thread drains both links every millisecond, keeping every message as (wall
    time, message), and streams `controls` at SETPOINT_RATE while it is set (`once`:
    controls sent instead, one packet each), whatever the test is doing."""

    def __init__(self):
        self.px4 = sitl.connect("udpin:127.0.0.1:0", protocol.ONBOARD_COMPONENT)
        self.mocap = sitl.connect("udpin:127.0.0.1:0", protocol.ONBOARD_COMPONENT)
        self.ports = [link.port.getsockname()[1] for link in (self.px4, self.mocap)]
        for link in (self.px4, self.mocap):  # room for a stalled test process (OS cap)
            link.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.log = {}  # message type -> [(wall time, message)]
        self.controls = None
        self.once = []
        self.sent = self.bad_sent = 0
        self.newest_stamp = 0  # [us] the newest ODOMETRY's time_usec
        self.stall = 0.0  # [s] the longest pause of the thread's loop while streaming
        self.lock = threading.Lock()
        self.closed = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def close(self):
        self.closed.set()
        self.thread.join()
        self.px4.close()
        self.mocap.close()

    def _loop(self):
        next_setpoint, last = 0.0, time.monotonic()
        while not self.closed.is_set():
            with self.lock:
                for link in (self.px4, self.mocap):
                    while (msg := link.recv_match(blocking=False)) is not None:
                        kind = msg.get_type()
                        self.log.setdefault(kind, []).append((time.monotonic(), msg))
                        if kind == "ODOMETRY":
                            self.newest_stamp = max(self.newest_stamp, msg.time_usec)
                now = time.monotonic()
                if self.controls is not None:  # a pause that could cost a setpoint
                    self.stall = max(self.stall, now - last)
                last = now
                if self.controls is not None and now >= next_setpoint:
                    next_setpoint = max(next_setpoint + 1.0 / SETPOINT_RATE, now)
                    controls = self.once.pop(0) if self.once else self.controls
                    self.bad_sent += int(not np.all(np.abs(controls) <= 1.0))  # NaN too
                    self.px4.mav.set_actuator_control_target_send(
                        int(now * 1e6), protocol.ACTUATOR_GROUP, protocol.PX4_SYSTEM,
                        protocol.PX4_COMPONENT, [float(u) for u in controls])
                    self.sent += 1
            time.sleep(0.001)

    def stream(self, controls):
        with self.lock:
            self.controls = controls

    def send_once(self, controls):
        with self.lock:
            self.once.append(controls)

    def wait(self, seconds, until=None):
        """Wait `seconds` or until until() is true; returns whether it became true."""
        end = time.monotonic() + seconds
        while True:
            if until is not None and until():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.002)

    def wait_plant(self, seconds, timeout=STARTUP_TIMEOUT):
        """Wait until the emulator's clock (the newest ODOMETRY's stamp) has gone on by
        `seconds` [s]: on a loaded machine it lags the wall clock (a CI run saw a
        third of real time while a test worker compiled beside it), and a manoeuvre
        timed on the wall clock would then last a third as long on the robot."""
        end = self.newest_stamp + seconds * 1e6
        assert self.wait(timeout, lambda: self.newest_stamp >= end), \
            "the emulator's clock stopped"

    def timed(self, kind, since=-math.inf, until=math.inf):
        with self.lock:
            return [(t, m) for t, m in self.log.get(kind, []) if since <= t < until]

    def of(self, kind, since=-math.inf, until=math.inf):
        return [m for _, m in self.timed(kind, since, until)]

    def command(self, command, *params, timeout=5.0):
        """COMMAND_LONG to PX4; its COMMAND_ACK's result."""
        start = time.monotonic()
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        with self.lock:
            self.px4.mav.command_long_send(protocol.PX4_SYSTEM, protocol.PX4_COMPONENT,
                                           command, 0, *p)
        acks = lambda: [m for m in self.of("COMMAND_ACK", start) if m.command == command]
        assert self.wait(timeout, acks), f"no COMMAND_ACK of command {command}"
        return acks()[0].result

    def request_offboard(self, tries=20, spacing=0.25):
        """MAV_CMD_DO_SET_MODE to OFFBOARD until ACCEPTED (at most `tries`, `spacing` [s]
        apart); the last result. The emulator's clock may lag the
        wall clock on a loaded machine (two test workers, a compile beside it): a stall
        longer than 1 / OFFBOARD_MIN_RATE restarts its proof of the stream
        (OFFBOARD_PROOF_S), so a stream of 1.2 s on the wall clock can still be short
        there. The deploy loop asks again too (`runtime.Deploy._engage`)."""
        for attempt in range(tries):
            if attempt:
                self.wait(spacing)
            result = self.command(mav.MAV_CMD_DO_SET_MODE,
                                  mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                  protocol.PX4_MAIN_MODE["OFFBOARD"])
            if result == mav.MAV_RESULT_ACCEPTED:
                break
        return result

    def heartbeat_until(self, predicate, since, timeout):
        """Wait for a HEARTBEAT after `since` with predicate(msg); its receipt time."""
        found = lambda: [t for t, m in self.timed("HEARTBEAT", since) if predicate(m)]
        assert self.wait(timeout, found), (
            f"no such HEARTBEAT (the client's longest stall while streaming "
            f"{self.stall:.3f} s)")
        return found()[0]


class Process:
    """An emulator process on the client's ports, started at once; stdout collected by a
    thread."""

    def __init__(self, client, args, cache):
        self.client = client
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=cache,
                   PYTHONPATH=os.pathsep.join([str(REPO)] + [p for p in [os.environ.get(
                       "PYTHONPATH")] if p]))
        px4, mocap = client.ports
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dash_jax.deploy.sitl", "--px4-url",
             f"udpout:127.0.0.1:{px4}", "--mocap-url", f"udpout:127.0.0.1:{mocap}", *args],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout),
                         daemon=True).start()

    def ready(self):
        """Wait for the ready line and the first HEARTBEAT."""
        c = self.client
        ready = lambda: any(line.startswith("sitl: ready") for line in self.lines)
        c.wait(STARTUP_TIMEOUT, lambda: ready() or self.proc.poll() is not None)
        assert ready(), "no ready line:\n" + self.output()
        assert c.wait(10.0, lambda: c.of("HEARTBEAT")), self.output()

    def output(self):
        return "".join(self.lines)

    def finish(self, timeout=30.0):
        """Wait for the process to end (killed after `timeout` [s]); its exit code."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("xla_cache"))


@pytest.fixture(scope="module")
def standing():
    params = DashParams.default()
    return params, float(dynamics.standing_height(params))


def _pwm_controls(params, thrust):
    """controls (8,) of equal ESC pulses for propeller thrust [N], vanes centred."""
    pwm = np.asarray(actuation.motor_command(params, thrust).pwm, float)
    return protocol.encode_actuators(pwm, np.zeros(4), float(params.vane_angle_max))


def _mode(msg):
    return protocol.px4_mode_name(msg.custom_mode)


class Flight:
    """The flight process and its stages; `stage(name)` runs the stages up to name once
    and returns what that one observed."""

    ORDER = ("passive", "offboard", "armed", "maneuvers", "landing", "terminated")

    def __init__(self, client, process, params, out):
        self.client, self.process, self.params, self.out = client, process, params, out
        self.done = {}
        mg = float(params.total_mass * params.gravity)
        # compiled here, not while the stream must keep going
        self.commands = {"idle": protocol.disarmed_actuators(),
                         "hover": _pwm_controls(params, mg),
                         "brake": _pwm_controls(params, 0.7 * mg)}

    def stage(self, name):
        """A stage that failed fails every later call the same way: running it again
        would start from the state the failure left (a stream already on, say) and report
        a misleading second failure."""
        for stage in self.ORDER[:self.ORDER.index(name) + 1]:
            if stage not in self.done:
                try:
                    self.done[stage] = getattr(self, "_" + stage)()
                except BaseException as error:
                    self.done[stage] = error
                    raise
            if isinstance(self.done[stage], BaseException):
                raise RuntimeError(f"stage {stage!r} failed earlier") from self.done[stage]
        return self.done[name]

    def _passive(self):
        """At least 1 s on the wall clock and PASSIVE_SAMPLES plant steps: the
        emulator's clock lags the wall clock when a test worker compiles beside it (a
        CI run once saw 64 steps in the wall second), and the checks of the standing
        start need the spring to have settled."""
        c = self.client
        self.process.ready()
        start = time.monotonic()
        c.wait(1.0)
        c.wait(STARTUP_TIMEOUT, lambda: len(c.of("ODOMETRY")) >= PASSIVE_SAMPLES)
        return {"start": start, "end": time.monotonic()}

    def _offboard(self):
        c = self.client
        custom = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        r = {"denied": c.command(mav.MAV_CMD_DO_SET_MODE, custom,
                                 protocol.PX4_MAIN_MODE["OFFBOARD"]),
             "loiter": c.command(mav.MAV_CMD_DO_SET_MODE, custom,
                                 protocol.PX4_MAIN_MODE["AUTO"], 3),
             "imu_50hz": c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                   mav.MAVLINK_MSG_ID_HIGHRES_IMU, 20000),
             "odometry_interval": c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                            mav.MAVLINK_MSG_ID_ODOMETRY, 20000)}
        r["stream_start"] = time.monotonic()
        c.stream(self.commands["idle"])
        c.wait(1.2)
        r["stream_end"] = time.monotonic()
        r["imu_default"] = c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                     mav.MAVLINK_MSG_ID_HIGHRES_IMU, 0)
        r["accepted"] = c.request_offboard()
        r["heartbeat"] = c.heartbeat_until(lambda m: _mode(m) == "OFFBOARD",
                                           r["stream_end"], 5.0)
        return r

    def _armed(self):
        c = self.client
        start = time.monotonic()
        result = c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.heartbeat_until(lambda m: protocol.is_armed(m.base_mode), start, 2.0)
        return {"result": result}

    def _maneuvers(self):
        c, w = self.client, {}
        w["hover"] = time.monotonic()
        c.stream(self.commands["hover"])
        nan = self.commands["hover"].copy()
        nan[0] = np.nan
        c.wait_plant(0.2)
        c.send_once(nan)
        c.wait_plant(0.2)
        w["high"] = time.monotonic()
        high = self.commands["hover"].copy()
        high[protocol.MOTOR_CHANNELS] = 1.5  # out of range: clipped to full speed
        c.stream(high)
        c.wait_plant(0.12)
        w["brake"] = time.monotonic()
        c.stream(self.commands["brake"])
        c.wait_plant(0.2)
        w["end"] = time.monotonic()
        return w

    def _landing(self):
        c = self.client
        c.stream(None)
        stop = time.monotonic()
        land = c.heartbeat_until(lambda m: _mode(m) == "AUTO.LAND", stop, 3.0)
        disarm = c.heartbeat_until(lambda m: not protocol.is_armed(m.base_mode), land, 10.0)
        return {"stop": stop, "land": land, "disarm": disarm}

    def _terminated(self):
        self.process.proc.send_signal(signal.SIGTERM)
        code = self.process.finish()
        self.client.wait(0.2)  # the last packets in the socket buffers
        with open(os.path.join(self.out, "sitl_events.json")) as fh:
            events = json.load(fh)
        return {"code": code, "events": events,
                "result": sim.SimResult.load(os.path.join(self.out, "sitl_result.npz")),
                "actuators": dict(np.load(os.path.join(self.out, "sitl_actuators.npz")))}


FAULT_AFTER = 0.5  # [s]
DROP, DELAY, POSITION_NOISE = 0.5, 0.1, 0.01  # [-], [s], [m]
SAFETY_DURATION = "180"  # [s] the processes end by a signal, this is a net


@pytest.fixture(scope="module", autouse=True)
def emulators(cache, standing, tmp_path_factory):
    """Both processes, started before the first test so that their start-up (import,
    compilation) overlaps the in-process tests and each other."""
    folders = {name: tmp_path_factory.mktemp(name) for name in ("flight", "faults")}
    args = {"flight": ["--scenario", "hop", "--leg-sensor", "--heartbeat-rate",
                       str(HEARTBEAT_RATE), "--offboard-loss-timeout", str(LOSS_TIMEOUT)],
            "faults": ["--plant", "mujoco", "--fault-after", str(FAULT_AFTER),
                       "--drop-mocap", str(DROP), "--mocap-delay-ms", str(DELAY * 1e3),
                       "--nan-mocap", "--stop-heartbeat", "--heartbeat-rate",
                       str(HEARTBEAT_RATE), "--noise", str(POSITION_NOISE), "0", "0", "0",
                       "0", "--seed", "3"]}
    clients, processes = {}, {}
    collecting = gc.isenabled()
    gc.disable()  # the module docstring says why
    try:
        for name in ("flight", "faults"):
            clients[name] = Client()
            processes[name] = Process(clients[name], args[name] + [
                "--duration", SAFETY_DURATION, "--out", str(folders[name])], cache)
        yield {name: (clients[name], processes[name], folders[name]) for name in processes}
    finally:
        if collecting:
            gc.enable()
        for process in processes.values():
            process.finish(timeout=0.1)
        for client in clients.values():
            client.close()


@pytest.fixture(scope="module")
def flight(emulators, standing):
    client, process, out = emulators["flight"]
    return Flight(client, process, standing[0], str(out))


# ---- configuration and helpers (in process) -------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("scenario", "jump"), ("plant", "mjx"), ("plant_dt", 0.0), ("plant_dt", float("nan")),
    ("px4_url", "127.0.0.1:14540"), ("mocap_url", "udpout:localhost"),
    ("attitude_rate", -1.0), ("heartbeat_rate", 0.0), ("motor_time_constant", -0.01),
    ("servo_rate", 0.0), ("offboard_loss_timeout", 0.0), ("noise", (0.0,) * 4),
    ("noise", (0.0, -1.0, 0.0, 0.0, 0.0)), ("fault_after", -1.0), ("drop_mocap", 1.5),
    ("mocap_delay", -0.1), ("seed", -1), ("duration", 0.0), ("attitude_filter", -0.1),
    ("attitude_filter", float("nan"))])
def test_config_rejects_bad_field(field, value):
    with pytest.raises(ValueError, match=f"SitlConfig.{field}"):
        sitl.SitlConfig(**{field: value})


def test_mujoco_plant_dt_must_be_whole_timesteps():
    sitl.SitlConfig(plant="mujoco", plant_dt=0.004)
    with pytest.raises(ValueError, match="plant_dt"):
        sitl.SitlConfig(plant="mujoco", plant_dt=0.0045)


def test_options_build_the_config():
    import argparse

    parser = argparse.ArgumentParser()
    sitl.add_arguments(parser)
    assert sitl.config_from_args(parser.parse_args([])) == sitl.SitlConfig()
    args = parser.parse_args(["--scenario", "traverse", "--plant", "mujoco", "--duration",
                              "3", "--out", "o", "--leg-sensor", "--drop-mocap", "0.25",
                              "--mocap-delay-ms", "40", "--nan-mocap", "--stop-heartbeat",
                              "--fault-after", "0.5", "--seed", "7", "--noise", "0.01",
                              "0.02", "0.03", "0.04", "0.05", "--plant-dt", "0.004",
                              "--attitude-rate", "100", "--mocap-rate", "120",
                              "--offboard-loss-timeout", "0.4", "--attitude-filter-ms",
                              "100"])
    assert sitl.config_from_args(args) == sitl.SitlConfig(
        scenario="traverse", plant="mujoco", duration=3.0, out="o", leg_sensor=True,
        drop_mocap=0.25, mocap_delay=0.04, nan_mocap=True, stop_heartbeat=True,
        fault_after=0.5, seed=7, noise=(0.01, 0.02, 0.03, 0.04, 0.05), plant_dt=0.004,
        attitude_rate=100.0, mocap_rate=120.0, offboard_loss_timeout=0.4,
        attitude_filter=0.1)
    # PX4's attitude filter: off without noise, the simulator's with it, or as given
    assert sitl.SitlConfig().attitude_time_constant == 0.0
    noisy = sitl.SitlConfig(noise=(0.0, 0.01, 0.0, 0.0, 0.0))
    assert noisy.attitude_time_constant == sim.ATTITUDE_FILTER > 0
    assert sitl.config_from_args(args).attitude_time_constant == 0.1


def test_px4_sends_its_filtered_attitude():
    """With attitude noise the attitude PX4 sends is the filter's estimate, under a fifth
    of the measurement's error at a fixed state; with the filter off it is the
    measurement itself."""
    import types

    sigma = math.radians(0.5)
    x = np.asarray(state.make_state((0.0, 0.0, 1.0), quat.from_axis_angle([1.0, 1.0, 0], 0.1)))
    errors = {}
    for tau in (None, 0.0):
        config = sitl.SitlConfig(noise=(0.0, sigma, 0.0, 0.02, 0.0), attitude_filter=tau)
        px4 = types.SimpleNamespace(config=config, _fuse_jit=sitl.attitude_filter(config),
                                    attitude_prior=x[state.QUATERNION].copy())
        rng, out = np.random.default_rng(4), []
        for _ in range(400):
            y = sitl.measure(x, config.noise, rng)
            sent = sitl.Emulator._px4_view(px4, y)
            if tau == 0.0:
                np.testing.assert_array_equal(sent, y)
            np.testing.assert_array_equal(np.delete(sent, state.QUATERNION),
                                          np.delete(y, state.QUATERNION))
            out.append(np.asarray(quat.difference(sent[state.QUATERNION],
                                                  x[state.QUATERNION])))
        errors[tau] = float(np.sqrt(np.mean(np.square(out[100:]))))
    assert errors[0.0] == pytest.approx(sigma, rel=0.15)
    assert errors[None] < 0.2 * sigma


def test_measure_draws_each_channel_alone():
    x = np.asarray(state.make_state((0.1, 0.2, 0.9), quat.from_axis_angle([1.0, 0, 0], 0.3),
                                    0.01, (0.5, 0.0, -0.2), (0.1, 0.2, 0.3)))
    rng = np.random.default_rng(0)
    assert np.array_equal(sitl.measure(x, (0.0,) * 5, rng), x)
    draws = np.stack([sitl.measure(x, (0.0, 0.05, 0.0, 0.0, 0.0), rng) for _ in range(2000)])
    assert np.array_equal(draws[:, state.POSITION], np.tile(x[state.POSITION], (2000, 1)))
    assert np.allclose(np.linalg.norm(draws[:, state.QUATERNION], axis=1), 1.0)
    # the rotation angle of a Gaussian rotation vector (0.05 rad per axis): RMS 0.05 sqrt 3
    angle = 2.0 * np.arccos(np.clip(np.abs(draws[:, state.QUATERNION] @ x[state.QUATERNION]),
                                    0.0, 1.0))
    assert np.sqrt(np.mean(angle**2)) == pytest.approx(0.05 * np.sqrt(3.0), rel=0.1)
    draws = np.stack([sitl.measure(x, (0.02, 0.0, 0.0, 0.0, 0.0), rng) for _ in range(2000)])
    assert np.std(draws[:, state.POSITION] - x[state.POSITION]) == pytest.approx(0.02,
                                                                                rel=0.1)
    assert np.array_equal(draws[:, state.NQ:], np.tile(x[state.NQ:], (2000, 1)))


def test_only_an_airborne_start_is_held(params):
    for name, held in (("hop", False), ("hover", False), ("traverse", False), ("fly", True)):
        sc = scenarios.SCENARIOS[name](params)
        assert sitl.airborne(params, sc.task.terrain, sc.x0) is held, name


def test_land_command_brakes_descends_and_rights(params):
    import jax
    import jax.numpy as jnp

    from dash_jax import attitude

    gains = attitude.AttitudeGains()
    land = jax.jit(sitl.land_command, static_argnums=1)
    speed = float(actuation.motor_speed_for_thrust(params, params.total_mass
                                                   * params.gravity))
    speeds = jnp.full(2, speed)
    thrust = lambda pwm: float(actuation.propeller_thrust(
        params, actuation.esc_speed(params, jnp.asarray(pwm))))
    mg = float(params.total_mass * params.gravity)
    at = lambda vz, q=(1.0, 0, 0, 0): land(
        params, gains, state.make_state((0, 0, 1.0), q, velocity=(0, 0, vz)), speeds)
    # at the landing speed it holds the weight; slower (at rest) it sinks, faster it brakes
    assert thrust(at(-sitl.LAND_SPEED)[0]) == pytest.approx(mg, rel=1e-3)
    assert thrust(at(0.0)[0]) < mg < thrust(at(-1.5)[0])
    assert thrust(at(-20.0)[0]) == pytest.approx(float(params.thrust_max), rel=1e-3)
    pwm, vanes = at(-sitl.LAND_SPEED, quat.from_axis_angle([1.0, 0.0, 0.0], 0.2))
    moment = actuation.thrust_wrench(params, thrust(pwm), vanes).moment
    assert moment[0] < 0 and abs(moment[1]) < 1e-9 * abs(moment[0]) + 1e-12


# ---- the flight process ---------------------------------------------------------------
def test_telemetry_describes_the_standing_start(flight, standing):
    params, z0 = standing
    c, w = flight.client, flight.stage("passive")
    beats = c.of("HEARTBEAT")
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in beats} == {
        (protocol.PX4_SYSTEM, protocol.PX4_COMPONENT)}
    assert all(m.autopilot == mav.MAV_AUTOPILOT_PX4 and m.type == mav.MAV_TYPE_GENERIC
               and _mode(m) == "MANUAL" and not protocol.is_armed(m.base_mode)
               and m.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
               and m.system_status == mav.MAV_STATE_STANDBY for m in beats)
    window = w["end"] - w["start"]
    for kind in ("ATTITUDE_QUATERNION", "HIGHRES_IMU", "ODOMETRY", "NAMED_VALUE_FLOAT"):
        rate = len(c.of(kind, w["start"], w["end"])) / window
        assert MIN_RATE < rate < 300.0, (kind, rate)
    odometry = c.of("ODOMETRY", until=w["end"])
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in odometry} == {
        (protocol.PX4_SYSTEM, protocol.MOCAP_COMPONENT)}
    # every sample of the plant clock, none lost or repeated
    stamps = np.array([m.time_usec for m in odometry])
    assert stamps[0] == 0 and np.all(np.diff(stamps) == 5000)
    first = odometry[0]
    assert (first.x, first.y) == (0.0, 0.0)
    assert first.z == pytest.approx(-z0, abs=FLOAT32_ATOL)  # NED: z down
    assert all(m.frame_id == m.child_frame_id == mav.MAV_FRAME_LOCAL_NED
               and m.estimator_type == mav.MAV_ESTIMATOR_TYPE_MOCAP
               and math.isnan(m.pose_covariance[0]) for m in odometry)
    # standing on the leg: the base is z0 - s above the foot, the spring rings below z0
    leg = {m.time_boot_ms: m.value for m in c.of("NAMED_VALUE_FLOAT", until=w["end"])
           if m.name == protocol.LEG_SENSOR_NAME}
    pairs = np.array([(-m.z, leg[m.time_usec // 1000]) for m in odometry
                      if m.time_usec // 1000 in leg])
    assert len(pairs) > 100
    assert np.allclose(pairs[:, 0], z0 - pairs[:, 1], atol=2 * FLOAT32_ATOL)
    assert 0.0 <= pairs[:, 1].min() and pairs[:, 1].max() < float(params.leg_travel)
    assert pairs[:, 1].max() > 0.005  # it did sink onto the spring
    for m in c.of("ATTITUDE_QUATERNION", until=w["end"]):
        assert (m.q1, m.q2, m.q3, m.q4) == (1.0, 0.0, 0.0, 0.0)
    # the accelerometer reads the specific force: -g along FRD z at rest, on average
    imu = c.of("HIGHRES_IMU", w["start"], w["end"])
    assert np.mean([m.zacc for m in imu]) == pytest.approx(-float(params.gravity), abs=0.5)
    assert max(abs(m.xacc) + abs(m.yacc) + abs(m.xgyro) for m in imu) < 1e-6


def test_message_intervals(flight):
    c, r = flight.client, flight.stage("offboard")
    assert r["imu_50hz"] == r["imu_default"] == mav.MAV_RESULT_ACCEPTED
    assert r["odometry_interval"] == mav.MAV_RESULT_DENIED  # not a PX4 stream
    imu = [m.time_usec for m in c.of("HIGHRES_IMU", r["stream_start"], r["stream_end"])]
    attitude = [m.time_boot_ms for m in c.of("ATTITUDE_QUATERNION", r["stream_start"],
                                             r["stream_end"])]
    assert len(imu) > 20 and set(np.diff(imu)) == {20000}
    assert set(np.diff(attitude)) == {5}  # unchanged
    assert c.wait(2.0, lambda: len(c.of("HIGHRES_IMU", r["heartbeat"])) > 10)
    later = [m.time_usec for m in c.of("HIGHRES_IMU", r["heartbeat"])]
    assert set(np.diff(later)) == {5000}  # back to the default rate


def test_offboard_needs_a_setpoint_stream(flight):
    c, r = flight.client, flight.stage("offboard")
    assert r["denied"] == mav.MAV_RESULT_DENIED
    assert r["loiter"] == mav.MAV_RESULT_DENIED  # a mode the emulator does not have
    assert all(_mode(m) == "MANUAL" for m in c.of("HEARTBEAT", until=r["stream_end"]))
    assert r["accepted"] == mav.MAV_RESULT_ACCEPTED


def test_arming_and_thrust_commands(flight, standing):
    params, z0 = standing
    c = flight.client
    assert flight.stage("armed")["result"] == mav.MAV_RESULT_ACCEPTED
    w = flight.stage("maneuvers")
    # first: the stream never stopped long enough for the emulator to leave OFFBOARD
    # (were it to, the hover and climb checks below would fail for that reason)
    modes = [(_mode(m), protocol.is_armed(m.base_mode))
             for m in c.of("HEARTBEAT", w["hover"] + 0.1, w["end"])]
    assert modes and set(modes) == {("OFFBOARD", True)}, (
        f"{sorted(set(modes))}; the client's longest stall while streaming "
        f"{c.stall:.3f} s (offboard loss timeout {LOSS_TIMEOUT} s)")
    hover = c.of("ODOMETRY", w["hover"] + 0.1, w["high"])
    height = np.array([-m.z for m in hover])
    # the hover thrust carries the weight: the leg unloads and the robot holds or rises
    assert height.min() > z0 - float(params.leg_travel)
    assert height[-1] >= height[0] - 1e-3 and -hover[-1].vz > -0.05
    climb = c.of("ODOMETRY", w["high"], w["end"])
    rise = np.array([-m.vz for m in climb])  # NED: up is -z
    assert rise.max() > 0.5 and rise.max() > -hover[-1].vz + 0.3


def test_offboard_loss_lands_and_disarms(flight, standing):
    params, z0 = standing
    c, r = flight.client, flight.stage("landing")
    # AUTO.LAND after offboard_loss_timeout (heartbeat period and scheduling on top)
    period = 1.0 / SETPOINT_RATE
    assert LOSS_TIMEOUT - period < r["land"] - r["stop"] < LOSS_TIMEOUT + 1.0
    descent = c.of("ODOMETRY", r["land"], r["disarm"])
    assert max(m.vz for m in descent) > 0.3  # NED: going down
    assert -descent[-1].z == pytest.approx(z0, abs=float(params.leg_travel))
    assert all(_mode(m) == "AUTO.LAND" for m in c.of("HEARTBEAT", r["land"]))


def test_sigterm_writes_the_results(flight, standing):
    params, z0 = standing
    r = flight.stage("terminated")
    assert r["code"] == 0, flight.process.output()
    summary = r["events"]["summary"]
    events = [e["event"] for e in r["events"]["events"]]
    order = ["OFFBOARD denied", "mode MANUAL -> OFFBOARD", "armed in OFFBOARD",
             "offboard engaged", "mode OFFBOARD -> AUTO.LAND (offboard lost",
             "disarmed in AUTO.LAND (land detector)"]
    found = [next(i for i, e in enumerate(events) if e.startswith(o)) for o in order]
    assert found == sorted(found), events
    c = flight.client
    assert summary["received"]["SET_ACTUATOR_CONTROL_TARGET"] == c.sent
    assert summary["actuator_packets"] == c.sent == len(r["actuators"]["t"])
    assert summary["rejected_setpoints"] == c.bad_sent > 3
    assert summary["sent"]["ODOMETRY"] == len(c.of("ODOMETRY"))
    assert summary["offboard_engaged_at"] < summary["disarmed_at"]
    applied = r["actuators"]["applied"]
    assert np.all(np.isfinite(applied)) and np.all(np.abs(applied) <= 1.0)
    assert np.isnan(r["actuators"]["controls"]).any()  # as received
    result = r["result"]
    assert result.t[0] == pytest.approx(PLANT_DT)
    assert np.allclose(np.diff(result.t), PLANT_DT)
    assert np.all(np.isfinite(result.X)) and np.all(result.step_status == 0)
    assert 0.0 <= result.thrust.min() and result.thrust.max() <= float(params.thrust_max)
    # the record starts standing at engagement and includes the climb
    assert state.position(result.X)[:, 2].max() > z0 + 0.1
    assert result.X[0, 2] == pytest.approx(z0, abs=float(params.leg_travel))
    sc = scenarios.SCENARIOS["hop"](params)
    metrics = scenarios.evaluate("hop", result, sc)
    assert not metrics["crashed"] and metrics["max_tilt_deg"] < 1.0
    assert r["events"]["metrics"]["hops"] == metrics["hops"]


# ---- the fault process ----------------------------------------------------------------
def test_faults_are_visible_after_fault_after(emulators):
    client, process, out = emulators["faults"]
    process.ready()
    client.stream(protocol.disarmed_actuators())
    client.wait(1.1)
    assert client.request_offboard() == mav.MAV_RESULT_ACCEPTED
    assert client.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    client.wait(FAULT_AFTER + 0.8)
    client.stream(None)
    process.proc.send_signal(signal.SIGINT)
    assert process.finish() == 0, process.output()
    client.wait(0.2)  # the last packets in the socket buffers
    with open(out / "sitl_events.json") as fh:
        report = json.load(fh)
    summary = report["summary"]
    engaged = summary["offboard_engaged_at"]
    start = next(e["t"] for e in report["events"] if e["event"].startswith("faults started"))
    assert start == pytest.approx(engaged + FAULT_AFTER, abs=PLANT_DT + 1e-9)
    odometry = client.timed("ODOMETRY")
    stamps = np.array([m.time_usec for _, m in odometry]) * 1e-6
    nan = np.array([math.isnan(m.x) and math.isnan(m.y) and math.isnan(m.z)
                    for _, m in odometry])
    before, after = stamps < start - 1e-9, stamps >= start - 1e-9
    # position NaN exactly from the fault on, velocity and attitude still finite
    assert not nan[before].any() and nan[after].all() and after.sum() > 50
    assert all(math.isfinite(m.vz) and math.isfinite(m.q[0]) for _, m in odometry)
    # before the fault: every sample, with the position noise asked for
    assert np.allclose(np.diff(stamps[before]), PLANT_DT)
    x = np.array([m.x for _, m in odometry])[before]
    assert np.std(x) == pytest.approx(POSITION_NOISE, rel=0.3)
    # after: about half of the samples dropped ...
    span = stamps[after].max() - start
    kept = after.sum() / (span / PLANT_DT + 1)
    assert 0.3 < kept < 0.7
    # every sample from the fault to the last step was dropped or delayed; the client got
    # every packet sent, the delayed ones of the run's last DELAY s excepted
    assert summary["mocap_dropped"] + summary["mocap_delayed"] == round(
        (summary["plant_time_s"] - start) / PLANT_DT)
    assert len(odometry) == summary["sent"]["ODOMETRY"]
    # ... and the rest arriving DELAY of plant time later than the undelayed ones did. The
    # plant clock at an arrival is that of the last attitude packet received by then (the
    # client drains the px4 link first): wall-clock lag would count the plant falling
    # behind real time on a loaded machine as delay (0.68 s once on CI).
    attitude = client.timed("ATTITUDE_QUATERNION")
    attitude_wall = np.array([t for t, _ in attitude])
    attitude_plant = np.array([m.time_boot_ms for _, m in attitude]) * 1e-3
    arrival = np.array([t for t, _ in odometry])
    last = np.searchsorted(attitude_wall, arrival, side="right") - 1
    assert (last >= 0).all()
    lag = attitude_plant[last] - stamps
    extra = np.median(lag[after]) - np.median(lag[before])
    assert DELAY - 0.03 < extra < DELAY + 0.03
    # no HEARTBEAT from the fault on, while the attitude stream goes on
    fault_wall = next(t for t, m in attitude if m.time_boot_ms >= round(start * 1e3))
    beats = [t for t, _ in client.timed("HEARTBEAT")]
    assert any(t < fault_wall for t in beats)
    assert not any(t > fault_wall + 0.05 for t in beats)
    assert len([t for t, _ in attitude if t > fault_wall + 0.05]) > MIN_RATE
    assert {f.split("/")[-1] for f in report["files"]} == {
        "sitl_result.npz", "sitl_actuators.npz", "sitl_events.json"}
    assert sim.SimResult.load(str(out / "sitl_result.npz")).X.shape[1] == state.NX
