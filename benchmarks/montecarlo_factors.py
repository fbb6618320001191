"""Which factors fail the controller: the Monte Carlo with each factor group alone.

    python benchmarks/montecarlo_factors.py --trials 256              # LCP plant
    python benchmarks/montecarlo_factors.py --scenarios hop --arms mean push
    python benchmarks/montecarlo_factors.py --scenarios hop --arms push \
        --knobs default tvel=50 tvel=50,att=200                       # weight settings
    python benchmarks/montecarlo_factors.py --scenarios hop --arms all \
        --mpc "cold_starts=(1.0,)" --knobs default cap=3000          # another controller
    python benchmarks/montecarlo_factors.py --scenarios hop --sim attitude_filter=0.2
    python benchmarks/montecarlo_factors.py --scenarios hop --seeds 5 17 142  # these seeds
    python benchmarks/montecarlo_factors.py --scenarios traverse --traverse-accel 0  # step
    python benchmarks/montecarlo_factors.py --smoke                   # 2 short trials

For each scenario, runs `montecarlo.run` once per arm of `montecarlo.factor_arms()`:
"mean" (no draws; the loop's mean latency and rotor lag, which the controller assumes),
one arm per group of `montecarlo.FACTOR_GROUPS` (model error, timing, noise, start,
push, command) drawn alone on top of "mean", and "all" (the default distributions).
Every arm runs the same controller, trial length and seeds 0 .. trials - 1 (--seeds:
the listed ones) with one compiled batch (`montecarlo.Runner`), so the arms differ by
their draws alone. With
--knobs, every seed of an arm runs once per weight setting (`task.Weights.tuned` knobs,
traced, so one compiled batch holds them side by side; "default" is
`Weights.default()`); --mpc FIELD=VALUE items replace `MPCConfig` fields of the
harness's controller for every arm, --sim FIELD=VALUE items `sim.SimConfig` fields of
its loop (`montecarlo.loop_config`), --traverse-accel the traverse reference's speed-up
from rest (it sets `scenarios.TRAVERSE_ACCEL`, the default of `scenarios.traverse`, for
the run). Writes
benchmarks/results/montecarlo_factors_<plant>_<backend>.json (--tag: a suffix),
rewritten after every arm: per scenario, setting and arm the success and crash rates
with 95 % intervals, the failed checks, the crash reasons and the wall time
(--save-reports: also each arm's per-trial report, gzipped, beside it).
"""

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402
from montecarlo_baseline import (  # noqa: E402
    KINDS,
    config_overrides,
    progress_printer,
    save_report,
    summary,
    weight_setting,
)

from dash_jax import montecarlo, scenarios, sim  # noqa: E402
from dash_jax import task as task_lib  # noqa: E402


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    arms = list(montecarlo.factor_arms())
    parser.add_argument("--trials", type=int, default=256)
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="run these seeds instead of 0 .. trials - 1 (e.g. an earlier "
                             "run's failed seeds)")
    parser.add_argument("--plant", choices=sorted(KINDS), default="lcp")
    parser.add_argument("--scenarios", nargs="+", default=["hop", "fly", "traverse"])
    parser.add_argument("--arms", nargs="+", choices=arms, default=arms)
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--knobs", nargs="+", default=["default"],
                        help='weight settings: "default" or knob=value,... (task.Weights.tuned)')
    parser.add_argument("--mpc", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="MPCConfig overrides of the harness's controller, every arm")
    parser.add_argument("--sim", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="sim.SimConfig overrides of the harness's loop, every arm")
    parser.add_argument("--traverse-accel", type=float, default=None, metavar="A",
                        help="the traverse reference speeds up from rest at A [m/s^2] "
                             f"(default scenarios.TRAVERSE_ACCEL, {scenarios.TRAVERSE_ACCEL})")
    parser.add_argument("--tag", default="", help="suffix of the JSON name")
    parser.add_argument("--save-reports", action="store_true",
                        help="also write each scenario and arm's per-trial report, gzipped, "
                             "to --out")
    args = parser.parse_args(argv)
    if args.traverse_accel is not None:
        scenarios.TRAVERSE_ACCEL = args.traverse_accel
    settings = {text: weight_setting(text) for text in args.knobs}
    seeds = args.seeds[:2] if args.smoke and args.seeds else args.seeds
    trials = len(seeds) if seeds else 2 if args.smoke else args.trials
    args.out = output_dir(args)
    dist = montecarlo.Distributions()
    sim_options = config_overrides(args.sim, sim.SimConfig)
    config = montecarlo.loop_config(plant_kind=KINDS[args.plant](), **sim_options)
    overrides = config_overrides(args.mpc)
    controller = montecarlo.harness_controller(dist, **overrides)
    out = {"plant": args.plant, "trials": trials, "seeds": seeds, "mpc_options": overrides,
           "sim_options": sim_options, "traverse_accel": scenarios.TRAVERSE_ACCEL,
           "arms": {
        name: {f: getattr(d, f) for g in montecarlo.FACTOR_GROUPS.values() for f in g}
        for name, d in montecarlo.factor_arms(dist).items() if name in args.arms},
        "knobs": settings, "scenarios": {}}
    for name in args.scenarios:
        duration = 0.3 if args.smoke else montecarlo.default_duration(name, dist)
        runner = None
        if config.plant_kind.jittable:
            ticks = int(round(duration / controller.config.dt))
            runner = montecarlo.Runner(controller, config, ticks)
        out["scenarios"][name] = {text: {} for text in settings}
        variants = [task_lib.Weights.tuned(**knobs) for knobs in settings.values()]
        for arm in args.arms:
            rep = montecarlo.run(name, trials, 0, duration, config, controller,
                                 montecarlo.factor_arms(dist)[arm], args.batch,
                                 progress=progress_printer(f"{name} {arm}", "runs"),
                                 runner=runner,
                                 weights=variants if len(variants) > 1 else None,
                                 seeds=seeds)
            parts = montecarlo.split_variants(rep, len(variants))
            if args.save_reports:
                save_report(rep, args.out,
                            f"montecarlo_factors_{args.plant}{args.tag}_{name}_{arm}")
            for text, part in zip(settings, parts, strict=True):
                out["scenarios"][name][text][arm] = summary(part)
                print(f"  {text}: success {part['success_rate']:.3f}, crashes "
                      f"{part['crash_rate']:.3f}", flush=True)
            write(f"montecarlo_factors_{args.plant}{args.tag}", out, args)


if __name__ == "__main__":
    main()
