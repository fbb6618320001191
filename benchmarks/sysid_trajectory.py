"""Trajectory identification measured: accuracy, the gradient's part, a model it does not share.

    python benchmarks/sysid_trajectory.py            # every part (about 25 min on 2 cores)
    python benchmarks/sysid_trajectory.py --parts lcp gradients
    python benchmarks/sysid_trajectory.py --smoke    # short logs, few iterations

Writes benchmarks/results/sysid_trajectory_<backend>.json with three parts:

- lcp: a robot that differs from the model (`TRUTH`: 6 % heavier, spring 15 % softer,
  c1 + c2 4 % weaker, friction 0.6 for 0.8, rotors lagging 40 ms for 30 ms) hops 10 s
  in place and flies 10 s at 0.5 m/s under the nominal controller on the LCP plant, with
  the rotor lag in the loop, and a 0.8 s drop test that informs the friction
  (`drop_test`: the foot lands with 1.8 m/s forward and slides; hopping and flight
  never load the friction cone to its edge, and a closed-loop start with that speed
  lifts off at once). The logs get motion-capture and IMU noise
  (`sysid.LOG_NOISE`). The fit starts from the nominal model with c1, c2 from the
  thrust stand (the truth's, 0.5 % off, prior 1 %: the trajectory alone cannot tell the
  scale of the forces, see `sysid.PRIOR_SIGMA`) and reports per parameter the truth, the
  estimate, its one-sigma uncertainty and which logs inform it (the sigma from each log
  alone).
- gradients: the same fit on the hop and slide logs with the relaxed contact gradient
  (rho = 1e-2, the default), the exact one (rho = 0), both also on 0.5 s windows
  (a whole hop per window), optax's L-BFGS on the relaxed
  gradient instead of Levenberg-Marquardt, and Nelder-Mead without gradients (the same
  windows, start states fixed at the logged ones), each with its cost history, cost
  evaluations, wall time and errors. A run of some parts keeps the others of an earlier
  JSON in the output folder.
- mujoco: logs of the MuJoCo (C) plant (soft contacts at 1 ms, a model the fit does not
  share) of a robot 15 % heavier with a 25 % softer spring and 40 ms rotors (hop 10 s,
  fly 8 s, noise-free states); prediction error over 0.5 s open-loop windows with the
  nominal and the identified model (c1 + c2 anchored at the stand's, prior 1 %).
"""

import argparse
import dataclasses
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402

from dash_jax import (  # noqa: E402
    DashParams,
    actuation,
    contact,
    dynamics,
    mpc,
    plants,
    scenarios,
    sim,
    state,
    sysid,
    terrain,
)

NOMINAL = DashParams.default()
TRUTH = dataclasses.replace(
    sysid.apply_parameters(NOMINAL, ("mass_scale", "spring_stiffness", "thrust_scale"),
                           np.log([1.06, 0.85, 0.96])), friction=0.6)
TRUTH_TAU = 0.04  # [s]
MUJOCO_TRUTH = sysid.apply_parameters(NOMINAL, ("mass_scale", "spring_stiffness"),
                                      np.log([1.15, 0.75]))
STAND_ERROR = 1.005  # the stand's c1 + c2 over the truth's
STAND_PRIOR = {"thrust_scale": 0.01}
NAMES = ("mass_scale", "spring_stiffness", "spring_damping", "friction", "c4",
         "thrust_scale", "motor_time_constant")
# (scenario, duration [s]) of the LCP plant's closed-loop logs
LCP_LOGS = (("hop", 10.0), ("fly", 10.0))
# the drop test that informs the friction: released 0.25 m above standing height with
# DROP_SPEED forward and the rotors commanded at 60 % of the weight, logged DROP_TIME
DROP_SPEED, DROP_TIME = 1.8, 0.8  # [m/s], [s]
# [samples] the long windows of the gradient comparison: 0.5 s, a whole hop, so each
# window's start state cannot absorb a touchdown that comes at the wrong time
LONG_WINDOW = 100
PARTS = ("lcp", "gradients", "mujoco")


def closed_loop(plant_params, name, duration, kind, tau, controller):
    """A `sim.SimResult` of the nominal controller on a plant of plant_params."""
    sc = scenarios.SCENARIOS[name](NOMINAL, duration=duration)
    pl = plants.plant(plant_params, sc.plant.terrain)
    config = sim.SimConfig(plant_kind=kind, motor_time_constant=tau,
                           rotor_lead=sim.MOTOR_TIME_CONSTANT)
    return sim.simulate(controller, sc.task, pl, sc.x0, duration, config)


def drop_test(truth, tau, duration=DROP_TIME, dt=0.005):
    """The `sysid.TrajectoryLog` (noise-free) of a drop test of the robot `truth` on the
    LCP plant: the foot lands at 2.2 m/s down and DROP_SPEED forward, more than the
    friction cone holds (0.6 of 0.8 here), so the foot slides while the spring is
    loaded. Open loop: what a bench test does by hand (no controller to keep it up)."""
    n = int(round(duration / dt))
    weight = float(NOMINAL.total_mass * NOMINAL.gravity)
    command = np.full(n, np.sqrt(0.6 * weight / float(NOMINAL.thrust_coefficient)))
    thrust = sysid.rotor_thrust(truth, jnp.asarray(command), tau, dt)
    U = jnp.column_stack([thrust, jnp.zeros((n, 4))])
    ground = terrain.flat(0.0)
    x0 = state.make_state((0.0, 0.0, float(dynamics.standing_height(truth)) + 0.25),
                          velocity=(DROP_SPEED, 0.0, 0.0))

    wrenches = jax.vmap(lambda u: actuation.control_wrench(truth, u))(U)
    X = np.asarray(jax.jit(lambda x, w: contact.rollout(truth, x, w, dt, ground)[0])(
        x0, wrenches))
    # the logged thrust column is the model's inversion of the command (not used)
    logged = np.column_stack([0.6 * weight * np.ones(n), np.zeros((n, 4))])
    return sysid.TrajectoryLog(X, logged, dt, ground, command)


def noisy(log, seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(log.X.shape[0], state.NDX)) * state.tangent(**sysid.LOG_NOISE)
    X = np.asarray(jax.vmap(state.retract)(jnp.asarray(log.X), jnp.asarray(d)))
    return log._replace(X=X)


def truth_values(truth, tau):
    return {n: sysid.start_value(truth, n, tau) for n in NAMES}


def table(fit, truth):
    rows = {}
    for n in fit.names:
        v, s, t = fit.values[n], fit.sigma[n], truth[n]
        rows[n] = {"truth": t, "fitted": v, "sigma": s, "error": v / t - 1,
                   "z": (v - t) / s if s > 0 else None}
    return rows


def part_lcp(args, logs, stand):
    t0 = time.perf_counter()
    fit = sysid.fit_trajectory(stand, list(logs.values()), NAMES, iterations=args.iterations,
                               prior_sigma=STAND_PRIOR)
    wall = time.perf_counter() - t0
    truth = truth_values(TRUTH, TRUTH_TAU)
    out = {"names": list(NAMES), "logs_s": {k: v.U.shape[0] * v.dt for k, v in logs.items()},
           "table": table(fit, truth), "wall_s": wall,
           "prediction_rms_before": fit.prediction_rms_before,
           "prediction_rms_after": fit.prediction_rms_after,
           "correlation": np.asarray(fit.correlation).tolist()}
    # which log informs which parameter: the sigma from each log alone (short fits)
    informs = {}
    for key, lg in logs.items():
        one = sysid.fit_trajectory(stand, lg, NAMES, iterations=max(2, args.iterations // 3),
                                   prior_sigma=STAND_PRIOR)
        informs[key] = {n: one.sigma[n] / abs(one.values[n]) for n in NAMES}
    out["relative_sigma_per_log"] = informs
    out["prior_relative_sigma"] = sysid.PRIOR_SIGMA
    return out


def part_gradients(args, logs, stand, out, save):
    """Fills `out` fit by fit, calling save() after each (a long part keeps what ran)."""
    names = ("mass_scale", "spring_stiffness", "spring_damping", "friction",
             "motor_time_constant")
    data = [logs["hop"], logs["drop"]]
    truth = truth_values(TRUTH, TRUTH_TAU)
    out.update({"names": list(names), "logs": ["hop", "drop"]})
    for label, rho, window in (("relaxed", 1e-2, sysid.WINDOW_STEPS),
                               ("exact", 0.0, sysid.WINDOW_STEPS),
                               ("relaxed_long_windows", 1e-2, LONG_WINDOW),
                               ("exact_long_windows", 0.0, LONG_WINDOW)):
        t0 = time.perf_counter()
        fit = sysid.fit_trajectory(stand, data, names, window, iterations=args.iterations,
                                   contact_config=contact.ContactConfig(rho=rho),
                                   prior_sigma=None)
        out[label] = {"rho": rho, "window_steps": window,
                      "cost_history": fit.cost_history.tolist(),
                      "evaluations": fit.evaluations, "wall_s": time.perf_counter() - t0,
                      "table": table(fit, truth)}
        save()
    t0 = time.perf_counter()
    fit = sysid.fit_trajectory_gradient_free(stand, data, names,
                                             evaluations=args.evaluations)
    out["gradient_free"] = {"method": "Nelder-Mead, start states fixed",
                            "cost_history": fit.cost_history[:: max(1, len(
                                fit.cost_history) // 100)].tolist(),
                            "final_cost": float(fit.cost_history[-1]),
                            "evaluations": fit.evaluations,
                            "wall_s": time.perf_counter() - t0,
                            "errors": {n: fit.values[n] / truth[n] - 1 for n in names}}
    save()
    t0 = time.perf_counter()
    fit = sysid.fit_trajectory(stand, data, names, iterations=args.iterations,
                               solver="lbfgs")
    out["lbfgs"] = {"rho": 1e-2, "solver": "optax L-BFGS, free start states",
                    "cost_history": fit.cost_history.tolist(),
                    "evaluations_at_least": fit.evaluations,
                    "wall_s": time.perf_counter() - t0, "table": table(fit, truth)}
    return out


def part_mujoco(args, controller):
    logs, scale = [], 1.0 if not args.smoke else 0.05
    for name, duration in (("hop", 10.0), ("fly", 8.0)):
        result = closed_loop(MUJOCO_TRUTH, name, max(1.0, duration * scale),
                             plants.MuJoCoPlant(), TRUTH_TAU, controller)
        logs.append(sysid.TrajectoryLog.from_result(result, terrain.flat(0.0)))
    before = sysid.prediction_error(NOMINAL, logs)
    fit = sysid.fit_trajectory(NOMINAL, logs, NAMES, iterations=args.iterations,
                               prior_sigma=STAND_PRIOR)
    after = sysid.prediction_error(fit.params, logs, motor_time_constant=fit.motor_time_constant)
    truth = truth_values(MUJOCO_TRUTH, TRUTH_TAU)
    return {"plant": "mujoco", "logs_s": [lg.U.shape[0] * lg.dt for lg in logs],
            "table": table(fit, truth), "prediction_before": before["median"],
            "prediction_after": after["median"], "windows": before["windows"],
            "horizon_s": before["horizon_s"],
            "position_error_ratio": after["median"]["position_rms"]
            / before["median"]["position_rms"],
            "velocity_error_ratio": after["median"]["velocity_rms"]
            / before["median"]["velocity_rms"]}


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--iterations", type=int, default=sysid.ITERATIONS)
    parser.add_argument("--logs", default=None,
                        help="folder that keeps the LCP plant's closed-loop logs between "
                             "runs (default: simulate them every run)")
    parser.add_argument("--evaluations", type=int, default=300,
                        help="Nelder-Mead's cost evaluations")
    args = parser.parse_args(argv)
    if args.smoke:
        args.iterations, args.evaluations = 2, 10
    controller = mpc.Controller(mpc.MPCConfig())
    stand = sysid.apply_parameters(NOMINAL, ("thrust_scale",), np.log([0.96 * STAND_ERROR]))
    out = {"truth": truth_values(TRUTH, TRUTH_TAU), "stand_error": STAND_ERROR - 1,
           "iterations": args.iterations}
    args.out = output_dir(args)
    earlier = os.path.join(args.out, f"sysid_trajectory_{jax.devices()[0].platform}.json")
    if not args.smoke and os.path.exists(earlier):  # keep the parts not rerun
        with open(earlier) as f:
            kept = {k: v for k, v in json.load(f).items() if k in PARTS
                    and k not in args.parts}
        out.update(kept)
        if kept:
            print(f"keeping {sorted(kept)} from {earlier}", flush=True)
    logs = {}
    if {"lcp", "gradients"} & set(args.parts):
        for i, (name, duration) in enumerate(LCP_LOGS):
            d = 1.0 if args.smoke else duration
            t0 = time.perf_counter()
            cached = args.logs and os.path.join(args.logs, f"{name}_{d:g}s.npz")
            if cached and os.path.exists(cached):
                result = sim.SimResult.load(cached)
            else:
                result = closed_loop(TRUTH, name, d, plants.LCPPlant(), TRUTH_TAU,
                                     controller)
                if cached:
                    os.makedirs(args.logs, exist_ok=True)
                    result.save(cached)
            logs[name] = noisy(sysid.TrajectoryLog.from_result(result, terrain.flat(0.0)), i)
            print(f"{name}: {d:.0f} s logged in {time.perf_counter() - t0:.0f} s", flush=True)
        logs["drop"] = noisy(drop_test(TRUTH, TRUTH_TAU), len(LCP_LOGS))
    for part in args.parts:
        t0 = time.perf_counter()
        out[part] = {"lcp": lambda: part_lcp(args, logs, stand),
                     "gradients": lambda: part_gradients(
                         args, logs, stand, out.setdefault("gradients", {}),
                         lambda: write("sysid_trajectory", out, args)),
                     "mujoco": lambda: part_mujoco(args, controller)}[part]()
        print(f"{part}: {time.perf_counter() - t0:.0f} s", flush=True)
        write("sysid_trajectory", out, args)


if __name__ == "__main__":
    main()
