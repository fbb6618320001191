"""Seeds of the Monte Carlo harness under two controllers, seed by seed.

    python benchmarks/montecarlo_seeds.py hop \
        --report benchmarks/results/montecarlo_reports/models_gpu/hop_mass1.json.gz \
        --pick crashed:16:48 succeeded:8:24 --mpc-a vane_margin=1.0 --mpc-b vane_margin=0.8
    python benchmarks/montecarlo_seeds.py hop --trials 1000 --batch 500 \
        --mpc-b iterations=1                                  # GPU: seeds 0 to 999
    python benchmarks/montecarlo_seeds.py hop --report ... --smoke

A thousand-trial run on a GPU finds where a controller fails; a CPU can then rerun a
sample of those seeds (`--pick KIND:START:STOP`: the report's crashed, succeeded or
failed seeds, in seed order, that slice) under the harness's controller with two sets of
`MPCConfig` overrides, the same seeds for both (`montecarlo.run(seeds=...)`), and compare
them trial by trial (`montecarlo.paired`, exact sign test). Such a sample is enriched in
failures, so its rates are not the distribution's; the paired comparison is what it is
for. A trial rerun on another machine may end otherwise (the closed loop turns rounding
into another trajectory), so both arms run here. Writes
benchmarks/results/montecarlo_seeds_<scenario>_<tag>_<backend>.json: the seeds, each
arm's options, rates, failed checks and per-seed outcomes, and the paired comparison.

Without a report, `--trials N` (and `--first-seed`) runs the seeds first .. first + N - 1
of the default distributions under both arms: the paired comparison of two controllers
over the distribution itself, in batches of `--batch` (a GPU run). `--draws GROUP`
draws one factor group alone (`montecarlo.factor_arms`: "noise" is the sensor noise on
top of the loop's mean latency and rotor lag, no push, no model error), so a lever can
be judged on the failure it is meant for.
"""

import argparse
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402
from montecarlo_baseline import (  # noqa: E402
    config_overrides,
    load_report,
    overrides_suffix,
    progress_printer,
    save_report,
)

from dash_jax import montecarlo, scenarios  # noqa: E402

KINDS = {"crashed": lambda r: r["crashed"], "succeeded": lambda r: r["success"],
         "failed": lambda r: not r["success"]}


def pick(report: dict, specs) -> list[int]:
    """The seeds named by `specs` ("KIND:START:STOP", KIND one of `KINDS`), in order."""
    rows = sorted(report["results"], key=lambda r: r["seed"])
    seeds = []
    for spec in specs:
        kind, start, stop = spec.split(":")
        if kind not in KINDS:
            raise SystemExit(f"--pick {spec!r}: KIND must be one of {sorted(KINDS)}")
        chosen = [r["seed"] for r in rows if KINDS[kind](r)][int(start):int(stop)]
        seeds += [s for s in chosen if s not in seeds]
    if not seeds:
        raise SystemExit(f"--pick {specs}: no seeds")
    return seeds


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("scenario", choices=sorted(scenarios.SCENARIOS))
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--report", help="a montecarlo report (.json[.gz]) to --pick from")
    source.add_argument("--trials", type=int, help="seeds first-seed .. + trials - 1")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=None, help="trials per batch")
    parser.add_argument("--pick", nargs="+", default=["crashed:0:16", "succeeded:0:8"])
    parser.add_argument("--mpc-a", nargs="*", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--mpc-b", nargs="*", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--draws", default="all", choices=list(montecarlo.factor_arms()),
                        help="the distributions: a factor arm of montecarlo.factor_arms() "
                             '(default "all", the default distributions)')
    parser.add_argument("--tag", default=None, help="file name tag (default from --mpc-b)")
    parser.add_argument("--save-reports", action="store_true",
                        help="also write each arm's per-trial report, gzipped, to --out")
    args = parser.parse_args(argv)
    if args.report is not None:
        if args.first_seed:
            raise SystemExit("--first-seed goes with --trials; --report picks its seeds")
        seeds = pick(load_report(args.report), args.pick)
    else:
        if args.trials < 1:
            raise SystemExit(f"--trials must be >= 1, got {args.trials}")
        seeds = list(range(args.first_seed, args.first_seed + args.trials))
    seeds = seeds[:2 if args.smoke else None]
    duration = 0.3 if args.smoke else None
    arms = {"a": config_overrides(args.mpc_a), "b": config_overrides(args.mpc_b)}
    tag = args.tag or overrides_suffix(arms["b"])[1:] or "default"
    tag = tag if args.draws == "all" else f"{args.draws}_{tag}"
    dist = montecarlo.factor_arms()[args.draws]
    out = {"scenario": args.scenario, "draws": args.draws, "report": args.report,
           "pick": args.pick if args.report else None, "seeds": seeds, "arms": {}}
    args.out = output_dir(args)
    reps = []
    for label, opts in arms.items():
        rep = montecarlo.run(args.scenario, len(seeds), duration=duration,
                             controller=montecarlo.harness_controller(dist, **opts),
                             dist=dist, seeds=seeds,
                             batch=args.batch,
                             progress=progress_printer(f"{args.scenario} {label}"))
        reps.append(rep)
        out["arms"][label] = {
            "mpc_options": opts, **{k: rep[k] for k in (
                "trials", "success_rate", "crash_rate", "failed_checks", "wall_s", "device")},
            "outcomes": {r["seed"]: {"success": r["success"], "crashed": r["crashed"]}
                         for r in rep["results"]}}
        if args.save_reports:
            save_report(rep, args.out, f"montecarlo_seeds_{args.scenario}_{tag}_{label}")
        print(f"{args.scenario} {label} {opts}: success {rep['success_rate']:.3f}, "
              f"crashes {rep['crash_rate']:.3f}", flush=True)
    out["paired"] = montecarlo.paired(*reps)
    write(f"montecarlo_seeds_{args.scenario}_{tag}", out, args)


if __name__ == "__main__":
    main()
