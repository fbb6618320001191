"""The paper's experiments as closed-loop scenarios (paper, Sec. VI).

Every scenario uses the same controller (`mpc.Controller`, `mpc.Weights.default()`); only
the reference, the obstacles and the terrain differ:

- hop: position hold near the standing height with the energy target of a 10 cm hop;
- hover: position hold 1.5 m up (energy target: at rest there), from standing;
- fly: a 0.5 m/s velocity reference at 1.5 m, from hover;
- traverse: a 0.3 m/s velocity command at hopping height past a box the robot may not
  land on: a keep-out sphere around the box top forbids every foothold near it, so the
  robot has to fly over it. No schedule says when; the plan decides.

`check(name, summary)` evaluates the acceptance criteria of a scenario (issue 5) and
returns {criterion: (value, passed)}.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dash_jax import dynamics, mpc, sim, terrain
from dash_jax.params import DashParams

HOP_APEX = 0.10  # [m] energy target of hopping: a 10 cm hop
CRUISE_HEIGHT = 1.5  # [m] base height of hover and flight


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A task for the controller, the plant it runs on, the start state and duration."""

    name: str
    description: str
    task: mpc.Task
    plant: sim.Plant
    x0: np.ndarray
    duration: float
    obstacle_x: float | None = None  # box centre [m] (traverse)


def _task(params, reference, spheres=(), ground=None):
    ground = terrain.flat() if ground is None else ground
    return mpc.Task(reference, mpc.obstacles(spheres), ground, mpc.Weights.default(),
                    params)


def hop(params: DashParams, duration: float = 10.0) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = mpc.position_hold([0.0, 0.0, z0 + HOP_APEX / 2], mpc.hop_energy(params, HOP_APEX))
    task = _task(params, ref)
    return Scenario("hop", "in-place hopping, position hold", task,
                    sim.plant(params, task.terrain), np.asarray(dynamics.make_state(
                        (0.0, 0.0, z0))), duration)


def hover(params: DashParams, duration: float = 8.0) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = mpc.position_hold([0.0, 0.0, CRUISE_HEIGHT], mpc.rest_energy(params,
                                                                       CRUISE_HEIGHT))
    task = _task(params, ref)
    return Scenario("hover", f"take off and hover at {CRUISE_HEIGHT} m, position hold",
                    task, sim.plant(params, task.terrain),
                    np.asarray(dynamics.make_state((0.0, 0.0, z0))), duration)


def fly(params: DashParams, duration: float = 8.0, speed: float = 0.5) -> Scenario:
    ref = mpc.velocity_command([0.0, 0.0, CRUISE_HEIGHT], [speed, 0.0, 0.0], 60.0,
                               mpc.rest_energy(params, CRUISE_HEIGHT, speed))
    task = _task(params, ref)
    return Scenario("fly", f"flight at {speed} m/s, {CRUISE_HEIGHT} m up", task,
                    sim.plant(params, task.terrain),
                    np.asarray(dynamics.make_state((0.0, 0.0, CRUISE_HEIGHT))), duration)


def traverse(params: DashParams, duration: float = 14.0, speed: float = 0.3,
             obstacle_x: float = 2.0, box_height: float = 0.3,
             keep_out: float = 0.6) -> Scenario:
    """Hop at `speed` along x past a box (0.4 x 0.6 x box_height m) centred at
    obstacle_x; the keep-out sphere (radius `keep_out`) sits on the box top's centre."""
    z0 = float(dynamics.standing_height(params))
    energy = mpc.hop_energy(params, HOP_APEX) + 0.5 * params.total_mass * speed**2
    ref = mpc.velocity_command([0.0, 0.0, z0 + HOP_APEX / 2], [speed, 0.0, 0.0], 60.0,
                               energy)
    half = (0.2, 0.3, box_height / 2)
    ground = terrain.with_boxes([((obstacle_x, 0.0, box_height / 2), half)])
    task = _task(params, ref, [((obstacle_x, 0.0, box_height), keep_out)], ground)
    return Scenario("traverse", f"{speed} m/s past a {box_height} m box at x = "
                    f"{obstacle_x} m (keep-out {keep_out} m)", task,
                    sim.plant(params, ground), np.asarray(dynamics.make_state(
                        (0.0, 0.0, z0))), duration, obstacle_x)


SCENARIOS = {"hop": hop, "hover": hover, "fly": fly, "traverse": traverse}


def phases_around(result: sim.SimResult, scenario: Scenario, min_flight: float = 0.05):
    """Hops before / after the keep-out zone and the longest flight [s] over it."""
    touchdowns = sim.contact_phases(result.mode, result.plant_dt, min_flight)
    obs = result.obstacles[0]
    x_td = result.X[touchdowns, 0] if touchdowns.size else np.zeros(0)
    before = int(np.sum(x_td < obs[0] - obs[3]))
    after = int(np.sum(x_td > obs[0] + obs[3]))
    over = np.abs(result.X[:, 0] - obs[0]) < obs[3]
    on_box = over & (result.mode > 0)
    return {"hops_before": before, "hops_after": after,
            "flight_over_obstacle_s": float(np.sum(over & (result.mode == 0))
                                            * result.plant_dt),
            "contacts_near_obstacle": int(np.sum(on_box))}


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
                                             and s["contacts_near_obstacle"] == 0),
                ">= 3 hops before": (s["hops_before"], s["hops_before"] >= 3),
                ">= 3 hops after": (s["hops_after"], s["hops_after"] >= 3)}
    raise ValueError(f"unknown scenario {name!r}")


__all__ = ["Scenario", "SCENARIOS", "hop", "hover", "fly", "traverse", "check",
           "phases_around", "HOP_APEX", "CRUISE_HEIGHT"]
