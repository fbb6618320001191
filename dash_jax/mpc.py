"""Contact-implicit MPC of DASH (paper, Sec. V-B and V-C).

At every control tick the MPC solves, by box-constrained iLQR/FDDP (`ilqr.solve_box`),

    min_U  sum_{k=0}^{N} ||x_k (-) x_ref,k||^2_Q + Q_E (E(x_k) - E_ref)^2
           + sum_{k=0}^{N-1} ||u_k - u_idle||^2_R
    s.t.   x_0 = measured state,  x_{k+1} = LCP(x_k, wrench(u_k))      (contact.step)
           u_min <= u_k <= u_max
           ||p_frame(x_k) - c_j|| >= alpha_j   for every active obstacle j and frame

and executes the first control. There is no mode logic: the contact schedule is whatever
the LCP dynamics produce along the optimised trajectory; hopping or flying emerges from
the costs, the references and the keep-out constraints.

Choices the paper leaves open, made here:
- Decision variables u = [T_p, alpha_1..4]: total propeller thrust [N] (equal motor
  speeds, tau_p = 0 as in the paper's identification) and the four vane angles [rad],
  mapped to the body wrench by `actuation.thrust_wrench`. Bounds [T_min, T_max] and
  +-vane_angle_max.
- Control regularisation is about u_idle = [T_min, 0, 0, 0, 0], the cheapest command the
  motors can hold, so R penalises the *injected* thrust (the paper's effort measure).
- The tracking error lives in the 14-dim tangent space (`dynamics.state_difference`).
- Keep-out frames: the body origin (COM) and the foot. Each obstacle is a sphere
  (centre, radius alpha); unused slots are switched off, so their number is static.
- Receding horizon: the previous controls shifted by one knot warm start the next solve,
  and so do the augmented-Lagrangian multipliers, which makes the dual update run across
  control ticks.
- References are piecewise-linear position paths (`Reference`): position hold is one
  waypoint, a velocity command two; the reference velocity is the path's slope and the
  orientation is upright with the reference yaw. The reference is moved to within
  `MPCConfig.max_reference_distance` of the robot, and the energy target to within the
  energy of lifting the robot that far (a reference governor); the controller says so.
- Safety: a non-finite, non-unit-quaternion or stale state, a non-finite reference or a
  failed solve never produce a NaN: the controller returns the previous plan shifted by
  one knot (while one is left) or an upright gentle-descent command, and reports the
  reason in `ControlInfo.status`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, contact, dynamics, ilqr, quat
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain, signed_distance

NU = 5  # [T_p, alpha_1..4]


class ControlStatus(enum.IntEnum):
    OK = 0
    REFERENCE_LIMITED = 1  # the reference was moved closer to the robot (governor)
    INFEASIBLE = 2  # the plan violates a keep-out constraint by more than the tolerance
    SOLVER_FAILED = 3  # non-finite or failed solve: fallback command
    BAD_STATE = 4  # NaN/inf state or non-unit quaternion: fallback command
    STALE_STATE = 5  # the state is older than max_state_age: fallback command
    BAD_REFERENCE = 6  # non-finite reference: fallback command

    @classmethod
    def uses_fallback(cls, status) -> bool:
        return int(status) >= cls.SOLVER_FAILED


# --------------------------------------------------------------------------------------
# problem data: weights, references, obstacles
# --------------------------------------------------------------------------------------
def _register(cls):
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in dataclasses.fields(cls)], meta_fields=[])


@_register
@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights (traced: changing them does not recompile).

    state (14,): diagonal of Q_x on the tangent error [dp (3) m, d_theta (3) rad body,
    ds m, dv (3) m/s, d_omega (3) rad/s body, ds_dot m/s]; energy: Q_E [1/J^2];
    control (5,): diagonal of R on u - u_idle [N, rad]; terminal (15,): factors on the
    diagonal of Q_x (14 entries) and on Q_E (last entry) at knot N.
    """

    state: jnp.ndarray
    energy: jnp.ndarray
    control: jnp.ndarray
    terminal: jnp.ndarray

    @staticmethod
    def default() -> Weights:
        """The one set used by every scenario (hop, hover, fly, traverse).

        Position, attitude and horizontal velocity are tracked; vertical velocity is
        not, so hopping (which needs it) costs only what its height error and energy
        error cost. Injected thrust is penalised (R on T_p - T_min), so passive hopping
        wins over hovering where contact is usable, while the energy target holds
        height in flight.

        Roll and pitch weigh as much as 2.6 cm of position per degree (400 / rad^2), and
        at the end of the horizon five times more than the rest (terminal 50 against
        10). The terminal knot stands in for the cost beyond the 0.6 s horizon: the leg
        is rigid in the body, so every touchdown turns forward speed into body pitch
        rate (about v / 0.93 m), which the vanes must undo in the next flight with only
        0.026 N m of moment per newton of thrust. A plan that ends tilted or turning
        leaves a foot placement no later plan can recover from; without these weights
        hopping at 0.3 m/s pitches over within a few hops.

        Chosen by closed-loop sweeps (`benchmarks/gait_sweep.py`; hop, hover, fly,
        traverse): a larger terminal factor on position or a smaller thrust weight makes
        `hop` hover at its apex; a smaller one leaves a slow, lightly damped position
        mode in `fly`; a smaller attitude weight, rate weight or attitude terminal
        factor lets forward hopping diverge.
        """
        state = np.array([60.0, 60.0, 60.0,  # position
                          400.0, 400.0, 2.0,  # roll, pitch, yaw
                          0.0,  # leg
                          8.0, 8.0, 0.0,  # velocity
                          10.0, 10.0, 0.2,  # angular velocity
                          0.0])
        terminal = np.full(dynamics.NDX + 1, 10.0)
        terminal[[3, 4, 10, 11]] = 50.0  # roll, pitch and their rates
        return Weights(state, np.asarray(3.0), np.array([0.02, 1.0, 1.0, 1.0, 1.0]),
                       terminal)


@_register
@dataclasses.dataclass(frozen=True)
class Reference:
    """A piecewise-linear position path and an energy target.

    times (W,) [s] increasing; positions (W, 3) [m, world]; yaw scalar [rad];
    energy: E_ref [J] (`dynamics.mechanical_energy` convention). Before the first and
    after the last waypoint the position is held.
    """

    times: jnp.ndarray
    positions: jnp.ndarray
    yaw: jnp.ndarray
    energy: jnp.ndarray


def position_hold(position, energy, yaw=0.0, waypoints: int = 2) -> Reference:
    """Hold `position` (3,) [m]; `waypoints` fixes the static path length W."""
    p = np.asarray(position, float)
    return Reference(np.arange(waypoints, dtype=float) * 1e3, np.tile(p, (waypoints, 1)),
                     np.asarray(yaw, float), np.asarray(energy, float))


def velocity_command(start, velocity, duration, energy, yaw=0.0, t0=0.0) -> Reference:
    """Move from `start` (3,) at `velocity` (3,) [m/s] for `duration` [s] from t0, then hold."""
    p0 = np.asarray(start, float)
    p1 = p0 + np.asarray(velocity, float) * duration
    return Reference(np.array([t0, t0 + duration]), np.stack([p0, p1]),
                     np.asarray(yaw, float), np.asarray(energy, float))


def waypoints(times, positions, energy, yaw=0.0) -> Reference:
    times = np.asarray(times, float)
    positions = np.asarray(positions, float)
    if times.ndim != 1 or positions.shape != (times.size, 3) or times.size < 2:
        raise ValueError(f"waypoints: need times (W,) and positions (W, 3) with W >= 2, "
                         f"got {times.shape} and {positions.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"waypoint times must increase, got {times.tolist()}")
    return Reference(times, positions, np.asarray(yaw, float), np.asarray(energy, float))


def rest_energy(params: DashParams, height, speed=0.0):
    """E [J] of the upright robot with its leg on the extension stop, its base at
    `height` [m] and moving at `speed` [m/s]: the energy target of hover and flight."""
    x = dynamics.make_state((0.0, 0.0, height))
    q, v = dynamics.split(x)
    return dynamics.mechanical_energy(params, q, v) + 0.5 * params.total_mass * speed**2


def hop_energy(params: DashParams, apex: float, ground: float = 0.0):
    """E [J] of a vertical hop whose base apex is `apex` [m] above the standing height
    (foot on the ground at `ground`, leg on its stop): the energy target of hopping."""
    return rest_energy(params, ground + dynamics.standing_height(params) + apex)


@_register
@dataclasses.dataclass(frozen=True)
class Obstacles:
    """Spherical keep-out zones: center (K, 3) [m, world], radius (K,) [m] (alpha),
    active (K,) 1.0 / 0.0. K is static."""

    center: jnp.ndarray
    radius: jnp.ndarray
    active: jnp.ndarray


def obstacles(spheres=(), slots: int = 2) -> Obstacles:
    """Obstacles from [(center (3,), radius), ...] in `slots` static slots."""
    if len(spheres) > slots:
        raise ValueError(f"{len(spheres)} obstacles do not fit in {slots} slots")
    center = np.zeros((slots, 3))
    radius = np.ones(slots)
    active = np.zeros(slots)
    for i, (c, r) in enumerate(spheres):
        if not r > 0:
            raise ValueError(f"obstacle {i}: radius must be positive, got {r!r}")
        center[i] = np.asarray(c, float)
        radius[i] = float(r)
        active[i] = 1.0
    return Obstacles(center, radius, active)


@_register
@dataclasses.dataclass(frozen=True)
class Task:
    """Everything the MPC is given besides the state (traced): reference, obstacles,
    terrain the model sees, weights and physical parameters."""

    reference: Reference
    obstacles: Obstacles
    terrain: Terrain
    weights: Weights
    params: DashParams


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Static settings (changing one recompiles).

    horizon N and dt [s] (paper: 20 x 0.03 s); iterations: iLQR iterations per tick (6:
    with 4, the robot tipped over in closed-loop traverse runs; N = 30 with 6 is as
    stable and costs 1.6 times the time, see `benchmarks/gait_sweep.py`);
    tolerance: the solve stops early once the expected cost decrease of a full step is
    below this (absolute, cost units); line_search: step lengths tried; contact: the
    model's time stepper (its rho is the gradient relaxation of Sec. V-C); al_penalty:
    keep-out penalty; keep_out_margin [m]: the plan keeps this much farther from every
    obstacle than its radius alpha, because the augmented Lagrangian enforces the
    constraint only approximately within a tick and the plant runs between the knots;
    violation_tolerance [m]: violation of the true radius by the plan reported as
    INFEASIBLE; max_reference_distance [m]: the reference governor; max_state_age [s];
    fallback_descent [m/s^2]: downward acceleration of the fallback command.
    """

    horizon: int = 20
    dt: float = 0.03
    iterations: int = 6
    tolerance: float = 1e-8
    line_search: tuple = (1.0, 0.5, 0.25, 0.1)
    contact: contact.ContactConfig = contact.ContactConfig(rho=1e-2)
    al_penalty: float = 1e3
    keep_out_margin: float = 0.05
    violation_tolerance: float = 0.02
    max_reference_distance: float = 1.0
    max_state_age: float = 0.1
    fallback_descent: float = 1.0

    def __post_init__(self):
        if self.horizon < 2:
            raise ValueError(f"MPCConfig.horizon must be >= 2, got {self.horizon}")
        if not self.dt > 0:
            raise ValueError(f"MPCConfig.dt must be positive, got {self.dt}")
        if self.iterations < 1:
            raise ValueError(f"MPCConfig.iterations must be >= 1, got {self.iterations}")
        if self.keep_out_margin < 0:
            raise ValueError(f"MPCConfig.keep_out_margin must be >= 0, got "
                             f"{self.keep_out_margin}")
        if not self.max_reference_distance > 0:
            raise ValueError("MPCConfig.max_reference_distance must be positive, got "
                             f"{self.max_reference_distance}")

    def ilqr_config(self) -> ilqr.ILQRConfig:
        return ilqr.ILQRConfig(max_iterations=self.iterations, tolerance=self.tolerance,
                               line_search=self.line_search, al_iterations=1,
                               al_penalty=self.al_penalty, mu_init=1e-4)


# --------------------------------------------------------------------------------------
# the optimal control problem
# --------------------------------------------------------------------------------------
def control_bounds(params: DashParams, dtype=float):
    """(lower (5,), upper (5,)) of u = [T_p, alpha_1..4]."""
    a = params.vane_angle_max
    lower = jnp.stack([params.thrust_min, -a, -a, -a, -a]).astype(dtype)
    upper = jnp.stack([params.thrust_max, a, a, a, a]).astype(dtype)
    return lower, upper


def idle_control(params: DashParams, dtype=float):
    """u_idle = [T_min, 0, 0, 0, 0]: the regularisation target."""
    return jnp.zeros(NU, dtype).at[0].set(params.thrust_min)


def wrench(params: DashParams, u):
    """Body wrench (6,) [force N, moment N m] of u = [T_p, alpha (4)]."""
    w = actuation.thrust_wrench(params, u[0], u[1:])
    return jnp.concatenate([w.force, w.moment])


def model_step(task: Task, x, u, dt, config: contact.ContactConfig):
    """The MPC's model x+ = LCP(x, wrench(u)) (paper eq. 17)."""
    x_next, _ = contact.step(task.params, x, wrench(task.params, u), dt, task.terrain,
                             config)
    return x_next


def reference_position(reference: Reference, t):
    """Reference position (3,) and velocity (3,) at time t [s] (piecewise linear)."""
    times, pos = jnp.asarray(reference.times), jnp.asarray(reference.positions)
    t = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
    span = times[i + 1] - times[i]
    w = (t - times[i]) / span
    p = pos[i] + w * (pos[i + 1] - pos[i])
    slope = (pos[i + 1] - pos[i]) / span
    inside = (t > times[0]) & (t < times[-1])
    return p, jnp.where(inside, slope, 0.0)


def reference_states(reference: Reference, t, horizon: int, dt: float, dtype=float):
    """X_ref [N+1, 15]: positions and velocities along the path at t + k dt, upright
    with the reference yaw, leg on its stop."""
    ts = t + dt * jnp.arange(horizon + 1, dtype=dtype)
    p, v = jax.vmap(lambda tk: reference_position(reference, tk))(ts)
    yaw = jnp.asarray(reference.yaw, dtype)
    qy = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
    n = horizon + 1
    return jnp.concatenate([p, jnp.tile(qy, (n, 1)), jnp.zeros((n, 1), dtype), v,
                            jnp.zeros((n, 4), dtype)], axis=1).astype(dtype)


class _Data(NamedTuple):
    task: Task
    X_ref: jnp.ndarray  # [N+1, 15]


def keep_out(params: DashParams, obstacles: Obstacles, x):
    """g (2K,) <= 0 wanted: alpha_j - ||p - c_j|| for the body origin and the foot
    (-1 for inactive slots). Smooth at the centre."""
    q, _ = dynamics.split(x)
    frames = jnp.stack([q[:3], dynamics.foot_position(params, q)])  # (2, 3)
    d = frames[:, None, :] - obstacles.center[None]  # (2, K, 3)
    dist = jnp.sqrt(jnp.sum(d**2, axis=-1) + 1e-12)
    g = obstacles.radius[None] - dist
    return jnp.where(obstacles.active[None] > 0, g, -1.0).reshape(-1)


@functools.lru_cache(maxsize=16)
def make_problem(config: MPCConfig) -> ilqr.Problem:
    """The iLQR `Problem` of the MPC (static in config; everything else in `_Data`).
    Cached: equal configs share one Problem, so jitted code traced with it is reused."""

    def residual(x, k, data: _Data):
        w = data.task.weights
        params = data.task.params
        dx = dynamics.state_difference(x, data.X_ref[k])
        q, v = dynamics.split(x)
        e = dynamics.mechanical_energy(params, q, v) - data.task.reference.energy
        return jnp.concatenate([jnp.sqrt(2.0 * w.state) * dx,
                                jnp.sqrt(2.0 * w.energy)[None] * e[None]])

    def running_residual(x, u, k, data: _Data):
        w = data.task.weights
        du = u - idle_control(data.task.params, u.dtype)
        return jnp.concatenate([residual(x, k, data), jnp.sqrt(2.0 * w.control) * du])

    def terminal_residual(x, data: _Data):
        return jnp.sqrt(data.task.weights.terminal) * residual(x, config.horizon, data)

    def dynamics_fn(x, u, k, data: _Data):
        return model_step(data.task, x, u, config.dt, config.contact)

    def constraints(x, u, k, data: _Data):
        return keep_out(data.task.params, data.task.obstacles, x) + config.keep_out_margin

    return ilqr.Problem(dynamics=dynamics_fn, running_cost=None, terminal_cost=None,
                        horizon=config.horizon, nx=dynamics.NX, nu=NU, ndx=dynamics.NDX,
                        constraints=constraints, difference=dynamics.state_difference,
                        retract=dynamics.state_retract, running_residual=running_residual,
                        terminal_residual=terminal_residual)


# --------------------------------------------------------------------------------------
# the controller
# --------------------------------------------------------------------------------------
class Command(NamedTuple):
    """What goes to the robot. thrust [N] (T_p), vane_angles (4,) [rad], motor_speeds (2,)
    [rad/s], pwm (2,) [us]; attitude target for the inner loop: orientation (4,) w-x-y-z
    world <- body and angular_velocity (3,) [rad/s, body]."""

    thrust: jnp.ndarray
    vane_angles: jnp.ndarray
    motor_speeds: jnp.ndarray
    pwm: jnp.ndarray
    orientation: jnp.ndarray
    angular_velocity: jnp.ndarray


class ControllerState(NamedTuple):
    """Carried between ticks. U [N, 5] and X [N+1, 15]: the last plan; multipliers
    [N, nc]; age: ticks since the last good solve; t: time of the last tick [s]."""

    U: jnp.ndarray
    X: jnp.ndarray
    multipliers: jnp.ndarray
    age: jnp.ndarray
    t: jnp.ndarray


class ControlInfo(NamedTuple):
    """X [N+1, 15], U [N, 5]: the plan; contact [N+1] bool: predicted foot contact
    (foot within 2 mm of the terrain) at each knot; cost; solver_status (ILQRStatus);
    iterations; max_violation [m]: the plan's deepest entry into a keep-out sphere of
    the true radius; status (ControlStatus)."""

    X: jnp.ndarray
    U: jnp.ndarray
    contact: jnp.ndarray
    cost: jnp.ndarray
    solver_status: jnp.ndarray
    iterations: jnp.ndarray
    max_violation: jnp.ndarray
    status: jnp.ndarray


def _shift(A):
    return jnp.concatenate([A[1:], A[-1:]], axis=0)


def _state_ok(x):
    """Finite, with a unit quaternion (`contact.input_ok`'s test of the state)."""
    return contact.input_ok(x, jnp.zeros(6, x.dtype))


def _reference_ok(reference: Reference):
    leaves = jax.tree_util.tree_leaves(reference)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(jnp.asarray(a))) for a in leaves]))


@dataclasses.dataclass(frozen=True)
class Controller:
    """The receding-horizon controller. `init` and `step` are pure and jittable
    (`jax.jit(controller.step)`); a Controller is hashable and static.

    Usage:
        ctrl = Controller(MPCConfig())
        cs = ctrl.init(task, x0)
        command, cs, info = ctrl.step(task, x, t, cs)
    """

    config: MPCConfig = MPCConfig()

    @property
    def problem(self) -> ilqr.Problem:
        return make_problem(self.config)

    def validate(self, task: Task, x=None):
        """Check shapes and ranges outside jit; raises ValueError naming the field."""
        task.params.validate()
        ref = task.reference
        if np.ndim(ref.times) != 1 or np.shape(ref.positions) != (np.size(ref.times), 3):
            raise ValueError(f"Reference: times (W,) and positions (W, 3) expected, got "
                             f"{np.shape(ref.times)} and {np.shape(ref.positions)}")
        if np.shape(task.weights.state) != (dynamics.NDX,) or np.shape(
                task.weights.control) != (NU,) or np.shape(task.weights.terminal) != (
                dynamics.NDX + 1,):
            raise ValueError("Weights: state (14,), control (5,) and terminal (15,) "
                             "expected")
        for name in ("state", "energy", "control", "terminal"):
            if np.any(np.asarray(getattr(task.weights, name)) < 0):
                raise ValueError(f"Weights.{name} must be non-negative")
        if x is not None and np.shape(x) != (dynamics.NX,):
            raise ValueError(f"state must have shape ({dynamics.NX},), got {np.shape(x)}")
        return self

    def fallback_controls(self, params: DashParams, dtype=float):
        """[N, 5]: upright gentle descent (thrust below weight by fallback_descent)."""
        t = params.total_mass * (params.gravity - self.config.fallback_descent)
        t = jnp.clip(t, params.thrust_min, params.thrust_max)
        u = jnp.zeros(NU, dtype).at[0].set(t)
        return jnp.tile(u, (self.config.horizon, 1))

    def init(self, task: Task, x0, t=0.0) -> ControllerState:
        """A cold controller state: hover-thrust controls rolled out from x0 (or from a
        hover state where x0 is unusable)."""
        x0 = jnp.asarray(x0)
        dtype = x0.dtype
        params = task.params
        N = self.config.horizon
        hover = jnp.clip(params.total_mass * params.gravity, params.thrust_min,
                         params.thrust_max)
        U = jnp.tile(jnp.zeros(NU, dtype).at[0].set(hover), (N, 1))
        x_safe = jnp.where(_state_ok(x0), x0, dynamics.make_state(dtype=dtype))
        X = ilqr.rollout(self.problem, x_safe, U, self._data(task, t, dtype))
        nc = 2 * task.obstacles.radius.shape[0]
        return ControllerState(U, X, jnp.zeros((N, nc), dtype), jnp.asarray(0),
                               jnp.asarray(t, dtype))

    def _data(self, task: Task, t, dtype):
        X_ref = reference_states(task.reference, t, self.config.horizon, self.config.dt,
                                 dtype)
        return _Data(task, X_ref)

    def step(self, task: Task, x, t, state: ControllerState, state_time=None):
        """One tick at time t [s] from the measured state x (15,) taken at `state_time`
        (default t). Returns (Command, ControllerState, ControlInfo)."""
        cfg = self.config
        x = jnp.asarray(x)
        dtype = x.dtype
        params = task.params
        state_time = t if state_time is None else state_time
        state_ok = _state_ok(x)
        fresh = (t - state_time) <= cfg.max_state_age
        ref_ok = _reference_ok(task.reference)
        usable = state_ok & fresh & ref_ok
        x_safe = jnp.where(usable, x, state.X[1])

        data = self._data(task, t, dtype)
        # reference governor: keep the reference within reach of the robot
        offset = data.X_ref[:, :3] - x_safe[None, :3]
        dist = jnp.linalg.norm(offset, axis=1, keepdims=True)
        scale = jnp.minimum(1.0, cfg.max_reference_distance / jnp.maximum(dist, 1e-9))
        X_ref = data.X_ref.at[:, :3].set(x_safe[None, :3] + scale * offset)
        # and the energy target within the energy of lifting the robot that far
        q_now, v_now = dynamics.split(x_safe)
        e_now = dynamics.mechanical_energy(params, q_now, v_now)
        e_span = params.total_mass * params.gravity * cfg.max_reference_distance
        e_ref = jnp.clip(task.reference.energy, e_now - e_span, e_now + e_span)
        limited = jnp.any(scale < 1.0) | (e_ref != task.reference.energy)
        task = dataclasses.replace(task, reference=dataclasses.replace(
            task.reference, energy=jnp.where(ref_ok, e_ref, 0.0)))
        data = _Data(task, jnp.where(ref_ok, X_ref, jnp.zeros_like(X_ref)))

        lower, upper = control_bounds(params, dtype)
        U0 = jnp.clip(_shift(state.U), lower, upper)
        sol = ilqr.solve_box(self.problem, x_safe, U0, lower, upper, data,
                             cfg.ilqr_config(), multipliers=_shift(state.multipliers))
        solved = usable & (sol.status != ilqr.ILQRStatus.NONFINITE) & jnp.all(
            jnp.isfinite(sol.U))

        fallback_U = jnp.where(state.age < cfg.horizon - 1, U0,
                               self.fallback_controls(params, dtype))
        U = jnp.where(solved, sol.U, fallback_U)
        X = jnp.where(solved, sol.X, _shift(state.X))
        lam = jnp.where(solved, sol.multipliers, _shift(state.multipliers))
        violation = jnp.maximum(sol.max_violation - cfg.keep_out_margin, 0.0)
        status = jnp.select(
            [~state_ok, ~fresh, ~ref_ok, ~solved,
             violation > cfg.violation_tolerance, limited],
            [ControlStatus.BAD_STATE, ControlStatus.STALE_STATE,
             ControlStatus.BAD_REFERENCE, ControlStatus.SOLVER_FAILED,
             ControlStatus.INFEASIBLE, ControlStatus.REFERENCE_LIMITED],
            ControlStatus.OK).astype(jnp.int32)
        new_state = ControllerState(U, X, lam, jnp.where(solved, 0, state.age + 1),
                                    jnp.asarray(t, dtype))
        command = self.command(params, X, U)
        phi = jax.vmap(lambda xk: signed_distance(
            task.terrain, dynamics.foot_position(params, xk[:dynamics.NQ]))[0])(X)
        info = ControlInfo(X, U, phi < 2e-3, jnp.where(solved, sol.cost, jnp.inf),
                           sol.status, sol.iterations,
                           jnp.where(solved, violation, jnp.inf), status)
        return command, new_state, info

    def command(self, params: DashParams, X, U) -> Command:
        """The first control of a plan as a `Command`, with the planned orientation and
        rate at knot 1 as the attitude target. Always finite."""
        u = U[0]
        speed = actuation.motor_speed_for_thrust(params, u[0])
        speeds = jnp.clip(jnp.stack([speed, speed]), params.motor_speed_min,
                          params.motor_speed_max)
        q_target = quat.normalize(X[1, 3:7])
        return Command(u[0], u[1:], speeds, actuation.esc_pwm(params, speeds), q_target,
                       X[1, 11:14])


__all__ = ["Controller", "MPCConfig", "Weights", "Reference", "Obstacles", "Task",
           "Command", "ControllerState", "ControlInfo", "ControlStatus", "position_hold",
           "velocity_command", "waypoints", "obstacles", "rest_energy", "hop_energy",
           "make_problem", "control_bounds", "idle_control", "wrench", "model_step",
           "reference_states", "reference_position", "keep_out"]
