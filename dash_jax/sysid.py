"""System identification of the actuation coefficients (paper, Sec. VI, "System
Identification") with optax.

Three test-stand experiments, each a CSV log with a header row (units in the names'
docs below, one sample per row, extra columns ignored):

* thrust stand (single-DOF seesaw with a scale):
  ``speed_upper, speed_lower, thrust`` -- motor speeds [rad/s], measured thrust [N].
  Fits c1, c2 of T = c1 W1^2 + c2 W2^2; the runs must include unequal speeds, otherwise
  only c1 + c2 is identifiable (reported as a ValueError).
* yaw stand (3-DOF rotational stand, unequal speeds):
  ``speed_upper, speed_lower, moment_z`` -- [rad/s], [rad/s], yaw moment [N m].
  Fits c3 of tau_z = c3 (W1^2 - W2^2).
* vane stand (3-DOF rotational stand, force gauge):
  ``thrust, alpha_1, alpha_2, alpha_3, alpha_4, moment_x, moment_y, moment_z`` --
  propeller thrust [N], servo angles [rad], body moments [N m]. Fits c4 of
  tau = 0.5 rho A c4 T_p L alpha with rho, A, l, h from `DashParams`.

Each fit minimises the mean squared residual over log-coefficients (so they stay positive)
with L-BFGS and returns the estimates with residual statistics.
"""

from __future__ import annotations

import csv
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dash_jax import actuation, contact, ilqr, linalg, state
from dash_jax.params import DashParams

THRUST_COLUMNS = ("speed_upper", "speed_lower", "thrust")
YAW_COLUMNS = ("speed_upper", "speed_lower", "moment_z")
VANE_COLUMNS = ("thrust", "alpha_1", "alpha_2", "alpha_3", "alpha_4",
                "moment_x", "moment_y", "moment_z")


class Fit(NamedTuple):
    """Estimates and residual statistics of one experiment.

    names: coefficient names; values: (k,) estimates; residual_rms / residual_max: in the
    measured quantity's unit; r_squared: 1 - SS_res / SS_tot; n_samples.
    """

    names: tuple
    values: np.ndarray
    residual_rms: float
    residual_max: float
    r_squared: float
    n_samples: int

    def as_dict(self) -> dict:
        return dict(zip(self.names, (float(v) for v in self.values), strict=True))


def load_log(path, columns) -> np.ndarray:
    """Read a CSV with a header row; returns (n, len(columns)) float64 in `columns` order."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}; header is "
                             f"{reader.fieldnames}")
        rows = [[float(r[c]) for c in columns] for r in reader]
    data = np.asarray(rows, dtype=float).reshape(-1, len(columns))
    if data.shape[0] == 0:
        raise ValueError(f"{path}: no samples")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{path}: non-finite values")
    return data


def save_log(path, columns, data) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        writer.writerows(np.asarray(data).tolist())


def _fit(model, x, y, names, scale, steps=200) -> Fit:
    """Least squares of y ~ model(c, x) over c = scale * exp(theta), with optax L-BFGS."""
    x = jnp.asarray(x, dtype=jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    y = jnp.asarray(y, dtype=x.dtype)
    scale = jnp.asarray(scale, dtype=x.dtype)
    y_scale = jnp.maximum(jnp.std(y), 1e-12)

    def loss(theta):
        r = (model(scale * jnp.exp(theta), x) - y) / y_scale
        return jnp.mean(r**2)

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    @jax.jit
    def run(theta):
        def body(carry, _):
            theta, state = carry
            value, grad = value_and_grad(theta, state=state)
            updates, state = opt.update(grad, state, theta, value=value, grad=grad,
                                        value_fn=loss)
            return (optax.apply_updates(theta, updates), state), value

        (theta, _), _ = jax.lax.scan(body, (theta, opt.init(theta)), None, length=steps)
        return theta

    theta = run(jnp.zeros_like(scale))
    values = np.asarray(scale * jnp.exp(theta))
    residual = np.asarray(model(jnp.asarray(values, x.dtype), x) - y)
    y_np = np.asarray(y)
    ss_tot = float(np.sum((y_np - y_np.mean(axis=0)) ** 2))
    return Fit(tuple(names), values, float(np.sqrt(np.mean(residual**2))),
               float(np.max(np.abs(residual))), 1.0 - float(np.sum(residual**2)) / ss_tot,
               int(np.shape(y)[0]))


def fit_thrust(data) -> Fit:
    """c1, c2 from thrust-stand data (n, 3): speed_upper, speed_lower, thrust."""
    data = np.asarray(data, dtype=float)
    w2 = data[:, :2] ** 2
    if np.linalg.matrix_rank(w2 / np.max(w2), tol=1e-6) < 2:
        raise ValueError("thrust log: every run has W1/W2 in the same ratio, so c1 and c2 "
                         "cannot be separated; add runs with unequal motor speeds")

    def model(c, x):
        return c[0] * x[:, 0] ** 2 + c[1] * x[:, 1] ** 2

    scale = np.full(2, np.mean(data[:, 2]) / np.mean(w2.sum(axis=1)))
    return _fit(model, data[:, :2], data[:, 2], ("c1", "c2"), scale)


def fit_yaw(data) -> Fit:
    """c3 from yaw-stand data (n, 3): speed_upper, speed_lower, moment_z."""
    data = np.asarray(data, dtype=float)
    dw2 = data[:, 0] ** 2 - data[:, 1] ** 2

    def model(c, x):
        return c[0] * (x[:, 0] ** 2 - x[:, 1] ** 2)

    scale = np.array([np.sum(np.abs(data[:, 2])) / max(np.sum(np.abs(dw2)), 1e-12)])
    return _fit(model, data[:, :2], data[:, 2], ("c3",), scale)


def fit_vane(params: DashParams, data) -> Fit:
    """c4 from vane-stand data (n, 8): thrust, alpha_1..4, moment_x, moment_y, moment_z."""
    data = np.asarray(data, dtype=float)

    def model(c, x):
        p = dataclasses.replace(params, c4=c[0])
        return jax.vmap(lambda t, a: actuation.thrust_wrench(p, t, a).moment)(x[:, 0],
                                                                           x[:, 1:5])

    return _fit(model, data[:, :5], data[:, 5:8], ("c4",), np.array([float(params.c4)]))


def identify(params: DashParams, thrust_log, yaw_log, vane_log) -> tuple[DashParams, tuple]:
    """All three fits from CSV paths or arrays; returns (updated params, (fits...))."""
    def read(log, columns):
        return load_log(log, columns) if isinstance(log, str) else np.asarray(log)

    ft = fit_thrust(read(thrust_log, THRUST_COLUMNS))
    fy = fit_yaw(read(yaw_log, YAW_COLUMNS))
    fv = fit_vane(params, read(vane_log, VANE_COLUMNS))
    new = dataclasses.replace(params, **ft.as_dict(), **fy.as_dict(), **fv.as_dict())
    return new.validate(), (ft, fy, fv)


def synthetic_stand_data(params: DashParams, seed: int = 0, n: int = 200,
                         noise: float = 0.02):
    """Stand logs generated from `params` with Gaussian noise of `noise` times each
    signal's RMS: (thrust (n, 3), yaw (n, 3), vane (n, 8)). For tests and tutorials."""
    rng = np.random.default_rng(seed)
    lo, hi = float(params.motor_speed_min), float(params.motor_speed_max)

    def noisy(y):
        return y + noise * np.sqrt(np.mean(y**2)) * rng.normal(size=y.shape)

    w = rng.uniform(lo, hi, size=(n, 2))
    thrust = float(params.c1) * w[:, 0] ** 2 + float(params.c2) * w[:, 1] ** 2
    thrust_log = np.column_stack([w, noisy(thrust)])
    w = rng.uniform(lo, hi, size=(n, 2))
    yaw = float(params.c3) * (w[:, 0] ** 2 - w[:, 1] ** 2)
    yaw_log = np.column_stack([w, noisy(yaw)])
    tp = rng.uniform(0.3, 1.0, n) * float(params.thrust_max)
    alpha = rng.uniform(-1, 1, (n, 4)) * float(params.vane_angle_max)
    moments = np.asarray(jax.vmap(lambda t, a: actuation.thrust_wrench(params, t, a).moment)(
        jnp.asarray(tp), jnp.asarray(alpha)))
    vane_log = np.column_stack([tp, alpha, noisy(moments)])
    return thrust_log, yaw_log, vane_log


# ======================================================================================
# Trajectory identification: the physical parameters from closed-loop logs, through the
# contact model
# ======================================================================================
# Parameters a trajectory fit can estimate: name -> (kind, scale). "log": the value is
# nominal * exp(theta); "add": nominal + scale * theta [m]. mass_scale multiplies every
# mass and inertia (the robot's parts grow together), inertia_scale the inertias alone;
# thrust_scale multiplies c1 and c2 together (a log of equal motor speeds, as the robot
# flies, informs c1 + c2 only: their split comes from the thrust stand, `fit_thrust`);
# motor_time_constant is the rotors' first-order lag [s] (not a DashParams field: the
# loop's `sim.Conditions` and the inner loop's `rotor_lead` take it).
TRAJECTORY_PARAMETERS = {
    "mass_scale": ("log", 1.0), "inertia_scale": ("log", 1.0),
    "spring_stiffness": ("log", 1.0), "spring_damping": ("log", 1.0),
    "spring_rest": ("add", 0.01), "friction": ("log", 1.0), "c4": ("log", 1.0),
    "thrust_scale": ("log", 1.0), "motor_time_constant": ("log", 1.0),
}
# the parameters that act through the rotor model of the logged speed commands
INPUT_PARAMETERS = ("thrust_scale", "motor_time_constant")
# [theta] prior standard deviation and bound of each (log: 0.5 is a factor e^0.5 = 1.65
# at one sigma, bounded to a factor 3; spring_rest: 1 cm, bounded to 5 cm). A parameter
# measured on its own gets a tighter prior through fit_trajectory's prior_sigma: the
# trajectory cannot tell the absolute scale of the forces. Scaling every mass, inertia,
# the spring, its damping and c1, c2 by one factor leaves every trajectory unchanged
# (gravity and the contact impulses scale along), so a log informs the ratios (thrust and
# stiffness per kilogram), and the mass (weighed) or c1 + c2 (thrust stand) must anchor
# them. The fit reports that as a near -1 correlation (`TrajectoryFit.correlation`).
PRIOR_SIGMA = 0.5
THETA_BOUND = {"log": np.log(3.0), "add": 5.0}
# [tangent units] measurement noise of the logged states: motion capture, IMU, leg
# sensor (montecarlo.Distributions' upper levels); the leg rate's is a 5 cm/s guess
LOG_NOISE = dict(position=1e-3, rotation=np.deg2rad(0.5), leg=2e-3, velocity=0.02,
                 body_rate=0.02, leg_rate=0.05)
# defaults of `fit_trajectory` and `dash-jax identify`: window length [samples] (0.1 s
# at the 5 ms plant step: a stance, or half a flight), Levenberg-Marquardt iterations,
# and the prediction-error window [s] of the report (the MPC's 0.6 s horizon, rounded)
WINDOW_STEPS = 20
ITERATIONS = 15
PREDICTION_HORIZON = 0.5
# [s] a log's first samples that no window starts in when the rotor model runs: the
# model starts the rotors at the first command, wrong by at most the lag it has decayed
# after this time (5 time constants of the 30 ms nominal: under 1 %)
ROTOR_SETTLE = 0.15


class TrajectoryLog(NamedTuple):
    """A log for trajectory identification: X [T, 15] states at the sample times (any
    noise included); U [T-1, 5] the actuator command u = [T_p, alpha_1..4] applied from
    sample k to k+1; dt [s] the sample period; terrain of the run; speed_command [T-1]
    [rad/s] (optional) the rotor speed sent over each step. With speed commands, the
    thrust column of U is not used: the fit models the rotors (their lag and c1 + c2),
    as it must for a robot, which logs what it sends, not the thrust it produced."""

    X: np.ndarray
    U: np.ndarray
    dt: float
    terrain: object
    speed_command: np.ndarray | None = None

    @staticmethod
    def from_result(result, terrain, commands: bool = True) -> TrajectoryLog:
        """From a `sim.SimResult`: its states, the servo angles, and (commands, when the
        result recorded them) the rotor speed commands, else the thrust the rotors
        produced (the plant's input u); X[k+1] = step(X[k], u[k+1])."""
        U = np.column_stack([result.thrust, result.vanes])
        speed = getattr(result, "speed_command", None)
        speed = np.asarray(speed, float)[1:] if commands and speed is not None else None
        return TrajectoryLog(np.asarray(result.X), U[1:], float(result.plant_dt), terrain,
                             speed)


class TrajectoryFit(NamedTuple):
    """names: fitted parameters; theta (P,): their values in the fit's coordinates;
    values {name: physical value} (mass_scale as the total mass [kg], thrust_scale as
    c1 + c2, motor_time_constant [s]); sigma {name: one standard deviation, same units}
    from the Gauss-Newton Hessian with the start states marginalised; params: the fitted
    DashParams; motor_time_constant [s] (the fitted one, else the nominal);
    cost_history [iterations + 1] (half the sum of squared whitened residuals, priors
    included); prediction_rms_before / _after: RMS whitened residual of the windows'
    predictions; windows, window_steps; evaluations: cost evaluations made; correlation
    [P, P] of the estimates (None without a covariance)."""

    names: tuple
    theta: np.ndarray
    values: dict
    sigma: dict
    params: DashParams
    motor_time_constant: float
    cost_history: np.ndarray
    prediction_rms_before: float
    prediction_rms_after: float
    windows: int
    window_steps: int
    evaluations: int
    correlation: np.ndarray | None = None

    def save(self, path: str, **extra) -> None:
        """The fitted DashParams as a file `DashParams.load` reads, with the fit's
        values, uncertainties and rotor time constant under "identification"."""
        self.params.save(path, identification={
            "names": list(self.names), "values": self.values, "sigma": self.sigma,
            "motor_time_constant": self.motor_time_constant,
            "prediction_rms_before": self.prediction_rms_before,
            "prediction_rms_after": self.prediction_rms_after,
            "windows": self.windows, "window_steps": self.window_steps,
            "correlation": None if self.correlation is None else
            np.asarray(self.correlation).tolist(), **extra})


def apply_parameters(params: DashParams, names, theta) -> DashParams:
    """params with the named trajectory parameters set from theta (P,) (jittable);
    motor_time_constant, not a DashParams field, is skipped (`time_constant`)."""
    changes = {}
    p = params
    for i, name in enumerate(names):
        kind, scale = TRAJECTORY_PARAMETERS[name]
        th = theta[i]
        if name == "motor_time_constant":
            continue
        if name in ("mass_scale", "inertia_scale", "thrust_scale"):
            s = jnp.exp(th)
            keys = {"mass_scale": ("body_mass", "leg_mass", "body_inertia", "leg_inertia"),
                    "inertia_scale": ("body_inertia", "leg_inertia"),
                    "thrust_scale": ("c1", "c2")}[name]
            for key in keys:
                changes[key] = changes.get(key, getattr(p, key)) * s
        elif kind == "add":
            changes[name] = getattr(p, name) + scale * th
        else:
            changes[name] = getattr(p, name) * jnp.exp(th)
    return dataclasses.replace(p, **changes)


def time_constant(names, theta, nominal):
    """The rotor time constant [s] of theta: nominal * exp(theta) if fitted, else
    nominal (jittable)."""
    if "motor_time_constant" in names:
        return nominal * jnp.exp(theta[list(names).index("motor_time_constant")])
    return jnp.asarray(nominal)


def rotor_thrust(params: DashParams, speed_command, tau, dt):
    """[T] propeller thrust [N] of the rotors under speed commands [T] [rad/s]: the
    first-order lag of `sim` (omega_k = omega_k-1 + a (command_k - omega_k-1), a =
    `actuation.lag_factor(tau, dt)`, omega_-1 = command_0) and T_p = (c1 + c2) omega^2."""
    a = actuation.lag_factor(tau, dt)

    def body(w, c):
        w = w + a * (c - w)
        return w, w

    _, w = jax.lax.scan(body, speed_command[0], speed_command)
    return params.thrust_coefficient * w**2


def _physical(params: DashParams, name, tau):
    if name == "motor_time_constant":
        return float(tau)
    return float(params.total_mass) if name == "mass_scale" else (
        float(np.mean(np.diag(np.asarray(params.body_inertia)))) if name == "inertia_scale"
        else float(params.thrust_coefficient) if name == "thrust_scale"
        else float(getattr(params, name)))


def start_value(params: DashParams, name: str, motor_time_constant: float | None = None):
    """The physical value of a trajectory parameter in `params` (the units of
    `TrajectoryFit.values`); the rotor time constant is the nominal
    `actuation.MOTOR_TIME_CONSTANT` unless given."""
    tau = (actuation.MOTOR_TIME_CONSTANT if motor_time_constant is None
           else motor_time_constant)
    return _physical(params, name, tau)


def _validate_names(names, allow_none=False):
    unknown = [n for n in names if n not in TRAJECTORY_PARAMETERS]
    if unknown or (not names and not allow_none) or len(set(names)) != len(names):
        raise ValueError(f"trajectory parameters must be distinct names among "
                         f"{sorted(TRAJECTORY_PARAMETERS)}, got {list(names)!r}")


class _Problem(NamedTuple):
    """The windows of a fit and its functions (see `trajectory_problem`)."""

    names: tuple
    Y: jnp.ndarray  # [n, W+1, 15] logged states of each window
    inputs: object  # theta -> U [n, W, 5] of each window
    residuals: object  # (S0 [n, 15], theta) -> (r [n, W+1, 14], Xh [n, W+1, 15])
    cost: object  # (S0, theta) -> half the whitened squared residuals plus the prior
    step: object  # (x, v = [theta, u], terrain) -> x+
    terrain: object
    bound: np.ndarray
    tau_nominal: float
    prior_sigma: jnp.ndarray  # [P] of theta


def trajectory_problem(params: DashParams, logs, names, window_steps: int = WINDOW_STEPS,
                       contact_config=None, motor_time_constant: float | None = None,
                       prior_sigma: dict | None = None) -> _Problem:
    """The multiple-shooting problem of `fit_trajectory` (shared with the comparison of
    gradients in benchmarks/sysid_gradients.py): windows, their inputs as a function of
    theta, the residuals and the cost."""
    _validate_names(names, allow_none=True)
    logs = [logs] if isinstance(logs, TrajectoryLog) else list(logs)
    if window_steps < 2:
        raise ValueError(f"window_steps must be >= 2, got {window_steps}")
    if not logs:
        raise ValueError("no logs to fit")
    if len({lg.dt for lg in logs}) != 1:
        raise ValueError("every log must have the same dt")
    cfg = contact.ContactConfig(rho=1e-2) if contact_config is None else contact_config
    tau0 = (actuation.MOTOR_TIME_CONSTANT if motor_time_constant is None
            else motor_time_constant)
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    P, W, dt = len(names), window_steps, logs[0].dt
    uses_rotors = any(n in INPUT_PARAMETERS for n in names)
    if uses_rotors and any(lg.speed_command is None for lg in logs):
        raise ValueError(f"{[n for n in names if n in INPUT_PARAMETERS]} act through the "
                         "rotor speed commands: every log needs speed_command")
    bound = np.array([THETA_BOUND[TRAJECTORY_PARAMETERS[n][0]] for n in names])
    prior_sigma = dict(prior_sigma or {})
    unknown = sorted(set(prior_sigma) - set(names))
    if unknown or not all(np.isfinite(v) and v > 0 for v in prior_sigma.values()):
        raise ValueError(f"prior_sigma must give positive sigmas of fitted parameters "
                         f"{list(names)}, got {prior_sigma!r}")
    sigma = jnp.asarray([prior_sigma.get(n, PRIOR_SIGMA) for n in names], dtype)

    targets, sources, terrains, fixed = [], [], [], []
    for li, lg in enumerate(logs):
        X, U = np.asarray(lg.X, float), np.asarray(lg.U, float)
        if X.shape[0] != U.shape[0] + 1 or X.shape[1] != state.NX or U.shape[1] != 5:
            raise ValueError(f"a TrajectoryLog needs X [T, 15] and U [T-1, 5], got "
                             f"{X.shape}, {U.shape}")
        speed = lg.speed_command
        if speed is not None and np.shape(speed) != (U.shape[0],):
            raise ValueError(f"speed_command must have shape ({U.shape[0]},), got "
                             f"{np.shape(speed)}")
        arrays = (X, U) + (() if speed is None else (np.asarray(speed, float),))
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("a TrajectoryLog has non-finite samples")
        first = int(np.ceil(ROTOR_SETTLE / dt)) if speed is not None else 0
        for k in range(first, U.shape[0] - W + 1, W):
            targets.append(X[k:k + W + 1])
            sources.append((li, k))
            terrains.append(lg.terrain)
            fixed.append(U[k:k + W])
    if not targets:
        raise ValueError(f"the logs are shorter than one window ({W} steps)")
    Y = jnp.asarray(np.stack(targets), dtype)
    U_fixed = jnp.asarray(np.stack(fixed), dtype)
    terrain = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *terrains)
    whiten = jnp.asarray(1.0 / state.tangent(**LOG_NOISE), dtype)
    speeds = [None if lg.speed_command is None else jnp.asarray(lg.speed_command, dtype)
              for lg in logs]
    rows = np.array([[li for li, _ in sources]]).T
    # per window j and step i: the index into its log's command sequence
    idx = np.array([k for _, k in sources])[:, None] + np.arange(W)[None, :]
    has_speed = np.array([speeds[li] is not None for li, _ in sources])

    def inputs(theta):
        """U [n, W, 5] of the windows: the logged thrust, or where the log has speed
        commands the rotor model's thrust (thrust_scale, motor_time_constant)."""
        if not has_speed.any():
            return U_fixed
        p = apply_parameters(params, names, theta)
        tau = time_constant(names, theta, tau0)
        thrust = U_fixed[..., 0]
        for li, sp in enumerate(speeds):
            if sp is None:
                continue
            mine = np.nonzero(rows[:, 0] == li)[0]
            modelled = rotor_thrust(p, sp, tau, dt)[idx[mine]]
            thrust = thrust.at[mine].set(modelled)
        return U_fixed.at[..., 0].set(thrust)

    def step(x, v, terr):
        p = apply_parameters(params, names, v[:P])
        return contact.actuated_step(p, x, v[P:], dt, terr, cfg)[0]

    def window_rollout(s0, theta, U_win, terr):
        def body(x, u):
            x1 = step(x, jnp.concatenate([theta, u]), terr)
            return x1, x1

        _, Xs = jax.lax.scan(body, s0, U_win)
        return jnp.concatenate([s0[None], Xs])

    def residuals(S0, theta):
        Xh = jax.vmap(window_rollout, (0, None, 0, 0))(S0, theta, inputs(theta), terrain)
        r = jax.vmap(jax.vmap(state.difference))(Xh, Y) * whiten  # [n, W+1, 14]
        return r, Xh

    def cost(S0, theta):
        r, _ = residuals(S0, theta)
        return 0.5 * jnp.sum(r**2) + 0.5 * jnp.sum((theta / sigma) ** 2)

    return _Problem(tuple(names), Y, inputs, residuals, cost, step, terrain, bound,
                    float(tau0), sigma)


def fit_trajectory(params: DashParams, logs, names=("mass_scale", "spring_stiffness"),
                   window_steps: int = WINDOW_STEPS, iterations: int = ITERATIONS,
                   contact_config=None,
                   motor_time_constant: float | None = None,
                   prior_sigma: dict | None = None, progress=None,
                   solver: str = "lm") -> TrajectoryFit:
    """Fit the named parameters (`TRAJECTORY_PARAMETERS`) to logs (a `TrajectoryLog` or
    a list of them) by minimising the multi-step prediction error of the contact model
    (multiple shooting).

    Each log is cut into windows of `window_steps` samples. Window j starts from its own
    estimated state s_j (a free variable whose prior is the logged state there) and is
    rolled out with `contact.actuated_step` under the logged commands (with speed
    commands, through the rotor model `rotor_thrust`); its residuals are the
    tangent-space errors (`state.difference`) to the logged states, whitened by
    `LOG_NOISE`. A short window keeps the prediction from drifting far (a long log does
    not explode) while spanning several contact events per log. Each parameter has a
    Gaussian prior N(0, PRIOR_SIGMA) on theta and a bound (`THETA_BOUND`); prior_sigma
    {name: sigma of theta} tightens one (a mass weighed to 0.5 %: {"mass_scale":
    0.005}), as the scale of the forces needs (see `PRIOR_SIGMA`).

    Solver: Levenberg-Marquardt on (theta, s_1..s_n) with the block structure of the
    problem (each s_j touches one window): per-step Jacobians from `ilqr.linearize` (one
    reverse-mode pass per step through the LCP's relaxed implicit gradient,
    `contact_config.rho`, default 1e-2 as the MPC's) with respect to the state and to
    v = [theta, u]; the inputs' sensitivity du/dtheta (rotor model) by forward mode;
    window sensitivities by the chain rule; the s_j eliminated by their 14 x 14 Schur
    complements, so a step costs one reduced P x P solve. theta is projected on its
    bounds. The covariance of theta is the inverse of the reduced Gauss-Newton Hessian
    at the optimum (start states marginalised), scaled by the residual variance when
    that exceeds 1 (noise levels that were too low). motor_time_constant: the nominal
    rotor lag [s] (default `actuation.MOTOR_TIME_CONSTANT`). progress(i, cost) after each
    iteration. Every array in float64 if x64 is on.

    solver "lbfgs" replaces Levenberg-Marquardt by optax's L-BFGS on the same cost
    (gradient by reverse mode through the rollout; theta projected on its bounds after
    each step; `LBFGS_STEPS_PER_ITERATION` steps per iteration), for comparison: it
    needs no Jacobians but many more steps (benchmarks/sysid_trajectory.py)."""
    _validate_names(names)
    if solver not in ("lm", "lbfgs"):
        raise ValueError(f"solver must be 'lm' or 'lbfgs', got {solver!r}")
    prob = trajectory_problem(params, logs, names, window_steps, contact_config,
                              motor_time_constant, prior_sigma)
    dtype = prob.Y.dtype
    P, W, n = len(names), window_steps, prob.Y.shape[0]
    whiten = jnp.asarray(1.0 / state.tangent(**LOG_NOISE), dtype)

    def dyn(x, v, k, terr):
        return prob.step(x, v, terr)

    def no_cost(*_):  # the Problem is used for its linearisation only
        return jnp.zeros((), dtype)

    problem = ilqr.Problem(dynamics=dyn, running_cost=no_cost, terminal_cost=no_cost,
                           horizon=W, nx=state.NX, nu=P + 5, ndx=state.NDX,
                           difference=state.difference, retract=state.retract)
    lin = ilqr.linearize(problem)

    @jax.jit
    def normal_equations(S0, theta):
        """Blocks of J^T J and J^T r at (S0, theta): Hss [n,14,14], Hst [n,14,P],
        Htt [P,P], gs [n,14], gt [P]."""
        r, Xh = prob.residuals(S0, theta)
        U, dU = prob.inputs(theta), jax.jacfwd(prob.inputs)(theta)  # [n,W,5], [n,W,5,P]
        V = jnp.concatenate([jnp.broadcast_to(theta, U.shape[:2] + (P,)), U], axis=-1)
        _, A, B = jax.vmap(lin)(Xh, V, prob.terrain)
        B = B[..., :P] + jnp.einsum("nkiu,nkup->nkip", B[..., P:], dU)

        def sens(A_w, B_w):
            def body(c, ab):
                Ss, St = c
                a, b = ab
                Ss, St = a @ Ss, a @ St + b
                return (Ss, St), (Ss, St)

            init = (jnp.eye(state.NDX, dtype=dtype), jnp.zeros((state.NDX, P), dtype))
            _, (Ss, St) = jax.lax.scan(body, init, (A_w, B_w))
            return (jnp.concatenate([init[0][None], Ss]),
                    jnp.concatenate([init[1][None], St]))

        Ss, St = jax.vmap(sens)(A, B)  # [n, W+1, 14, 14], [n, W+1, 14, P]
        Js = Ss * whiten[None, None, :, None]
        Jt = St * whiten[None, None, :, None]
        Hss = jnp.einsum("nkia,nkib->nab", Js, Js)
        Hst = jnp.einsum("nkia,nkib->nab", Js, Jt)
        Htt = jnp.einsum("nkia,nkib->ab", Jt, Jt) + jnp.diag(1.0 / prob.prior_sigma**2)
        gs = jnp.einsum("nkia,nki->na", Js, r)
        gt = jnp.einsum("nkia,nki->a", Jt, r) + theta / prob.prior_sigma**2
        return Hss, Hst, Htt, gs, gt

    @jax.jit
    def lm_step(S0, theta, lam):
        Hss, Hst, Htt, gs, gt = normal_equations(S0, theta)
        eye = jnp.eye(state.NDX, dtype=dtype)
        Hss_d = Hss + lam * (eye * jnp.diagonal(Hss, axis1=1, axis2=2)[:, None, :] + 1e-9 * eye)
        inv = jax.vmap(linalg.inv)(Hss_d)
        reduced = (Htt + lam * jnp.diag(jnp.diag(Htt))
                   - jnp.einsum("nsa,nst,ntb->ab", Hst, inv, Hst))
        rhs = gt - jnp.einsum("nsa,nst,nt->a", Hst, inv, gs)
        d_theta = -linalg.solve(reduced, rhs)
        d_s = -jnp.einsum("nst,nt->ns", inv, gs + jnp.einsum("nta,a->nt", Hst, d_theta))
        theta_new = jnp.clip(theta + d_theta, -prob.bound, prob.bound)
        S_new = jax.vmap(state.retract)(S0, d_s)
        return S_new, theta_new

    cost = jax.jit(prob.cost)

    @jax.jit
    def covariance(S0, theta):
        Hss, Hst, Htt, _, _ = normal_equations(S0, theta)
        inv = jax.vmap(linalg.inv)(Hss)
        return linalg.inv(Htt - jnp.einsum("nsa,nst,ntb->ab", Hst, inv, Hst))

    S0 = prob.Y[:, 0]
    theta = jnp.zeros(P, dtype)
    lam = 1e-3
    history = [float(cost(S0, theta))]
    evaluations = 1
    rms_before = float(jnp.sqrt(jnp.mean(prob.residuals(S0, theta)[0] ** 2)))
    if solver == "lbfgs":
        S0, theta, more = _lbfgs(prob, S0, theta, iterations, history, progress)
        evaluations += more
    for i in range(iterations if solver == "lm" else 0):
        for _ in range(8):  # raise the damping until the step lowers the cost
            S_try, th_try = lm_step(S0, theta, lam)
            c = float(cost(S_try, th_try))
            evaluations += 1
            if np.isfinite(c) and c < history[-1]:
                S0, theta, lam = S_try, th_try, max(lam / 3.0, 1e-9)
                break
            lam *= 10.0
        history.append(float(cost(S0, theta)))
        if progress is not None:
            progress(i, history[-1])
        if history[-2] - history[-1] <= 1e-9 * max(history[-2], 1.0):
            break
    r, _ = prob.residuals(S0, theta)
    dof = max(int(r.size) - P - n * state.NDX, 1)
    variance = max(float(jnp.sum(r**2)) / dof, 1.0)
    cov = np.asarray(covariance(S0, theta)) * variance
    return _result(params, prob, theta, cov, history, rms_before,
                   float(jnp.sqrt(jnp.mean(r**2))), evaluations)


LBFGS_STEPS_PER_ITERATION = 10


def _lbfgs(prob: _Problem, S0, theta, iterations, history, progress):
    """optax L-BFGS on (theta, the start states' tangent offsets); appends the cost after
    each iteration to history. Returns (S0, theta, cost evaluations)."""
    Y0, P = prob.Y[:, 0], theta.shape[0]

    def split(z):
        d = z[P:].reshape(Y0.shape[0], state.NDX)
        return jax.vmap(state.retract)(Y0, d), jnp.clip(z[:P], -prob.bound, prob.bound)

    def loss(z):
        return prob.cost(*split(z))

    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    @jax.jit
    def run(z, opt_state):
        def body(carry, _):
            z, st = carry
            value, grad = value_and_grad(z, state=st)
            updates, st = opt.update(grad, st, z, value=value, grad=grad, value_fn=loss)
            z = optax.apply_updates(z, updates)
            return (z.at[:P].set(jnp.clip(z[:P], -prob.bound, prob.bound)), st), value

        (z, opt_state), _ = jax.lax.scan(body, (z, opt_state), None,
                                         length=LBFGS_STEPS_PER_ITERATION)
        return z, opt_state, loss(z)

    z = jnp.concatenate([theta, jnp.zeros(Y0.shape[0] * state.NDX, theta.dtype)])
    opt_state = opt.init(z)
    for i in range(iterations):
        z, opt_state, c = run(z, opt_state)
        history.append(float(c))
        if progress is not None:
            progress(i, history[-1])
    S0, theta = split(z)
    # each L-BFGS step evaluates the cost and its gradient at least once (more in its
    # line search): a lower bound on the evaluations
    return S0, theta, iterations * LBFGS_STEPS_PER_ITERATION


def _result(params, prob: _Problem, theta, cov, history, rms_before, rms_after,
            evaluations) -> TrajectoryFit:
    names = prob.names
    fitted = apply_parameters(params, names, jnp.asarray(theta))
    tau = float(time_constant(names, jnp.asarray(theta), prob.tau_nominal))
    values = {nm: _physical(fitted, nm, tau) for nm in names}
    sigma = {}
    for i, nm in enumerate(names):
        kind, scale = TRAJECTORY_PARAMETERS[nm]
        sd = float(np.sqrt(max(cov[i, i], 0.0))) if cov is not None else float("nan")
        sigma[nm] = (values[nm] * sd) if kind == "log" else scale * sd
    fitted = jax.tree.map(lambda a: np.asarray(a, float), fitted)
    corr = None
    if cov is not None:
        sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        corr = cov / np.outer(sd, sd)
    return TrajectoryFit(tuple(names), np.asarray(theta), values, sigma, fitted, tau,
                         np.asarray(history), rms_before, rms_after, prob.Y.shape[0],
                         prob.Y.shape[1] - 1, int(evaluations), corr)


def fit_trajectory_gradient_free(params: DashParams, logs, names=("mass_scale",
                                 "spring_stiffness"), window_steps: int = WINDOW_STEPS,
                                 evaluations: int = 400, contact_config=None,
                                 motor_time_constant: float | None = None,
                                 prior_sigma: dict | None = None) -> TrajectoryFit:
    """The gradient-free baseline of `fit_trajectory` on the same windows and cost:
    Nelder-Mead (scipy) over theta alone, each window started at its logged state (a
    derivative-free method cannot carry the 14 free start states of every window). It
    tells what the contact gradient buys; sigma is not estimated (NaN)."""
    from scipy.optimize import minimize

    prob = trajectory_problem(params, logs, names, window_steps, contact_config,
                              motor_time_constant, prior_sigma)
    S0 = prob.Y[:, 0]
    cost = jax.jit(lambda th: prob.cost(S0, jnp.clip(th, -prob.bound, prob.bound)))
    history = []

    def f(th):
        c = float(cost(jnp.asarray(th, prob.Y.dtype)))
        history.append(c if np.isfinite(c) else np.inf)
        return history[-1]

    P = len(names)
    out = minimize(f, np.zeros(P), method="Nelder-Mead",
                   options={"maxfev": evaluations, "xatol": 1e-5, "fatol": 1e-6,
                            "initial_simplex": np.vstack([np.zeros(P), 0.2 * np.eye(P)])})
    theta = np.clip(out.x, -prob.bound, prob.bound)
    rms = [float(jnp.sqrt(jnp.mean(prob.residuals(S0, jnp.asarray(t, prob.Y.dtype))[0]
                                   ** 2))) for t in (np.zeros(P), theta)]
    return _result(params, prob, theta, None, np.minimum.accumulate(history), rms[0],
                   rms[1], len(history))


def prediction_error(params: DashParams, logs, horizon: float = PREDICTION_HORIZON,
                     motor_time_constant: float | None = None) -> dict:
    """How well a model predicts logs open loop: every log cut into windows of
    `horizon` [s], each rolled out from its logged start state under the logged
    commands (the rotor model where the log has speed commands), compared with the
    logged states. Returns per-window arrays: position_rms [m], velocity_rms [m/s],
    tilt_rms [rad] (attitude error angle), whitened_rms (all 14 tangent channels over
    `LOG_NOISE`), and their medians under "median"."""
    logs = [logs] if isinstance(logs, TrajectoryLog) else list(logs)
    steps = int(round(horizon / logs[0].dt))
    prob = trajectory_problem(params, logs, (), steps, None, motor_time_constant)
    theta = jnp.zeros(0, prob.Y.dtype)
    r, Xh = jax.jit(prob.residuals)(prob.Y[:, 0], theta)
    d = np.asarray(r) * state.tangent(**LOG_NOISE)  # back to physical units
    out = {"position_rms": np.sqrt(np.mean(np.sum(d[..., 0:3] ** 2, -1), 1)),
           "tilt_rms": np.sqrt(np.mean(np.sum(d[..., 3:6] ** 2, -1), 1)),
           "velocity_rms": np.sqrt(np.mean(np.sum(d[..., 7:10] ** 2, -1), 1)),
           "whitened_rms": np.sqrt(np.mean(np.asarray(r) ** 2, (1, 2)))}
    out["median"] = {k: float(np.median(v)) for k, v in out.items()}
    out["windows"], out["horizon_s"] = int(r.shape[0]), steps * logs[0].dt
    return out


def default_names(logs) -> tuple:
    """The parameters `dash-jax identify` fits by default: mass, spring stiffness and
    damping, friction and vane effectiveness c4, and with speed commands in every log
    thrust_scale (c1 + c2) and the rotor time constant. Not the inertia: the vane
    moment is c4 T_p L alpha, so a log of vane-driven rotations informs c4 / I, and
    c4 is the one that varies (servo trim, duct flow)."""
    logs = [logs] if isinstance(logs, TrajectoryLog) else list(logs)
    names = ("mass_scale", "spring_stiffness", "spring_damping", "friction", "c4")
    if all(lg.speed_command is not None for lg in logs):
        names += INPUT_PARAMETERS
    return names
