"""Which model should the controller plan with? The Monte Carlo of planning models, same seeds.

    python benchmarks/montecarlo_models.py --trials 1000 --mass-scales 1.0 1.05  # GPU
    python benchmarks/montecarlo_models.py --trials 24 --scenarios hop
    python benchmarks/montecarlo_models.py --smoke

The robot is the default distributions' (`montecarlo.Distributions` around the nominal
robot); only the controller's model changes between arms: its body and leg masses times
each of `--mass-scales` (1.0 is the nominal model, the default controller). A model
heavier than the robot plans more thrust than the nominal robot needs, which is where
the failures are one-sided: a robot heavier than its model falls short of its plans
(the crashes of the default hop sit at thrust-to-weight ratios of 0.85 to 1.1), one
lighter overshoots them.

Every arm of a scenario runs the same seeds through one compiled batch runner (the model
is traced data), so an arm costs its run time but no compile. Writes
benchmarks/results/montecarlo_models_lcp_<backend>.json, rewritten after every arm: per
scenario and arm the success and crash rates with 95 % intervals, the failed checks, the
crash reasons, the factors that split success most (`montecarlo_baseline.summary`,
`factor_split`) and the success and crash rates by the robot's thrust-to-weight ratio
against the nominal (`by_thrust_to_weight`), and each arm's seed-by-seed comparison
with the first arm (`montecarlo.paired`, exact sign test); the per-trial reports go to
--reports.
"""

import argparse
import dataclasses
import os
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402
from montecarlo_baseline import factor_split, progress_printer, summary  # noqa: E402

from dash_jax import DashParams, montecarlo  # noqa: E402


def planning_model(mass_scale: float) -> DashParams:
    """The nominal model with its body and leg masses times `mass_scale` (inertia,
    thrust and spring as identified)."""
    p = DashParams.default()
    return dataclasses.replace(p, body_mass=p.body_mass * mass_scale,
                               leg_mass=p.leg_mass * mass_scale)


# bins of the drawn robot's thrust scale over its mass scale (the Distributions give 0.82
# to 1.22)
RATIO_EDGES = (0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.15, 1.25)


def by_thrust_to_weight(rep, edges=RATIO_EDGES) -> dict:
    """{"lo-hi": {"trials", "success_rate", "crash_rate"}} of a report's trials binned by
    the robot's thrust-to-weight ratio against the nominal robot's (thrust_scale /
    mass_scale of the draws: 1 is the nominal ratio)."""
    rows = rep["results"]
    ratio = np.array([r["factors"]["thrust_scale"] / r["factors"]["mass_scale"]
                      for r in rows])
    success = np.array([r["success"] for r in rows], float)
    crashed = np.array([r["crashed"] for r in rows], float)
    out = {}
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (ratio >= lo) & (ratio < hi)
        if inside.any():
            out[f"{lo:.2f}-{hi:.2f}"] = {"trials": int(inside.sum()),
                                         "success_rate": float(success[inside].mean()),
                                         "crash_rate": float(crashed[inside].mean())}
    return out


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--trials", type=int, default=24)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--scenarios", nargs="+", default=["hop", "fly", "traverse"])
    parser.add_argument("--mass-scales", type=float, nargs="+", default=[1.0, 1.05],
                        help="model mass over the nominal, one arm each; the first is "
                             "the reference of the paired comparisons")
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--reports", default=None, help="folder of the per-trial reports")
    args = parser.parse_args(argv)
    if any(not s > 0 for s in args.mass_scales):
        raise SystemExit(f"--mass-scales must be positive, got {args.mass_scales}")
    trials = 2 if args.smoke else args.trials
    args.out = output_dir(args)
    reports = args.reports or os.path.join(args.out, "montecarlo_reports")
    controller, config = montecarlo.harness_controller(), montecarlo.loop_config()
    nominal = DashParams.default()
    out = {"plant": "lcp", "trials": trials, "first_seed": args.first_seed,
           "mass_scales": args.mass_scales, "scenarios": {}}
    for name in args.scenarios:
        duration = 0.3 if args.smoke else montecarlo.default_duration(
            name, montecarlo.Distributions())
        runner = montecarlo.Runner(controller, config,
                                   int(round(duration / controller.config.dt)))
        entry = out["scenarios"][name] = {}
        reps = []
        for scale in args.mass_scales:
            label = f"mass x{scale:g}"

            rep = montecarlo.run(
                name, trials, args.first_seed, duration, config, controller,
                batch=args.batch, params=planning_model(scale), plant_params=nominal,
                runner=runner, progress=progress_printer(f"{name} {label}"),
                out_dir=os.path.join(reports, f"models_{name}_mass{scale:g}"))
            reps.append(rep)
            entry[label] = {**summary(rep),
                            "success_low_vs_high_third_of_each_factor": factor_split(rep),
                            "by_thrust_to_weight": by_thrust_to_weight(rep)}
            if len(reps) > 1:
                entry[label]["paired_with_first"] = montecarlo.paired(reps[0], rep)
            write("montecarlo_models_lcp", out, args)


if __name__ == "__main__":
    main()
