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
# contact model (issue 15's first part: the plant input is the applied actuator command)
# ======================================================================================
# Parameters a trajectory fit can estimate: name -> (kind, scale). "log": the value is
# nominal * exp(theta); "add": nominal + scale * theta [m]. mass_scale multiplies every
# mass and inertia (the robot's parts grow together), inertia_scale the inertias alone.
TRAJECTORY_PARAMETERS = {
    "mass_scale": ("log", 1.0), "inertia_scale": ("log", 1.0),
    "spring_stiffness": ("log", 1.0), "spring_damping": ("log", 1.0),
    "spring_rest": ("add", 0.01), "friction": ("log", 1.0), "c4": ("log", 1.0),
}
# [theta] prior standard deviation and bound of each (log: 0.5 is a factor e^0.5 = 1.65
# at one sigma, bounded to a factor 3; spring_rest: 1 cm, bounded to 5 cm)
PRIOR_SIGMA = 0.5
THETA_BOUND = {"log": np.log(3.0), "add": 5.0}
# [tangent units] measurement noise of the logged states: motion capture, IMU, leg
# sensor (montecarlo.Distributions' upper levels); the leg rate's is a 5 cm/s guess
LOG_NOISE = dict(position=1e-3, rotation=np.deg2rad(0.5), leg=2e-3, velocity=0.02,
                 body_rate=0.02, leg_rate=0.05)


class TrajectoryLog(NamedTuple):
    """A log for trajectory identification: X [T, 15] states at the sample times (any
    noise included), U [T-1, 5] the actuator command u = [T_p, alpha_1..4] applied from
    sample k to k+1, dt [s] the sample period; terrain of the run."""

    X: np.ndarray
    U: np.ndarray
    dt: float
    terrain: object

    @staticmethod
    def from_result(result, terrain) -> TrajectoryLog:
        """From a `sim.SimResult`: its plant states, the thrust the rotors produced and
        the servo angles (the plant's input u); X[k+1] = step(X[k], u[k+1])."""
        U = np.column_stack([result.thrust, result.vanes])
        return TrajectoryLog(np.asarray(result.X), U[1:], float(result.plant_dt), terrain)


class TrajectoryFit(NamedTuple):
    """names: fitted parameters; theta (P,): their values in the fit's coordinates;
    values {name: physical value} (mass_scale as the total mass [kg]); sigma {name: one
    standard deviation, same units} from the Gauss-Newton Hessian with the start states
    marginalised; params: the fitted DashParams; cost_history [iterations + 1] (half the
    sum of squared whitened residuals, priors included); prediction_rms_before / _after:
    RMS whitened residual of the windows' predictions; windows, window_steps."""

    names: tuple
    theta: np.ndarray
    values: dict
    sigma: dict
    params: DashParams
    cost_history: np.ndarray
    prediction_rms_before: float
    prediction_rms_after: float
    windows: int
    window_steps: int


def apply_parameters(params: DashParams, names, theta) -> DashParams:
    """params with the named trajectory parameters set from theta (P,) (jittable)."""
    changes = {}
    p = params
    for i, name in enumerate(names):
        kind, scale = TRAJECTORY_PARAMETERS[name]
        th = theta[i]
        if name in ("mass_scale", "inertia_scale"):
            s = jnp.exp(th)
            keys = (("body_mass", "leg_mass") if name == "mass_scale" else ()) + (
                "body_inertia", "leg_inertia")
            for key in keys:
                changes[key] = changes.get(key, getattr(p, key)) * s
        elif kind == "add":
            changes[name] = getattr(p, name) + scale * th
        else:
            changes[name] = getattr(p, name) * jnp.exp(th)
    return dataclasses.replace(p, **changes)


def _physical(params: DashParams, name):
    return float(params.total_mass) if name == "mass_scale" else (
        float(np.mean(np.diag(np.asarray(params.body_inertia)))) if name == "inertia_scale"
        else float(getattr(params, name)))


def _validate_names(names):
    unknown = [n for n in names if n not in TRAJECTORY_PARAMETERS]
    if unknown or not names:
        raise ValueError(f"trajectory parameters must be some of "
                         f"{sorted(TRAJECTORY_PARAMETERS)}, got {list(names)!r}")


def fit_trajectory(params: DashParams, logs, names=("mass_scale", "spring_stiffness"),
                   window_steps: int = 20, iterations: int = 15, contact_config=None,
                   progress=None) -> TrajectoryFit:
    """Fit the named parameters to logs (a `TrajectoryLog` or a list of them) by
    minimising the multi-step prediction error of the contact model (multiple shooting).

    Each log is cut into windows of `window_steps` samples. Window j starts from its own
    estimated state s_j (a free variable whose prior is the logged state there) and is
    rolled out with `contact.actuated_step` under the logged commands; its residuals are
    the tangent-space errors (`state.difference`) to the logged states, whitened by
    `LOG_NOISE`. A short window keeps the prediction from drifting far (a long log does
    not explode) while spanning several contact events per log. Each parameter has a
    Gaussian prior N(0, PRIOR_SIGMA) on theta and a bound (`THETA_BOUND`).

    Solver: Levenberg-Marquardt on (theta, s_1..s_n) with the block structure of the
    problem (each s_j touches one window): per-step Jacobians from `ilqr.linearize` (one
    reverse-mode pass per step through the LCP's relaxed implicit gradient,
    `contact_config.rho`), window sensitivities by the chain rule, the s_j eliminated by
    their 14 x 14 Schur complements, so a step costs one reduced P x P solve. theta is
    projected on its bounds. The covariance of theta is the inverse of the reduced
    Gauss-Newton Hessian at the optimum (start states marginalised), scaled by the
    residual variance when that exceeds 1 (noise levels that were too low).
    progress(i, cost) after each iteration. Every array in float64 if x64 is on."""
    _validate_names(names)
    logs = [logs] if isinstance(logs, TrajectoryLog) else list(logs)
    if window_steps < 2:
        raise ValueError(f"window_steps must be >= 2, got {window_steps}")
    cfg = contact.ContactConfig(rho=1e-2) if contact_config is None else contact_config
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    P, W = len(names), window_steps
    bound = np.array([THETA_BOUND[TRAJECTORY_PARAMETERS[n][0]] for n in names])

    # windows of every log: targets Y [n, W+1, 15] (Y[:, 0] the start states' priors),
    # commands U [n, W, 5]
    targets, inputs, terrains = [], [], []
    for lg in logs:
        X, U = np.asarray(lg.X, float), np.asarray(lg.U, float)
        if X.shape[0] != U.shape[0] + 1 or X.shape[1] != state.NX or U.shape[1] != 5:
            raise ValueError(f"a TrajectoryLog needs X [T, 15] and U [T-1, 5], got "
                             f"{X.shape}, {U.shape}")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
            raise ValueError("a TrajectoryLog has non-finite samples")
        for k in range(0, U.shape[0] - W + 1, W):
            targets.append(X[k:k + W + 1])
            inputs.append(U[k:k + W])
            terrains.append(lg.terrain)
    if not targets:
        raise ValueError(f"the logs are shorter than one window ({W} steps)")
    if len({lg.dt for lg in logs}) != 1:
        raise ValueError("every log must have the same dt")
    dt = logs[0].dt
    Y = jnp.asarray(np.stack(targets), dtype)
    Uw = jnp.asarray(np.stack(inputs), dtype)
    terrain = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *terrains)
    whiten = jnp.asarray(1.0 / state.tangent(**LOG_NOISE), dtype)
    n = Y.shape[0]

    def dyn(x, theta, k, data):
        U_win, terr = data
        p = apply_parameters(params, names, theta)
        return contact.actuated_step(p, x, U_win[k], dt, terr, cfg)[0]

    def no_cost(*_):  # the Problem is used for its linearisation only
        return jnp.zeros((), dtype)

    problem = ilqr.Problem(dynamics=dyn, running_cost=no_cost, terminal_cost=no_cost, horizon=W,
                           nx=state.NX, nu=P, ndx=state.NDX, difference=state.difference,
                           retract=state.retract)
    lin = ilqr.linearize(problem)

    def window_rollout(s0, theta, U_win, terr):
        def body(x, k):
            x1 = dyn(x, theta, k, (U_win, terr))
            return x1, x1

        _, Xs = jax.lax.scan(body, s0, jnp.arange(W))
        return jnp.concatenate([s0[None], Xs])

    def residuals(S0, theta):
        Xh = jax.vmap(window_rollout, (0, None, 0, 0))(S0, theta, Uw, terrain)
        r = jax.vmap(jax.vmap(state.difference))(Xh, Y) * whiten  # [n, W+1, 14]
        return r, Xh

    def total_cost(S0, theta):
        r, _ = residuals(S0, theta)
        return 0.5 * jnp.sum(r**2) + 0.5 * jnp.sum((theta / PRIOR_SIGMA) ** 2)

    @jax.jit
    def normal_equations(S0, theta):
        """Blocks of J^T J and J^T r at (S0, theta): Hss [n,14,14], Hst [n,14,P],
        Htt [P,P], gs [n,14], gt [P]."""
        r, Xh = residuals(S0, theta)
        thetas = jnp.tile(theta, (W, 1))
        _, A, B = jax.vmap(lambda X_, U_, T_: lin(X_, thetas, (U_, T_)))(Xh, Uw, terrain)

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
        Htt = jnp.einsum("nkia,nkib->ab", Jt, Jt) + jnp.eye(P, dtype=dtype) / PRIOR_SIGMA**2
        gs = jnp.einsum("nkia,nki->na", Js, r)
        gt = jnp.einsum("nkia,nki->a", Jt, r) + theta / PRIOR_SIGMA**2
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
        theta_new = jnp.clip(theta + d_theta, -bound, bound)
        S_new = jax.vmap(state.retract)(S0, d_s)
        return S_new, theta_new

    cost = jax.jit(total_cost)

    @jax.jit
    def covariance(S0, theta):
        Hss, Hst, Htt, _, _ = normal_equations(S0, theta)
        inv = jax.vmap(linalg.inv)(Hss)
        return linalg.inv(Htt - jnp.einsum("nsa,nst,ntb->ab", Hst, inv, Hst))

    S0 = Y[:, 0]
    theta = jnp.zeros(P, dtype)
    lam = 1e-3
    history = [float(cost(S0, theta))]
    rms_before = float(jnp.sqrt(jnp.mean(residuals(S0, theta)[0] ** 2)))
    for i in range(iterations):
        for _ in range(8):  # raise the damping until the step lowers the cost
            S_try, th_try = lm_step(S0, theta, lam)
            c = float(cost(S_try, th_try))
            if np.isfinite(c) and c < history[-1]:
                S0, theta, lam = S_try, th_try, max(lam / 3.0, 1e-9)
                break
            lam *= 10.0
        history.append(float(cost(S0, theta)))
        if progress is not None:
            progress(i, history[-1])
        if history[-2] - history[-1] <= 1e-9 * max(history[-2], 1.0):
            break
    r, _ = residuals(S0, theta)
    dof = max(int(r.size) - P - n * state.NDX, 1)
    variance = max(float(jnp.sum(r**2)) / dof, 1.0)
    cov = np.asarray(covariance(S0, theta)) * variance
    fitted = apply_parameters(params, names, theta)
    values = {nm: _physical(fitted, nm) for nm in names}
    sigma = {}
    for i, nm in enumerate(names):
        kind, scale = TRAJECTORY_PARAMETERS[nm]
        sd = float(np.sqrt(max(cov[i, i], 0.0)))
        sigma[nm] = (values[nm] * sd) if kind == "log" else scale * sd
    return TrajectoryFit(tuple(names), np.asarray(theta), values, sigma, fitted,
                         np.asarray(history), rms_before,
                         float(jnp.sqrt(jnp.mean(r**2))), n, W)
