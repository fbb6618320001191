"""Closed-loop sweep of cost weights and references for hopping while moving.

    python benchmarks/gait_sweep.py --duration 8 --grid att=20,400 rate=1,10
    python benchmarks/gait_sweep.py --horizon 30 --iterations 6 --grid apex=0.1,0.25

Every combination of the grid values is one robot; all robots run side by side in one
vmapped, jitted closed loop (`sim.make_tick`) on flat ground, from standing, with a
velocity command along x that starts after `hold` seconds. Weight knobs are traced, so
the whole grid shares one compilation; horizon, iterations and rho are static (one run
per value; defaults: `mpc.MPCConfig()`'s). Writes
benchmarks/results/gait_sweep_<backend>.json: per robot its knob values, hops, the time
it stayed upright (tilt < 30 deg), maximum tilt while upright, mean velocity over the
last half, final position error and mean injected thrust. Use a GPU (device tool) for
grids of more than a few robots; on CPU keep the grid small.

Knobs (defaults are `mpc.Weights.default()` and the traverse reference):
  pos     horizontal position weight (x, y)     att    roll/pitch weight
  rate    roll/pitch rate weight                vel    horizontal velocity weight
  R       thrust weight                         vane   vane-angle weight
  QE      energy weight                         term   terminal factor
  tatt    terminal factor of roll/pitch and their rates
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
from _timing import write  # noqa: E402

from dash_jax import DashParams, dynamics, mpc, scenarios, sim, terrain  # noqa: E402

DEFAULTS = {"pos": 60.0, "att": 400.0, "rate": 10.0, "vel": 8.0, "R": 0.02, "vane": 1.0,
            "QE": 3.0, "term": 10.0, "tatt": 50.0, "apex": 0.10, "speed": 0.3, "hold": 0.0}


def weights(k):
    w = mpc.Weights.default()
    s = np.array(w.state)
    s[[0, 1]] = k["pos"]
    s[[3, 4]] = k["att"]
    s[[10, 11]] = k["rate"]
    s[[7, 8]] = k["vel"]
    c = np.array(w.control)
    c[0] = k["R"]
    c[1:] = k["vane"]
    term = np.full(dynamics.NDX + 1, k["term"])
    term[[3, 4, 10, 11]] = k["tatt"]
    return mpc.Weights(s, np.asarray(k["QE"]), c, term)


def task(params, k, obstacle):
    z = float(dynamics.standing_height(params)) + k["apex"] / 2
    energy = mpc.hop_energy(params, k["apex"]) + 0.5 * params.total_mass * k["speed"]**2
    span = 60.0
    ref = mpc.waypoints([-1.0, k["hold"], k["hold"] + span],
                        [[0.0, 0.0, z], [0.0, 0.0, z], [k["speed"] * span, 0.0, z]],
                        energy)
    if obstacle:
        tr = scenarios.traverse(params)
        return mpc.Task(ref, tr.task.obstacles, tr.task.terrain, weights(k), params)
    return mpc.Task(ref, mpc.obstacles([]), terrain.flat(), weights(k), params)


def obstacle_metrics(X, mode, plant_dt, tk):
    """Traverse metrics (`scenarios.passage`) and the keep-out violation."""
    g = np.asarray(jax.vmap(lambda x: mpc.keep_out(tk.params, tk.obstacles, x))(X))
    return {"keep_out_violation_m": float(max(0.0, np.max(g))),
            **scenarios.passage(X, mode, plant_dt, tk.terrain)}


def metrics(X, mode, thrust, ref, plant_dt, thrust_min):
    """Per-robot metrics from plant traces X [T, 15], mode [T], thrust [T]."""
    tilt = np.degrees(sim.tilt(X))
    fallen = np.flatnonzero((tilt > 30.0) | (X[:, 2] < 0.3))
    upright = fallen[0] if fallen.size else X.shape[0]
    half = slice(X.shape[0] // 2, None)
    return {
        "hops": int(sim.contact_phases(mode[:upright], plant_dt).size),
        "upright_s": float(upright * plant_dt),
        "max_tilt_deg": float(np.max(tilt[:max(upright, 1)])),
        "mean_vx_second_half": float(np.mean(X[half, 8])),
        "final_x_error_m": float(X[-1, 0] - ref[-1, 0]),
        "max_horizontal_error_m": float(np.max(np.linalg.norm(X[:upright, :2]
                                                              - ref[:upright, :2], axis=1)))
        if upright else 0.0,
        "mean_injected_thrust_N": float(np.mean(np.abs(thrust - thrust_min))),
        "stance_fraction": float(np.mean(mode[:upright] > 0)) if upright else 0.0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=8.0)
    base = mpc.MPCConfig()
    ap.add_argument("--horizon", type=int, default=base.horizon)
    ap.add_argument("--iterations", type=int, default=base.iterations)
    ap.add_argument("--rho", type=float, default=base.contact.rho)
    ap.add_argument("--direct-vanes", action="store_true")
    ap.add_argument("--grid", nargs="*", default=[], help="knob=v1,v2,... (see above)")
    ap.add_argument("--obstacle", action="store_true",
                    help="the traverse strip and its keep-out spheres in every robot's task")
    ap.add_argument("--tag", default="", help="suffix of the JSON name")
    args = ap.parse_args()

    axes = {}
    for item in args.grid:
        name, _, values = item.partition("=")
        if name not in DEFAULTS:
            raise SystemExit(f"unknown knob {name!r}; knobs: {', '.join(DEFAULTS)}")
        axes[name] = [float(v) for v in values.split(",")]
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
    x0 = jnp.asarray(dynamics.make_state((0.0, 0.0, float(
        dynamics.standing_height(params)))))
    B = len(combos)
    plant = sim.plant(params, terrain.flat())

    cstate = jax.vmap(lambda tk: controller.init(tk, x0))(batch)
    command = jax.vmap(lambda cs: controller.command(params, cs.X, cs.U))(cstate)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    carry = sim.Carry(jnp.tile(x0, (B, 1)), cstate, command, keys)
    tick = jax.jit(jax.vmap(sim.make_tick(controller, sim_cfg), in_axes=(None, 0, 0, None)))

    ticks = int(round(args.duration / cfg.dt))
    Xs, modes, thrusts = [], [], []
    start = time.perf_counter()
    compile_s = None
    for i in range(ticks):
        carry, log = tick(plant, batch, carry, jnp.asarray(i * cfg.dt))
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
        ref = np.asarray(jax.vmap(lambda tt: mpc.reference_position(tasks[b].reference,
                                                                    tt)[0])(t))
        m = metrics(X[b], mode[b], thrust[b], ref, sim_cfg.plant_dt,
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
        "results": rows})


if __name__ == "__main__":
    main()
