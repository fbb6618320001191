"""Closed-loop simulation of DASH under the CI-MPC (paper, Fig. 3 architecture).

Time scales: the plant is the LCP time stepper (`contact.step`) at `SimConfig.plant_dt`
(default 5 ms); the MPC runs every `MPCConfig.dt` (0.03 s) with zero-order hold of its
thrust; the attitude loop (`attitude.py`) runs at every plant step and turns the MPC's
planned orientation into vane angles. With `inner_loop=False` the MPC's vane angles are
applied directly instead.

One control tick (`tick`, jitted) is: measure (optional Gaussian noise), MPC step, then
`substeps` plant steps, where the previous command is held for the first
`latency_steps` of them (actuation latency), and scheduled pushes add a velocity change
to the plant. `simulate` calls it in a Python loop, which gives progress output and
lets a deploy script use the same controller call.

Metrics (`summarize`): the paper's injected control effort integral |T(t) - T_min| dt,
hop count (touchdowns after a flight phase of at least `min_flight` s), mechanical
energy, contact timeline, position / velocity tracking error (whole run and the second
half, the steady part), maximum tilt, keep-out clearance, controller status counts.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import attitude, contact, dynamics, mpc, quat
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings (changing one recompiles).

    plant_dt [s] (must divide the MPC dt); inner_loop: attitude loop on (True) or the
    MPC's vanes applied directly; gains of that loop; latency_steps: plant steps the
    previous command is held after each tick; noise (4,): standard deviations of the
    measured position [m], orientation [rad], velocity [m/s], body rate [rad/s];
    plant_contact: the plant's time stepper.
    """

    plant_dt: float = 0.005
    inner_loop: bool = True
    gains: attitude.AttitudeGains = attitude.AttitudeGains()
    latency_steps: int = 0
    noise: tuple = (0.0, 0.0, 0.0, 0.0)
    plant_contact: contact.ContactConfig = contact.ContactConfig()

    def substeps(self, mpc_dt: float) -> int:
        n = int(round(mpc_dt / self.plant_dt))
        if n < 1 or abs(n * self.plant_dt - mpc_dt) > 1e-9:
            raise ValueError(f"SimConfig.plant_dt={self.plant_dt} must divide the MPC dt "
                             f"{mpc_dt}")
        if not 0 <= self.latency_steps <= n:
            raise ValueError(f"SimConfig.latency_steps must be in [0, {n}], got "
                             f"{self.latency_steps}")
        return n


class Plant(NamedTuple):
    """What the plant is made of (traced): its parameters and terrain, and scheduled
    pushes: push_times (P,) [s], push_velocity (P, 3) [m/s, world] added to the base."""

    params: DashParams
    terrain: Terrain
    push_times: jnp.ndarray
    push_velocity: jnp.ndarray


def plant(params: DashParams, terrain: Terrain, pushes=()) -> Plant:
    """A plant from [(time, (dvx, dvy, dvz)), ...] pushes."""
    times = np.array([p[0] for p in pushes] + [np.inf])
    dv = np.array([p[1] for p in pushes] + [(0.0, 0.0, 0.0)], float)
    return Plant(params, terrain, times, dv)


class Carry(NamedTuple):
    x: jnp.ndarray  # plant state (15,)
    controller: mpc.ControllerState
    command: mpc.Command  # the one being applied
    key: jnp.ndarray


class TickLog(NamedTuple):
    """One tick: plant trajectory X [n, 15] after each substep, thrust [n], vanes [n, 4],
    mode [n] (ContactMode), step status [n]; controller status, solver status,
    iterations, cost, predicted contact [N+1]; keep-out g [n, 2K] of the plant."""

    X: jnp.ndarray
    thrust: jnp.ndarray
    vanes: jnp.ndarray
    mode: jnp.ndarray
    step_status: jnp.ndarray
    status: jnp.ndarray
    solver_status: jnp.ndarray
    iterations: jnp.ndarray
    cost: jnp.ndarray
    predicted_contact: jnp.ndarray
    keep_out: jnp.ndarray


def _measure(x, key, noise):
    if not any(noise):
        return x
    s = jnp.asarray(noise, x.dtype)
    e = jax.random.normal(key, (12,), x.dtype)
    q = x[3:7]
    q = quat.retract(q, s[1] * e[3:6])
    return jnp.concatenate([x[:3] + s[0] * e[:3], q, x[7:8], x[8:11] + s[2] * e[6:9],
                            x[11:14] + s[3] * e[9:12], x[14:]])


def make_tick(controller: mpc.Controller, config: SimConfig):
    """tick(plant, task, carry, t) -> (carry, TickLog); pure, jit it once per config."""
    n = config.substeps(controller.config.dt)
    pdt = config.plant_dt

    def substep(pl: Plant, carry_x, inputs):
        x = carry_x
        cmd, t = inputs
        params = pl.params
        if config.inner_loop:
            ff = mpc.wrench(params, jnp.concatenate([cmd.thrust[None], cmd.vane_angles]))[3:]
            vanes = attitude.vane_angles(params, cmd.thrust, x[3:7], x[11:14],
                                         cmd.orientation, cmd.angular_velocity,
                                         config.gains, feedforward=ff)
        else:
            vanes = cmd.vane_angles
        u = jnp.concatenate([cmd.thrust[None], vanes])
        x_next, info = contact.step(params, x, mpc.wrench(params, u), pdt, pl.terrain,
                                    config.plant_contact)
        due = (pl.push_times >= t) & (pl.push_times < t + pdt)
        x_next = x_next.at[8:11].add(jnp.sum(jnp.where(due[:, None], pl.push_velocity, 0.0),
                                             axis=0))
        return x_next, (x_next, cmd.thrust, vanes, info.mode, info.status)

    def tick(pl: Plant, task: mpc.Task, carry: Carry, t):
        key, sub = jax.random.split(carry.key)
        y = _measure(carry.x, sub, config.noise)
        command, cstate, info = controller.step(task, y, t, carry.controller)
        hold = jnp.arange(n) < config.latency_steps
        cmds = jax.tree.map(lambda old, new: jnp.where(
            hold.reshape((n,) + (1,) * old.ndim), old[None], new[None]), carry.command,
            command)
        times = t + pdt * jnp.arange(n, dtype=carry.x.dtype)
        x, (X, thrust, vanes, mode, sstat) = jax.lax.scan(
            lambda xc, inp: substep(pl, xc, inp), carry.x, (cmds, times))
        g = jax.vmap(lambda xk: mpc.keep_out(task.params, task.obstacles, xk))(X)
        log = TickLog(X, thrust, vanes, mode, sstat, info.status, info.solver_status,
                      info.iterations, info.cost, info.contact, g)
        return Carry(x, cstate, command, key), log

    return tick


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Host-side record (numpy). t [T] plant times [s]; X [T, 15]; thrust [T] [N];
    vanes [T, 4]; mode [T]; energy [T] [J]; reference [T, 3] position [m] and
    reference_velocity [T, 3]; tick arrays [M]: status, solver_status, iterations,
    cost, solve_time [s] (wall, per tick); keep_out [T, 2K] (g <= 0 wanted);
    obstacles (K, 4) active spheres [cx, cy, cz, radius]; thrust_min [N]."""

    t: np.ndarray
    X: np.ndarray
    thrust: np.ndarray
    vanes: np.ndarray
    mode: np.ndarray
    energy: np.ndarray
    reference: np.ndarray
    reference_velocity: np.ndarray
    status: np.ndarray
    solver_status: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray
    solve_time: np.ndarray
    keep_out: np.ndarray
    obstacles: np.ndarray
    thrust_min: float
    plant_dt: float
    mpc_dt: float

    def save(self, path_npz: str, summary_path: str | None = None, summary=None):
        np.savez_compressed(path_npz, **{f.name: np.asarray(getattr(self, f.name))
                                         for f in dataclasses.fields(self)})
        if summary_path is not None:
            with open(summary_path, "w") as fh:
                json.dump(summary if summary is not None else summarize(self), fh,
                          indent=2)

    @staticmethod
    def load(path_npz: str) -> SimResult:
        data = np.load(path_npz)
        kwargs = {f.name: data[f.name] for f in dataclasses.fields(SimResult)}
        for name in ("thrust_min", "plant_dt", "mpc_dt"):
            kwargs[name] = float(kwargs[name])
        return SimResult(**kwargs)


def simulate(controller: mpc.Controller, task: mpc.Task, pl: Plant, x0, duration: float,
             config: SimConfig = SimConfig(), seed: int = 0, progress=None,
             tick_fn=None) -> SimResult:
    """Run the closed loop for `duration` [s] from x0 (15,).

    progress(i, ticks, log) is called after each tick (for a progress bar); tick_fn: a
    jitted `make_tick(controller, config)` to reuse one compilation across runs.
    """
    controller.validate(task, x0)
    pl.params.validate()
    config.substeps(controller.config.dt)  # validates plant_dt and latency
    ticks = int(round(duration / controller.config.dt))
    if ticks < 1:
        raise ValueError(f"duration must cover at least one MPC tick, got {duration}")
    tick = tick_fn if tick_fn is not None else jax.jit(make_tick(controller, config))
    x0 = jnp.asarray(x0)
    cstate = controller.init(task, x0)
    command = controller.command(task.params, cstate.X, cstate.U)
    carry = Carry(x0, cstate, command, jax.random.PRNGKey(seed))
    logs, times = [], []
    for i in range(ticks):
        start = time.perf_counter()
        carry, log = tick(pl, task, carry, jnp.asarray(i * controller.config.dt, x0.dtype))
        log = jax.device_get(log)
        times.append(time.perf_counter() - start)
        logs.append(log)
        if progress is not None:
            progress(i, ticks, log)
    stack = jax.tree.map(lambda *a: np.stack(a), *logs)
    X = stack.X.reshape(-1, dynamics.NX)
    t = (np.arange(X.shape[0]) + 1) * config.plant_dt
    energy = np.asarray(jax.vmap(lambda x: dynamics.mechanical_energy(
        pl.params, x[:dynamics.NQ], x[dynamics.NQ:]))(X))
    ref = jax.vmap(lambda tt: mpc.reference_position(task.reference, tt))(jnp.asarray(t))
    obs = np.concatenate([np.asarray(task.obstacles.center),
                          np.asarray(task.obstacles.radius)[:, None]], axis=1)
    obs = obs[np.asarray(task.obstacles.active) > 0]
    return SimResult(
        t=t, X=X, thrust=stack.thrust.reshape(-1), vanes=stack.vanes.reshape(-1, 4),
        mode=stack.mode.reshape(-1), energy=energy, reference=np.asarray(ref[0]),
        reference_velocity=np.asarray(ref[1]), status=stack.status,
        solver_status=stack.solver_status, iterations=stack.iterations, cost=stack.cost,
        solve_time=np.asarray(times), keep_out=stack.keep_out.reshape(X.shape[0], -1),
        obstacles=obs,
        thrust_min=float(pl.params.thrust_min), plant_dt=config.plant_dt,
        mpc_dt=controller.config.dt)


# --------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------
def contact_phases(mode, plant_dt: float, min_flight: float = 0.05):
    """Touchdown indices: a step in contact after at least `min_flight` s of flight."""
    stance = np.asarray(mode) > 0
    touchdowns, flight = [], 0
    for i, s in enumerate(stance):
        if s:
            if flight * plant_dt >= min_flight and i > 0:
                touchdowns.append(i)
            flight = 0
        else:
            flight += 1
    return np.asarray(touchdowns, int)


def tilt(X):
    """Angle [rad] between the body z axis and the world z axis, per row of X [T, 15]."""
    q = np.asarray(X)[:, 3:7]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return np.asarray(jax.vmap(quat.tilt)(jnp.asarray(q)))


def injected_effort(result: SimResult) -> float:
    """The paper's effort integral |T(t) - T_min| dt [N s]."""
    return float(np.sum(np.abs(result.thrust - result.thrust_min)) * result.plant_dt)


def summarize(result: SimResult, min_flight: float = 0.05) -> dict:
    """Scalar metrics of a run (JSON-ready)."""
    X, t = result.X, result.t
    half = t >= t[-1] / 2
    err = X[:, :3] - result.reference
    verr = X[:, 8:11] - result.reference_velocity
    touchdowns = contact_phases(result.mode, result.plant_dt, min_flight)
    stance = result.mode > 0
    duration = float(t[-1])
    effort = injected_effort(result)
    counts = {mpc.ControlStatus(s).name: int(np.sum(result.status == s))
              for s in np.unique(result.status)}
    clearance = -np.max(result.keep_out, axis=1) if result.obstacles.size else None
    return {
        "duration_s": duration,
        "hops": int(touchdowns.size),
        "stance_fraction": float(np.mean(stance)),
        "injected_effort_Ns": effort,
        "mean_injected_thrust_N": effort / duration,
        "mean_thrust_N": float(np.mean(result.thrust)),
        "max_tilt_deg": float(np.degrees(np.max(tilt(X)))),
        "horizontal_drift_m": float(np.max(np.linalg.norm(err[:, :2], axis=1))),
        "position_rms_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
        "steady_position_error_m": float(np.mean(np.linalg.norm(err[half], axis=1))),
        "steady_velocity_rms_mps": float(np.sqrt(np.mean(np.sum(verr[half] ** 2, axis=1)))),
        "steady_horizontal_velocity_rms_mps": float(
            np.sqrt(np.mean(np.sum(verr[half, :2] ** 2, axis=1)))),
        "energy_mean_J": float(np.mean(result.energy)),
        "energy_std_J": float(np.std(result.energy)),
        "min_clearance_m": None if clearance is None else float(np.min(clearance)),
        "keep_out_violation_m": 0.0 if clearance is None else float(
            max(0.0, -np.min(clearance))),
        "controller_status": counts,
        "iterations_mean": float(np.mean(result.iterations)),
        "solve_time_median_ms": float(np.median(result.solve_time) * 1e3),
        "solve_time_p99_ms": float(np.percentile(result.solve_time, 99) * 1e3),
        # the first tick includes compilation
        "real_time_factor": float(result.mpc_dt / np.mean(result.solve_time[1:]))
        if result.solve_time.size > 1 else None,
        "final_position_m": [float(v) for v in X[-1, :3]],
    }


__all__ = ["SimConfig", "Plant", "plant", "SimResult", "simulate", "make_tick",
           "summarize", "contact_phases", "tilt", "injected_effort"]
