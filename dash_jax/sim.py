"""Closed-loop simulation of DASH under the CI-MPC (paper, Fig. 3 architecture).

Time scales: the plant (`plants`: the LCP model, MuJoCo or MJX) advances in steps of
`SimConfig.plant_dt` (default 5 ms); the MPC runs every `MPCConfig.dt` (0.03 s); the
attitude loop (`attitude.py`) runs at every plant step on the latest command and turns
its planned orientation into vane angles (`inner_loop=False` applies the MPC's vanes).

The loop is as real as `Conditions` makes it (traced: one compilation serves every
value, so a Monte Carlo batch can draw them per trial; `SimConfig` holds the defaults
the CLI sets):
- actuation latency [s]: a new command reaches the actuators this long after its tick
  (at most one MPC tick); until then the previous one acts;
- state delay [s]: the MPC sees the plant state this much older (motion capture and
  estimation), rounded to plant steps, up to `SimConfig.max_state_delay`; the controller
  is told the state's time, so a delay beyond its `max_state_age` is reported stale;
- sensor noise (5,): Gaussian, on the tangent space, of position [m], attitude [rad],
  velocity [m/s], body rate [rad/s] and leg compression [m]; the attitude loop sees the
  current attitude and rate (IMU) with the same noise; with `SimConfig.attitude_filter`
  the attitude both see is the flight controller's estimate instead, a complementary
  filter of the noisy attitude and gyro (`estimation.fuse_attitude`), as the robot's
  software reads it from PX4 (`deploy.runtime`);
- motor time constant [s]: first-order lag of the rotor speed towards the commanded
  speed; the commanded speed is the controller's inversion of its thrust (controller
  parameters) and the thrust produced is the plant's (c1, c2 of the plant);
- servo rate limit [rad/s] of the vanes; their force uses the plant's vane gain (c4).
The controller and the attitude loop use the task's (controller's) parameters; only the
plant uses `Plant.params`.

One control tick (`make_tick`, jitted) is: measure, MPC step, then `substeps` plant
steps, with scheduled pushes adding a velocity change to the plant. `simulate` calls it
in a Python loop (progress output); `make_run` scans the ticks of a whole run in one
program for batches.

The result (`SimResult`) keeps every trace a tick logs, including the plant's step
status and the clearance of the body's collision points (crash detection); its metrics
are in `metrics`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, attitude, dynamics, estimation, metrics, mpc, plants, state
from dash_jax import task as task_lib
from dash_jax.plants import Plant

# [s] the rotors' time constant (`actuation.MOTOR_TIME_CONSTANT`, where it is explained)
MOTOR_TIME_CONSTANT = actuation.MOTOR_TIME_CONSTANT
# [rad/s] vane servo slew rate: a standard digital servo turns 60 degrees in 0.1 s.
SERVO_RATE = np.pi / 3 / 0.1
NOISE_CHANNELS = ("position", "rotation", "velocity", "body_rate", "leg")
# [s] time constant of the flight controller's attitude filter (`estimation.fuse_attitude`)
# in the real loop (`montecarlo.loop_config`, the CLI with sensor noise): near the best
# for the harness's largest noise (0.43 s), half the time to follow a gyro bias. Against
# the measured attitude (0.5 degree of white noise at most, as the attitude loop and the
# MPC read it before), one NVIDIA H200, default distributions, the same seeds, successes
# / crashes: hop 258 / 34 against 167 / 27 of 400 (124 trials succeed with the filter
# alone, 33 without it alone, p = 1e-13), traverse 64 / 22 against 33 / 26 of 150 (41
# against 10, p = 2e-5); with the terminal capture term (`task.Weights` cap 10000)
# 311 / 14 against 213 / 18 and 60 / 22 against 36 / 27
# (`benchmarks/results/montecarlo_factors_lcp_af{0.2,0.0}_{gpu,trav_gpu}_gpu.json`).
ATTITUDE_FILTER = 0.2


def attitude_filter_for(noise) -> float:
    """[s] the attitude filter's time constant of a loop with sensor noise (5,): the
    robot's (`ATTITUDE_FILTER`) where any channel is noisy, none (0) in the ideal loop,
    whose measurement is the truth. The CLI and the SITL emulator's PX4 use it."""
    return ATTITUDE_FILTER if any(float(v) > 0 for v in noise) else 0.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Conditions:
    """Loop conditions of a run (traced; the module docstring says what each does).

    actuation_latency [s] in [0, MPC dt]; state_delay [s] in [0, max_state_delay];
    noise (5,) standard deviations (`NOISE_CHANNELS`); motor_time_constant [s] (0:
    instant); servo_rate [rad/s] (inf: no limit).
    """

    actuation_latency: jnp.ndarray
    state_delay: jnp.ndarray
    noise: jnp.ndarray
    motor_time_constant: jnp.ndarray
    servo_rate: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings (changing one recompiles) and the default loop conditions.

    plant_dt [s] (must divide the MPC dt); inner_loop: attitude loop on (True) or the
    MPC's vanes applied directly; gains of that loop; plant_kind: `plants.LCPPlant()`,
    `plants.MJXPlant()` or `plants.MuJoCoPlant()`; max_state_delay [s]: the longest
    state delay a run may ask for (the length of the state history); rotor_lead [s]:
    the inner loop's estimate of the rotor time constant for its rotor-lag compensation
    (`actuation.speed_lead`; 0, the default of the ideal loop: none, the target speed is
    sent; the Monte Carlo's `montecarlo.loop_config` sets `MOTOR_TIME_CONSTANT`);
    attitude_filter [s]: the time constant of the flight controller's attitude estimate
    (`estimation.fuse_attitude`) that the attitude loop and the MPC read in place of
    the measured attitude (0: the measurement, white noise and all).

    Defaults of `conditions()` (the ideal loop; `MOTOR_TIME_CONSTANT` and `SERVO_RATE`
    are the documented values of a real one): actuation_latency 0 s, state_delay 0 s,
    noise (0, 0, 0, 0, 0), motor_time_constant 0 s (instant), servo_rate inf.
    """

    plant_dt: float = 0.005
    inner_loop: bool = True
    gains: attitude.AttitudeGains = attitude.AttitudeGains()
    plant_kind: object = plants.LCPPlant()
    max_state_delay: float = 0.05
    rotor_lead: float = 0.0
    attitude_filter: float = 0.0
    actuation_latency: float = 0.0
    state_delay: float = 0.0
    noise: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    motor_time_constant: float = 0.0
    servo_rate: float = float("inf")

    def __post_init__(self):
        if not (np.isfinite(self.plant_dt) and self.plant_dt > 0):
            raise ValueError(f"SimConfig.plant_dt must be positive, got {self.plant_dt!r}")
        if not (np.isfinite(self.rotor_lead) and self.rotor_lead >= 0):
            raise ValueError(f"SimConfig.rotor_lead must be a finite time constant >= 0 s, "
                             f"got {self.rotor_lead!r}")
        if not (np.isfinite(self.attitude_filter) and self.attitude_filter >= 0):
            raise ValueError(f"SimConfig.attitude_filter must be a finite time constant "
                             f">= 0 s, got {self.attitude_filter!r}")
        if not self.max_state_delay >= 0:
            raise ValueError(f"SimConfig.max_state_delay must be >= 0, got "
                             f"{self.max_state_delay!r}")
        if len(self.noise) != len(NOISE_CHANNELS):
            raise ValueError(f"SimConfig.noise needs {len(NOISE_CHANNELS)} entries "
                             f"{NOISE_CHANNELS}, got {self.noise!r}")
        check_conditions(self.conditions(), self)

    def substeps(self, mpc_dt: float) -> int:
        n = int(round(mpc_dt / self.plant_dt))
        if n < 1 or abs(n * self.plant_dt - mpc_dt) > 1e-9:
            raise ValueError(f"SimConfig.plant_dt={self.plant_dt} must divide the MPC dt "
                             f"{mpc_dt}")
        return n

    def delay_steps(self) -> int:
        """Length of the state history minus one: max_state_delay in plant steps."""
        return int(np.ceil(self.max_state_delay / self.plant_dt - 1e-9))

    def conditions(self, dtype=float) -> Conditions:
        """The default `Conditions` of this configuration."""
        return Conditions(np.asarray(self.actuation_latency, dtype),
                          np.asarray(self.state_delay, dtype),
                          np.asarray(self.noise, dtype),
                          np.asarray(self.motor_time_constant, dtype),
                          np.asarray(self.servo_rate, dtype))


def check_conditions(cond: Conditions, config: SimConfig, mpc_dt: float | None = None):
    """Raise ValueError naming the field of out-of-range conditions (host side; batched
    conditions are checked entry by entry)."""
    def need(ok, name, rule):
        if not np.all(ok):
            raise ValueError(f"Conditions.{name} must be {rule}, got "
                             f"{np.asarray(getattr(cond, name)).tolist()}")

    latency = np.asarray(cond.actuation_latency)
    need(np.isfinite(latency) & (latency >= 0), "actuation_latency", "finite and >= 0 s")
    if mpc_dt is not None:
        need(latency <= mpc_dt + 1e-12, "actuation_latency", f"at most one MPC tick "
             f"({mpc_dt} s)")
    delay = np.asarray(cond.state_delay)
    need(np.isfinite(delay) & (delay >= 0) & (delay <= config.max_state_delay + 1e-12),
         "state_delay", f"in [0, SimConfig.max_state_delay = {config.max_state_delay}] s")
    noise = np.asarray(cond.noise)
    need(np.shape(noise)[-1:] == (len(NOISE_CHANNELS),), "noise",
         f"{len(NOISE_CHANNELS)} standard deviations {NOISE_CHANNELS}")
    need(np.isfinite(noise) & (noise >= 0), "noise", "finite and >= 0")
    tau = np.asarray(cond.motor_time_constant)
    need(np.isfinite(tau) & (tau >= 0), "motor_time_constant", "finite and >= 0 s")
    need(np.asarray(cond.servo_rate) > 0, "servo_rate", "positive (inf: no limit)")


class Actuators(NamedTuple):
    """What the actuators are doing: motor_speed [rad/s] (equal speeds) and vanes (4,)
    [rad] (servo positions); speed_estimate [rad/s]: the inner loop's model of the
    rotor speed (`actuation.speed_lead`); speed_command [rad/s]: the speed the inner
    loop last sent to the ESCs (what a robot's log records; None before the first);
    attitude_prior (4,): the flight controller's attitude estimate predicted to the
    current step (`estimation.fuse_attitude`; None: no filter, the measurement)."""

    motor_speed: jnp.ndarray
    vanes: jnp.ndarray
    speed_estimate: jnp.ndarray
    speed_command: jnp.ndarray = None
    attitude_prior: jnp.ndarray = None


class Carry(NamedTuple):
    plant: object  # the plant kind's state (x for the LCP plant)
    history: jnp.ndarray  # [D+1, 15] plant states, newest first (state delay)
    actuators: Actuators
    controller: mpc.ControllerState
    command: mpc.Command  # the one the actuators follow
    key: jnp.ndarray
    attitudes: jnp.ndarray  # [D+1, 4] the attitude estimates of the history's states


class TickLog(NamedTuple):
    """One tick: plant trajectory X [n, 15] after each substep, thrust [n] (produced by
    the plant's rotors), vanes [n, 4] (servo positions), mode [n] (foot contact), step
    status [n], body clearance [n] [m] (plant.PlantStep); controller status, solver
    status, iterations, cost, predicted contact [N+1]; keep-out g [n, 2K] of the plant;
    speed_command [n] [rad/s] (the inner loop's rotor speed command); thrust_gain: the
    controller's thrust gain estimate (`estimation`)."""

    X: jnp.ndarray
    thrust: jnp.ndarray
    vanes: jnp.ndarray
    mode: jnp.ndarray
    step_status: jnp.ndarray
    body_clearance: jnp.ndarray
    status: jnp.ndarray
    solver_status: jnp.ndarray
    iterations: jnp.ndarray
    cost: jnp.ndarray
    predicted_contact: jnp.ndarray
    keep_out: jnp.ndarray
    speed_command: jnp.ndarray
    thrust_gain: jnp.ndarray


def measure(x, key, noise):
    """The measured state: x (+) d with Gaussian d (14,) of standard deviations
    noise (5,) = (position [m], rotation [rad], velocity [m/s], body rate [rad/s], leg
    [m]); the leg rate is measured exactly. Traced noise levels are fine."""
    noise = jnp.asarray(noise, x.dtype)
    sigma = jnp.concatenate([jnp.full(3, noise[0]), jnp.full(3, noise[1]), noise[4:5],
                             jnp.full(3, noise[2]), jnp.full(3, noise[3]),
                             jnp.zeros(1, x.dtype)])
    e = jax.random.normal(key, (state.NDX,), x.dtype)
    return state.retract(x, sigma * e)


def _first_order(current, target, time_constant, dt):
    """One step of a first-order lag (exact for a constant target); instant when the
    time constant is 0."""
    return current + actuation.lag_factor(time_constant, dt) * (target - current)


def actuate(task: task_lib.Task, pl: Plant, cond: Conditions, act: Actuators,
            cmd: mpc.Command, x_imu, config: SimConfig):
    """One plant step of the actuators. The attitude loop (controller's parameters) turns
    the command and the IMU's attitude and rate into vane targets; the rotors lag the
    speed the controller commands and the servos slew at most servo_rate. Returns
    (u applied (5,) = [T_p produced by the plant's rotors, vanes], new Actuators)."""
    dt = config.plant_dt
    inner = attitude.inner_loop(task.params, cmd.thrust, cmd.vane_angles, cmd.orientation,
                                cmd.angular_velocity, state.quaternion(x_imu),
                                state.body_rate(x_imu), act.speed_estimate,
                                config.rotor_lead, dt, config.gains, config.inner_loop)
    speed_cmd, target, estimate = inner
    speed = _first_order(act.motor_speed, speed_cmd, cond.motor_time_constant, dt)
    step = jnp.clip(target - act.vanes, -cond.servo_rate * dt, cond.servo_rate * dt)
    vanes = act.vanes + step
    thrust = actuation.propeller_thrust(pl.params, jnp.stack([speed, speed]))
    return jnp.concatenate([thrust[None], vanes]), Actuators(speed, vanes, estimate,
                                                             speed_cmd, act.attitude_prior)


def _delayed(history, cond: Conditions, config: SimConfig):
    """(state, its age [s]) from the history [D+1, 15], newest first."""
    k = jnp.clip(jnp.round(cond.state_delay / config.plant_dt).astype(jnp.int32), 0,
                 history.shape[0] - 1)
    return history[k], k * config.plant_dt


def observe(config: SimConfig, cond: Conditions, history, attitudes, key):
    """(the state the MPC is given, its age [s]): the history's state `state_delay` old
    (`_delayed`), measured with the noise, its attitude the estimate of `attitudes` of
    the same age where the attitude filter is on (attitudes None: the measurement)."""
    x_seen, age = _delayed(history, cond, config)
    y = measure(x_seen, key, cond.noise)
    if config.attitude_filter > 0 and attitudes is not None:
        y = state.replace(y, quaternion=_delayed(attitudes, cond, config)[0])
    return y, age


def control(controller: mpc.Controller, config: SimConfig, task, cond: Conditions,
            history, cstate, key, t, attitudes=None):
    """The MPC's part of a tick: the delayed, noisy state into `Controller.step` (its
    attitude the estimate of `attitudes` [D+1, 4] of the same age, with the attitude
    filter on). Returns (Command, ControllerState, ControlInfo, key, key for the
    substeps)."""
    key, sub, inner = jax.random.split(key, 3)
    y, age = observe(config, cond, history, attitudes, sub)
    command, cstate, info = controller.step(task, y, t, cstate, t - age)
    return command, cstate, info, key, inner


def actuate_measured(task, pl: Plant, cond: Conditions, act: Actuators, cmd, x, key,
                     config: SimConfig):
    """`actuate` on the IMU's noisy view of x, its attitude the flight controller's
    estimate where `SimConfig.attitude_filter` is on (the Actuators' attitude_prior
    then moves on a step); returns (u, Actuators, key)."""
    key, sub = jax.random.split(key)
    y = measure(x, sub, cond.noise)
    if config.attitude_filter > 0 and act.attitude_prior is not None:
        q, prior = estimation.fuse_attitude(act.attitude_prior, state.quaternion(y),
                                            state.body_rate(y), config.plant_dt,
                                            config.attitude_filter)
        y = state.replace(y, quaternion=q)
        act = act._replace(attitude_prior=prior)
    u, act = actuate(task, pl, cond, act, cmd, y, config)
    return u, act, key


def _attitude_seen(config: SimConfig, act: Actuators, x):
    """(4,) the attitude estimate of state x for the history: the filter's prior for
    x's step, or x's own attitude without the filter (unread then)."""
    if config.attitude_filter > 0 and act.attitude_prior is not None:
        return act.attitude_prior
    return state.quaternion(x)


def _push(history, row):
    """history [D+1, ...] with row in front, the oldest dropped."""
    return jnp.concatenate([row[None], history[:-1]], axis=0)


def make_tick(controller: mpc.Controller, config: SimConfig):
    """tick(plant, task, cond, carry, t) -> (carry, TickLog); pure, jit it once per
    configuration (for a plant kind that is jittable)."""
    n = config.substeps(controller.config.dt)
    pdt = config.plant_dt
    kind = config.plant_kind

    def substep(pl: Plant, task, cond, carry, inputs):
        pstate, history, attitudes, act, key = carry
        cmd, t = inputs
        u, act, key = actuate_measured(task, pl, cond, act, cmd, kind.observe(pstate), key,
                                       config)
        pstate, out = kind.step(pl, pstate, u, pdt)
        pstate = kind.add_velocity(pstate, plants.pushes_due(pl, t, pdt))
        x_next = kind.observe(pstate)
        history = _push(history, x_next)
        attitudes = _push(attitudes, _attitude_seen(config, act, x_next))
        return (pstate, history, attitudes, act, key), (x_next, u[0], u[1:], out.mode,
                                                        out.status, out.body_clearance,
                                                        act.speed_command)

    def tick(pl: Plant, task: task_lib.Task, cond: Conditions, carry: Carry, t):
        command, cstate, info, key, inner = control(controller, config, task, cond,
                                                    carry.history, carry.controller,
                                                    carry.key, t, carry.attitudes)
        times = t + pdt * jnp.arange(n, dtype=carry.history.dtype)
        hold = times - t < cond.actuation_latency - 1e-9
        cmds = jax.tree.map(lambda old, new: jnp.where(
            hold.reshape((n,) + (1,) * old.ndim), old[None], new[None]), carry.command,
            command)
        (pstate, history, attitudes, act, _), (X, thrust, vanes, mode, sstat, clear,
                                                speed) = jax.lax.scan(
            lambda c, inp: substep(pl, task, cond, c, inp),
            (carry.plant, carry.history, carry.attitudes, carry.actuators, inner),
            (cmds, times))
        # the plant's clearance: its own geometry (parameters), the task's obstacles
        g = jax.vmap(lambda xk: task_lib.keep_out(pl.params, task.obstacles, xk))(X)
        log = TickLog(X, thrust, vanes, mode, sstat, clear, info.status, info.solver_status,
                      info.iterations, info.cost, info.contact, g, speed,
                      info.thrust_gain)
        return Carry(pstate, history, act, cstate, command, key, attitudes), log

    return tick


def make_host_tick(controller: mpc.Controller, config: SimConfig):
    """The tick of `make_tick` for a plant kind that runs on the host (MuJoCo C): the
    controller, the actuators and the measurement are jitted, the plant steps run in a
    Python loop between them. Same arguments, same carry, same TickLog."""
    n = config.substeps(controller.config.dt)
    pdt = config.plant_dt
    kind = config.plant_kind

    jit_control = jax.jit(lambda *a: control(controller, config, *a))
    actuators = jax.jit(lambda *a: actuate_measured(*a, config))

    keep_out = jax.jit(jax.vmap(task_lib.keep_out, in_axes=(None, None, 0)))

    def tick(pl: Plant, task: task_lib.Task, cond: Conditions, carry: Carry, t):
        t = float(t)
        command, cstate, info, key, inner = jit_control(task, cond, carry.history,
                                                        carry.controller, carry.key, t,
                                                        carry.attitudes)
        pstate, act, history = carry.plant, carry.actuators, np.asarray(carry.history)
        attitudes = np.asarray(carry.attitudes)
        rows = []
        for i in range(n):
            ti = t + i * pdt
            cmd = carry.command if i * pdt < float(cond.actuation_latency) - 1e-9 else command
            u, act, inner = actuators(task, pl, cond, act, cmd, kind.observe(pstate), inner)
            pstate, out = kind.step(pl, pstate, np.asarray(u), pdt)
            pstate = kind.add_velocity(pstate, np.asarray(plants.pushes_due(pl, ti, pdt)))
            x_next = np.asarray(kind.observe(pstate))
            history = np.concatenate([x_next[None], history[:-1]], axis=0)
            attitudes = np.concatenate([np.asarray(_attitude_seen(config, act, x_next))[None],
                                        attitudes[:-1]], axis=0)
            rows.append((x_next, float(u[0]), np.asarray(u[1:]), int(out.mode),
                         int(out.status), float(out.body_clearance),
                         float(act.speed_command)))
        X, thrust, vanes, mode, sstat, clear, speed = (np.asarray(c) for c in zip(
            *rows, strict=True))
        log = TickLog(X, thrust, vanes, mode, sstat, clear, info.status, info.solver_status,
                      info.iterations, info.cost, info.contact,
                      keep_out(pl.params, task.obstacles, jnp.asarray(X)), speed,
                      info.thrust_gain)
        return Carry(pstate, jnp.asarray(history), act, cstate, command, key,
                     jnp.asarray(attitudes)), log

    return tick


def prepare(config: SimConfig, pl: Plant) -> Plant:
    """The plant with what its kind needs built on the host (the MJX model); the LCP
    plant needs nothing."""
    prep = getattr(config.plant_kind, "prepare", None)
    return pl if prep is None else prep(pl)


@functools.lru_cache(maxsize=16)
def _controller_start(controller: mpc.Controller):
    """The controller's cold start and first command, jitted once per controller: run
    eagerly, the warm-start rollout's scan compiled again in every run (15 s a trial of
    the host plant's Monte Carlo, and compiled code that piled up until LLVM ran out of
    memory after 65 trials)."""

    def start(task, x0):
        cstate = controller.init(task, x0)
        return cstate, controller.command(task.params, cstate.X, cstate.U)

    return jax.jit(start)


def initial_carry(controller: mpc.Controller, config: SimConfig, task: task_lib.Task,
                  pl: Plant, x0, seed=0) -> Carry:
    """The loop's state at t = 0: the plant at x0 (also its whole state history), the
    actuators at the controller's first command, a cold controller."""
    x0 = jnp.asarray(x0)
    cstate, command = _controller_start(controller)(task, x0)
    q0 = state.quaternion(x0)
    act = Actuators(command.motor_speeds[0], command.vane_angles,
                    command.motor_speeds[0], command.motor_speeds[0], q0)
    history = jnp.tile(x0[None], (config.delay_steps() + 1, 1))
    attitudes = jnp.tile(q0[None], (config.delay_steps() + 1, 1))
    key = seed if not isinstance(seed, int) else jax.random.PRNGKey(seed)
    return Carry(config.plant_kind.init(pl, x0), history, act, cstate, command, key,
                 attitudes)


def make_run(controller: mpc.Controller, config: SimConfig, ticks: int):
    """run(plant, task, cond, carry) -> (carry, TickLog stacked over `ticks`): a whole
    closed-loop run as one `lax.scan` (jit and vmap it for batches)."""
    tick = make_tick(controller, config)
    dt = controller.config.dt

    def run(pl, task, cond, carry):
        def body(c, i):
            return tick(pl, task, cond, c, i * jnp.asarray(dt, c.history.dtype))
        return jax.lax.scan(body, carry, jnp.arange(ticks))

    return run


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Host-side record (numpy). t [T] plant times [s]; X [T, 15]; thrust [T] [N];
    vanes [T, 4]; mode [T] (foot contact); step_status [T] (contact.StepStatus of each
    plant step); body_clearance [T] [m] (the body's collision points to the terrain);
    energy [T] [J]; reference [T, 3] position [m] and reference_velocity [T, 3]; tick
    arrays [M]: status, solver_status, iterations, cost, solve_time [s] (wall, per
    tick; NaN for a batched run), predicted_contact [M, N+1] (the plan's contact at
    each knot); keep_out [T, 2K] (g <= 0 wanted, plant geometry); obstacles (K, 4)
    active zones [cx, cy, cz, radius, hx, hy, hz]; thrust_min [N]; speed_command [T]
    [rad/s] the rotor speed command sent at each step (None where the source did not
    record it: a log's input for `sysid` identification of the rotor lag); thrust_gain
    [M]: the controller's thrust gain estimate at each tick (`estimation`; None where
    not recorded)."""

    t: np.ndarray
    X: np.ndarray
    thrust: np.ndarray
    vanes: np.ndarray
    mode: np.ndarray
    step_status: np.ndarray
    body_clearance: np.ndarray
    energy: np.ndarray
    reference: np.ndarray
    reference_velocity: np.ndarray
    status: np.ndarray
    solver_status: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    solve_time: np.ndarray
    predicted_contact: np.ndarray
    keep_out: np.ndarray
    obstacles: np.ndarray
    thrust_min: float
    plant_dt: float
    mpc_dt: float
    speed_command: np.ndarray | None = None
    thrust_gain: np.ndarray | None = None

    def save(self, path_npz: str, summary_path: str | None = None, summary=None):
        np.savez_compressed(path_npz, **{f.name: np.asarray(getattr(self, f.name))
                                         for f in dataclasses.fields(self)
                                         if getattr(self, f.name) is not None})
        if summary_path is not None:
            with open(summary_path, "w") as fh:
                json.dump(summary if summary is not None else metrics.summarize(self), fh,
                          indent=2)

    def window(self, keep) -> SimResult:
        """The run at the plant steps where keep [T] (bool) holds; the tick arrays and
        the scalars are kept whole."""
        keep = np.asarray(keep, bool)
        return dataclasses.replace(self, **{
            name: np.asarray(getattr(self, name))[keep] for name in (
                "t", "X", "thrust", "vanes", "mode", "step_status", "body_clearance",
                "energy", "reference", "reference_velocity", "keep_out",
                "speed_command") if getattr(self, name) is not None})

    @staticmethod
    def load(path_npz: str) -> SimResult:
        data = np.load(path_npz)
        kwargs = {f.name: data[f.name] for f in dataclasses.fields(SimResult)
                  if f.name in data}
        for name in ("thrust_min", "plant_dt", "mpc_dt"):
            kwargs[name] = float(kwargs[name])
        return SimResult(**kwargs)


def simulate(controller: mpc.Controller, task: task_lib.Task, pl: Plant, x0, duration: float,
             config: SimConfig = SimConfig(), seed: int = 0, progress=None,
             tick_fn=None, conditions: Conditions | None = None) -> SimResult:
    """Run the closed loop for `duration` [s] from x0 (15,).

    progress(i, ticks, log) is called after each tick (for a progress bar); tick_fn: a
    jitted `make_tick(controller, config)` to reuse one compilation across runs;
    conditions: the loop conditions (default `config.conditions()`).
    """
    controller.validate(task, x0)
    pl.params.validate()
    config.substeps(controller.config.dt)
    cond = config.conditions() if conditions is None else conditions
    check_conditions(cond, config, controller.config.dt)
    ticks = int(round(duration / controller.config.dt))
    if ticks < 1:
        raise ValueError(f"duration must cover at least one MPC tick, got {duration}")
    if tick_fn is None:
        tick_fn = (jax.jit(make_tick(controller, config)) if config.plant_kind.jittable
                   else make_host_tick(controller, config))
    pl = prepare(config, pl)
    x0 = jnp.asarray(x0)
    cond = jax.tree.map(lambda a: jnp.asarray(a, x0.dtype), cond)
    carry = initial_carry(controller, config, task, pl, x0, seed)
    logs, times = [], []
    for i in range(ticks):
        start = time.perf_counter()
        carry, log = tick_fn(pl, task, cond, carry,
                             jnp.asarray(i * controller.config.dt, x0.dtype))
        log = jax.device_get(log)
        times.append(time.perf_counter() - start)
        logs.append(log)
        if progress is not None:
            progress(i, ticks, log)
    stack = jax.tree.map(lambda *a: np.stack(a), *logs)
    return result_from_logs(stack, task, pl, config, controller.config.dt,
                            np.asarray(times))


def traces(params, task: task_lib.Task, X, t):
    """The per-step traces of a run that a `SimResult` carries besides the states:
    energy [T] [J] and keep-out g [T, 2K] of X [T, 15] with `params`, the task's reference
    position and velocity [T, 3] at the times t [T] [s]. Jittable."""
    energy = jax.vmap(lambda x: dynamics.mechanical_energy(params, *state.split(x)))(X)
    g = jax.vmap(lambda x: task_lib.keep_out(params, task.obstacles, x))(X)
    p, v = jax.vmap(lambda tt: task_lib.reference_position(task.reference, tt))(t)
    return energy, g, p, v


# jitted once per trace length: eager, it took 0.2 s of every Monte Carlo trial's host work
_traces = jax.jit(traces)


def obstacle_zones(obstacles: task_lib.Obstacles) -> np.ndarray:
    """(K, 7) [cx, cy, cz, radius, hx, hy, hz] of the active keep-out zones (host)."""
    zones = np.concatenate([np.asarray(obstacles.center),
                            np.asarray(obstacles.radius)[:, None],
                            np.asarray(obstacles.half_size)], axis=1)
    return zones[np.asarray(obstacles.active) > 0]


def result_from_logs(stack: TickLog, task: task_lib.Task, pl: Plant, config: SimConfig,
                     mpc_dt: float, solve_time=None) -> SimResult:
    """A `SimResult` from tick logs stacked over M ticks (host side)."""
    stack = jax.tree.map(np.asarray, stack)
    X = stack.X.reshape(-1, state.NX)
    t = (np.arange(X.shape[0]) + 1) * config.plant_dt
    energy, _, ref_p, ref_v = jax.device_get(_traces(pl.params, task, jnp.asarray(X),
                                                     jnp.asarray(t)))
    ticks = stack.status.shape[0]
    return SimResult(
        t=t, X=X, thrust=stack.thrust.reshape(-1), vanes=stack.vanes.reshape(-1, 4),
        mode=stack.mode.reshape(-1), step_status=stack.step_status.reshape(-1),
        body_clearance=stack.body_clearance.reshape(-1),
        energy=np.asarray(energy), reference=np.asarray(ref_p),
        reference_velocity=np.asarray(ref_v), status=stack.status,
        solver_status=stack.solver_status, iterations=stack.iterations, cost=stack.cost,
        solve_time=np.full(ticks, np.nan) if solve_time is None else solve_time,
        predicted_contact=stack.predicted_contact,
        keep_out=stack.keep_out.reshape(X.shape[0], -1),
        obstacles=obstacle_zones(task.obstacles),
        thrust_min=float(pl.params.thrust_min), plant_dt=config.plant_dt, mpc_dt=mpc_dt,
        speed_command=stack.speed_command.reshape(-1), thrust_gain=stack.thrust_gain)


__all__ = ["SimConfig", "Conditions", "check_conditions", "Actuators", "Carry", "TickLog",
           "SimResult", "simulate", "attitude_filter_for", "ATTITUDE_FILTER",
           "result_from_logs", "make_tick", "make_run", "make_host_tick", "initial_carry",
           "prepare", "measure", "observe", "actuate", "control",
           "traces", "obstacle_zones",
           "actuate_measured",
           "MOTOR_TIME_CONSTANT", "SERVO_RATE", "NOISE_CHANNELS"]
