"""Software-in-the-loop twin of the robot: a real-time plant that speaks PX4's MAVLink.

The deploy loop (`dash_jax.deploy.runtime`) talks to PX4 v1.13 and to a motion-capture
bridge over UDP (`protocol`). This module stands in for both on loopback: it runs the
simulated robot (`plants.LCPPlant`, one jitted step, or `plants.MuJoCoPlant` on the host)
on the wall clock and exchanges with the deploy side what PX4 and the mocap bridge would,
through pymavlink (MAVLink 2: ODOMETRY is #331, beyond MAVLink 1's ids).

What it emulates:
- one loop at `plant_dt` on the wall clock, scheduled by absolute deadlines
  (`time.perf_counter`): iteration k starts at boot + k plant_dt (boot: the start of
  `Emulator.run`), so the plant time t_k = k plant_dt never drifts from the wall clock;
  a late iteration is not skipped, the next ones run at once until the loop has caught
  up (every iteration that starts more than one plant_dt late counts as an overrun).
  Iteration k: drain every received message on both links (non-blocking), run the
  supervisor (offboard loss, faults), send the telemetry due at t_k, which describes the
  state x(t_k) and is stamped t_k (the sample time: `time_boot_ms`, `time_usec` on the
  boot clock), then step the actuators and the plant from t_k to t_k+1 under the
  commands received so far. The first packets therefore describe the scenario's start
  state exactly. Sending before stepping keeps every packet causal: a sample is never of
  a state later than its time stamp.
- PX4 link (`px4_url`, sysid `PX4_SYSTEM`, compid `PX4_COMPONENT`): HEARTBEAT at
  heartbeat_rate (type MAV_TYPE_GENERIC, autopilot MAV_AUTOPILOT_PX4, base_mode
  CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed, custom_mode `protocol.px4_custom_mode`
  of the mode, system_status STANDBY / ACTIVE when armed); ATTITUDE_QUATERNION (q NED <-
  FRD, body rate FRD) and HIGHRES_IMU (gyro FRD [rad/s]; accelerometer: the specific
  force R^T (a - g) in FRD [m/s^2], g = (0, 0, -9.81) the world's gravity and a the
  world acceleration of the base over the plant step that ended at t_k,
  (v_k - v_k-1) / plant_dt, so a robot at rest reads (0, 0, -9.81); fields_updated 0x3F
  says that only those six are valid, every other field is 0) at attitude_rate; with
  `leg_sensor`, NAMED_VALUE_FLOAT `LEG_SENSOR_NAME`, the leg compression [m], at
  attitude_rate. MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id 31, 105 or, with the leg
  sensor, 251; param2 interval [us], 0: default rate, -1: off) changes a stream's rate; a
  stream never goes faster than one message per plant step.
- mocap link (`mocap_url`, sysid `PX4_SYSTEM`, compid `MOCAP_COMPONENT`): ODOMETRY at
  mocap_rate, frame_id and child_frame_id MAV_FRAME_LOCAL_NED: base position and
  velocity NED, q NED <- FRD, body rate FRD, covariances unknown (first element NaN),
  estimator_type MAV_ESTIMATOR_TYPE_MOCAP, quality 0 (unknown).
- both links are pymavlink `udpout:` connections to the deploy side's `udpin:` ports; the
  deploy side replies to the address it learned, so commands and setpoints arrive on the
  same sockets (`udpin:` URLs work too: the emulator then sends to every peer that has
  sent it a packet, nothing before the first).
- sensor noise: `noise` (5,) standard deviations of `sim.NOISE_CHANNELS`, drawn with
  numpy like `sim.measure` (position, body rotation vector, velocity, body rate, leg),
  independently for the PX4 side (one draw per plant step that sends anything, shared by
  attitude, gyro and leg) and for the mocap side (one per ODOMETRY); the accelerometer is
  exact (no noise channel for it). The attitude sent is PX4's estimate: the complementary
  filter the simulator's loop runs (`estimation.fuse_attitude` at attitude_rate, time
  constant `attitude_filter`, by default `sim.attitude_filter_for(noise)`: on with any
  noise, off without), so the deploy side reads what the Monte Carlo's controller reads.
- modes (PX4 v1.13, simplified): MANUAL at boot, OFFBOARD, AUTO.LAND. MAV_CMD_DO_SET_MODE
  (param1 base mode with CUSTOM_MODE_ENABLED, param2 main mode, param3 sub mode) to
  MANUAL or AUTO.LAND is accepted, to OFFBOARD only with a live setpoint stream: a
  SET_ACTUATOR_CONTROL_TARGET of group `ACTUATOR_GROUP` (target system 0 or
  `PX4_SYSTEM`) with no gap longer than 1 / `OFFBOARD_MIN_RATE` for the last
  `OFFBOARD_PROOF_S` s and the last one at most that gap ago; anything else is DENIED.
  MAV_CMD_COMPONENT_ARM_DISARM: param1 1 arms a disarmed vehicle (in OFFBOARD only
  while the stream is alive: the last setpoint at most offboard_loss_timeout old; in
  MANUAL there is no RC check), param1 0 disarms at once in any state. Real PX4 refuses
  to disarm a flying vehicle unless param2 is the force code 21196; this emulator does
  not check. Every COMMAND_LONG is answered with a COMMAND_ACK (other commands:
  MAV_RESULT_UNSUPPORTED).
- offboard loss (COM_OF_LOSS_T = offboard_loss_timeout): in OFFBOARD, no setpoint for
  that long switches an armed vehicle to AUTO.LAND and a disarmed one back to MANUAL.
- actuators: armed in OFFBOARD, the latest setpoint acts (sample and hold); its
  controls are cleaned before anything uses them: a non-finite channel keeps the
  previous value of that channel, every channel is clipped to [-1, 1] (each packet that
  needed either counts as a rejected setpoint). `protocol.decode_actuators` gives the
  two ESC pulses and four vane angles; each rotor's speed target is `actuation.esc_speed`
  of its pulse, capped at motor_speed_max (the rotor cannot spin faster than its loaded
  top speed), and the rotor speed follows it with the first-order lag of
  motor_time_constant (`actuation.lag_factor`); the plant's propeller thrust is
  `actuation.propeller_thrust` of the two speeds (equal pulses give c1 W^2 + c2 W^2;
  unequal ones would make a coaxial yaw moment that the plant input u = [T_p, alpha]
  cannot carry: not emulated). The servos slew at most servo_rate towards their targets.
  Disarmed, or armed in MANUAL (no RC: zero throttle), the speed targets are 0 and the
  vanes centre.
- AUTO.LAND: the emulator's own land controller on the true state: propeller thrust
  T = m (g + LAND_VELOCITY_GAIN (-LAND_SPEED - v_z)) / max(R_zz, 0.5), through the ESC
  map (`actuation.motor_command`, clipped to [T_min, T_max]); vanes from
  `attitude.vane_angles` towards upright with the current yaw. PX4's land detector is
  the foot in contact with the ground for LAND_DETECT_S without a break: then it
  disarms.
- faults, from fault_after [s] after the vehicle is first armed in OFFBOARD: drop_mocap
  (probability that each ODOMETRY is not sent), mocap_delay (ODOMETRY sent that much
  later, at the first plant step at or after its due time, with its original
  time_usec), nan_mocap (ODOMETRY position NaN), stop_heartbeat (no HEARTBEAT, the rest
  goes on).
- start: the scenario's x0. A robot that starts standing (hop, hover, traverse) steps
  from the first iteration under zero thrust and settles on its spring; one whose foot
  starts more than AIRBORNE_CLEARANCE above the terrain (fly) is held at x0, as on a
  tether, until it is first armed in OFFBOARD (it would otherwise fall before the deploy
  side could arm); its accelerometer reads the specific force of a held body, -g.
- records: every plant step's true state, thrust, servo angles, contact mode, step
  status and body clearance, every actuator packet (receipt time on the boot clock, the
  controls as received and as applied, mode, armed) and every event (mode changes,
  arming with its reason, faults). `run` writes them to `out` at its end, also after
  SIGINT/SIGTERM (`main`) or an exception: sitl_result.npz (a `sim.SimResult` from the
  moment the vehicle was first armed in OFFBOARD; see `Emulator.result`),
  sitl_actuators.npz and sitl_events.json (events, summary and the scenario's
  `scenarios.evaluate` metrics).

What it does not emulate: PX4's estimator beyond that attitude filter (no gyro bias,
no EKF of position and velocity: the mocap side sends the truth plus noise), its
attitude and rate controllers and mixer beyond the pass-through of group 3, RC input,
parameters, missions, MAVLink routing between the links, other commands and
messages (SET_MODE, COMMAND_INT, arming checks, the force-disarm code), the coaxial yaw
moment of unequal rotor speeds, ESC idle and desync, servo backlash, mocap occlusion,
and time synchronisation (TIMESYNC): the boot clock is the emulator's own. The plant
has no pushes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque

import jax
import jax.numpy as jnp
import numpy as np
from pymavlink import mavutil

from dash_jax import (
    actuation,
    attitude,
    dynamics,
    estimation,
    mpc,
    plants,
    quat,
    scenarios,
    sim,
    state,
)
from dash_jax.contact import StepStatus
from dash_jax.deploy import protocol
from dash_jax.params import DashParams
from dash_jax.terrain import signed_distance

mavlink = protocol.mavlink

PLANTS = ("lcp", "mujoco")
LAND_SPEED = 0.5  # [m/s] AUTO.LAND descent speed (PX4's MPC_LAND_SPEED)
LAND_VELOCITY_GAIN = 3.0  # [1/s] vertical velocity loop of AUTO.LAND
LAND_MIN_UPRIGHT = 0.5  # the thrust's tilt compensation 1 / R_zz is capped at 2
LAND_DETECT_S = 1.0  # [s] foot contact without a break before the land detector disarms
AIRBORNE_CLEARANCE = 1e-3  # [m] foot above the terrain at x0: held until engaged
PROGRESS_PERIOD = 5.0  # [s] of plant time between progress lines
IMU_FIELDS = 0x3F  # HIGHRES_IMU.fields_updated: xacc .. zgyro
UNKNOWN_COVARIANCE = [float("nan")] + [0.0] * 20
STREAM_IDS = {"ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
              "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
              "NAMED_VALUE_FLOAT": mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT}
MODES = ("MANUAL", "OFFBOARD", "AUTO.LAND")
_CUSTOM_MODES = {"MANUAL": protocol.px4_custom_mode("MANUAL"),
                 "OFFBOARD": protocol.px4_custom_mode("OFFBOARD"),
                 "AUTO.LAND": protocol.px4_custom_mode("AUTO", "LAND")}
_URL_KINDS = ("udpout:", "udpin:")
_TIME_EPS = 1e-9  # [s] a stream is due at t when t + this >= its due time


@dataclasses.dataclass(frozen=True)
class SitlConfig:
    """Settings of the emulator (the module docstring says what each does).

    scenario: a key of `scenarios.SCENARIOS` (start state x0, terrain and obstacles,
    built with `DashParams.default()`); plant: "lcp" or "mujoco"; plant_dt [s];
    px4_url, mocap_url: pymavlink connection strings ("udpout:host:port" or
    "udpin:host:port"); attitude_rate, mocap_rate, heartbeat_rate [Hz];
    motor_time_constant [s] (0: instant); servo_rate [rad/s] (inf: no limit);
    offboard_loss_timeout [s] (PX4's COM_OF_LOSS_T); leg_sensor: send the leg
    compression; noise (5,): standard deviations of `sim.NOISE_CHANNELS`; fault_after [s]
    after the first arming in OFFBOARD; drop_mocap: probability in [0, 1]; mocap_delay
    [s]; nan_mocap, stop_heartbeat: faults on or off; seed: noise and drops; duration
    [s] of wall clock (None: until `Emulator.stop`); out: folder of the result files
    (None: none written); attitude_filter [s]: PX4's attitude filter's time constant
    (None: `sim.attitude_filter_for(noise)`; 0: the measured attitude is sent).
    """

    scenario: str = "hop"
    plant: str = "lcp"
    plant_dt: float = 0.005
    px4_url: str = "udpout:" + protocol.PX4_URL
    mocap_url: str = "udpout:" + protocol.MOCAP_URL
    attitude_rate: float = 200.0
    mocap_rate: float = 200.0
    heartbeat_rate: float = 1.0
    motor_time_constant: float = sim.MOTOR_TIME_CONSTANT
    servo_rate: float = sim.SERVO_RATE
    offboard_loss_timeout: float = 1.0
    leg_sensor: bool = False
    noise: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    fault_after: float = 2.0
    drop_mocap: float = 0.0
    mocap_delay: float = 0.0
    nan_mocap: bool = False
    stop_heartbeat: bool = False
    seed: int = 0
    duration: float | None = None
    out: str | None = None
    attitude_filter: float | None = None

    def __post_init__(self):
        def need(ok, name, rule):
            if not ok:
                raise ValueError(f"SitlConfig.{name} must be {rule}, got "
                                 f"{getattr(self, name)!r}")

        need(self.scenario in scenarios.SCENARIOS, "scenario",
             f"one of {sorted(scenarios.SCENARIOS)}")
        need(self.plant in PLANTS, "plant", f"one of {PLANTS}")
        need(_positive(self.plant_dt), "plant_dt", "a positive number of seconds")
        if self.plant == "mujoco":
            n = self.plant_dt / plants.MuJoCoPlant().timestep
            need(abs(n - round(n)) < 1e-6, "plant_dt",
                 f"a whole multiple of MuJoCo's timestep {plants.MuJoCoPlant().timestep} s")
        for name in ("px4_url", "mocap_url"):
            need(_valid_url(getattr(self, name)), name,
                 f"a pymavlink UDP connection string {' or '.join(_URL_KINDS)}host:port")
        for name in ("attitude_rate", "mocap_rate", "heartbeat_rate"):
            need(_positive(getattr(self, name)), name, "a positive rate [Hz]")
        need(_finite(self.motor_time_constant) and self.motor_time_constant >= 0,
             "motor_time_constant", "finite and >= 0 s")
        need(_number(self.servo_rate) and self.servo_rate > 0, "servo_rate",
             "positive [rad/s] (inf: no limit)")
        need(_positive(self.offboard_loss_timeout), "offboard_loss_timeout",
             "a positive number of seconds")
        need(isinstance(self.leg_sensor, bool), "leg_sensor", "a bool")
        need(len(self.noise) == len(sim.NOISE_CHANNELS)
             and all(_finite(s) and s >= 0 for s in self.noise), "noise",
             f"{len(sim.NOISE_CHANNELS)} finite standard deviations >= 0 "
             f"{sim.NOISE_CHANNELS}")
        need(_finite(self.fault_after) and self.fault_after >= 0, "fault_after",
             "finite and >= 0 s")
        need(_finite(self.drop_mocap) and 0.0 <= self.drop_mocap <= 1.0, "drop_mocap",
             "a probability in [0, 1]")
        need(_finite(self.mocap_delay) and self.mocap_delay >= 0, "mocap_delay",
             "finite and >= 0 s")
        for name in ("nan_mocap", "stop_heartbeat"):
            need(isinstance(getattr(self, name), bool), name, "a bool")
        need(isinstance(self.seed, int) and not isinstance(self.seed, bool)
             and self.seed >= 0, "seed", "an int >= 0")
        need(self.duration is None or _positive(self.duration), "duration",
             "None or a positive number of seconds")
        need(self.out is None or isinstance(self.out, str), "out", "None or a folder path")
        need(self.attitude_filter is None or (_finite(self.attitude_filter)
                                               and self.attitude_filter >= 0),
             "attitude_filter", "None or a finite time constant >= 0 s")

    @property
    def attitude_time_constant(self) -> float:
        """[s] the attitude filter's time constant in use (0: none)."""
        if self.attitude_filter is None:
            return sim.attitude_filter_for(self.noise)
        return float(self.attitude_filter)

    @property
    def faults(self) -> bool:
        """True when a fault is configured."""
        return (self.drop_mocap > 0 or self.mocap_delay > 0 or self.nan_mocap
                or self.stop_heartbeat)


def _number(value) -> bool:
    return isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(
        value, bool)


def _finite(value) -> bool:
    return _number(value) and math.isfinite(value)


def _positive(value) -> bool:
    return _finite(value) and value > 0


def _valid_url(url) -> bool:
    if not isinstance(url, str) or not url.startswith(_URL_KINDS):
        return False
    host, _, port = url.split(":", 1)[1].rpartition(":")
    return bool(host) and port.isdigit() and 0 < int(port) < 65536


def connect(url: str, component: int):
    """A pymavlink MAVLink 2 connection from `PX4_SYSTEM`/component on `url`.

    pymavlink picks the wire version of a connection from the MAVLINK20 environment
    variable when the dialect is loaded; ODOMETRY (#331) needs MAVLink 2, so this sets
    it for the process (pymavlink's own way of choosing it)."""
    os.environ["MAVLINK20"] = "1"
    return mavutil.mavlink_connection(url, source_system=protocol.PX4_SYSTEM,
                                      source_component=component, dialect="common")


# ---- jitted physics ---------------------------------------------------------------------
def _actuators(params: DashParams, dt: float, time_constant: float, servo_rate: float,
               speeds, vanes, pwm, vane_targets, motors_on):
    """One plant step of the ESCs, rotors and servos.

    speeds (2,) [rad/s] rotors (upper, lower); vanes (4,) [rad] servo positions; pwm (2,)
    [us] ESC pulses; vane_targets (4,) [rad]; motors_on: bool (False: speed target 0).
    Returns (speeds (2,), vanes (4,), u (5,) = [T_p [N], vanes] for the plant)."""
    target = jnp.clip(actuation.esc_speed(params, pwm), 0.0, params.motor_speed_max)
    target = jnp.where(motors_on, target, 0.0)
    speeds = speeds + actuation.lag_factor(time_constant, dt) * (target - speeds)
    vanes = vanes + jnp.clip(vane_targets - vanes, -servo_rate * dt, servo_rate * dt)
    thrust = actuation.propeller_thrust(params, speeds)
    return speeds, vanes, jnp.concatenate([thrust[None], vanes])


def land_command(params: DashParams, gains: attitude.AttitudeGains, x, speeds):
    """AUTO.LAND's command on the true state x (15,) with rotor speeds (2,) [rad/s]:
    (ESC pulses (2,) [us], vane targets (4,) [rad]).

    Thrust T = m (g + LAND_VELOCITY_GAIN (-LAND_SPEED - v_z)) / max(R_zz, 0.5), through
    `actuation.motor_command` (clipped to [T_min, T_max]); vanes from
    `attitude.vane_angles` at the thrust the rotors make now towards the upright
    orientation with the current yaw (`quat.heading`)."""
    q = quat.normalize(state.quaternion(x))
    upright = jnp.maximum(quat.to_matrix(q)[2, 2], LAND_MIN_UPRIGHT)
    vz = state.velocity(x)[2]
    thrust = params.total_mass * (params.gravity + LAND_VELOCITY_GAIN * (-LAND_SPEED - vz))
    motors = actuation.motor_command(params, thrust / upright)
    q_desired = quat.heading(q)
    thrust_now = jnp.maximum(actuation.propeller_thrust(params, speeds), params.thrust_min)
    vanes = attitude.vane_angles(params, thrust_now, q, state.body_rate(x), q_desired,
                                 jnp.zeros(3, q.dtype), gains)
    return motors.pwm, vanes


def airborne(params: DashParams, terrain, x) -> bool:
    """True when the foot of state x (15,) is more than AIRBORNE_CLEARANCE [m] above the
    terrain (host side)."""
    foot = dynamics.foot_position(params, jnp.asarray(x)[:state.NQ])
    return bool(signed_distance(terrain, foot)[0] > AIRBORNE_CLEARANCE)


# ---- host-side helpers ------------------------------------------------------------------
_retract = jax.jit(state.retract)
_body_vector = jax.jit(lambda q, v: quat.rotate(quat.conjugate(quat.normalize(q)), v))


def attitude_filter(config: SitlConfig):
    """PX4's attitude filter, jitted: (prior, q measured, body rate measured) -> (q,
    next prior) of `estimation.fuse_attitude` at the IMU period 1 / attitude_rate and
    the config's `attitude_time_constant`."""
    dt, tau = 1.0 / config.attitude_rate, config.attitude_time_constant
    return jax.jit(lambda prior, q, w: estimation.fuse_attitude(prior, q, w, dt, tau))


def measure(x, noise, rng: np.random.Generator):
    """A noisy copy of x (15,) (numpy): `sim.measure`'s channels and law, x (+) d with
    d (14,) Gaussian of standard deviations noise (5,) = (position [m], body rotation
    vector [rad], velocity [m/s], body rate [rad/s], leg [m]) drawn with the numpy
    generator rng; the leg rate is exact. Zero noise returns x as it is."""
    x = np.asarray(x, float)
    sigma_p, sigma_r, sigma_v, sigma_w, sigma_s = noise
    if not any((sigma_p, sigma_r, sigma_v, sigma_w, sigma_s)):
        return x.copy()
    sigma = state.tangent(position=sigma_p, rotation=sigma_r, leg=sigma_s,
                          velocity=sigma_v, body_rate=sigma_w)
    return np.asarray(_retract(x, sigma * rng.standard_normal(state.NDX)))


class _Stream:
    """A periodic message on the plant clock: due at t when t reaches `next`; interval
    [s] (None: off)."""

    def __init__(self, default_rate: float):
        self.default = 1.0 / default_rate
        self.interval: float | None = self.default
        self.next = 0.0

    def set_interval(self, interval_us: float, t: float):
        if interval_us < 0:
            self.interval = None
        else:
            self.interval = self.default if interval_us == 0 else interval_us * 1e-6
            self.next = t

    def due(self, t: float) -> bool:
        if self.interval is None or t + _TIME_EPS < self.next:
            return False
        # one per due time; a stream faster than the plant sends once per step
        self.next = max(self.next + self.interval, t + _TIME_EPS)
        return True


class Emulator:
    """The real-time twin: build it (plant, links, compiled steps), then `run`.

    `run` blocks until `duration` has passed or `stop` is called (from another thread or
    a signal handler; a stopped emulator stays stopped) and returns the summary dict;
    `close` releases the sockets. log(line) receives the progress lines (default: print
    to stdout, flushed). Attributes: config; params (`DashParams.default()`, the plant's
    and the land controller's); scenario (`scenarios.Scenario`); plant (`plants.Plant`);
    kind (the plant kind); x0 (15,) start state; px4, mocap (pymavlink connections);
    after or during `run`: mode, armed, x (15,) true state now, events, summary()."""

    def __init__(self, config: SitlConfig, log=None):
        self.config = config
        self._log = log if log is not None else _print
        self.params = DashParams.default().validate()
        self.scenario = scenarios.SCENARIOS[config.scenario](self.params)
        self.plant = plants.plant(self.params, self.scenario.task.terrain)
        self.kind = plants.LCPPlant() if config.plant == "lcp" else plants.MuJoCoPlant()
        self.dtype = np.dtype(jnp.asarray(0.0).dtype)  # float64 with jax_enable_x64
        self.x0 = np.asarray(self.scenario.x0, self.dtype)
        self.airborne_start = airborne(self.params, self.plant.terrain, self.x0)
        self.clearance0 = float(plants.body_clearance(self.params, self.plant.terrain,
                                                      jnp.asarray(self.x0)))
        self.gains = attitude.AttitudeGains()
        self._stop = threading.Event()
        dt, tau, rate = config.plant_dt, config.motor_time_constant, config.servo_rate
        params, pl, kind = self.params, self.plant, self.kind
        actuate = lambda *a: _actuators(params, dt, tau, rate, *a)
        if kind.jittable:
            def step(pstate, *a):
                speeds, vanes, u = actuate(*a)
                pstate, out = kind.step(pl, pstate, u, dt)
                return pstate, speeds, vanes, u, out

            self._step_jit = jax.jit(step)
        else:
            self._actuate_jit = jax.jit(actuate)
        self._land_jit = jax.jit(lambda x, speeds: land_command(params, self.gains, x, speeds))
        self._traces_jit = jax.jit(lambda X, t: sim.traces(params, self.scenario.task, X, t))
        self._fuse_jit = attitude_filter(config)
        # compile (and for MuJoCo load the model) now, not in the first real-time step
        self._physics(self._init_pstate(), np.zeros(2), np.zeros(4),
                      np.full(2, protocol.PWM_CENTER), np.zeros(4), False)
        jax.block_until_ready(self._land_jit(jnp.asarray(self.x0), jnp.zeros(2, self.dtype)))
        q0 = self.x0[state.QUATERNION]
        jax.block_until_ready(self._fuse_jit(q0, q0, np.zeros(3, self.dtype)))
        measure(self.x0, (1e-3,) * 5, np.random.default_rng(0))  # the noise's retract
        _body_vector(self.x0[state.QUATERNION], np.zeros(3, self.dtype))  # the IMU's
        self.px4 = connect(config.px4_url, protocol.PX4_COMPONENT)
        self.mocap = connect(config.mocap_url, protocol.MOCAP_COMPONENT)
        self._reset()

    # ---- plant ------------------------------------------------------------------------
    def _init_pstate(self):
        return self.kind.init(self.plant, self.x0)

    def _physics(self, pstate, speeds, vanes, pwm, vane_targets, motors_on):
        """One step of actuators and plant; returns (pstate, speeds, vanes, u, PlantStep)
        with host (numpy) arrays."""
        args = [np.asarray(a, self.dtype) for a in (speeds, vanes, pwm, vane_targets)]
        if self.kind.jittable:
            pstate, speeds, vanes, u, out = self._step_jit(pstate, *args, motors_on)
            speeds, vanes, u, out = jax.device_get((speeds, vanes, u, out))
            return pstate, speeds, vanes, u, out
        speeds, vanes, u = jax.device_get(self._actuate_jit(*args, motors_on))
        pstate, out = self.kind.step(self.plant, pstate, np.asarray(u, float),
                                     self.config.plant_dt)
        return pstate, speeds, vanes, u, out

    # ---- state ------------------------------------------------------------------------
    def _reset(self):
        c = self.config
        self.mode, self.armed = "MANUAL", False
        self.pstate = self._init_pstate()
        self.x = np.asarray(self.kind.observe(self.pstate), float)
        self.v_previous = self.x[state.VELOCITY].copy()
        self.speeds, self.vanes = np.zeros(2), np.zeros(4)
        self.controls = protocol.disarmed_actuators()  # latest setpoint, cleaned
        self.stream_start: float | None = None
        self.last_setpoint: float | None = None
        self.engaged_at: float | None = None
        self.engaged_step: int | None = None
        self.fault_started = False
        self.disarmed_at: float | None = None
        self.contact_time = 0.0
        self.attitude_prior = self.x[state.QUATERNION].copy()  # PX4's filter (`_px4_view`)
        self.streams = {"HEARTBEAT": _Stream(c.heartbeat_rate),
                        "ATTITUDE_QUATERNION": _Stream(c.attitude_rate),
                        "HIGHRES_IMU": _Stream(c.attitude_rate),
                        "ODOMETRY": _Stream(c.mocap_rate)}
        if c.leg_sensor:
            self.streams["NAMED_VALUE_FLOAT"] = _Stream(c.attitude_rate)
        seeds = np.random.SeedSequence(c.seed).spawn(3)
        self.rng_px4, self.rng_mocap, self.rng_fault = (np.random.default_rng(s)
                                                        for s in seeds)
        self.delayed: deque = deque()
        self.received, self.sent = Counter(), Counter()
        self.rejected_setpoints = self.mocap_dropped = self.mocap_delayed = 0
        self.overruns = 0
        self.events: list[dict] = []
        self.trace = {k: [] for k in ("X", "thrust", "vanes", "mode", "step_status",
                                      "body_clearance")}
        self.packets = {k: [] for k in ("t", "controls", "applied", "mode", "armed")}
        self.step_times: list[float] = []
        self.t = 0.0
        self.boot = None

    def stop(self):
        """Ask `run` to end after the current iteration (thread- and signal-safe)."""
        self._stop.set()

    def close(self):
        """Close both links."""
        self.px4.close()
        self.mocap.close()

    def _event(self, t: float, text: str):
        self.events.append({"t": round(t, 6), "event": text})
        self._log(f"sitl: {t:8.3f} s  {text}")

    def _set_mode(self, t: float, mode: str, reason: str):
        if mode != self.mode:
            self._event(t, f"mode {self.mode} -> {mode} ({reason})")
            self.mode = mode

    def _arm(self, t: float, reason: str):
        self.armed = True
        self.contact_time = 0.0
        self._event(t, f"armed in {self.mode} ({reason})")

    def _disarm(self, t: float, reason: str):
        self.armed = False
        if self.engaged_at is not None:
            self.disarmed_at = t
        self._event(t, f"disarmed in {self.mode} ({reason})")

    def _stream_alive(self, t: float, timeout: float) -> bool:
        return self.last_setpoint is not None and t - self.last_setpoint <= timeout

    def _offboard_ready(self, t: float) -> bool:
        """The setpoint stream has run at more than OFFBOARD_MIN_RATE for the last
        OFFBOARD_PROOF_S seconds."""
        gap = 1.0 / protocol.OFFBOARD_MIN_RATE
        return (self._stream_alive(t, gap)
                and t - self.stream_start >= protocol.OFFBOARD_PROOF_S - _TIME_EPS)

    # ---- receiving --------------------------------------------------------------------
    def _drain(self, t: float):
        for link in (self.px4, self.mocap):
            while True:
                msg = link.recv_match(blocking=False)
                if msg is None:
                    break
                kind = msg.get_type()
                self.received[kind] += 1
                if link is not self.px4:
                    continue
                if kind == "SET_ACTUATOR_CONTROL_TARGET":
                    self._on_setpoint(t, msg)
                elif kind == "COMMAND_LONG":
                    self._on_command(t, msg)

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, protocol.PX4_SYSTEM)

    def _on_setpoint(self, t: float, msg):
        if msg.group_mlx != protocol.ACTUATOR_GROUP or not self._for_us(msg):
            self.received["SET_ACTUATOR_CONTROL_TARGET (ignored)"] += 1
            return
        raw = np.asarray(msg.controls, float)
        finite = np.isfinite(raw)
        applied = np.clip(np.where(finite, raw, self.controls), -1.0, 1.0)
        if not finite.all() or np.any(np.abs(raw[finite]) > 1.0):
            self.rejected_setpoints += 1
        self.controls = applied
        gap = 1.0 / protocol.OFFBOARD_MIN_RATE
        if self.last_setpoint is None or t - self.last_setpoint > gap:
            self.stream_start = t
        self.last_setpoint = t
        p = self.packets
        p["t"].append(time.perf_counter() - self.boot)
        p["controls"].append(raw)
        p["applied"].append(applied)
        p["mode"].append(self.mode)
        p["armed"].append(self.armed)

    def _on_command(self, t: float, msg):
        if not self._for_us(msg) or msg.target_component not in (0, protocol.PX4_COMPONENT):
            return
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(t, msg)
        elif msg.command == mavlink.MAV_CMD_DO_SET_MODE:
            result = self._do_set_mode(t, msg)
        elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(t, msg)
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._send(self.px4, self.px4.mav.command_ack_encode(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _set_interval(self, t: float, msg) -> int:
        names = {v: k for k, v in STREAM_IDS.items()}
        name = names.get(int(msg.param1))
        if name is None or name not in self.streams or not math.isfinite(msg.param2):
            return mavlink.MAV_RESULT_DENIED
        self.streams[name].set_interval(msg.param2, t)
        return mavlink.MAV_RESULT_ACCEPTED

    def _do_set_mode(self, t: float, msg) -> int:
        if not all(math.isfinite(p) for p in (msg.param1, msg.param2, msg.param3)):
            return mavlink.MAV_RESULT_DENIED
        if not int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED
        name = protocol.px4_mode_name(int(msg.param2) << 16 | int(msg.param3) << 24)
        if name not in MODES:
            return mavlink.MAV_RESULT_DENIED
        if name == "OFFBOARD" and not self._offboard_ready(t):
            self._event(t, "OFFBOARD denied: no setpoint stream")
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(t, name, "command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_disarm(self, t: float, msg) -> int:
        if msg.param1 == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode == "OFFBOARD" and not self._stream_alive(
                    t, self.config.offboard_loss_timeout):
                self._event(t, "arming denied: no setpoint stream")
                return mavlink.MAV_RESULT_DENIED
            self._arm(t, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        if msg.param1 == 0.0:
            if self.armed:
                self._disarm(t, "command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    # ---- supervisor -------------------------------------------------------------------
    def _supervise(self, t: float, step: int):
        c = self.config
        if self.mode == "OFFBOARD" and not self._stream_alive(t, c.offboard_loss_timeout):
            reason = f"offboard lost: no setpoint for {c.offboard_loss_timeout:g} s"
            self._set_mode(t, "AUTO.LAND" if self.armed else "MANUAL", reason)
        if self.engaged_at is None and self.armed and self.mode == "OFFBOARD":
            self.engaged_at, self.engaged_step = t, step
            self._event(t, "offboard engaged (first armed in OFFBOARD)")
        if (c.faults and not self.fault_started and self.engaged_at is not None
                and t + _TIME_EPS >= self.engaged_at + c.fault_after):
            self.fault_started = True
            parts = [f"drop_mocap {c.drop_mocap:g}" if c.drop_mocap > 0 else "",
                     f"mocap_delay {c.mocap_delay:g} s" if c.mocap_delay > 0 else "",
                     "nan_mocap" if c.nan_mocap else "",
                     "stop_heartbeat" if c.stop_heartbeat else ""]
            self._event(t, "faults started: " + ", ".join(p for p in parts if p))

    # ---- sending ----------------------------------------------------------------------
    def _px4_view(self, y):
        """The measured state y (15,) as PX4 reports it: its attitude the filter's
        estimate (`SitlConfig.attitude_time_constant`; y as it is at 0), which moves
        the filter on by one IMU period."""
        if self.config.attitude_time_constant <= 0:
            return y
        q, prior = self._fuse_jit(self.attitude_prior, y[state.QUATERNION],
                                  y[state.BODY_RATE])
        self.attitude_prior = np.asarray(prior)
        y = np.array(y, copy=True)
        y[state.QUATERNION] = np.asarray(q)
        return y

    def _send(self, link, msg):
        link.mav.send(msg)
        self.sent[msg.get_type()] += 1

    def _send_due(self, t: float):
        c, x, s = self.config, self.x, self.streams
        px4 = self.px4.mav
        boot_ms, usec = int(round(t * 1e3)), int(round(t * 1e6))
        if s["HEARTBEAT"].due(t) and not (self.fault_started and c.stop_heartbeat):
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            self._send(self.px4, px4.heartbeat_encode(
                mavlink.MAV_TYPE_GENERIC, mavlink.MAV_AUTOPILOT_PX4, base,
                _CUSTOM_MODES[self.mode], status, 3))
        imu_due = [name for name in ("ATTITUDE_QUATERNION", "HIGHRES_IMU", "NAMED_VALUE_FLOAT")
                   if name in s and s[name].due(t)]
        if imu_due:
            y = self._px4_view(measure(x, c.noise, self.rng_px4))
            q = protocol.quaternion_to_mavlink(y[state.QUATERNION])
            rate = protocol.vector_to_mavlink(y[state.BODY_RATE])
        if "ATTITUDE_QUATERNION" in imu_due:
            self._send(self.px4, px4.attitude_quaternion_encode(boot_ms, *q, *rate,
                                                                [0.0] * 4))
        if "HIGHRES_IMU" in imu_due:
            acc = self._specific_force()
            self._send(self.px4, px4.highres_imu_encode(usec, *acc, *rate, 0.0, 0.0, 0.0,
                                                        0.0, 0.0, 0.0, 0.0, IMU_FIELDS, 0))
        if "NAMED_VALUE_FLOAT" in imu_due:
            self._send(self.px4, px4.named_value_float_encode(
                boot_ms, protocol.LEG_SENSOR_NAME.encode(), float(y[state.LEG])))
        if s["ODOMETRY"].due(t):
            self._odometry(t, usec)
        while self.delayed and self.delayed[0][0] <= t + _TIME_EPS:
            self._send(self.mocap, self.delayed.popleft()[1])

    def _specific_force(self):
        """Accelerometer (3,) [m/s^2, FRD]: R^T (a + g e_z) in the body frame, a the
        base's world acceleration over the last plant step."""
        a = (self.x[state.VELOCITY] - self.v_previous) / self.config.plant_dt
        a[2] += self.params.gravity
        return protocol.vector_to_mavlink(
            np.asarray(_body_vector(self.x[state.QUATERNION], a)))

    def _odometry(self, t: float, usec: int):
        c = self.config
        faulty = self.fault_started
        if faulty and c.drop_mocap > 0 and self.rng_fault.random() < c.drop_mocap:
            self.mocap_dropped += 1
            return
        y = measure(self.x, c.noise, self.rng_mocap)
        p = protocol.vector_to_mavlink(y[state.POSITION])
        if faulty and c.nan_mocap:
            p = np.full(3, np.nan)
        v = protocol.vector_to_mavlink(y[state.VELOCITY])
        q = protocol.quaternion_to_mavlink(y[state.QUATERNION])
        rate = protocol.vector_to_mavlink(y[state.BODY_RATE])
        msg = self.mocap.mav.odometry_encode(
            usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *p, list(q), *v,
            *rate, UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE, 0,
            mavlink.MAV_ESTIMATOR_TYPE_MOCAP, 0)
        if faulty and c.mocap_delay > 0:
            self.mocap_delayed += 1
            self.delayed.append((t + c.mocap_delay, msg))
        else:
            self._send(self.mocap, msg)

    # ---- actuators and plant ----------------------------------------------------------
    def _targets(self):
        """(pwm (2,) [us], vane targets (4,) [rad], motors on) of the current mode."""
        if self.armed and self.mode == "OFFBOARD":
            pwm, vanes = protocol.decode_actuators(self.controls, self.params.vane_angle_max)
            return pwm, vanes, True
        if self.armed and self.mode == "AUTO.LAND":
            pwm, vanes = jax.device_get(self._land_jit(jnp.asarray(self.x, self.dtype),
                                                       jnp.asarray(self.speeds, self.dtype)))
            return pwm, vanes, True
        return np.full(2, protocol.PWM_CENTER - protocol.PWM_SPAN), np.zeros(4), False

    def _advance(self, t: float):
        if self.airborne_start and self.engaged_at is None:  # held at x0
            self._record(self.x, 0.0, self.vanes, 0, StepStatus.OK, self.clearance0)
            self.v_previous = self.x[state.VELOCITY].copy()
            return
        pwm, vane_targets, on = self._targets()
        self.pstate, speeds, vanes, u, out = self._physics(self.pstate, self.speeds,
                                                           self.vanes, pwm, vane_targets, on)
        self.speeds, self.vanes = np.asarray(speeds, float), np.asarray(vanes, float)
        self.v_previous = self.x[state.VELOCITY].copy()
        self.x = np.asarray(self.kind.observe(self.pstate), float)
        self._record(self.x, u[0], u[1:], out.mode, out.status, out.body_clearance)
        if self.armed and self.mode == "AUTO.LAND":
            self.contact_time = self.contact_time + self.config.plant_dt if out.mode > 0 \
                else 0.0
            if self.contact_time >= LAND_DETECT_S - _TIME_EPS:
                self._disarm(t + self.config.plant_dt, "land detector")

    def _record(self, x, thrust, vanes, mode, status, clearance):
        tr = self.trace
        tr["X"].append(x)
        tr["thrust"].append(float(thrust))
        tr["vanes"].append(np.asarray(vanes, float))
        tr["mode"].append(int(mode))
        tr["step_status"].append(int(status))
        tr["body_clearance"].append(float(clearance))

    # ---- the loop ---------------------------------------------------------------------
    def run(self) -> dict:
        """The real-time loop (module docstring); returns `summary()` and writes the
        result files when `out` is set, however the loop ends."""
        c = self.config
        self._reset()
        self.boot = time.perf_counter()
        self._log(f"sitl: ready, listening on {c.px4_url} (PX4) and {c.mocap_url} (mocap); "
                  f"plant {c.plant} at {c.plant_dt * 1e3:g} ms, scenario {c.scenario}")
        k, next_progress = 0, PROGRESS_PERIOD
        try:
            while not self._stop.is_set():
                t = k * c.plant_dt
                if c.duration is not None and t >= c.duration - _TIME_EPS:
                    break
                late = time.perf_counter() - (self.boot + t)
                if late < 0:
                    time.sleep(-late)
                elif late > c.plant_dt:
                    self.overruns += 1
                start = time.perf_counter()
                self.t = t
                self._drain(t)
                self._supervise(t, k)
                self._send_due(t)
                self._advance(t)
                self.step_times.append(time.perf_counter() - start)
                k += 1
                if t + c.plant_dt >= next_progress - _TIME_EPS:
                    next_progress += PROGRESS_PERIOD
                    self._log(f"sitl: t {k * c.plant_dt:7.2f} s, {self.mode}, "
                              f"{'armed' if self.armed else 'disarmed'}, "
                              f"{self.overruns} overruns, step "
                              f"{1e3 * np.median(self.step_times[-1000:]):.2f} ms median")
            self.t = k * c.plant_dt
        finally:
            summary = self.summary()
            if c.out is not None:
                summary["files"] = self.write(c.out, summary)
        return summary

    def summary(self) -> dict:
        """Counts of the run so far (JSON-ready)."""
        times = np.asarray(self.step_times) * 1e3
        return {"steps": len(self.trace["X"]), "plant_time_s": round(self.t, 6),
                "overruns": self.overruns,
                "iteration_median_ms": float(np.median(times)) if times.size else None,
                "iteration_p99_ms": float(np.percentile(times, 99)) if times.size else None,
                "mode": self.mode, "armed": self.armed,
                "received": dict(sorted(self.received.items())),
                "sent": dict(sorted(self.sent.items())),
                "actuator_packets": len(self.packets["t"]),
                "rejected_setpoints": self.rejected_setpoints,
                "mocap_dropped": self.mocap_dropped, "mocap_delayed": self.mocap_delayed,
                "offboard_engaged_at": self.engaged_at, "disarmed_at": self.disarmed_at}

    def result(self) -> sim.SimResult | None:
        """The plant record as a `sim.SimResult` from the moment the vehicle was first
        armed in OFFBOARD (None before that): t [T] = (1..T) plant_dt [s] after it;
        reference from the scenario's task at those times; keep_out and energy with the
        plant's parameters. The emulator does not see the controller's ticks: status,
        solver_status, cost and predicted_contact [0, N+1] have no entries, iterations
        and solve_time one NaN each (`metrics.summarize` takes their mean, median and
        percentile, which an empty array cannot give); mpc_dt is `mpc.MPCConfig`'s."""
        if self.engaged_step is None or self.engaged_step >= len(self.trace["X"]):
            return None
        i0, c, task = self.engaged_step, self.config, self.scenario.task
        X = np.stack(self.trace["X"][i0:])
        t = (np.arange(X.shape[0]) + 1) * c.plant_dt
        energy, g, ref, ref_v = jax.device_get(self._traces_jit(jnp.asarray(X, self.dtype),
                                                                jnp.asarray(t, self.dtype)))
        horizon = mpc.MPCConfig().horizon
        return sim.SimResult(
            t=t, X=X, thrust=np.asarray(self.trace["thrust"][i0:]),
            vanes=np.stack(self.trace["vanes"][i0:]),
            mode=np.asarray(self.trace["mode"][i0:], np.int32),
            step_status=np.asarray(self.trace["step_status"][i0:], np.int32),
            body_clearance=np.asarray(self.trace["body_clearance"][i0:]),
            energy=np.asarray(energy, float), reference=np.asarray(ref, float),
            reference_velocity=np.asarray(ref_v, float),
            status=np.zeros(0, np.int32), solver_status=np.zeros(0, np.int32),
            iterations=np.full(1, np.nan), cost=np.zeros(0),
            solve_time=np.full(1, np.nan),
            predicted_contact=np.zeros((0, horizon + 1), np.int32),
            keep_out=np.asarray(g, float), obstacles=sim.obstacle_zones(task.obstacles),
            thrust_min=float(self.params.thrust_min), plant_dt=c.plant_dt,
            mpc_dt=mpc.MPCConfig().dt)

    def write(self, out: str, summary: dict | None = None) -> list[str]:
        """Write sitl_result.npz (when the vehicle was armed in OFFBOARD),
        sitl_actuators.npz and sitl_events.json to the folder `out`; returns the paths."""
        os.makedirs(out, exist_ok=True)
        summary = self.summary() if summary is None else summary
        paths, metrics = [], None
        result = self.result()
        if result is not None:
            path = os.path.join(out, "sitl_result.npz")
            result.save(path)
            paths.append(path)
            metrics = scenarios.evaluate(self.config.scenario, result, self.scenario)
        p = self.packets
        path = os.path.join(out, "sitl_actuators.npz")
        np.savez_compressed(
            path, t=np.asarray(p["t"], float),
            controls=np.asarray(p["controls"], float).reshape(-1, protocol.CHANNELS),
            applied=np.asarray(p["applied"], float).reshape(-1, protocol.CHANNELS),
            mode=np.asarray(p["mode"], dtype="U9"), armed=np.asarray(p["armed"], bool))
        paths.append(path)
        path = os.path.join(out, "sitl_events.json")
        paths.append(path)
        with open(path, "w") as fh:
            json.dump(_jsonable({"events": self.events, "summary": summary,
                                 "config": dataclasses.asdict(self.config),
                                 "metrics": metrics, "files": paths}), fh, indent=2,
                      allow_nan=False)
        return paths


def _jsonable(value):
    """value with NaN/inf floats as None and numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    return value


def _print(line: str):
    print(line, flush=True)


# ---- command line -----------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser):
    """One option per `SitlConfig` field (defaults from it), plus --float32."""
    d = SitlConfig()
    a = parser.add_argument
    a("--scenario", choices=sorted(scenarios.SCENARIOS), default=d.scenario,
      help="start state, terrain and obstacles (default: %(default)s)")
    a("--plant", choices=PLANTS, default=d.plant, help="LCP model (jitted) or MuJoCo (C)")
    a("--plant-dt", type=float, default=d.plant_dt, help="plant step [s]")
    a("--px4-url", default=d.px4_url, help="PX4 link (pymavlink connection string)")
    a("--mocap-url", default=d.mocap_url, help="motion-capture link")
    a("--attitude-rate", type=float, default=d.attitude_rate,
      help="ATTITUDE_QUATERNION, HIGHRES_IMU (and LEG) rate [Hz]")
    a("--mocap-rate", type=float, default=d.mocap_rate, help="ODOMETRY rate [Hz]")
    a("--heartbeat-rate", type=float, default=d.heartbeat_rate, help="HEARTBEAT rate [Hz]")
    a("--motor-time-constant", type=float, default=d.motor_time_constant,
      help="rotor speed time constant [s]")
    a("--servo-rate", type=float, default=d.servo_rate, help="vane servo slew rate [rad/s]")
    a("--offboard-loss-timeout", type=float, default=d.offboard_loss_timeout,
      help="PX4's COM_OF_LOSS_T [s]: setpoint silence before AUTO.LAND")
    a("--leg-sensor", action="store_true", help="send NAMED_VALUE_FLOAT LEG (compression)")
    a("--noise", type=float, nargs=5, default=list(d.noise),
      metavar=("POS", "ATT", "VEL", "RATE", "LEG"),
      help="measurement noise standard deviations [m, rad, m/s, rad/s, m]")
    a("--attitude-filter-ms", type=float, default=None,
      help="time constant of PX4's attitude filter [ms] (0: send the measured attitude; "
           "default: sim.ATTITUDE_FILTER with --noise, else 0)")
    a("--fault-after", type=float, default=d.fault_after,
      help="faults start this long after the first arming in OFFBOARD [s]")
    a("--drop-mocap", type=float, default=d.drop_mocap,
      help="probability that an ODOMETRY packet is dropped (after --fault-after)")
    a("--mocap-delay-ms", type=float, default=d.mocap_delay * 1e3,
      help="ODOMETRY sent this much later [ms] (after --fault-after)")
    a("--nan-mocap", action="store_true", help="ODOMETRY position NaN (after --fault-after)")
    a("--stop-heartbeat", action="store_true", help="no HEARTBEAT (after --fault-after)")
    a("--seed", type=int, default=d.seed, help="noise and drop draws")
    a("--duration", type=float, default=d.duration,
      help="wall seconds to run (default: until SIGINT/SIGTERM)")
    a("--out", default=d.out, help="folder of the result files (default: none written)")
    a("--float32", action="store_true", help="run the plant in float32 (default float64)")


def config_from_args(args) -> SitlConfig:
    """The `SitlConfig` of parsed `add_arguments` options."""
    return SitlConfig(
        scenario=args.scenario, plant=args.plant, plant_dt=args.plant_dt,
        px4_url=args.px4_url, mocap_url=args.mocap_url, attitude_rate=args.attitude_rate,
        mocap_rate=args.mocap_rate, heartbeat_rate=args.heartbeat_rate,
        motor_time_constant=args.motor_time_constant, servo_rate=args.servo_rate,
        offboard_loss_timeout=args.offboard_loss_timeout, leg_sensor=args.leg_sensor,
        noise=tuple(args.noise), fault_after=args.fault_after, drop_mocap=args.drop_mocap,
        mocap_delay=args.mocap_delay_ms * 1e-3, nan_mocap=args.nan_mocap,
        stop_heartbeat=args.stop_heartbeat, seed=args.seed, duration=args.duration,
        out=args.out, attitude_filter=None if args.attitude_filter_ms is None
        else args.attitude_filter_ms * 1e-3)


def main(args) -> int:
    """Run the emulator of parsed `add_arguments` options until --duration or SIGINT /
    SIGTERM, print a summary; 0 on a normal end, 64 on a bad option. float64 unless
    --float32."""
    try:
        config = config_from_args(args)
    except ValueError as e:
        print(f"sitl: {e}", file=sys.stderr)
        return 64
    if not getattr(args, "float32", False):
        jax.config.update("jax_enable_x64", True)
    emulator = Emulator(config)
    handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handlers[sig] = signal.signal(sig, lambda *_: emulator.stop())
    try:
        s = emulator.run()
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        emulator.close()
    median = s["iteration_median_ms"]
    print(f"sitl: done after {s['plant_time_s']:.2f} s, {s['steps']} steps, "
          f"{s['overruns']} overruns, iteration "
          f"{'-' if median is None else f'{median:.2f}'} ms median; {s['mode']}, "
          f"{'armed' if s['armed'] else 'disarmed'}; {s['actuator_packets']} actuator "
          f"packets ({s['rejected_setpoints']} rejected); sent {s['sent']}", flush=True)
    for path in s.get("files", []):
        print(f"sitl: wrote {path}", flush=True)
    return 0


__all__ = ["SitlConfig", "Emulator", "add_arguments", "config_from_args", "main", "connect",
           "measure", "land_command", "airborne", "PLANTS", "MODES", "STREAM_IDS",
           "LAND_SPEED", "LAND_VELOCITY_GAIN", "LAND_DETECT_S", "AIRBORNE_CLEARANCE"]


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="python -m dash_jax.deploy.sitl",
                                      description=__doc__.split("\n\n")[0])
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
