"""Does identification pay in closed loop? The Monte Carlo of a wrong model and of the fitted one.

    python benchmarks/sysid_montecarlo.py --trials 24      # hop, fly, traverse; LCP plant
    python benchmarks/sysid_montecarlo.py --smoke

The robot (`PLANT`) is 15 % heavier than the nominal model and its spring 25 % softer.
Its logs, 10 s of hopping and 8 s of flight under the nominal controller on the LCP
plant with the harness's loop (rotor lag, its compensation) and motion-capture noise,
are fitted with `sysid.fit_trajectory` (c1 + c2 anchored at the stand's, prior 1 %).
Then `montecarlo.run` draws the default distributions around that robot, the same seeds
for both controllers, and runs the harness's controller with the nominal model and with
the identified one. Writes benchmarks/results/sysid_montecarlo_<backend>.json: the fit
(values against the truth) and, per scenario and model, success and crash rates with
95 % intervals and the checks that failed, and per scenario the seed-by-seed comparison
(`montecarlo.paired`: a = nominal, b = identified, with the exact sign test).
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402
from sysid_trajectory import NAMES, NOMINAL, STAND_PRIOR, closed_loop, noisy, table  # noqa: E402,I001

from dash_jax import montecarlo, mpc, plants, sim, sysid, terrain  # noqa: E402

PLANT = sysid.apply_parameters(NOMINAL, ("mass_scale", "spring_stiffness"),
                               np.log([1.15, 0.75]))
LOGS = (("hop", 10.0), ("fly", 8.0))


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--trials", type=int, default=24)
    parser.add_argument("--scenarios", nargs="+", default=["hop", "fly", "traverse"])
    parser.add_argument("--batch", type=int, default=None)
    args = parser.parse_args(argv)
    trials = 2 if args.smoke else args.trials
    controller = mpc.Controller(mpc.MPCConfig())
    logs = []
    for i, (name, duration) in enumerate(LOGS):
        d = 1.0 if args.smoke else duration
        result = closed_loop(PLANT, name, d, plants.LCPPlant(), sim.MOTOR_TIME_CONSTANT,
                             controller)
        logs.append(noisy(sysid.TrajectoryLog.from_result(result, terrain.flat(0.0)), i))
    t0 = time.perf_counter()
    fit = sysid.fit_trajectory(NOMINAL, logs, NAMES, iterations=2 if args.smoke else
                               sysid.ITERATIONS, prior_sigma=STAND_PRIOR)
    truth = {n: sysid.start_value(PLANT, n) for n in NAMES}
    out = {"plant": "lcp", "trials": trials, "fit": table(fit, truth),
           "fit_wall_s": time.perf_counter() - t0, "scenarios": {}}
    args.out = output_dir(args)
    harness = montecarlo.harness_controller()
    for name in args.scenarios:
        out["scenarios"][name] = {}
        reps = []
        for label, model in (("nominal", NOMINAL), ("identified", fit.params)):
            rep = montecarlo.run(name, trials, 0, 0.6 if args.smoke else None,
                                 controller=harness, batch=args.batch, params=model,
                                 plant_params=PLANT)
            reps.append(rep)
            out["scenarios"][name][label] = {k: rep[k] for k in (
                "trials", "success_rate", "success_ci95", "crash_rate", "crash_ci95",
                "failed_checks", "wall_s", "device")}
            print(f"{name} {label}: success {rep['success_rate']:.3f}, crashes "
                  f"{rep['crash_rate']:.3f}", flush=True)
        out["scenarios"][name]["paired"] = montecarlo.paired(*reps)
        write("sysid_montecarlo", out, args)


if __name__ == "__main__":
    main()
