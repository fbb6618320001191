"""The paper's experiments as closed-loop scenarios (paper, Sec. VI).

Every scenario uses the same controller (`mpc.Controller`, `task.Weights.default()`); only
the reference, the obstacles and the terrain differ:

- hop: position hold near the standing height with the energy target of a 10 cm hop;
- hover: position hold 1.5 m up (energy target: at rest there), from standing;
- fly: a 0.5 m/s velocity reference at 1.5 m, from hover;
- traverse: a 0.3 m/s velocity command at hopping height across a strip the robot may
  not land on: a keep-out zone buried under it forbids every foothold on and next to
  it, so the robot has to fly over it. No schedule says when; the plan decides.

`check(name, summary)` evaluates the acceptance criteria of a scenario and returns
{criterion: (value, passed)}; every scenario's include "no crash".
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dash_jax import dynamics, metrics, plants, sim, state, terrain
from dash_jax import task as task_lib
from dash_jax.params import DashParams

HOP_APEX = 0.10  # [m] energy target of hopping: a 10 cm hop
OBSTACLE_SLOTS = 2  # keep-out slots of every scenario's task (one shape, one compile)
CRUISE_HEIGHT = 1.5  # [m] base height of hover and flight
DURATIONS = {"hop": 10.0, "hover": 8.0, "fly": 8.0, "traverse": 14.0}  # [s] defaults
# the default traverse: command [m/s], strip centre [m] and length [m]
TRAVERSE_DEFAULTS = {"speed": 0.3, "obstacle_x": 2.0, "strip_length": 0.3}
TRAVERSE_ACCEL = 0.4  # [m/s^2] the traverse reference's speed-up from rest (`traverse`)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A task for the controller, the plant it runs on, the start state and duration."""

    name: str
    description: str
    task: task_lib.Task
    plant: plants.Plant
    x0: np.ndarray
    duration: float
    obstacle_x: float | None = None  # box centre [m] (traverse)


def _start(position, velocity):
    """The start state: upright at `position` [m], base velocity `velocity` [m/s]."""
    return np.asarray(state.make_state(position, velocity=velocity))


def _task(params, reference, spheres=(), ground=None):
    ground = terrain.flat() if ground is None else ground
    return task_lib.Task(reference, task_lib.obstacles(spheres, OBSTACLE_SLOTS), ground,
                         task_lib.Weights.default(), params)


def hop(params: DashParams, duration: float = DURATIONS["hop"],
        start_velocity=(0.0, 0.0, 0.0)) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = task_lib.position_hold([0.0, 0.0, z0 + HOP_APEX / 2],
                                 task_lib.hop_energy(params, HOP_APEX))
    task = _task(params, ref)
    return Scenario("hop", "in-place hopping, position hold", task,
                    plants.plant(params, task.terrain), _start((0.0, 0.0, z0), start_velocity),
                    duration)


def hover(params: DashParams, duration: float = DURATIONS["hover"],
          start_velocity=(0.0, 0.0, 0.0)) -> Scenario:
    z0 = float(dynamics.standing_height(params))
    ref = task_lib.position_hold([0.0, 0.0, CRUISE_HEIGHT], task_lib.rest_energy(params,
                                                                       CRUISE_HEIGHT))
    task = _task(params, ref)
    return Scenario("hover", f"take off and hover at {CRUISE_HEIGHT} m, position hold",
                    task, plants.plant(params, task.terrain),
                    _start((0.0, 0.0, z0), start_velocity), duration)


def fly(params: DashParams, duration: float = DURATIONS["fly"], speed: float = 0.5,
        start_velocity=(0.0, 0.0, 0.0)) -> Scenario:
    ref = task_lib.velocity_command([0.0, 0.0, CRUISE_HEIGHT], [speed, 0.0, 0.0], 60.0,
                               task_lib.rest_energy(params, CRUISE_HEIGHT, speed))
    task = _task(params, ref)
    return Scenario("fly", f"flight at {speed} m/s, {CRUISE_HEIGHT} m up", task,
                    plants.plant(params, task.terrain),
                    _start((0.0, 0.0, CRUISE_HEIGHT), start_velocity), duration)


def traverse(params: DashParams, duration: float = DURATIONS["traverse"],
             speed: float = TRAVERSE_DEFAULTS["speed"],
             obstacle_x: float = TRAVERSE_DEFAULTS["obstacle_x"],
             strip_length: float = TRAVERSE_DEFAULTS["strip_length"], strip_width: float = 2.4,
             strip_height: float = 0.05, start_velocity=(0.0, 0.0, 0.0),
             accel: float | None = None) -> Scenario:
    """Hop at `speed` along x across a strip the robot may not land on (a low platform
    `strip_length` x `strip_width` x `strip_height` m centred at x = obstacle_x), too
    wide to hop around: the robot must fly over it.

    The keep-out is one rounded box buried under the strip (`strip_zone`): it caps the
    strip with a low ridge (0.1 m above the ground), so no foothold on or next to the
    strip is allowed while the body may pass just above its hopping apex. A zone on the
    strip itself would have to reach far above it to cover its ends, and a plan facing
    such a hill hops along its side or around it instead of over it.

    The reference speeds up from rest at `accel` [m/s^2] (default `TRAVERSE_ACCEL`;
    0: a step to `speed` at t = 0; `task.velocity_command`). Why a ramp: a hopping
    robot changes its speed at touchdowns, and against a step to a fast command the
    plans fly to catch up with a reference that runs 0.1 to 0.37 m ahead (a replay of
    Monte Carlo seed 18, 0.47 m/s: flights of 1.8 and 2.4 s before the third touchdown
    at 5 s; `python benchmarks/start_costs.py --scenario traverse --seed 18`), and
    too few hops before the strip is the check fast commands fail most (81 of the 200
    fastest of 1000 trials,
    `benchmarks/results/montecarlo_factors_lcp_s29def_traverse1000_gpu.json`).
    With 0.4 m/s^2, on this 2-core CPU, successes / crashes
    (`benchmarks/results/montecarlo_factors_lcp_s30acc{0,04,04csc}_travfast48_cpu.json`,
    `..._s30acc04_traverse48_cpu.json`; `python benchmarks/montecarlo_factors.py
    --scenarios traverse --arms all --traverse-accel 0.4 --seeds ...`):
    the first 48 seeds commanded above 0.38 m/s 33 / 2 against 20 / 1 (17 succeed with
    it alone, 4 without it alone, p = 0.007; too few hops before 3 against 26), with the
    minimum-thrust start as well (`MPCConfig` cold_starts (1.0, 0.0), clearance 0.08)
    35 / 3; seeds 0 to 47 36 / 2 against 32 / 0 (p = 0.45; both crashes robots with
    0.92 of their model's thrust-to-weight, pushed). But the ideal-loop traverse with it
    crossed and then flew to the end (9 hops before, 0 after; with the minimum-thrust
    start 4 and 10, every check passed). At 1000 trials (seeds 0 to 999, one NVIDIA
    H100) it was 784 / 40 against 699 / 31 for the step (p = 2e-7 on successes), and
    with the minimum-thrust start 789 / 31 (crashes 23 / 23 seed by seed against the
    step;
    `benchmarks/results/montecarlo_factors_lcp_s31{acc04,acc04csc,def}_traverse1000_gpu.json`):
    0.4 is the default, together with that start (`MPCConfig.cold_starts`).
    """
    z0 = float(dynamics.standing_height(params))
    energy = task_lib.hop_energy(params, HOP_APEX) + 0.5 * params.total_mass * speed**2
    ref = task_lib.velocity_command([0.0, 0.0, z0 + HOP_APEX / 2], [speed, 0.0, 0.0], 60.0,
                                    energy, accel=TRAVERSE_ACCEL if accel is None else accel)
    half = (strip_length / 2, strip_width / 2, strip_height / 2)
    ground = terrain.with_boxes([((obstacle_x, 0.0, strip_height / 2), half)])
    task = _task(params, ref, [strip_zone(obstacle_x, strip_length, strip_width)], ground)
    return Scenario("traverse", f"{speed} m/s across a {strip_length} x {strip_width} m "
                    f"strip at x = {obstacle_x} m that may not be landed on", task,
                    plants.plant(params, ground), _start((0.0, 0.0, z0), start_velocity),
                    duration, obstacle_x)


STRIP_DEPTH = 0.6  # [m] the strip's keep-out box lies this far below the ground
STRIP_RADIUS = 0.7  # [m] ... and keeps out everything within this distance of it
STRIP_END = 0.15  # [m] the box ends this far inside each end of the strip
# [m] the strip's keep-out reaches this far beyond the strip at ground level
STRIP_REACH = float(np.sqrt(STRIP_RADIUS**2 - STRIP_DEPTH**2) - STRIP_END)
HOPS_AFTER_TIME = 3.0  # [s] after the strip: time for TRAVERSE_HOPS hops (0.6 s each)
# [s] of hopping before the keep-out in the default traverse (0.3 m/s, strip at x = 2 m)
TRAVERSE_LEAD = ((TRAVERSE_DEFAULTS["obstacle_x"] - STRIP_REACH
                  - TRAVERSE_DEFAULTS["strip_length"] / 2) / TRAVERSE_DEFAULTS["speed"])


def traverse_layout(speed: float | None = None, strip_length: float | None = None,
                    lead: float = TRAVERSE_LEAD) -> tuple[float, float]:
    """(obstacle_x [m], duration [s]) of a traverse at `speed` [m/s]: the strip's centre
    where its keep-out begins after `lead` [s] of hopping at that speed, and a run long
    enough to cross the strip and its keep-out at that speed and then hop for
    `HOPS_AFTER_TIME`, or for three of the speed check's windows (`SPEED_WINDOW`, every
    0.5 s) once the body is `SPEED_MARGIN` past the strip, whichever is longer; at least
    `DURATIONS["traverse"]`. The default traverse's layout at its 0.3 m/s (the strip at
    2 m, 14 s) keeps its lead at every speed, so a slow command still reaches the strip
    early and hops after it (at 0.15 m/s the strip at 2 m was reached only at the end of
    the 14 s). At slow speeds the lead leaves no whole window before the strip (0.15
    m/s: the body is within SPEED_MARGIN of it from 3.5 s), so the windows are after it.
    speed, strip_length: None for the default traverse's (`TRAVERSE_DEFAULTS`)."""
    speed = TRAVERSE_DEFAULTS["speed"] if speed is None else speed
    if strip_length is None:
        strip_length = TRAVERSE_DEFAULTS["strip_length"]
    if not (np.isfinite(speed) and speed > 0):
        raise ValueError(f"traverse_layout: speed must be > 0 m/s, got {speed!r}")
    x = speed * lead + STRIP_REACH + strip_length / 2
    cross = (strip_length + 2 * STRIP_REACH) / speed
    after = max(HOPS_AFTER_TIME, (SPEED_MARGIN - STRIP_REACH) / speed + SPEED_WINDOW + 1.0)
    return float(x), float(max(DURATIONS["traverse"], np.ceil(lead + cross + after)))


def strip_zone(x: float, length: float, width: float, depth: float = STRIP_DEPTH,
               radius: float = STRIP_RADIUS):
    """The keep-out of a no-landing strip `length` x `width` [m] centred at x on the
    ground: one rounded box (`task.obstacles` zone), a rectangle `depth` below the
    ground spanning the strip's width and its length less `STRIP_END` at each end,
    inflated by `radius`. Above the ground it is a low flat-topped ridge,
    radius - depth = 0.1 m high, whose footprint reaches sqrt(radius^2 - depth^2) =
    0.36 m beyond the rectangle: every foothold on the strip and within 5 cm of it is
    inside (a test checks), while the body may pass just above its hopping apex. For
    any length and width it is one slot."""
    if not (length > 0 and width > 0 and radius > depth > 0):
        raise ValueError(f"strip_zone: need length, width > 0 and radius > depth > 0, got "
                         f"{length}, {width}, {radius}, {depth}")
    half = (max(length / 2 - STRIP_END, 0.0), width / 2, 0.0)
    return ((x, 0.0, -depth), radius, half)


SCENARIOS = {"hop": hop, "hover": hover, "fly": fly, "traverse": traverse}


def phases_around(result: sim.SimResult, scenario: Scenario,
                  min_flight: float = metrics.MIN_FLIGHT):
    """`metrics.passage` of a traverse run over its strip."""
    return metrics.passage(result.X, result.mode, result.plant_dt, scenario.task.terrain,
                           min_flight)


def evaluate(name: str, result: sim.SimResult, scenario: Scenario,
             push_times=None) -> dict:
    """`metrics.summarize` of a run of scenario `name`, with the strip passage for
    traverse, the re-centring error (`metrics.settle_error`: the horizontal error from
    `RECENTRE_TIME` after the start and after the last push on) and the acceptance checks
    under "checks": {criterion: {"value", "passed"}}. push_times [s]: the pushes the
    run's plant gave (default: those of the scenario's plant; infinite entries are the
    plant's padding)."""
    summary = metrics.summarize(result)
    pushes = scenario.plant.push_times if push_times is None else push_times
    summary.update(recentre(result, pushes))
    summary["hop_gap_after_push_s"] = hop_gap_after_push(result, pushes)
    if name == "traverse":
        summary.update(phases_around(result, scenario))
        summary.update(metrics.speed_windows(result, scenario.task.terrain,
                                             SPEED_MARGIN, SPEED_WINDOW))
    summary["checks"] = {k: {"value": v, "passed": ok}
                         for k, (v, ok) in check(name, summary).items()}
    return summary


def last_push(push_times, start: float) -> float:
    """[s] The latest of start and the finite entries of push_times (infinite entries
    are the plant's padding)."""
    times = np.asarray(push_times, float).reshape(-1)
    return max([start] + [float(v) for v in times if np.isfinite(v)])


def recentre(result: sim.SimResult, push_times=()) -> dict:
    """{"recentre_from_s", "recentre_error_m", "recovered_velocity_rms_mps"}: the
    horizontal error from the reference (`metrics.settle_error`) from `RECENTRE_TIME`
    after the start and after the last of push_times [s] (infinite entries ignored) on,
    and the RMS velocity error (`metrics.velocity_rms`) over the run's second half from
    that time on: the steady velocity error once a push has had the time hopping in
    place gets to re-centre (a 0.5 m/s push late in a flight is a transient, not a
    steady error; `summarize`'s "steady_velocity_rms_mps" keeps the whole second half)."""
    since = last_push(push_times, 0.0) + RECENTRE_TIME
    steady = max(since, 0.5 * float(np.asarray(result.t)[-1]))
    return {"recentre_from_s": since,
            "recentre_error_m": metrics.settle_error(result, since),
            "recovered_velocity_rms_mps": metrics.velocity_rms(result, steady)}


def hop_gap_after_push(result: sim.SimResult, push_times=()) -> float:
    """[s] The longest time without a touchdown (`metrics.contact_phases`) from the last
    of push_times (infinite entries and those at or after the run's end, pushes the
    plant never applied, ignored; none: the start) to the end of the run:
    the robustness issue's "hopping resumes within 2 s after a disturbance", measured
    directly. A robot that hovers from the push to the end scores the time from its
    last touchdown (or the push) to the end; one that hops on at 0.6 s per hop, 0.6.
    Reported, not a check: hop's acceptance check is the rate (`HOP_RATE`) over the
    whole run, which a flight of about 2 s after a hard push already fails."""
    t = np.asarray(result.t, float)
    reached = [v for v in np.asarray(push_times, float).reshape(-1) if v < t[-1]]
    since = last_push(reached, float(t[0]))
    touchdowns = t[metrics.contact_phases(result.mode, result.plant_dt)]
    marks = np.concatenate([[since], touchdowns[touchdowns > since], [t[-1]]])
    return float(np.max(np.diff(marks)))


HOP_RATE = 1.5  # [hops/s] hopping in place: 15 hops in 10 s (about 0.6 s per hop)
# hopping in place re-centres: within RECENTRE_RADIUS of the hold position from
# RECENTRE_TIME after the start and after a push on (the robustness issue's criterion)
RECENTRE_TIME = 3.0  # [s]
RECENTRE_RADIUS = 0.1  # [m]
TRAVERSE_HOPS = 3  # hops before and after the strip
# traverse holds its speed away from the strip: the mean forward speed over every
# SPEED_WINDOW with the body more than SPEED_MARGIN outside the strip's footprint (its
# keep-out reaches 0.36 m beyond it) within SPEED_TOLERANCE of the command
SPEED_MARGIN = 0.5  # [m]
SPEED_WINDOW = 2.0  # [s]
SPEED_TOLERANCE = 0.1  # [m/s]


def check(name: str, summary: dict) -> dict:
    """Acceptance criteria of a scenario: {criterion: (value, passed)}. Every scenario
    must not crash (`metrics.crash`); counts scale with the run's duration."""
    s = summary
    out = {"no crash": (s["crash_time_s"] if s["crashed"] else 0.0, not s["crashed"])}
    tilt = s["max_tilt_deg"] if s["max_tilt_deg"] is not None else float("inf")
    if name == "hop":
        rate = s["hops_per_s"]
        out.update({f">= {HOP_RATE} hops/s": (rate, rate >= HOP_RATE),
                    "tilt < 20 deg": (tilt, tilt < 20.0),
                    f"within {RECENTRE_RADIUS} m {RECENTRE_TIME:g} s after a push": (
                        s["recentre_error_m"], s["recentre_error_m"] < RECENTRE_RADIUS)})
    elif name == "hover":
        e = s["steady_position_error_m"]
        out["steady position error < 2 cm"] = (e, e < 0.02)
    elif name == "fly":
        e = s["recovered_velocity_rms_mps"]
        out[f"velocity RMS error < 0.05 m/s from {RECENTRE_TIME:g} s after a push"] = (
            e, e < 0.05)
    elif name == "traverse":
        out.update({"no keep-out violation": (s["keep_out_violation_m"],
                                              s["keep_out_violation_m"] <= 0.0),
                    "flight over the obstacle": (s["flight_over_obstacle_s"],
                                                 s["flight_over_obstacle_s"] > 0.0
                                                 and s["contacts_over_obstacle"] == 0),
                    f">= {TRAVERSE_HOPS} hops before": (s["hops_before"],
                                                        s["hops_before"] >= TRAVERSE_HOPS),
                    f">= {TRAVERSE_HOPS} hops after": (s["hops_after"],
                                                       s["hops_after"] >= TRAVERSE_HOPS),
                    f"speed within {SPEED_TOLERANCE} m/s over {SPEED_WINDOW:g} s windows": (
                        s["speed_window_error_mps"],
                        s["speed_window_error_mps"] <= SPEED_TOLERANCE)})
    else:
        raise ValueError(f"unknown scenario {name!r}")
    return {k: (float(v), bool(ok)) for k, (v, ok) in out.items()}


__all__ = ["Scenario", "SCENARIOS", "hop", "hover", "fly", "traverse", "check", "evaluate",
           "phases_around", "strip_zone", "STRIP_DEPTH", "STRIP_RADIUS", "STRIP_END",
           "STRIP_REACH", "HOPS_AFTER_TIME", "TRAVERSE_LEAD", "TRAVERSE_DEFAULTS",
           "traverse_layout",
           "HOP_APEX", "HOP_RATE", "TRAVERSE_HOPS", "RECENTRE_TIME", "RECENTRE_RADIUS",
           "recentre", "SPEED_MARGIN", "SPEED_TOLERANCE", "SPEED_WINDOW",
           "OBSTACLE_SLOTS", "CRUISE_HEIGHT", "DURATIONS"]
