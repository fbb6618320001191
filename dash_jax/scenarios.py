"""The paper's experiments as closed-loop scenarios (paper, Sec. VI).

Every scenario uses the same controller (`mpc.Controller`, `task.Weights.default()`); only
the reference, the obstacles and the terrain differ:

- hop: position hold near the standing height with the energy target of a 10 cm hop;
- hover: position hold 1.5 m up (energy target: at rest there), from standing;
- fly: a 0.5 m/s velocity reference at 1.5 m, from hover;
- traverse: a 0.3 m/s velocity command at hopping height across a strip the robot may
  not land on: keep-out spheres buried under it forbid every foothold on and next to
  it, so the robot has to fly over it. No schedule says when; the plan decides.

`check(name, summary)` evaluates the acceptance criteria of a scenario (issue 5) and
returns {criterion: (value, passed)}.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dash_jax import dynamics, metrics, sim, state, terrain
from dash_jax import task as task_lib
from dash_jax.params import DashParams

HOP_APEX = 0.10  # [m] energy target of hopping: a 10 cm hop
OBSTACLE_SLOTS = 8  # keep-out slots of every scenario's task (one shape, one compile)
CRUISE_HEIGHT = 1.5  # [m] base height of hover and flight


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A task for the controller, the plant it runs on, the start state and duration."""

    name: str
    description: str
    task: task_lib.Task
    plant: sim.Plant
    x0: np.ndarray
    duration: float
    obstacle_x: float | None = None  # box centre [m] (traverse)


def _task(params, reference, spheres=(), ground=None):
    ground = terrain.flat() if ground is None else ground
    return task_lib.Task(reference, task_lib.obstacles(spheres, OBSTACLE_SLOTS), ground,
                         task_lib.Weights.default(), params)


def hop(params: DashParams, duration: float = 10.0) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = task_lib.position_hold([0.0, 0.0, z0 + HOP_APEX / 2],
                                 task_lib.hop_energy(params, HOP_APEX))
    task = _task(params, ref)
    return Scenario("hop", "in-place hopping, position hold", task,
                    sim.plant(params, task.terrain), np.asarray(state.make_state(
                        (0.0, 0.0, z0))), duration)


def hover(params: DashParams, duration: float = 8.0) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = task_lib.position_hold([0.0, 0.0, CRUISE_HEIGHT], task_lib.rest_energy(params,
                                                                       CRUISE_HEIGHT))
    task = _task(params, ref)
    return Scenario("hover", f"take off and hover at {CRUISE_HEIGHT} m, position hold",
                    task, sim.plant(params, task.terrain),
                    np.asarray(state.make_state((0.0, 0.0, z0))), duration)


def fly(params: DashParams, duration: float = 8.0, speed: float = 0.5) -> Scenario:
    ref = task_lib.velocity_command([0.0, 0.0, CRUISE_HEIGHT], [speed, 0.0, 0.0], 60.0,
                               task_lib.rest_energy(params, CRUISE_HEIGHT, speed))
    task = _task(params, ref)
    return Scenario("fly", f"flight at {speed} m/s, {CRUISE_HEIGHT} m up", task,
                    sim.plant(params, task.terrain),
                    np.asarray(state.make_state((0.0, 0.0, CRUISE_HEIGHT))), duration)


def traverse(params: DashParams, duration: float = 14.0, speed: float = 0.3,
             obstacle_x: float = 2.0, strip_length: float = 0.3, strip_width: float = 2.4,
             strip_height: float = 0.05) -> Scenario:
    """Hop at `speed` along x across a strip the robot may not land on (a low platform
    `strip_length` x `strip_width` x `strip_height` m centred at x = obstacle_x), too
    wide to hop around: the robot must fly over it.

    The keep-out is a row of spheres (`strip_spheres`) whose centres lie 0.6 m below
    the ground: each caps the strip with a low dome (top 0.1 m above the ground, 0.36 m
    footprint radius), so no foothold on or next to the strip is allowed while the
    body may pass just above its hopping apex. Spheres on the strip itself would have
    to reach far above it to cover its ends, and a plan facing such a hill hops along
    its side or around it instead of over it.
    """
    z0 = float(dynamics.standing_height(params))
    energy = task_lib.hop_energy(params, HOP_APEX) + 0.5 * params.total_mass * speed**2
    ref = task_lib.velocity_command([0.0, 0.0, z0 + HOP_APEX / 2], [speed, 0.0, 0.0], 60.0,
                               energy)
    half = (strip_length / 2, strip_width / 2, strip_height / 2)
    ground = terrain.with_boxes([((obstacle_x, 0.0, strip_height / 2), half)])
    task = _task(params, ref, strip_spheres(obstacle_x, strip_width), ground)
    return Scenario("traverse", f"{speed} m/s across a {strip_length} x {strip_width} m "
                    f"strip at x = {obstacle_x} m that may not be landed on", task,
                    sim.plant(params, ground), np.asarray(state.make_state(
                        (0.0, 0.0, z0))), duration, obstacle_x)


def strip_spheres(x: float, width: float, depth: float = 0.6, radius: float = 0.7,
                  spacing: float = 0.4):
    """Keep-out spheres [(centre, radius), ...] along y, centred `depth` below the ground
    at x, spaced `spacing` apart over `width` (ends included)."""
    n = int(np.ceil(width / spacing)) + 1
    if n > OBSTACLE_SLOTS:
        raise ValueError(f"a {width} m strip needs {n} keep-out spheres; the tasks have "
                         f"{OBSTACLE_SLOTS} slots")
    ys = np.linspace(-width / 2, width / 2, n)
    return [((x, float(y), -depth), radius) for y in ys]


SCENARIOS = {"hop": hop, "hover": hover, "fly": fly, "traverse": traverse}


def phases_around(result: sim.SimResult, scenario: Scenario,
                  min_flight: float = metrics.MIN_FLIGHT):
    """`metrics.passage` of a traverse run over its strip."""
    return metrics.passage(result.X, result.mode, result.plant_dt, scenario.task.terrain,
                           min_flight)


def check(name: str, summary: dict) -> dict:
    """Acceptance criteria of issue 5: {criterion: (value, passed)}."""
    s = summary
    if name == "hop":
        return {"hops >= 15 in 10 s": (s["hops"], s["hops"] >= 15),
                "tilt < 20 deg": (s["max_tilt_deg"], s["max_tilt_deg"] < 20.0),
                "drift < 0.2 m": (s["horizontal_drift_m"], s["horizontal_drift_m"] < 0.2)}
    if name == "hover":
        e = s["steady_position_error_m"]
        return {"steady position error < 2 cm": (e, e < 0.02)}
    if name == "fly":
        e = s["steady_velocity_rms_mps"]
        return {"velocity RMS error < 0.05 m/s": (e, e < 0.05)}
    if name == "traverse":
        return {"no keep-out violation": (s["keep_out_violation_m"],
                                          s["keep_out_violation_m"] <= 0.0),
                "flight over the obstacle": (s["flight_over_obstacle_s"],
                                             s["flight_over_obstacle_s"] > 0.0
                                             and s["contacts_over_obstacle"] == 0),
                ">= 3 hops before": (s["hops_before"], s["hops_before"] >= 3),
                ">= 3 hops after": (s["hops_after"], s["hops_after"] >= 3)}
    raise ValueError(f"unknown scenario {name!r}")


__all__ = ["Scenario", "SCENARIOS", "hop", "hover", "fly", "traverse", "check",
           "phases_around", "strip_spheres", "HOP_APEX", "OBSTACLE_SLOTS",
           "CRUISE_HEIGHT"]
