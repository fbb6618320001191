"""Closed-loop sweep of cost weights and references for hopping while moving.

    python benchmarks/gait_sweep.py --duration 8 --grid att=20,400 rate=1,10
    python benchmarks/gait_sweep.py --horizon 30 --iterations 6 --grid apex=0.1,0.25
    python benchmarks/gait_sweep.py --smoke --grid att=20,400 --obstacle   # CI: 3 ticks

Every combination of the grid values is one robot; all robots run side by side in one
vmapped, jitted closed loop (`sim.make_tick`) on flat ground (with --obstacle: the
traverse strip and its keep-out zone, for the plant too), from standing, with a
velocity command along x that starts after `hold` seconds. Weight knobs are traced, so
the whole grid shares one compilation; horizon, iterations and rho are static (one run
per value; defaults: `mpc.MPCConfig()`'s). Writes
benchmarks/results/gait_sweep_<backend>.json: per robot its knob values, hops, the time
it stayed upright (tilt < 30 deg), maximum tilt while upright, mean velocity over the
last half, final position error and mean injected thrust. Use a GPU (device tool) for
grids of more than a few robots; on CPU keep the grid small. `--smoke` runs 0.09 s (3
ticks) unless --duration is given and writes to a temporary folder (or --out).

Knobs (defaults are `task.Weights.default()` and the traverse reference):
  pos     horizontal position weight (x, y)     att    roll/pitch weight
  rate    roll/pitch rate weight                vel    horizontal velocity weight
  R       thrust weight                         vane   vane-angle weight
  QE      energy weight                         term   terminal factor
  tatt    terminal factor of roll/pitch and their rates
  tpos    terminal factor of x-y position       tvel   terminal factor of x-y velocity
  cap     terminal capture weight [1/m^2]       tau    its time constant [s]
  apex    hop apex of the energy target [m]     speed  commanded speed [m/s]
  hold    seconds of position hold before the velocity command
"""

import argparse
import dataclasses
import itertools
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402

from dash_jax import (  # noqa: E402
    DashParams,
    dynamics,
    metrics,
    mpc,
    plants,
    scenarios,
    sim,
    state,
    terrain,
)
from dash_jax import task as task_lib  # noqa: E402

# the weight knobs (`task.Weights.tuned`) and the reference's
DEFAULTS = {**task_lib.WEIGHT_KNOBS, "apex": 0.10, "speed": 0.3, "hold": 0.0}


def weights(k):
    """`Weights.tuned` with the weight knobs of k (`Weights.default()` at DEFAULTS)."""
    return task_lib.Weights.tuned(**{n: k[n] for n in task_lib.WEIGHT_KNOBS})


def task(params, k, obstacle):
    z = float(dynamics.standing_height(params)) + k["apex"] / 2
    energy = task_lib.hop_energy(params, k["apex"]) + 0.5 * params.total_mass * k["speed"]**2
    span = 60.0
    ref = task_lib.waypoints([-1.0, k["hold"], k["hold"] + span],
                             [[0.0, 0.0, z], [0.0, 0.0, z], [k["speed"] * span, 0.0, z]],
                             energy)
    if obstacle:
        tr = scenarios.traverse(params)
        return task_lib.Task(ref, tr.task.obstacles, tr.task.terrain, weights(k), params)
    return task_lib.Task(ref, task_lib.obstacles([]), terrain.flat(), weights(k), params)


def obstacle_metrics(X, mode, plant_dt, tk):
    """Traverse metrics (`metrics.passage`) and the keep-out violation."""
    g = np.asarray(jax.vmap(lambda x: task_lib.keep_out(tk.params, tk.obstacles, x))(X))
    return {"keep_out_violation_m": float(max(0.0, np.max(g))),
            **metrics.passage(X, mode, plant_dt, tk.terrain)}


def robot_metrics(X, mode, thrust, ref, plant_dt, thrust_min):
    """Per-robot metrics from plant traces X [T, 15], mode [T], thrust [T] and the
    reference position ref [T, 3]."""
    tilt = np.degrees(metrics.tilt(X))
    p = state.position(X)
    fallen = np.flatnonzero((tilt > 30.0) | (p[:, 2] < 0.3))
    upright = fallen[0] if fallen.size else X.shape[0]
    half = slice(X.shape[0] // 2, None)
    return {
        "hops": int(metrics.contact_phases(mode[:upright], plant_dt).size),
        "upright_s": float(upright * plant_dt),
        "max_tilt_deg": float(np.max(tilt[:max(upright, 1)])),
        "mean_vx_second_half": float(np.mean(state.velocity(X[half])[:, 0])),
        "final_x_error_m": float(p[-1, 0] - ref[-1, 0]),
        "max_horizontal_error_m": float(np.max(np.linalg.norm(p[:upright, :2]
                                                              - ref[:upright, :2], axis=1)))
        if upright else 0.0,
        "mean_injected_thrust_N": metrics.injected_effort(thrust, thrust_min, plant_dt)
        / (len(thrust) * plant_dt),
        "stance_fraction": float(np.mean(mode[:upright] > 0)) if upright else 0.0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None,
                    help="closed-loop seconds (default 8; smoke 0.09)")
    base = mpc.MPCConfig()
    ap.add_argument("--horizon", type=int, default=base.horizon)
    ap.add_argument("--iterations", type=int, default=base.iterations)
    ap.add_argument("--rho", type=float, default=base.contact.rho)
    ap.add_argument("--direct-vanes", action="store_true")
    ap.add_argument("--grid", nargs="*", default=[], help="knob=v1,v2,... (see above)")
    ap.add_argument("--obstacle", action="store_true",
                    help="the traverse strip and its keep-out spheres in every robot's task")
    ap.add_argument("--tag", default="", help="suffix of the JSON name")
    add_output_args(ap)
    args = ap.parse_args()
    if args.duration is None:
        args.duration = 0.09 if args.smoke else 8.0

    axes = {}
    for item in args.grid:
        name, _, values = item.partition("=")
        if name not in DEFAULTS:
            raise SystemExit(f"unknown knob {name!r}; knobs: {', '.join(DEFAULTS)}")
        axes[name] = [float(v) for v in values.split(",")]  # a None default: term's
    combos = [dict(DEFAULTS, **dict(zip(axes, vals, strict=True)))
              for vals in itertools.product(*axes.values())] or [dict(DEFAULTS)]

    params = DashParams.default()
    cfg = dataclasses.replace(base, horizon=args.horizon, iterations=args.iterations,
                              contact=dataclasses.replace(base.contact, rho=args.rho))
    controller = mpc.Controller(cfg)
    sim_cfg = sim.SimConfig(inner_loop=not args.direct_vanes)
    tasks = [task(params, k, args.obstacle) for k in combos]
    for t in tasks:
        controller.validate(t)
    batch = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(v) for v in a]), *tasks)
    x0 = jnp.asarray(state.make_state((0.0, 0.0, float(
        dynamics.standing_height(params)))))
    B = len(combos)
    # the plant stands on the ground the tasks' model sees (the strip with --obstacle)
    plant = sim.prepare(sim_cfg, plants.plant(params, tasks[0].terrain))
    cond = jax.tree.map(lambda a: jnp.asarray(a, x0.dtype), sim_cfg.conditions())
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    carry = jax.vmap(lambda tk, key: sim.initial_carry(controller, sim_cfg, tk, plant, x0,
                                                       key))(batch, keys)
    tick = jax.jit(jax.vmap(sim.make_tick(controller, sim_cfg),
                            in_axes=(None, 0, None, 0, None)))

    ticks = int(round(args.duration / cfg.dt))
    Xs, modes, thrusts = [], [], []
    start = time.perf_counter()
    compile_s = None
    for i in range(ticks):
        carry, log = tick(plant, batch, cond, carry, jnp.asarray(i * cfg.dt))
        log = jax.device_get((log.X, log.mode, log.thrust))
        if compile_s is None:
            compile_s = time.perf_counter() - start
            start = time.perf_counter()
        Xs.append(log[0])
        modes.append(log[1])
        thrusts.append(log[2])
        if i % 20 == 0:
            print(f"tick {i}/{ticks} ({time.perf_counter() - start:.1f} s)", flush=True)
    loop_s = time.perf_counter() - start
    X = np.concatenate(Xs, axis=1)  # [B, T, 15]
    mode = np.concatenate(modes, axis=1)
    thrust = np.concatenate(thrusts, axis=1)
    t = (np.arange(X.shape[1]) + 1) * sim_cfg.plant_dt
    rows = []
    for b, k in enumerate(combos):
        ref = np.asarray(jax.vmap(lambda tt: task_lib.reference_position(tasks[b].reference,
                                                                    tt)[0])(t))
        m = robot_metrics(X[b], mode[b], thrust[b], ref, sim_cfg.plant_dt,
                          float(params.thrust_min))
        if args.obstacle:
            m.update(obstacle_metrics(X[b], mode[b], sim_cfg.plant_dt, tasks[b]))
        rows.append({"knobs": {n: k[n] for n in axes}, **m})
    rows.sort(key=lambda r: (-r["upright_s"], -r["hops"]))
    for r in rows[:20]:
        print(r)
    write("gait_sweep" + args.tag, {
        "duration_s": args.duration, "horizon": args.horizon,
        "iterations": args.iterations, "rho": args.rho,
        "inner_loop": not args.direct_vanes, "obstacle": args.obstacle, "robots": B,
        "compile_s": compile_s, "loop_s": loop_s, "defaults": DEFAULTS, "grid": axes,
        "results": rows}, args)


if __name__ == "__main__":
    main()
