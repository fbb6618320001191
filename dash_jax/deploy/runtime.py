"""The deploy loop: the CI-MPC and the attitude loop on the robot's computer, talking
MAVLink to PX4 (`protocol` lists the messages), with watchdogs, a failsafe and a log.

Threads, each on its own clock (`time.monotonic`), none waiting for another:
- one receiver per link (PX4, motion capture) keeps the newest measurements;
- the MPC thread runs the ahead-of-time compiled `mpc.Controller.step` every
  MPCConfig.dt (0.03 s) on the newest assembled state and publishes its command;
- the attitude thread, at `rates.attitude_hz` (200 Hz), runs the inner loop
  (`attitude.inner_loop`: rotor-lag lead and the vane angles that track the newest
  plan's attitude on the newest IMU attitude), runs the watchdogs, and sends
  SET_ACTUATOR_CONTROL_TARGET; it alone decides what is sent, so a slow or failed MPC
  tick never holds up a command.

State assembly: position and velocity from motion capture (ODOMETRY), attitude and body
rate from PX4 (ATTITUDE_QUATERNION), converted from NED/FRD (`protocol`). The leg
compression s comes from the leg sensor the configuration names (NAMED_VALUE_FLOAT;
its rate by a finite difference over 20 ms) or else from kinematics: with the terrain
known, the leg is at its extension stop unless the fully extended foot would be below
the surface, and then it is compressed by the foot's depth along the leg,
s = -phi(foot at s = 0) / (n . R e_z), clipped to the travel; its rate keeps the foot
still on the ground, s_dot = -n . J_foot[:, :6] v / n . J_foot[:, 6] (0 in flight).
This is exact for a foot that neither slips nor sinks, which the controller's model
assumes too. Times: each source's packets carry its own clock; the receiver maps them
to ours by the smallest (receipt - send) seen so far (allowing 1e-4 s/s of drift), so a
packet delayed on the way is seen as old, and the state's time is that of its oldest
part. The MPC is told that time, so it predicts across the age (`Controller.predict`).

Watchdogs (each attitude tick, in this order): SIGINT, an exception in the controller,
PX4 heartbeat older than link.heartbeat_timeout_s, a NaN in the state, a state older than
limits.max_state_age_ms, an MPC tick running longer than limits.max_tick_ms, tilt over
limits.max_tilt_deg, PX4 leaving OFFBOARD or disarming. The first that trips (its reason
logged) starts the failsafe in the same attitude tick, and it latches (no return to the
MPC): FALLBACK for failsafe.fallback_s, the controller's fallback command, as
`Controller.choose_plan` makes it: the last plan's controls and attitude knot by knot,
and once it is used up thrust m (g - fallback_descent), upright at the current yaw
(through the attitude loop); then
LANDING, a vertical-speed loop to -failsafe.landing_speed_mps on the measured velocity
(open loop at the fallback thrust while the state is stale) until the foot touches the
ground (leg compression over `log.CONTACT_LEG`), then the thrust ramps down to idle over
failsafe.landed_s (the spring takes the weight); without a fresh state it lands open
loop and gives up after failsafe.landing_timeout_s; then DISARMED: stopped motors and
centred vanes, and MAV_CMD_COMPONENT_ARM_DISARM(0). The
planned end of the task (task.duration_s) goes to LANDING directly. Whatever happens, a
command that would not be finite is replaced by the fallback one before it is encoded,
and `protocol.encode_actuators` clips every channel to [-1, 1].

Arming: wait for PX4's heartbeat and a fresh state, compile the controller ahead of time
(`aot.compiled_step`: the tick exported once to the compilation-cache folder, then
loaded without tracing and compiled through the persistent compilation cache), time
`limits.warmup_ticks` ticks on the live state and refuse to arm when their p99 is over
limits.tick_budget_ms; then stream setpoints (stopped motors) for more than
OFFBOARD_PROOF_S, switch PX4 to OFFBOARD, arm, and start the MPC at t = 0.
"""

from __future__ import annotations

import enum
import gc
import os
import signal
import sys
import threading
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, aot, attitude, dynamics, quat, scenarios, state
from dash_jax.deploy import log as log_lib
from dash_jax.deploy import protocol
from dash_jax.deploy.config import DeployConfig
from dash_jax.params import DashParams
from dash_jax.terrain import signed_distance

mavlink = protocol.mavlink
CLOCK_DRIFT = 1e-4  # [s/s] allowed drift between a sender's clock and ours
LANDING_GAIN = 2.0  # [1/s] vertical-speed loop of the landing
LEG_RATE_WINDOW = 0.02  # [s] finite difference of the leg sensor


class GcPauses:
    """Pauses of Python's cyclic garbage collector, as `gc.callbacks` reports them: the
    collections per generation, the longest and the total pause [ms] (`summary`; the
    log's footer has them, counted from the setpoint stream before arming on, or None
    where the run ended before it). A collection holds the GIL, so it stops every
    thread of the loop while it runs; a full one in a process that has traced the
    controller walks about 220k objects in about 0.2 s, six MPC periods. The loop
    allocates little that lives: a 60 s hop against SITL on this 2-core CPU saw three
    generation-0 collections, the longest 0.06 ms
    (`benchmarks/results/deploy_loop_60s_cpu.json`), so the collector stays on as it is
    (no `gc.freeze`); the count is there to show it if that changes."""

    def __init__(self):
        self.counts = [0, 0, 0]
        self.max_ms = self.total_ms = 0.0
        self._start = None

    def __call__(self, phase, info):
        if phase == "start":
            self._start = time.perf_counter()
        elif self._start is not None:
            ms = (time.perf_counter() - self._start) * 1e3
            self._start = None
            self.counts[min(int(info["generation"]), 2)] += 1
            self.max_ms = max(self.max_ms, ms)
            self.total_ms += ms

    def summary(self) -> dict:
        return {"collections": list(self.counts), "max_ms": self.max_ms,
                "total_ms": self.total_ms}


class Phase(enum.IntEnum):
    PREARM = 0  # streaming stopped-motor setpoints, not yet armed
    NOMINAL = 1  # the MPC's commands
    FALLBACK = 2
    LANDING = 3
    DISARMED = 4


class ExitCode(enum.IntEnum):
    OK = 0  # the task ran to its end, landed and disarmed
    NO_VEHICLE = 1  # no heartbeat or no state in time, or PX4 refused OFFBOARD or arming
    REFUSED = 2  # the warm-up ticks were over the budget: not armed
    FAILSAFE = 3  # a watchdog tripped; landed and disarmed


# ---- time and measurements ---------------------------------------------------------------
class SenderClock:
    """Maps a sender's timestamps [s] to ours: local = sender + offset, offset the
    smallest (receipt - sender) so far, let grow by CLOCK_DRIFT per second."""

    def __init__(self):
        self.offset = None
        self.last = None

    def local(self, sender_s: float, receipt: float) -> float:
        sample = receipt - sender_s
        if self.offset is None:
            self.offset = sample
        else:
            self.offset = min(self.offset + CLOCK_DRIFT * (receipt - self.last), sample)
        self.last = receipt
        return sender_s + self.offset


class Measurements:
    """The newest measurement of each kind, written by the receivers (under `lock`).
    Times are local (`time.monotonic`): *_time of the measurement, *_receipt of its
    packet's arrival."""

    def __init__(self):
        self.lock = threading.Lock()
        self.q = self.omega = self.p = self.v = None
        self.att_time = self.att_receipt = self.mocap_time = self.mocap_receipt = None
        self.leg = None
        self.leg_time = None
        self.leg_history = []  # (time, s) over LEG_RATE_WINDOW
        self.heartbeat = None  # local receipt time of PX4's last heartbeat
        self.base_mode = self.custom_mode = None
        self.acks = {}  # command id -> (result, receipt)
        self.counts = {}

    def snapshot(self):
        with self.lock:
            return dict(q=self.q, omega=self.omega, p=self.p, v=self.v,
                        att_time=self.att_time, att_receipt=self.att_receipt,
                        mocap_time=self.mocap_time, mocap_receipt=self.mocap_receipt,
                        leg=self.leg, leg_time=self.leg_time, leg_rate=self._leg_rate(),
                        heartbeat=self.heartbeat, base_mode=self.base_mode,
                        custom_mode=self.custom_mode)

    def _leg_rate(self):
        h = self.leg_history
        if len(h) < 2 or h[-1][0] <= h[0][0]:
            return 0.0
        return (h[-1][1] - h[0][1]) / (h[-1][0] - h[0][0])


class Receiver(threading.Thread):
    """Reads one link and updates `Measurements` (a daemon thread)."""

    def __init__(self, conn, meas: Measurements, stop: threading.Event, leg_sensor: str):
        super().__init__(daemon=True)
        self.conn, self.meas, self.stop_event, self.leg_sensor = conn, meas, stop, leg_sensor
        self.clock = SenderClock()

    def run(self):
        while not self.stop_event.is_set():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.005)
            except (OSError, ConnectionError):
                time.sleep(0.005)
                continue
            if msg is not None:
                self.handle(msg, time.monotonic())

    def handle(self, msg, now):
        kind = msg.get_type()
        m = self.meas
        with m.lock:
            m.counts[kind] = m.counts.get(kind, 0) + 1
            if kind == "ATTITUDE_QUATERNION":
                m.q = protocol.quaternion_from_mavlink([msg.q1, msg.q2, msg.q3, msg.q4])
                m.omega = protocol.vector_from_mavlink(
                    [msg.rollspeed, msg.pitchspeed, msg.yawspeed])
                m.att_time = self.clock.local(msg.time_boot_ms * 1e-3, now)
                m.att_receipt = now
            elif kind == "ODOMETRY":
                m.p = protocol.vector_from_mavlink([msg.x, msg.y, msg.z])
                m.v = protocol.vector_from_mavlink([msg.vx, msg.vy, msg.vz])
                m.mocap_time = self.clock.local(msg.time_usec * 1e-6, now)
                m.mocap_receipt = now
            elif kind == "HEARTBEAT" and msg.get_srcComponent() == protocol.PX4_COMPONENT:
                m.heartbeat, m.base_mode, m.custom_mode = now, msg.base_mode, msg.custom_mode
            elif kind == "COMMAND_ACK":
                m.acks[msg.command] = (msg.result, now)
            elif (kind == "NAMED_VALUE_FLOAT" and self.leg_sensor
                  and msg.name.rstrip("\x00") == self.leg_sensor):
                m.leg_time = self.clock.local(msg.time_boot_ms * 1e-3, now)
                m.leg = float(msg.value)
                m.leg_history = [h for h in m.leg_history
                                 if h[0] > m.leg_time - LEG_RATE_WINDOW] + [(m.leg_time,
                                                                             m.leg)]


def leg_estimate(params: DashParams, terrain, p, q, v, omega):
    """(s, s_dot) [m, m/s] of the kinematic leg estimate (module docstring) from the base
    position p (3,) [world], attitude q (4,), velocity v (3,) [world] and body rate omega
    (3,) [body]. Jittable."""
    x0 = state.make_state(p, q, 0.0, v, omega, 0.0, dtype=p.dtype)
    q0, _ = state.split(x0)
    phi, n = signed_distance(terrain, dynamics.foot_position(params, q0))
    axis = quat.to_matrix(q) @ jnp.array([0.0, 0.0, 1.0], p.dtype)
    along = jnp.maximum(jnp.dot(n, axis), 1e-3)  # compressing s lifts the foot along +z_b
    s = jnp.clip(-phi / along, 0.0, params.leg_travel)
    qs = q0.at[state.Q_LEG].set(s)
    J = dynamics.foot_jacobian(params, qs)
    v6 = jnp.concatenate([v, omega])
    rate = -jnp.dot(n, J[:, :6] @ v6) / jnp.dot(n, J[:, 6])
    return s, jnp.where(s > 0, rate, 0.0)


class Assembled(NamedTuple):
    """x (15,) or None, its time (local, oldest part), the newest attitude receipt."""

    x: np.ndarray | None
    time: float | None
    att_receipt: float | None


def _hover_thrust(params: DashParams, accel: float) -> float:
    return float(np.clip(params.total_mass * (params.gravity + accel), params.thrust_min,
                         params.thrust_max))


class CommandSlot(NamedTuple):
    """What the MPC thread publishes: the command's parts (numpy), its tick number, the
    receipt time of the newest state packet it was computed from, the tick's time t [s
    since arming] and its plan, U [N, 5] and X [N+1, 15] (the failsafe's fallback)."""

    thrust: float
    vanes: np.ndarray
    orientation: np.ndarray
    angular_velocity: np.ndarray
    tick: int
    state_receipt: float
    t: float
    U: np.ndarray
    X: np.ndarray


class Deploy:
    """One deploy run (`run` returns an `ExitCode`). Built from a `DeployConfig`; `log`
    is the path of its log once `run` has started."""

    def __init__(self, config: DeployConfig, out=print):
        self.cfg = config
        self.out = out
        self.dtype = np.float32 if config.float32 else np.float64
        self.params = DashParams.default().validate()
        self.scenario = scenarios.SCENARIOS[config.scenario](self.params)
        self.task = self.scenario.task
        from dash_jax import mpc

        self.controller = mpc.Controller(config.mpc_config)
        # the controller's gentle descent (Controller.fallback_controls) [N]
        self.fallback_thrust = float(self.controller.fallback_controls(self.params)[0, 0])
        self.meas = Measurements()
        self.stop_event = threading.Event()
        self.sigint = threading.Event()
        self.send_lock = threading.Lock()
        self.phase = Phase.PREARM
        self.fault = None  # (reason, detail, t)
        self.mpc_error = None
        self.t_arm = None
        self.command = None  # CommandSlot
        self.tick_started = None  # local start time of the MPC tick in progress
        self.counters = {"mpc_ticks": 0, "mpc_deadline_misses": 0, "att_ticks": 0,
                         "att_deadline_misses": 0, "sent": 0, "nonfinite_replaced": 0}
        self.gc = None  # GcPauses, from the setpoint stream before arming on
        self.log = None
        self._writer = None

    # ---- links ------------------------------------------------------------------------
    def _connect(self):
        from pymavlink import mavutil

        kw = dict(source_system=protocol.PX4_SYSTEM, source_component=protocol.ONBOARD_COMPONENT,
                  dialect="common", baud=self.cfg.baud)
        self.px4 = mavutil.mavlink_connection(self.cfg.px4, **kw)
        self.mocap = mavutil.mavlink_connection(self.cfg.mocap, **kw)
        self.receivers = [Receiver(c, self.meas, self.stop_event, self.cfg.leg_sensor)
                          for c in (self.px4, self.mocap)]
        for r in self.receivers:
            r.start()

    def _send(self, fn, *args):
        """Send on the PX4 link (serialised: the threads share its sequence counter).
        A link not yet connected (no packet received on a udpin) drops the message."""
        with self.send_lock:
            try:
                fn(*args)
            except (OSError, ConnectionError):
                pass

    def _command_long(self, command, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self._send(self.px4.mav.command_long_send, protocol.PX4_SYSTEM,
                   protocol.PX4_COMPONENT, command, 0, *p)

    def _await_ack(self, command, timeout, since):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.meas.lock:
                ack = self.meas.acks.get(command)
            if ack is not None and ack[1] >= since:
                return ack[0]
            time.sleep(0.005)
        return None

    # ---- state ------------------------------------------------------------------------
    def _compile_helpers(self):
        params, terrain = self.params, self.task.terrain
        rotor = self.cfg.rotor_time_constant_ms * 1e-3
        dt = 1.0 / self.cfg.attitude_hz
        gains = attitude.AttitudeGains()

        @jax.jit
        def inner(thrust, vanes, q_d, w_d, q, w, estimate):
            cmd = attitude.inner_loop(params, thrust, vanes, q_d, w_d, q, w, estimate, rotor,
                                      dt, gains)
            thrust_sent = actuation.propeller_thrust(
                params, jnp.stack([cmd.speed_command, cmd.speed_command]))
            pwm = actuation.esc_pwm(params, jnp.stack([cmd.speed_command] * 2))
            return pwm, cmd.vane_angles, cmd.speed_estimate, thrust_sent

        @jax.jit
        def assemble(p, q, v, w, leg, leg_rate, use_sensor):
            q = quat.normalize(q)
            s_est, rate_est = leg_estimate(params, terrain, p, q, v, w)
            s = jnp.where(use_sensor, leg, s_est)
            s_dot = jnp.where(use_sensor, leg_rate, rate_est)
            return state.make_state(p, q, s, v, w, s_dot, dtype=p.dtype)

        self._inner, self._assemble = inner, assemble
        self._heading = jax.jit(quat.heading)
        d = self.dtype
        z3, q0 = np.zeros(3, d), np.array([1.0, 0, 0, 0], d)
        inner(d(0.0), np.zeros(4, d), q0, z3, q0, z3, d(0.0))
        assemble(z3, q0, z3, z3, d(0.0), d(0.0), False)
        self._heading(q0)

    def assemble(self, snap) -> Assembled:
        """The state from the newest measurements (module docstring); x None while a part
        is missing."""
        if snap["q"] is None or snap["p"] is None:
            return Assembled(None, None, snap["att_receipt"])
        use_sensor = bool(self.cfg.leg_sensor)
        if use_sensor and snap["leg"] is None:
            return Assembled(None, None, snap["att_receipt"])
        d = self.dtype
        x = np.asarray(self._assemble(
            np.asarray(snap["p"], d), np.asarray(snap["q"], d), np.asarray(snap["v"], d),
            np.asarray(snap["omega"], d), d(snap["leg"] or 0.0), d(snap["leg_rate"]),
            use_sensor))
        times = [snap["att_time"], snap["mocap_time"]] + (
            [snap["leg_time"]] if use_sensor else [])
        return Assembled(x, min(times), snap["att_receipt"])

    # ---- the MPC thread ---------------------------------------------------------------
    def _compile_controller(self, x):
        """The AOT-compiled step and a controller state at x."""
        cache = os.path.expanduser(self.cfg.compilation_cache)
        os.makedirs(cache, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        start = time.perf_counter()
        x = jnp.asarray(x, self.dtype)
        self._init = jax.jit(self.controller.init)
        cs = self._init(self.task, x)
        step, path, loaded = aot.compiled_step(self.controller, self.task, x, cs, cache)
        self.out(f"deploy: controller compiled in {time.perf_counter() - start:.1f} s "
                 f"({'loaded' if loaded else 'exported'} {path})")
        return step, cs

    def _warmup(self, step, cs):
        """Time warmup_ticks ticks on the live state; returns (median, p99) [ms]."""
        times = []
        for i in range(self.cfg.warmup_ticks):
            a = self.assemble(self.meas.snapshot())
            t = jnp.asarray(i * self.cfg.mpc_period, self.dtype)
            start = time.perf_counter()
            out = step(self.task, jnp.asarray(a.x, self.dtype), t, cs, t)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - start)
            cs = out[1]
        ms = np.asarray(times[1:]) * 1e3
        return float(np.median(ms)), float(np.percentile(ms, 99))

    def _mpc_thread(self, step, cs):
        period = self.cfg.mpc_period
        tick = 0
        next_start = self.t_arm
        slow = self.cfg.slow_tick_ms * 1e-3
        while not self.stop_event.is_set() and self.phase == Phase.NOMINAL:
            now = time.monotonic()
            if now < next_start:
                time.sleep(next_start - now)
            start = time.monotonic()
            self.tick_started = start
            a = self.assemble(self.meas.snapshot())
            t = start - self.t_arm
            try:
                x = jnp.asarray(a.x, self.dtype)
                t_state = a.time - self.t_arm
                t0 = time.perf_counter()
                command, cs, info = step(self.task, x, jnp.asarray(t, self.dtype), cs,
                                         jnp.asarray(t_state, self.dtype))
                command, info = jax.device_get((command, info))
                solve = time.perf_counter() - t0
                if slow > 0 and t >= self.cfg.slow_tick_after_s:
                    time.sleep(slow)
                if 0 < self.cfg.raise_after_s <= t:
                    raise RuntimeError("injected controller fault (debug.raise_after_s)")
            except Exception as e:  # the watchdog lands the robot; the log says why
                self.mpc_error = f"{type(e).__name__}: {e}"
                self.tick_started = None
                return
            self.command = CommandSlot(float(command.thrust), np.asarray(command.vane_angles),
                                       np.asarray(command.orientation),
                                       np.asarray(command.angular_velocity), tick,
                                       a.att_receipt, t, np.asarray(info.U),
                                       np.asarray(info.X))
            end = time.monotonic()
            self.tick_started = None
            tick_ms = (end - start) * 1e3
            late = tick_ms > self.cfg.tick_budget_ms
            self.counters["mpc_ticks"] += 1
            self.counters["mpc_deadline_misses"] += int(late)
            self._writer.write(
                "tick", t=t, state_time=t_state, x=np.asarray(x), thrust=command.thrust,
                vanes=command.vane_angles, orientation=command.orientation,
                status=info.status, solver_status=info.solver_status,
                iterations=info.iterations, cost=info.cost,
                predicted_contact=info.contact.astype(float), solve_ms=solve * 1e3,
                tick_ms=tick_ms, late=late)
            tick += 1
            # an overrun tick (a deadline miss) is followed at once by the next one: the
            # plan is then as fresh as the computer allows (each tick uses its own time)
            next_start = max(next_start + period, end)

    # ---- the attitude thread ----------------------------------------------------------
    def _watchdog(self, now, snap, a: Assembled):
        """(reason, detail) of the first failsafe reason that applies now, or None. The
        detail of a timeout gives the age at detection and its limit [ms]."""
        cfg = self.cfg

        def late(age, limit):
            return {"age_ms": age * 1e3, "limit_ms": limit * 1e3}

        if self.sigint.is_set():
            return "sigint", {"message": "SIGINT received"}
        if self.mpc_error is not None:
            return "controller_exception", {"message": self.mpc_error}
        beat = now - (snap["heartbeat"] or self.t_boot)
        if beat > cfg.heartbeat_timeout_s:
            return "heartbeat_lost", late(beat, cfg.heartbeat_timeout_s)
        if a.x is None or not np.all(np.isfinite(a.x)):
            return "nan_state", {"message": "the assembled state is not finite"}
        age = now - a.time
        if age > cfg.max_state_age_ms * 1e-3:
            return "stale_state", late(age, cfg.max_state_age_ms * 1e-3)
        started = self.tick_started
        if started is not None and now - started > cfg.max_tick_ms * 1e-3:
            return "tick_overrun", late(now - started, cfg.max_tick_ms * 1e-3)
        qx, qy = a.x[state.QUATERNION][1:3] / np.linalg.norm(a.x[state.QUATERNION])
        tilt = float(np.degrees(np.arccos(np.clip(1 - 2 * (qx**2 + qy**2), -1, 1))))
        if tilt > cfg.max_tilt_deg:
            return "tilt_limit", {"tilt_deg": tilt, "limit_deg": cfg.max_tilt_deg}
        base, custom = snap["base_mode"], snap["custom_mode"]
        # a heartbeat sent before the arming was acknowledged still shows the old mode
        fresh_beat = snap["heartbeat"] is not None and snap["heartbeat"] > self.t_arm
        if fresh_beat and base is not None and (not protocol.is_armed(base)
                                 or protocol.px4_mode_name(custom) != "OFFBOARD"):
            return "vehicle_mode", {"message": f"PX4 is {protocol.px4_mode_name(custom)}, "
                                    f"{'armed' if protocol.is_armed(base) else 'disarmed'}"}
        return None

    def _enter(self, phase, now, event, reason=None, detail=None):
        self.phase = phase
        self.phase_since = now
        t = now - self.t_arm if self.t_arm is not None else None
        self._writer.write("event", t=t, event=event, reason=reason, detail=detail,
                           phase=phase.name)
        text = (", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{v}"
                          for k, v in detail.items()) if isinstance(detail, dict) else detail)
        self.out(f"deploy: {event}" + (f" ({reason}: {text})" if reason else "")
                 + (f" at t = {t:.3f} s" if t is not None else ""))

    def _setpoint(self, now, snap, a: Assembled):
        """(thrust [N], vanes (4,), attitude target q (4,), omega (3,)) of the phase."""
        params = self.params
        if self.phase == Phase.NOMINAL and self.command is not None:
            c = self.command
            return c.thrust, c.vanes, c.orientation, c.angular_velocity
        q_now = snap["q"] if snap["q"] is not None else np.array([1.0, 0, 0, 0])
        level = np.asarray(self._heading(np.asarray(q_now, self.dtype)))  # keep the yaw
        upright = (self.fallback_thrust, np.zeros(4), level, np.zeros(3))
        if self.phase == Phase.NOMINAL:  # armed, the first tick not done: hover
            return _hover_thrust(params, 0.0), np.zeros(4), level, np.zeros(3)
        if self.phase == Phase.FALLBACK and self.command is not None:
            # the controller's fallback: the last plan, knot by knot, while it lasts
            c = self.command
            k = int((now - self.t_arm - c.t) // self.cfg.mpc_period)
            if 0 <= k < c.U.shape[0]:
                x_k = c.X[k + 1]
                q_k = x_k[state.QUATERNION] / np.linalg.norm(x_k[state.QUATERNION])
                return float(c.U[k, 0]), c.U[k, 1:], q_k, x_k[state.BODY_RATE]
        if self.phase == Phase.LANDING and self.touchdown is not None:
            # on the ground: the thrust ramps down to idle over landed_s, then disarm
            since, thrust = self.touchdown
            w = min(1.0, (now - since) / self.cfg.landed_s)
            return (thrust + w * (float(params.thrust_min) - thrust),) + upright[1:]
        if self.phase == Phase.LANDING:
            fresh = (a.x is not None and np.all(np.isfinite(a.x))
                     and now - a.time <= self.cfg.max_state_age_ms * 1e-3)
            if fresh:
                vz = float(state.velocity(a.x)[2])
                accel = LANDING_GAIN * (-self.cfg.landing_speed_mps - vz)
                return (_hover_thrust(params, accel),) + upright[1:]
        return upright

    def _attitude_step(self, now, estimate):
        snap = self.meas.snapshot()
        a = self.assemble(snap)
        if self.phase == Phase.NOMINAL:
            reason = self._watchdog(now, snap, a)
            if reason is not None:
                self.fault = (*reason, now - self.t_arm)
                self._enter(Phase.FALLBACK, now, "failsafe", *reason)
            elif now - self.t_arm >= self.cfg.duration_s:
                self._enter(Phase.LANDING, now, "landing", "done",
                            f"task ended after {self.cfg.duration_s:g} s")
        if self.phase == Phase.FALLBACK and now - self.phase_since >= self.cfg.fallback_s:
            self._enter(Phase.LANDING, now, "landing", self.fault[0], "after the fallback")
        if self.phase == Phase.LANDING:
            on_ground = a.x is not None and np.isfinite(a.x).all() and (
                float(state.leg(a.x)) > log_lib.CONTACT_LEG)
            if self.touchdown is None and on_ground:
                self.touchdown = (now, self._setpoint(now, snap, a)[0])
                self._writer.write("event", t=now - self.t_arm, event="touchdown",
                                   reason=None, detail=None, phase=self.phase.name)
            if self.touchdown is not None and now - self.touchdown[0] >= self.cfg.landed_s:
                self._enter(Phase.DISARMED, now, "disarmed", "landed",
                            f"thrust ramped down over {self.cfg.landed_s:g} s on the ground")
            else:
                fresh = (a.x is not None and np.isfinite(a.x).all()
                         and now - a.time <= self.cfg.max_state_age_ms * 1e-3)
                self.blind = 0.0 if fresh else self.blind + 1.0 / self.cfg.attitude_hz
                if self.blind >= self.cfg.landing_timeout_s:
                    self._enter(Phase.DISARMED, now, "disarmed", "landing_timeout",
                                f"no state and no touchdown for "
                                f"{self.cfg.landing_timeout_s:g} s")

        d = self.dtype
        if self.phase in (Phase.PREARM, Phase.DISARMED):
            controls = protocol.disarmed_actuators()
            thrust_sent, vanes, estimate = 0.0, np.zeros(4), 0.0
        else:
            thrust, vanes_ff, q_d, w_d = self._setpoint(now, snap, a)
            q = snap["q"] if snap["q"] is not None else np.array([1.0, 0, 0, 0])
            w = snap["omega"] if snap["omega"] is not None else np.zeros(3)
            pwm, vanes, new_estimate, thrust_sent = (np.asarray(v) for v in self._inner(
                d(thrust), np.asarray(vanes_ff, d), np.asarray(q_d, d), np.asarray(w_d, d),
                np.asarray(q, d), np.asarray(w, d), d(estimate)))
            if not (np.all(np.isfinite(pwm)) and np.all(np.isfinite(vanes))):
                # never send it: the fallback thrust with centred vanes instead
                self.counters["nonfinite_replaced"] += 1
                fb = self.fallback_thrust
                speed = float(actuation.motor_speed_for_thrust(self.params, fb))
                pwm = np.asarray(actuation.esc_pwm(self.params, np.array([speed, speed])))
                vanes, new_estimate, thrust_sent = np.zeros(4), speed, fb
            estimate = float(new_estimate)
            controls = protocol.encode_actuators(pwm, vanes, float(self.params.vane_angle_max))
        self._send(self.px4.mav.set_actuator_control_target_send,
                   int((now - self.t_boot) * 1e6), protocol.ACTUATOR_GROUP, protocol.PX4_SYSTEM,
                   protocol.PX4_COMPONENT, controls.astype(np.float32))
        sent = time.monotonic()
        self.counters["sent"] += 1
        latency_mpc = np.nan
        c = self.command
        if c is not None and c.tick != self._last_tick_sent:
            self._last_tick_sent = c.tick
            latency_mpc = (sent - c.state_receipt) * 1e3 if c.state_receipt else np.nan
        if self.t_arm is not None:
            self._writer.write(
                "att", t=now - self.t_arm, phase=self.phase.name,
                x=a.x if a.x is not None else np.full(state.NX, np.nan),
                age_ms=(now - a.time) * 1e3 if a.time is not None else np.nan,
                thrust=float(thrust_sent), vanes=np.asarray(vanes, float), controls=controls,
                period_ms=self._period_ms, work_ms=self._work_ms,
                latency_att_ms=(sent - a.att_receipt) * 1e3 if a.att_receipt else np.nan,
                latency_mpc_ms=latency_mpc)
        return estimate

    def _attitude_thread(self):
        period = 1.0 / self.cfg.attitude_hz
        next_start = time.monotonic()
        last = None
        estimate = 0.0
        beat = 0.0
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now < next_start:
                time.sleep(next_start - now)
                now = time.monotonic()
            self._period_ms = (now - last) * 1e3 if last is not None else np.nan
            if last is not None and now - last > 2 * period:
                self.counters["att_deadline_misses"] += 1
            last = now
            if now - beat >= 1.0:
                beat = now
                self._send(self.px4.mav.heartbeat_send, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                           mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
            try:
                estimate = self._attitude_step(now, estimate)
                self._work_ms = (time.monotonic() - now) * 1e3
            except Exception as e:  # a bug here must not leave the motors running
                self.out(f"deploy: attitude loop error {type(e).__name__}: {e}")
                self._writer.write("event", t=None, event="attitude_error", reason=repr(e),
                                   detail=None, phase=self.phase.name)
                self._send(self.px4.mav.set_actuator_control_target_send, 0,
                           protocol.ACTUATOR_GROUP, protocol.PX4_SYSTEM,
                           protocol.PX4_COMPONENT, protocol.disarmed_actuators())
                self.phase = Phase.DISARMED
                return
            self.counters["att_ticks"] += 1
            if self.phase == Phase.DISARMED and now - self.phase_since > 0.5:
                return
            next_start += period
            if now - next_start > period:
                next_start = now + period

    # ---- the run ----------------------------------------------------------------------
    def _wait(self, what, ok, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.sigint.is_set():
                return False
            if ok():
                return True
            time.sleep(0.01)
        self.out(f"deploy: {what} not seen within {timeout:g} s (link.wait_for_vehicle_s)")
        return False

    def run(self) -> ExitCode:
        cfg = self.cfg
        os.makedirs(cfg.log_folder, exist_ok=True)
        self.log = os.path.join(cfg.log_folder,
                                time.strftime("deploy_%Y%m%d_%H%M%S") + f"_{os.getpid()}.jsonl")
        self._writer = log_lib.LogWriter(self.log)
        self._writer.write("header", config=dict(vars(cfg)), scenario=cfg.scenario,
                           mpc_dt=cfg.mpc_period, attitude_dt=1.0 / cfg.attitude_hz,
                           params=log_lib.params_record(self.params))
        self.t_boot = time.monotonic()
        self.phase_since = self.t_boot
        self.touchdown = None  # (time, thrust) of the landing's first ground contact
        self.blind = 0.0  # [s] of landing without a fresh state
        self._last_tick_sent = None
        self._period_ms = np.nan
        self._work_ms = np.nan  # [ms] the previous attitude tick's own time
        self.out(f"deploy: {cfg.scenario} for {cfg.duration_s:g} s; PX4 {cfg.px4}, motion "
                 f"capture {cfg.mocap}; log {self.log}")
        try:
            return self._run()
        finally:
            self.stop_event.set()
            if self.gc is not None and self.gc in gc.callbacks:
                gc.callbacks.remove(self.gc)
            summary = self.summary()
            self._writer.write("footer", **summary)
            self._writer.close()
            self.out(f"deploy: log written to {self.log}")

    def _run(self) -> ExitCode:
        cfg = self.cfg
        self._connect()
        self._compile_helpers()
        if not self._wait("PX4 heartbeat", lambda: self.meas.heartbeat is not None,
                          cfg.wait_for_vehicle_s):
            return ExitCode.NO_VEHICLE
        # the attitude at the attitude loop's rate; the raw IMU is not used: off (-1)
        self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                           mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 1e6 / cfg.attitude_hz)
        self._command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                           mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, -1)
        if not self._wait("a complete state (attitude and motion capture)",
                          lambda: self.assemble(self.meas.snapshot()).x is not None,
                          cfg.wait_for_vehicle_s):
            return ExitCode.NO_VEHICLE
        x = self.assemble(self.meas.snapshot()).x
        if not np.all(np.isfinite(x)):
            self.out("deploy: the measured state is not finite: not arming")
            return ExitCode.NO_VEHICLE
        step, cs = self._compile_controller(x)
        median, p99 = self._warmup(step, cs)
        self._writer.write("event", t=None, event="warmup", reason=None,
                           detail={"median_ms": median, "p99_ms": p99}, phase="PREARM")
        self.out(f"deploy: warm-up {cfg.warmup_ticks} ticks: median {median:.1f} ms, p99 "
                 f"{p99:.1f} ms (budget {cfg.tick_budget_ms:g} ms)")
        if p99 > cfg.tick_budget_ms:
            self.out(f"deploy: refusing to arm: tick p99 {p99:.1f} ms is over the budget "
                     f"{cfg.tick_budget_ms:g} ms (limits.tick_budget_ms)")
            self._writer.write("event", t=None, event="refused", reason="tick_budget",
                               detail={"p99_ms": p99, "budget_ms": cfg.tick_budget_ms},
                               phase="PREARM")
            return ExitCode.REFUSED
        self.gc = GcPauses()
        gc.callbacks.insert(0, self.gc)  # first: JAX's own callback's time is counted
        att = threading.Thread(target=self._attitude_thread, daemon=True)
        att.start()  # streams stopped-motor setpoints: PX4's proof of life
        time.sleep(protocol.OFFBOARD_PROOF_S + 0.2)
        if not self._engage():
            self.stop_event.set()
            att.join()
            return ExitCode.NO_VEHICLE
        self.t_arm = time.monotonic()
        x = self.assemble(self.meas.snapshot()).x
        cs = self._init(self.task, jnp.asarray(x, self.dtype))
        self._enter(Phase.NOMINAL, self.t_arm, "armed")
        mpc = threading.Thread(target=self._mpc_thread, args=(step, cs), daemon=True)
        mpc.start()
        att.join()
        if self.phase == Phase.DISARMED:
            self._command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            self._await_ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.5, self.phase_since)
        self.stop_event.set()
        mpc.join(timeout=5.0)
        return ExitCode.OK if self.fault is None else ExitCode.FAILSAFE

    def _engage(self) -> bool:
        """OFFBOARD, then arm; False (said why) if PX4 refuses or does not answer."""
        steps = [("OFFBOARD", mavlink.MAV_CMD_DO_SET_MODE,
                  (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, protocol.PX4_MAIN_MODE["OFFBOARD"],
                   0)),
                 ("arming", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,))]
        for name, command, params in steps:
            result = None
            for _ in range(3):
                since = time.monotonic()
                self._command_long(command, *params)
                result = self._await_ack(command, 0.5, since)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    break
            if result != mavlink.MAV_RESULT_ACCEPTED:
                self.out(f"deploy: PX4 did not accept {name} (result {result})")
                self._writer.write("event", t=None, event="refused", reason=name,
                                   detail={"result": result}, phase="PREARM")
                return False
        return True

    def summary(self) -> dict:
        c = dict(self.counters)
        c.update(fault=None if self.fault is None else
                 {"reason": self.fault[0], "detail": self.fault[1], "t": self.fault[2]},
                 phase=self.phase.name, received=dict(self.meas.counts),
                 gc=None if self.gc is None else self.gc.summary())
        return c


def main(config: DeployConfig, out=print) -> int:
    """Run the deploy loop with SIGINT handled as a failsafe reason; returns the exit
    code (`ExitCode`)."""
    if not config.float32:
        jax.config.update("jax_enable_x64", True)
    # the MPC thread gets the GIL back within 1 ms of XLA returning (default 5 ms)
    sys.setswitchinterval(1e-3)
    run = Deploy(config, out)
    previous = signal.signal(signal.SIGINT, lambda *_: run.sigint.set())
    try:
        return int(run.run())
    finally:
        signal.signal(signal.SIGINT, previous)


__all__ = ["Deploy", "DeployConfig", "ExitCode", "GcPauses", "Phase", "SenderClock", "Measurements",
           "leg_estimate", "main"]
