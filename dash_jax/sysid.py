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

from dash_jax import actuation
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
