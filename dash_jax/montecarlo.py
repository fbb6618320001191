"""Monte Carlo of the closed loop: randomized trials of a scenario, batched and sharded.

Each trial draws, from its own seed (`Trial.seed`, so any trial can be replayed alone):
- plant errors (`Distributions`): mass and inertia scale, spring stiffness and damping
  scale, friction, thrust coefficients (c1, c2) and vane effectiveness (c4) scale;
- loop conditions (`sim.Conditions`): actuation latency, state delay, sensor noise up to
  motion-capture and IMU grade (each channel a uniform fraction of `noise_max`), rotor
  time constant;
- the start: a velocity of up to `start_speed` in a uniformly random direction and a
  tilt of up to `start_tilt` about a random horizontal axis;
- one horizontal push of up to `push_speed` at a uniform time in `push_window`;
- for moving scenarios (fly, traverse) the commanded speed, and for traverse the strip's
  length and position: its keep-out begins after `traverse_lead` seconds of hopping at
  the commanded speed, so every trial can reach it, and the traverse trials last
  `traverse_duration(dist)`, long enough to cross the longest strip at the slowest
  speed and hop `scenarios.TRAVERSE_HOPS` times after it.
The controller keeps the nominal parameters (`DashParams.default()`) unless `run` is
given others (`params`, an identified model, say), and the draws perturb the nominal
robot unless `run` is given another (`plant_params`).

A batch of trials is one jitted, vmapped program (`sim.make_run`); its leading axis is
sharded over every local device with `jax.sharding`, or over the `devices` given to
`run` (one code path for one CPU, one GPU or several GPUs; benchmarks/montecarlo_scaling.py
measures 1, 2, 4 and 8). The mesh holds only this process's devices, so processes on
several hosts share no work: each runs all the trials it is asked for, the same ones on
every host unless each gets its own seeds (host i: `seed` + i * `trials`), and their
reports are pooled by hand (no `jax.distributed.initialize()` needed). On a CPU trials
run in batches of 4 by default: a batch of 25 stalled XLA's CPU thread pool (both
intra-op threads waiting inside the vmapped LU solves, no progress for minutes), while
batches of 3 and 4 ran. A plant that steps on the host (MuJoCo C) runs its trials one
after another instead, with one compiled controller tick. Each trial's traces become a
`sim.SimResult`; success means every acceptance check of the scenario
(`scenarios.check`, "no crash" included) passes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import mpc, plants, quat, scenarios, sim, state
from dash_jax.params import DashParams

MOVING = ("fly", "traverse")


@dataclasses.dataclass(frozen=True)
class Distributions:
    """Ranges the trials draw from, uniform unless said (low, high). Scales multiply the
    nominal value. noise_max: (position [m], attitude [rad], velocity [m/s], body rate
    [rad/s], leg [m]): motion capture (1 mm, 0.5 deg, 2 cm/s) and a MEMS IMU's rate noise
    (0.02 rad/s) with a 2 mm leg sensor."""

    mass_scale: tuple = (0.9, 1.1)
    inertia_scale: tuple = (0.9, 1.1)
    spring_scale: tuple = (0.8, 1.2)
    damping_scale: tuple = (0.5, 1.5)
    friction: tuple = (0.4, 1.2)
    thrust_scale: tuple = (0.9, 1.1)
    vane_scale: tuple = (0.85, 1.15)
    latency: tuple = (0.0, 0.015)  # [s]
    state_delay: tuple = (0.0, 0.04)  # [s]
    noise_max: tuple = (1e-3, np.radians(0.5), 0.02, 0.02, 2e-3)
    motor_time_constant: tuple = (0.02, 0.04)  # [s], around sim.MOTOR_TIME_CONSTANT
    start_speed: float = 0.3  # [m/s]
    start_tilt: float = np.radians(5.0)  # [rad]
    push_speed: float = 0.5  # [m/s]
    push_window: tuple = (1.0, 0.6)  # [s] from 1 s to 60 % of the run
    speed: tuple = (0.1, 0.5)  # [m/s] command of fly and traverse
    traverse_lead: tuple = (2.5, 4.0)  # [s] of hopping before the strip's keep-out
    strip_length: tuple = (0.2, 1.0)  # [m] traverse strip length

    @staticmethod
    def nominal() -> Distributions:
        """No randomness: every trial is the nominal scenario in the ideal loop (the
        traverse strip 0.3 m long, its keep-out reached after 5.2 s at 0.3 m/s)."""
        one, zero = (1.0, 1.0), (0.0, 0.0)
        mu = float(DashParams.default().friction)
        return Distributions(
            mass_scale=one, inertia_scale=one, spring_scale=one, damping_scale=one,
            friction=(mu, mu), thrust_scale=one, vane_scale=one, latency=zero,
            state_delay=zero, noise_max=(0.0,) * 5, motor_time_constant=zero,
            start_speed=0.0, start_tilt=0.0, push_speed=0.0, speed=(0.3, 0.3),
            traverse_lead=(5.2, 5.2), strip_length=(0.3, 0.3))


# the factor groups of `factor_arms`: the Distributions fields each one draws
FACTOR_GROUPS = {
    "model": ("mass_scale", "inertia_scale", "spring_scale", "damping_scale", "friction",
              "thrust_scale", "vane_scale"),
    "timing": ("latency", "state_delay", "motor_time_constant"),
    "noise": ("noise_max",),
    "start": ("start_speed", "start_tilt"),
    "push": ("push_speed",),
    "command": ("speed", "traverse_lead", "strip_length"),
}


def factor_arms(dist: Distributions | None = None) -> dict[str, Distributions]:
    """Distributions that isolate each factor group of `dist` (default `Distributions()`):
    "mean" draws nothing but runs the real loop's known means (the middle of `dist`'s
    latency and rotor time constant, which the harness's controller and inner loop
    assume); each of `FACTOR_GROUPS` draws its own fields from `dist` on top of "mean";
    "all" is `dist`. Run every arm with one controller (`harness_controller(dist)`) and
    one duration (`default_duration(name, dist)`), so an arm's failures are its group's."""
    dist = dist or Distributions()
    mid = lambda r: (0.5 * (r[0] + r[1]),) * 2  # noqa: E731
    mean = dataclasses.replace(Distributions.nominal(), latency=mid(dist.latency),
                               motor_time_constant=mid(dist.motor_time_constant))
    arms = {"mean": mean}
    for group, fields in FACTOR_GROUPS.items():
        arms[group] = dataclasses.replace(mean, **{f: getattr(dist, f) for f in fields})
    arms["all"] = dist
    return arms


STRIP_REACH = scenarios.STRIP_REACH  # [m] the keep-out's reach beyond the strip
HOPS_AFTER_TIME = scenarios.HOPS_AFTER_TIME  # [s] of hopping after the strip


def loop_config(**overrides) -> sim.SimConfig:
    """The `sim.SimConfig` of the harness's real loop: the robot's software as it would
    run there, with the inner loop's rotor-lag compensation on (`rotor_lead` =
    `sim.MOTOR_TIME_CONSTANT`, the documented rotor time constant; the trials draw the
    plant's own) and the flight controller's attitude filter (`attitude_filter` =
    `sim.ATTITUDE_FILTER`: the attitude loop and the MPC read its estimate, as the
    robot's software reads PX4's). `overrides` replace fields (plant_kind, rotor_lead=0
    for the loop without it, attitude_filter=0 for the measured attitude)."""
    return sim.SimConfig(**{"rotor_lead": sim.MOTOR_TIME_CONSTANT,
                            "attitude_filter": sim.ATTITUDE_FILTER, **overrides})


def harness_controller(dist: Distributions | None = None, **overrides) -> mpc.Controller:
    """The harness's controller: `MPCConfig()` with the latency estimate of its delay
    compensation at the middle of the latencies the trials draw (`dist.latency`, 7.5 ms
    by default), which the robot's software would have measured. `overrides` replace
    MPCConfig fields."""
    dist = dist or Distributions()
    latency = 0.5 * (dist.latency[0] + dist.latency[1])
    return mpc.Controller(mpc.MPCConfig(**{"actuation_latency": latency, **overrides}))


def traverse_duration(dist: Distributions) -> float:
    """[s] of a traverse trial: the longest lead, the longest strip and its keep-out
    crossed at the slowest speed, then `HOPS_AFTER_TIME`."""
    cross = (dist.strip_length[1] + 2 * STRIP_REACH) / dist.speed[0]
    return float(np.ceil(dist.traverse_lead[1] + cross + HOPS_AFTER_TIME))


def default_duration(name: str, dist: Distributions) -> float:
    """[s] of a trial: the scenario's default, `traverse_duration` for traverse."""
    return traverse_duration(dist) if name == "traverse" else scenarios.DURATIONS[name]


@dataclasses.dataclass(frozen=True)
class Trial:
    """One trial: its seed and the factors drawn from it (JSON-ready)."""

    seed: int
    factors: dict


def draw(seed: int, scenario: str, duration: float, dist: Distributions) -> Trial:
    """The factors of the trial with this seed (host side, numpy)."""
    rng = np.random.default_rng(seed)

    def u(r):
        return float(rng.uniform(*r))

    f = {name: u(getattr(dist, name)) for name in (
        "mass_scale", "inertia_scale", "spring_scale", "damping_scale", "friction",
        "thrust_scale", "vane_scale", "latency", "state_delay", "motor_time_constant")}
    f["noise"] = [float(rng.uniform()) * m for m in dist.noise_max]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    f["start_velocity"] = (direction * rng.uniform(0.0, dist.start_speed)).tolist()
    f["start_tilt"] = u((0.0, dist.start_tilt))
    f["start_tilt_axis"] = float(rng.uniform(0.0, 2 * np.pi))
    angle = rng.uniform(0.0, 2 * np.pi)
    speed = rng.uniform(0.0, dist.push_speed)
    f["push_time"] = u((dist.push_window[0], max(dist.push_window[0],
                                                 dist.push_window[1] * duration)))
    f["push_velocity"] = [float(speed * np.cos(angle)), float(speed * np.sin(angle)), 0.0]
    if scenario in MOVING:
        f["speed"] = u(dist.speed)
    if scenario == "traverse":
        f["strip_length"] = u(dist.strip_length)
        f["traverse_lead"] = u(dist.traverse_lead)
        f["obstacle_x"] = scenarios.traverse_layout(f["speed"], f["strip_length"],
                                                    f["traverse_lead"])[0]
    return Trial(int(seed), f)


def build(trial: Trial, scenario: str, duration: float, params: DashParams, dtype=float,
          plant_params: DashParams | None = None, weights=None):
    """(Scenario, Plant, Conditions, x0) of a trial: the task keeps `params` (the
    controller's model), the plant gets the drawn errors on top of `plant_params`
    (default `params`: a robot that differs from its model by the draws alone).
    weights: the task's cost weights (`task.Weights`; default the scenario's)."""
    f = trial.factors
    kwargs = {"duration": duration}
    kwargs.update({k: f[k] for k in ("speed", "obstacle_x", "strip_length") if k in f})
    sc = scenarios.SCENARIOS[scenario](params, **kwargs)
    if weights is not None:
        sc = dataclasses.replace(sc, task=dataclasses.replace(sc.task, weights=weights))
    m, i = f["mass_scale"], f["inertia_scale"]
    params = params if plant_params is None else plant_params
    plant_params = dataclasses.replace(
        params, body_mass=params.body_mass * m, leg_mass=params.leg_mass * m,
        body_inertia=np.asarray(params.body_inertia) * m * i,
        leg_inertia=np.asarray(params.leg_inertia) * m * i,
        spring_stiffness=params.spring_stiffness * f["spring_scale"],
        spring_damping=params.spring_damping * f["damping_scale"],
        friction=f["friction"], c1=params.c1 * f["thrust_scale"],
        c2=params.c2 * f["thrust_scale"], c4=params.c4 * f["vane_scale"]).validate()
    pl = plants.plant(plant_params, sc.plant.terrain,
                      [(f["push_time"], tuple(f["push_velocity"]))])
    axis = np.array([np.cos(f["start_tilt_axis"]), np.sin(f["start_tilt_axis"]), 0.0])
    x0 = np.asarray(state.replace(
        jnp.asarray(sc.x0), quaternion=quat.from_axis_angle(jnp.asarray(axis),
                                                            f["start_tilt"]),
        velocity=jnp.asarray(f["start_velocity"])), dtype)
    cond = sim.Conditions(np.asarray(f["latency"], dtype), np.asarray(f["state_delay"], dtype),
                          np.asarray(f["noise"], dtype),
                          np.asarray(f["motor_time_constant"], dtype),
                          np.asarray(sim.SERVO_RATE, dtype))
    return sc, pl, cond, x0


def _stack(trees):
    return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *trees)


def wilson(successes: int, n: int, z: float = 1.96):
    """95 % Wilson score interval (low, high) of a rate."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired(a: dict, b: dict) -> dict:
    """Two reports of the same seeds (two controllers or models) compared trial by trial,
    for "success" and "crashed": how many seeds both, only a, only b and neither had,
    and the two-sided exact sign test over the discordant seeds (McNemar's exact test:
    the chance of a split at least this uneven if a and b were equally good). Raises
    ValueError unless both hold the same seeds."""
    rows_a = {r["seed"]: r for r in a["results"]}
    rows_b = {r["seed"]: r for r in b["results"]}
    if sorted(rows_a) != sorted(rows_b):
        raise ValueError("paired reports must hold the same seeds")
    out = {"trials": len(rows_a)}
    for key in ("success", "crashed"):
        pairs = [(bool(rows_a[s][key]), bool(rows_b[s][key])) for s in rows_a]
        only_a = sum(x and not y for x, y in pairs)
        only_b = sum(y and not x for x, y in pairs)
        n, k = only_a + only_b, min(only_a, only_b)
        tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n if n else 1.0
        out[key] = {"both": sum(x and y for x, y in pairs), "only_a": only_a,
                    "only_b": only_b, "neither": sum(not (x or y) for x, y in pairs),
                    "sign_test_p": min(1.0, 2.0 * tail)}
    return out


class Runner:
    """Compiled batch runner of one scenario length and configuration (static), reused
    across batches of the same size."""

    def __init__(self, controller: mpc.Controller, config: sim.SimConfig, ticks: int,
                 devices=None):
        """devices: the jax devices a batch is sharded over (default every local one)."""
        self.devices = tuple(jax.local_devices() if devices is None else devices)
        if not self.devices:
            raise ValueError(f"devices must name at least one device, got {devices!r}")
        if not config.plant_kind.jittable:
            raise ValueError("a batch needs a jittable plant (lcp or mjx); `run` steps "
                             "MuJoCo (C) trials one by one")
        self.controller, self.config, self.ticks = controller, config, ticks
        run = sim.make_run(controller, config, ticks)

        def one(pl, task, cond, x0, key):
            carry = sim.initial_carry(controller, config, task, pl, x0, key)
            return run(pl, task, cond, carry)[1]

        self._batched = jax.jit(jax.vmap(one))

    def __call__(self, pl, task, cond, x0, keys):
        """TickLog [B, ticks, ...] of a batch of trials (stacked pytrees, leading axis B),
        the batch sharded over `self.devices` (B padded to a multiple of them)."""
        return self.fetch(self.dispatch(pl, task, cond, x0, keys))

    def dispatch(self, pl, task, cond, x0, keys):
        """Start a batch (as `__call__`) and return at once: (logs on the devices, B).
        The host can build the next batch while the devices run this one."""
        devices = self.devices
        b = keys.shape[0]
        pad = (-b) % len(devices)
        args = (pl, task, cond, x0, keys)
        if pad:
            args = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], pad, 0)]),
                                args)
        mesh = jax.sharding.Mesh(np.asarray(devices), ("trials",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("trials"))
        return self._batched(*jax.device_put(args, sharding)), b

    @staticmethod
    def fetch(started):
        """The host TickLog [B, ...] of a `dispatch`ed batch (waits for it)."""
        logs, b = started
        return jax.tree.map(lambda a: a[:b], jax.device_get(logs))


def evaluate(name: str, trial: Trial, sc, result: sim.SimResult) -> dict:
    """Summary, checks and outcome of one trial's run (`scenarios.evaluate`, with the
    trial's push)."""
    summary = scenarios.evaluate(name, result, sc, [trial.factors["push_time"]])
    failed = [k for k, c in summary["checks"].items() if not c["passed"]]
    return {"seed": trial.seed, "success": not failed, "crashed": summary["crashed"],
            "crash_reason": summary["crash_reason"], "failed_checks": failed,
            "factors": trial.factors,
            "metrics": {**{k: summary[k] for k in (
                "hops_per_s", "max_tilt_deg", "max_yaw_rate_radps", "horizontal_drift_m",
                "recentre_error_m", "hop_gap_after_push_s",
                "steady_position_error_m", "steady_velocity_rms_mps",
                "recovered_velocity_rms_mps",
                "keep_out_violation_m", "min_body_clearance_m", "injected_effort_Ns",
                "crash_time_s")},
                # traverse only
                "speed_window_error_mps": summary.get("speed_window_error_mps")}}


def run(name: str, trials: int, seed: int = 0, duration: float | None = None,
        config: sim.SimConfig | None = None, controller: mpc.Controller | None = None,
        dist: Distributions | None = None, batch: int | None = None,
        out_dir: str | None = None, progress=None, dtype=jnp.float64,
        params: DashParams | None = None, plant_params: DashParams | None = None,
        devices=None, runner: Runner | None = None, weights=None, seeds=None) -> dict:
    """Run `trials` trials of scenario `name` with seeds seed .. seed + trials - 1, or
    with the listed `seeds` (then trials must be their number), e.g. the failed seeds
    of an earlier report under another controller.

    batch: trials per compiled batch (default: 4 per device on a CPU, see the module
    docstring, 256 per device otherwise); out_dir: the JSON report is rewritten there
    after every batch (partial results); progress(done, total): called after every
    batch. config: default `loop_config()`; controller: default `harness_controller(dist)`.
    params: the controller's model (default `DashParams.default()`, e.g. identified
    ones from `sysid`); plant_params: the robot the draws perturb (default params).
    devices: the jax devices each batch is sharded over (default every local one).
    runner: a `Runner` of this controller, config and trial length to reuse (its compiled
    batch), e.g. across `factor_arms`; default a new one (compiled on its first batch).
    weights: every trial's cost weights (`task.Weights`, traced: no recompile; default
    the scenarios' `Weights.default()`), or a list of V of them: then every seed runs
    once with each, side by side in the batches (trials x V runs; each result's
    "variant" is its index in the list; `split_variants` splits the report). Returns
    the report (`report`)."""
    if name not in scenarios.SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {list(scenarios.SCENARIOS)}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    seeds = list(range(seed, seed + trials)) if seeds is None else [int(s) for s in seeds]
    if len(seeds) != trials or len(set(seeds)) != trials:
        raise ValueError(f"seeds must be {trials} distinct seeds, got {len(seeds)} "
                         f"({len(set(seeds))} distinct)")
    dist = dist or Distributions()
    controller = controller or harness_controller(dist)
    config = config or loop_config()
    duration = duration or default_duration(name, dist)
    ticks = int(round(duration / controller.config.dt))
    params = (DashParams.default() if params is None else params).astype(dtype)
    plant_params = None if plant_params is None else plant_params.astype(dtype)
    variants = list(weights) if isinstance(weights, (list, tuple)) else [weights]
    if not config.plant_kind.jittable:
        if len(variants) > 1:
            raise ValueError("a host plant (MuJoCo C) runs one weights variant at a time")
        return _run_host(name, seeds, duration, config, controller, dist, out_dir,
                         progress, dtype, params, plant_params, variants[0])
    if runner is None:
        runner = Runner(controller, config, ticks, devices)
    elif (runner.controller, runner.config, runner.ticks) != (controller, config, ticks):
        raise ValueError("runner was built for another controller, config or trial length "
                         f"({runner.ticks} ticks; this run needs {ticks})")
    cpu = runner.devices[0].platform == "cpu"
    batch = batch or (4 if cpu else 256) * len(runner.devices)
    results, start = [], time.perf_counter()
    jobs = [(s, v) for s in seeds for v in range(len(variants))]

    def inputs(first):
        these = jobs[first:first + batch]
        seeds = [s for s, _ in these]
        drawn = [draw(s, name, duration, dist) for s in seeds]
        built = [build(t, name, duration, params, dtype, plant_params, variants[v])
                 for t, (_, v) in zip(drawn, these, strict=True)]
        for _, _, cond, _ in built:
            sim.check_conditions(cond, config, controller.config.dt)
        pl = _stack([sim.prepare(config, b[1]) for b in built])
        task = _stack([b[0].task for b in built])
        cond = _stack([b[2] for b in built])
        x0 = np.stack([b[3] for b in built])
        keys = np.stack([np.asarray(jax.random.PRNGKey(s)) for s in seeds])
        return drawn, built, (pl, task, cond, x0, keys)

    # pipelined: the next batch is built while the devices run this one (host work per
    # trial, building the scenario and evaluating its run, is tens of ms)
    rep, firsts = None, list(range(0, len(jobs), batch))
    drawn, built, args = inputs(firsts[0])
    started = runner.dispatch(*args)
    for i in range(len(firsts)):
        this_drawn, this_built, this_started = drawn, built, started
        if i + 1 < len(firsts):
            drawn, built, args = inputs(firsts[i + 1])
            started = runner.dispatch(*args)
        logs = runner.fetch(this_started)
        for j, (t, (sc, p, _, _)) in enumerate(zip(this_drawn, this_built, strict=True)):
            one = jax.tree.map(lambda a, j=j: a[j], logs)
            res = sim.result_from_logs(one, sc.task, p, config, controller.config.dt)
            results.append(evaluate(name, t, sc, res))
            if len(variants) > 1:
                results[-1]["variant"] = jobs[len(results) - 1][1]
        rep = report(name, results, duration, dist, config, time.perf_counter() - start,
                     runner.devices)
        if out_dir is not None:
            write_report(rep, out_dir)
        if progress is not None:
            progress(len(results), len(jobs), rep)
    return rep


def _run_host(name, seeds, duration, config, controller, dist, out_dir, progress,
              dtype, params, plant_params, weights) -> dict:
    """`run` on a plant that steps on the host (MuJoCo C): the trials one after another
    through `sim.simulate` with one shared tick (`sim.make_host_tick`), each with the
    draws, conditions and noise key of its seed, as a batch would give it."""
    tick = sim.make_host_tick(controller, config)
    results, start = [], time.perf_counter()
    for s in seeds:
        trial = draw(s, name, duration, dist)
        sc, pl, cond, x0 = build(trial, name, duration, params, dtype, plant_params,
                                 weights)
        result = sim.simulate(controller, sc.task, pl, x0, duration, config, seed=s,
                              tick_fn=tick, conditions=cond)
        results.append(evaluate(name, trial, sc, result))
        rep = report(name, results, duration, dist, config, time.perf_counter() - start,
                     jax.local_devices()[:1])
        if out_dir is not None:
            write_report(rep, out_dir)
        if progress is not None:
            progress(len(results), len(seeds), rep)
    return rep


def report(name, results, duration, dist, config, wall_s, devices=None) -> dict:
    """Success and crash rates with 95 % intervals, the failed trials, per-factor data.
    devices: those the trials ran on (default every local one), named in "device"."""
    devices = jax.local_devices() if devices is None else devices
    d = devices[0]
    return {"scenario": name, "trials": len(results), "duration_s": duration,
            "device": f"{d.platform}:{getattr(d, 'device_kind', '')} x {len(devices)}",
            "plant": type(config.plant_kind).__name__, "wall_s": wall_s,
            **rates(results), "distributions": dataclasses.asdict(dist),
            "results": results}


def rates(results) -> dict:
    """Of a list of per-trial results (`evaluate`): trials, success and crash rates with
    95 % intervals (`wilson`), the count of each failed check, and the failed trials'
    seeds, checks and crash reasons."""
    n = len(results)
    ok = sum(r["success"] for r in results)
    crashes = sum(r["crashed"] for r in results)
    reasons = {}
    for r in results:
        for c in r["failed_checks"]:
            reasons[c] = reasons.get(c, 0) + 1
    return {"trials": n, "success_rate": ok / n, "success_ci95": wilson(ok, n),
            "crash_rate": crashes / n, "crash_ci95": wilson(crashes, n),
            "failed_checks": reasons,
            "failed": [{k: r[k] for k in ("seed", "failed_checks", "crash_reason")}
                       for r in results if not r["success"]]}


def split_variants(rep: dict, variants: int) -> list[dict]:
    """The per-variant reports of a `run` with a list of `variants` weights: each the
    report with that variant's results alone (same seeds) and their rates."""
    out = []
    for v in range(variants):
        mine = [r for r in rep["results"] if r.get("variant", 0) == v]
        out.append({**rep, **rates(mine), "results": mine})
    return out


def write_report(rep: dict, out_dir: str) -> str:
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"montecarlo_{rep['scenario']}.json")
    with open(path, "w") as fh:
        json.dump(rep, fh, indent=1, default=float)
    return path


def factor_table(rep: dict) -> dict:
    """{factor: (values [n], success [n])} of a report's scalar factors (for plots)."""
    rows = rep["results"]
    success = np.array([r["success"] for r in rows], bool)
    out = {}
    for key, value in rows[0]["factors"].items():
        if np.isscalar(value):
            out[key] = (np.array([r["factors"][key] for r in rows], float), success)
        elif key in ("start_velocity", "push_velocity", "noise"):
            out[key] = (np.array([np.linalg.norm(r["factors"][key]) for r in rows]), success)
    return out


__all__ = ["Distributions", "Trial", "draw", "traverse_duration", "default_duration",
           "STRIP_REACH", "HOPS_AFTER_TIME", "build", "Runner", "evaluate", "run", "report",
           "write_report", "wilson", "paired", "rates", "factor_table", "MOVING"]
