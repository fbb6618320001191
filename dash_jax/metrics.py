"""Metrics of a closed-loop run, computed from its traces alone (no simulator needed).

- hops: touchdowns after a flight phase of at least `min_flight` s (`contact_phases`);
- tilt: the angle between the body z axis and the world z axis;
- the paper's injected control effort, int |T(t) - T_min| dt (Sec. VI-A);
- `passage`: hops before and after an obstacle, flight time above it;
- `crash`: the first time the robot tipped past `CRASH_TILT`, touched the terrain with
  a body part other than the foot, or left the finite numbers;
- `summarize`: every scalar metric of a run as a JSON-ready dict.

Each function takes numpy arrays (a trace X [T, 15], a contact mode [T], ...) or a
record with the fields of `sim.SimResult`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import quat, state
from dash_jax.contact import StepStatus
from dash_jax.mpc import ControlStatus

MIN_FLIGHT = 0.05  # [s] flight shorter than this does not make the next contact a hop
CRASH_TILT = np.radians(60.0)  # [rad] past this tilt the robot cannot recover: a crash
CRASH_REASONS = ("non-finite state", "tilt", "body contact")


def contact_phases(mode, plant_dt: float, min_flight: float = MIN_FLIGHT):
    """Touchdown indices of a contact-mode trace [T]: a step in contact after at least
    `min_flight` s of flight."""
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
    return np.asarray(_tilt(jnp.asarray(state.quaternion(np.asarray(X)))))


@jax.jit
def _tilt(q):  # jitted: eager, the Monte Carlo harness spent 6 ms per call dispatching
    return jax.vmap(quat.tilt)(q / jnp.linalg.norm(q, axis=1, keepdims=True))


def injected_effort(thrust, thrust_min: float, plant_dt: float) -> float:
    """The paper's effort integral int |T(t) - T_min| dt [N s] of a thrust trace [T] [N]."""
    return float(np.sum(np.abs(np.asarray(thrust) - thrust_min)) * plant_dt)


def cumulative_effort(thrust, thrust_min: float, plant_dt: float):
    """int_0^t |T - T_min| dt [N s] along a thrust trace [T]; its end is
    `injected_effort`."""
    return np.cumsum(np.abs(np.asarray(thrust) - thrust_min)) * plant_dt


def over_box(X, ground, margin: float = 0.0):
    """[T] bool: is the base of X [T, 15] over the footprint of the first box of `ground`
    grown by `margin` [m] along each horizontal axis?"""
    box_c = np.asarray(ground.box_center)[0, :2]
    box_h = np.asarray(ground.box_half_size)[0, :2]
    horizontal = state.position(np.asarray(X))[:, :2]
    return np.all(np.abs(horizontal - box_c) < box_h + margin, axis=1)


def passage(X, mode, plant_dt: float, ground, min_flight: float = MIN_FLIGHT):
    """Obstacle metrics of a plant trace X [T, 15], mode [T] over the first box of
    `ground` (a `terrain.Terrain`): touchdowns before the base first comes over the box
    (its footprint) and after it last leaves it, time in flight above the box, and plant
    steps in contact while above it. A run that never gets over the box has no hops
    after it."""
    touchdowns = contact_phases(mode, plant_dt, min_flight)
    over = over_box(X, ground)
    idx = np.flatnonzero(over)
    first, last = (idx[0], idx[-1]) if idx.size else (X.shape[0], X.shape[0])
    mode = np.asarray(mode)
    return {"hops_before": int(np.sum(touchdowns < first)),
            "hops_after": int(np.sum(touchdowns > last)),
            "flight_over_obstacle_s": float(np.sum(over & (mode == 0)) * plant_dt),
            "contacts_over_obstacle": int(np.sum(over & (mode > 0)))}


def speed_windows(result, ground, margin: float, window: float = 2.0, every: float = 0.5,
                  start: float = 2.0) -> dict:
    """Speed tracking away from the first box of `ground`: over windows `window` [s] long
    starting every `every` [s] from `start` [s] (the run starts at rest) in which the
    body stays more than `margin` [m] (along each horizontal axis) outside the box's
    footprint, the mean forward speed (the horizontal velocity along the reference
    velocity's direction) against the mean commanded speed. Returns
    {"speed_window_error_mps": the largest |difference| (0 with no window),
    "speed_windows": their number}."""
    t = np.asarray(result.t)
    v = state.velocity(np.asarray(result.X))[:, :2]
    ref = np.asarray(result.reference_velocity)[:, :2]
    command = np.linalg.norm(ref, axis=1)
    direction = ref / np.maximum(command, 1e-9)[:, None]
    forward = np.sum(v * direction, axis=1)
    near = over_box(result.X, ground, margin)
    worst, count = 0.0, 0
    for t0 in np.arange(start, t[-1] - window + 1e-9, every):
        inside = (t >= t0) & (t < t0 + window)
        if not inside.any() or near[inside].any():
            continue
        error = abs(float(np.mean(forward[inside]) - np.mean(command[inside])))
        worst = max(worst, error if np.isfinite(error) else float("inf"))
        count += 1
    return {"speed_window_error_mps": worst, "speed_windows": count}


def crash(X, body_clearance, plant_dt: float) -> dict:
    """The first crash of a plant trace X [T, 15] with body_clearance [T] [m]: the state
    is non-finite, the tilt exceeds `CRASH_TILT`, or a collision point of the body other
    than the foot is at or below the terrain (clearance <= 0). Returns {"crashed",
    "crash_time_s" (None if not), "crash_reason" (one of `CRASH_REASONS` or None)}."""
    X = np.asarray(X)
    finite = np.all(np.isfinite(X), axis=1)
    tilted = finite & (tilt(X) > CRASH_TILT)  # a non-finite row's NaN tilt compares False
    touched = ~(np.asarray(body_clearance) > 0.0)
    flags = np.stack([~finite, tilted, touched & finite])  # CRASH_REASONS order
    hit = flags.any(axis=0)
    if not hit.any():
        return {"crashed": False, "crash_time_s": None, "crash_reason": None}
    i = int(np.argmax(hit))
    return {"crashed": True, "crash_time_s": (i + 1) * plant_dt,
            "crash_reason": CRASH_REASONS[int(np.argmax(flags[:, i]))]}


def status_counts(status, names) -> dict:
    """{name: count} of an integer status trace, names an IntEnum."""
    status = np.asarray(status)
    return {names(s).name: int(np.sum(status == s)) for s in np.unique(status)}


def summarize(result, min_flight: float = MIN_FLIGHT) -> dict:
    """Scalar metrics of a run (a `sim.SimResult`), JSON-ready.

    Tracking errors are over the whole run and over its second half (the steady part);
    the keep-out clearance is the plant's, measured with the plant's parameters."""
    X, t = result.X, result.t
    half = t >= t[-1] / 2
    err = state.position(X) - result.reference
    verr = state.velocity(X) - result.reference_velocity
    touchdowns = contact_phases(result.mode, result.plant_dt, min_flight)
    stance = result.mode > 0
    duration = float(t[-1])
    effort = injected_effort(result.thrust, result.thrust_min, result.plant_dt)
    clearance = -np.max(result.keep_out, axis=1) if result.obstacles.size else None
    solve_time = np.asarray(result.solve_time)
    finite = np.all(np.isfinite(X), axis=1)
    crashed = crash(X, result.body_clearance, result.plant_dt)
    # the samples up to the crash (all of them without one): what a tumble does after it
    # says nothing of the controller
    before = finite & (np.arange(len(finite)) < (
        round(crashed["crash_time_s"] / result.plant_dt) if crashed["crashed"]
        else len(finite)))
    return {
        **crashed,
        "duration_s": duration,
        "hops": int(touchdowns.size),
        "hops_per_s": touchdowns.size / duration,
        "stance_fraction": float(np.mean(stance)),
        "injected_effort_Ns": effort,
        "mean_injected_thrust_N": effort / duration,
        "mean_thrust_N": float(np.mean(result.thrust)),
        "max_tilt_deg": float(np.degrees(np.max(tilt(X)[finite]))) if finite.any()
        else None,
        # [rad/s] the largest |body z rate| up to a crash: the yaw spin that tipped
        # hoppers over after a push while the yaw-rate weight was low
        # (`task.Weights.default`)
        "max_yaw_rate_radps": float(np.max(np.abs(state.body_rate(X[before])[:, 2])))
        if before.any() else None,
        "min_body_clearance_m": float(np.nanmin(result.body_clearance)),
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
        "controller_status": status_counts(result.status, ControlStatus),
        "plant_step_status": status_counts(result.step_status, StepStatus),
        "plant_failures": int(np.sum(np.asarray(result.step_status) != StepStatus.OK)),
        "iterations_mean": float(np.mean(result.iterations)),
        "solve_time_median_ms": _finite_or_none(np.median(solve_time) * 1e3),
        "solve_time_p99_ms": _finite_or_none(np.percentile(solve_time, 99) * 1e3),
        # the first tick includes compilation
        "real_time_factor": _finite_or_none(result.mpc_dt / np.mean(solve_time[1:]))
        if solve_time.size > 1 else None,
        "final_position_m": [float(v) for v in state.position(X[-1])],
    }


def _from(result, since: float):
    """Mask of the samples from time `since` [s] to the end of the run (the last sample
    where `since` is later)."""
    t = np.asarray(result.t)
    return t >= min(since, t[-1])


def _finite_or_inf(value) -> float:
    return float(value) if np.isfinite(value) else float("inf")


def settle_error(result, since: float) -> float:
    """[m] the largest horizontal distance from the reference from time `since` [s] to
    the end of the run (the last sample where `since` is later)."""
    keep = _from(result, since)
    err = state.position(result.X[keep])[:, :2] - np.asarray(result.reference)[keep, :2]
    return _finite_or_inf(np.max(np.linalg.norm(err, axis=1)))


def velocity_rms(result, since: float) -> float:
    """[m/s] the RMS velocity error from the reference from time `since` [s] to the end
    of the run (the last sample where `since` is later)."""
    keep = _from(result, since)
    verr = state.velocity(result.X[keep]) - np.asarray(result.reference_velocity)[keep]
    return _finite_or_inf(np.sqrt(np.mean(np.sum(verr**2, axis=1))))


def _finite_or_none(value):
    return float(value) if np.isfinite(value) else None


__all__ = ["MIN_FLIGHT", "CRASH_TILT", "CRASH_REASONS", "crash", "contact_phases", "tilt",
           "injected_effort", "cumulative_effort", "passage", "status_counts", "summarize",
           "settle_error", "velocity_rms", "speed_windows", "over_box"]
