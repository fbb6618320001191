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

The result (`SimResult`) keeps every trace a tick logs, including the plant's step
status (an LCP failure in the plant reaches the summary); its metrics are in `metrics`.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, attitude, contact, dynamics, metrics, mpc, state
from dash_jax import task as task_lib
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


def measure(x, key, noise):
    """The measured state: x (+) d with Gaussian d (14,) of standard deviations
    noise = (position [m], orientation [rad], velocity [m/s], body rate [rad/s]); the leg
    is measured exactly."""
    if not any(noise):
        return x
    s = state.tangent(position=noise[0], rotation=noise[1], velocity=noise[2],
                      body_rate=noise[3])
    e = jax.random.normal(key, (state.NDX,), x.dtype)
    return state.retract(x, jnp.asarray(s, x.dtype) * e)


def make_tick(controller: mpc.Controller, config: SimConfig):
    """tick(plant, task, carry, t) -> (carry, TickLog); pure, jit it once per config."""
    n = config.substeps(controller.config.dt)
    pdt = config.plant_dt

    def substep(pl: Plant, carry_x, inputs):
        x = carry_x
        cmd, t = inputs
        params = pl.params
        if config.inner_loop:
            ff = actuation.thrust_wrench(params, cmd.thrust, cmd.vane_angles).moment
            vanes = attitude.vane_angles(params, cmd.thrust, state.quaternion(x),
                                         state.body_rate(x), cmd.orientation,
                                         cmd.angular_velocity, config.gains, feedforward=ff)
        else:
            vanes = cmd.vane_angles
        u = jnp.concatenate([cmd.thrust[None], vanes])
        x_next, info = contact.actuated_step(params, x, u, pdt, pl.terrain,
                                             config.plant_contact)
        due = (pl.push_times >= t) & (pl.push_times < t + pdt)
        push = jnp.sum(jnp.where(due[:, None], pl.push_velocity, 0.0), axis=0)
        x_next = state.replace(x_next, velocity=state.velocity(x_next) + push)
        return x_next, (x_next, cmd.thrust, vanes, info.mode, info.status)

    def tick(pl: Plant, task: task_lib.Task, carry: Carry, t):
        key, sub = jax.random.split(carry.key)
        y = measure(carry.x, sub, config.noise)
        command, cstate, info = controller.step(task, y, t, carry.controller)
        hold = jnp.arange(n) < config.latency_steps
        cmds = jax.tree.map(lambda old, new: jnp.where(
            hold.reshape((n,) + (1,) * old.ndim), old[None], new[None]), carry.command,
            command)
        times = t + pdt * jnp.arange(n, dtype=carry.x.dtype)
        x, (X, thrust, vanes, mode, sstat) = jax.lax.scan(
            lambda xc, inp: substep(pl, xc, inp), carry.x, (cmds, times))
        # the plant's clearance: its own geometry (parameters), the task's obstacles
        g = jax.vmap(lambda xk: task_lib.keep_out(pl.params, task.obstacles, xk))(X)
        log = TickLog(X, thrust, vanes, mode, sstat, info.status, info.solver_status,
                      info.iterations, info.cost, info.contact, g)
        return Carry(x, cstate, command, key), log

    return tick


@dataclasses.dataclass(frozen=True)
class SimResult:
    """Host-side record (numpy). t [T] plant times [s]; X [T, 15]; thrust [T] [N];
    vanes [T, 4]; mode [T] (ContactMode); step_status [T] (contact.StepStatus of each
    plant step); energy [T] [J]; reference [T, 3] position [m] and reference_velocity
    [T, 3]; tick arrays [M]: status, solver_status, iterations, cost, solve_time [s]
    (wall, per tick), predicted_contact [M, N+1] (the plan's contact at each knot);
    keep_out [T, 2K] (g <= 0 wanted, plant geometry);
    obstacles (K, 4) active spheres [cx, cy, cz, radius]; thrust_min [N]."""

    t: np.ndarray
    X: np.ndarray
    thrust: np.ndarray
    vanes: np.ndarray
    mode: np.ndarray
    step_status: np.ndarray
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

    def save(self, path_npz: str, summary_path: str | None = None, summary=None):
        np.savez_compressed(path_npz, **{f.name: np.asarray(getattr(self, f.name))
                                         for f in dataclasses.fields(self)})
        if summary_path is not None:
            with open(summary_path, "w") as fh:
                json.dump(summary if summary is not None else metrics.summarize(self), fh,
                          indent=2)

    @staticmethod
    def load(path_npz: str) -> SimResult:
        data = np.load(path_npz)
        kwargs = {f.name: data[f.name] for f in dataclasses.fields(SimResult)}
        for name in ("thrust_min", "plant_dt", "mpc_dt"):
            kwargs[name] = float(kwargs[name])
        return SimResult(**kwargs)


def simulate(controller: mpc.Controller, task: task_lib.Task, pl: Plant, x0, duration: float,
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
    X = stack.X.reshape(-1, state.NX)
    t = (np.arange(X.shape[0]) + 1) * config.plant_dt
    energy = np.asarray(jax.vmap(lambda x: dynamics.mechanical_energy(
        pl.params, *state.split(x)))(X))
    ref = jax.vmap(lambda tt: task_lib.reference_position(task.reference, tt))(jnp.asarray(t))
    obs = np.concatenate([np.asarray(task.obstacles.center),
                          np.asarray(task.obstacles.radius)[:, None]], axis=1)
    obs = obs[np.asarray(task.obstacles.active) > 0]
    return SimResult(
        t=t, X=X, thrust=stack.thrust.reshape(-1), vanes=stack.vanes.reshape(-1, 4),
        mode=stack.mode.reshape(-1), step_status=stack.step_status.reshape(-1),
        energy=energy, reference=np.asarray(ref[0]),
        reference_velocity=np.asarray(ref[1]), status=stack.status,
        solver_status=stack.solver_status, iterations=stack.iterations, cost=stack.cost,
        solve_time=np.asarray(times), predicted_contact=stack.predicted_contact,
        keep_out=stack.keep_out.reshape(X.shape[0], -1),
        obstacles=obs,
        thrust_min=float(pl.params.thrust_min), plant_dt=config.plant_dt,
        mpc_dt=controller.config.dt)


__all__ = ["SimConfig", "Plant", "plant", "Carry", "TickLog", "SimResult", "simulate",
           "make_tick", "measure"]
