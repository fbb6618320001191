"""Monte Carlo baseline of the controller: success and crash rates per scenario.

    python benchmarks/montecarlo_baseline.py --trials 200            # LCP plant
    python benchmarks/montecarlo_baseline.py --trials 50 --plant mjx # MJX plant
    python benchmarks/montecarlo_baseline.py --trials 50 --plant mujoco  # MuJoCo (C),
                                                     # trials one by one (no GPU needed)
    python benchmarks/montecarlo_baseline.py --smoke                  # 2 short trials
    python benchmarks/montecarlo_baseline.py --controller baseline    # the loop before
                                                                      # issue 13's levers
    python benchmarks/montecarlo_baseline.py --iterations 2           # 2 per tick
    python benchmarks/montecarlo_baseline.py --mpc thrust_gain_rate=0 # any MPCConfig field

Runs `montecarlo.run` with the default distributions (`montecarlo.Distributions`) and
the default controller for each scenario, seeds 0 .. trials - 1, and writes
benchmarks/results/montecarlo_<plant>_<backend>.json: per scenario the trials, success
and crash rates with 95 % intervals, the checks that failed (counts), the crash
reasons, the factors whose range splits success most (success rate in the lower and
upper third of each factor's range) and the wall time; the full per-trial reports go to
--reports (default: next to the JSON, in montecarlo_reports/).

The JSON is rewritten after every scenario, so a run that is cut off keeps the
scenarios it finished. A run of some scenarios keeps the other scenarios of an earlier
file in the same folder when that file has the same plant, controller and trial count
(a 50-trial MJX run can be split over two device calls); the script prints which.
"""

import argparse
import ast
import gzip
import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, output_dir, write  # noqa: E402

from dash_jax import montecarlo, mpc, plants  # noqa: E402
from dash_jax import task as task_lib  # noqa: E402

KINDS = {"lcp": plants.LCPPlant, "mjx": plants.MJXPlant, "mujoco": plants.MuJoCoPlant}
# the controller and loop options of each --controller choice
CONTROLLERS = {"current": ({}, {}),
               "baseline": ({"compensate_delay": False}, {"rotor_lead": 0.0})}


def config_overrides(items, config_class=mpc.MPCConfig) -> dict:
    """{field: value} of FIELD=VALUE items naming fields of config_class (`MPCConfig`
    by default, `sim.SimConfig` for the loop's; Python literals)."""
    out = {}
    for item in items:
        field, _, value = item.partition("=")
        if field not in config_class.__dataclass_fields__ or not value:
            raise SystemExit(f"{item!r}: expected FIELD=VALUE with a "
                             f"{config_class.__name__} field")
        out[field] = ast.literal_eval(value)
    return out


def weight_setting(text: str) -> dict:
    """{knob: value} of a --knobs item (`task.Weights.tuned`): "default" or
    "knob=value,knob=value"."""
    if text == "default":
        return {}
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name not in task_lib.WEIGHT_KNOBS or not value:
            raise SystemExit(f"--knobs {text!r}: expected knob=value items, knobs "
                             f"{list(task_lib.WEIGHT_KNOBS)}")
        out[name] = float(value)
    return out


def overrides_suffix(overrides: dict) -> str:
    """The file-name part of `config_overrides`' fields: "_<field><value>" each, in order
    (a tuple's entries joined by "-", so the name holds no spaces or brackets)."""
    text = lambda v: "-".join(map(str, v)) if isinstance(v, (tuple, list)) else str(v)
    return "".join(f"_{k}{text(v)}" for k, v in overrides.items())


def save_report(rep: dict, folder: str, name: str) -> str:
    """Write a `montecarlo.run` report, gzipped, to folder/name.json.gz; returns the path."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"{name}.json.gz")
    with gzip.open(path, "wt") as f:
        json.dump(rep, f)
    return path


def load_report(path: str) -> dict:
    """A report written by `save_report` (gzipped) or `montecarlo.write_report` (JSON)."""
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)


def progress_printer(label: str, unit: str = "trials"):
    """A `montecarlo.run` progress callback that prints the label, the trials done and
    the running success and crash rates after every batch."""

    def progress(done, total, rep):
        print(f"{label}: {done}/{total} {unit}, success {rep['success_rate']:.3f}, "
              f"crashes {rep['crash_rate']:.3f}, {rep['wall_s']:.0f} s", flush=True)

    return progress


def factor_split(rep):
    """{factor: (success in its lowest third, in its highest third)}, most split first."""
    out = {}
    for name, (values, success) in montecarlo.factor_table(rep).items():
        lo, hi = np.quantile(values, [1 / 3, 2 / 3])
        low, high = success[values <= lo], success[values >= hi]
        if low.size and high.size and hi > lo:
            out[name] = (float(low.mean()), float(high.mean()))
    return dict(sorted(out.items(), key=lambda kv: -abs(kv[1][0] - kv[1][1])))


def summary(rep):
    """The JSON entry of one run's report: rates with 95 % intervals, failed checks,
    crash reasons, failed seeds, wall time."""
    crashes = {}
    for r in rep["results"]:
        if r["crash_reason"]:
            crashes[r["crash_reason"]] = crashes.get(r["crash_reason"], 0) + 1
    return {**{k: rep[k] for k in ("trials", "duration_s", "device", "success_rate",
                                   "success_ci95", "crash_rate", "crash_ci95",
                                   "failed_checks", "wall_s")},
            "crash_reasons": crashes, "failed_seeds": [r["seed"] for r in rep["failed"]]}


def earlier_scenarios(args, label, trials):
    """The scenarios of an earlier JSON of this label in the output folder, when it ran
    the same plant, controller and trial count; else {}."""
    path = os.path.join(args.out, f"montecarlo_{label}_{jax.devices()[0].platform}.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        earlier = json.load(f)
    if (earlier.get("plant"), earlier.get("controller"), earlier.get("trials"),
            earlier.get("smoke")) != (args.plant, args.controller, trials, args.smoke):
        return {}
    kept = {k: v for k, v in earlier["scenarios"].items() if k not in args.scenarios}
    if kept:
        print(f"keeping {sorted(kept)} from {path}", flush=True)
    return kept


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--trials", type=int, default=200)
    parser.add_argument("--plant", choices=sorted(KINDS), default="lcp")
    parser.add_argument("--scenarios", nargs="+", default=["hop", "fly", "traverse"])
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--controller", choices=sorted(CONTROLLERS), default="current")
    parser.add_argument("--reports", default=None, help="folder of the per-trial reports")
    parser.add_argument("--iterations", type=int, default=None,
                        help="iLQR iterations per tick (default: MPCConfig's); the label "
                             "gains _it<N>")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="seeds first .. first + trials - 1 (the label gains _from<N>)")
    parser.add_argument("--cold-starts", type=float, nargs="*", default=None,
                        help="MPCConfig.cold_starts (thrust-to-weight ratios of the extra "
                             "starts; default MPCConfig's; solved MPCConfig.cold_starts_per_tick "
                             "per tick in turn, --mpc cold_starts_per_tick=0 for all); the "
                             "label gains _cold<F>_...")
    parser.add_argument("--mpc", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="other MPCConfig fields (Python literals), e.g. "
                             "thrust_gain_rate=0; the label gains _<field><value>")
    args = parser.parse_args(argv)
    trials = 2 if args.smoke else args.trials
    extra = config_overrides(args.mpc)
    mpc_options, loop_options = CONTROLLERS[args.controller]
    if args.iterations is not None:
        mpc_options = {**mpc_options, "iterations": args.iterations}
    if args.cold_starts is not None:
        mpc_options = {**mpc_options, "cold_starts": tuple(args.cold_starts)}
    mpc_options = {**mpc_options, **extra}
    config = montecarlo.loop_config(plant_kind=KINDS[args.plant](), **loop_options)
    controller = montecarlo.harness_controller(**mpc_options)
    label = args.plant + ("" if args.controller == "current" else f"_{args.controller}") + (
        "" if args.iterations is None else f"_it{args.iterations}") + (
        "" if args.cold_starts is None
        else "_cold" + "_".join(f"{f:g}" for f in args.cold_starts)) + (
        f"_from{args.first_seed}" if args.first_seed else "") + overrides_suffix(extra)
    args.out = output_dir(args)  # one folder for every write below, smoke runs included
    reports = args.reports or os.path.join(args.out, "montecarlo_reports")
    out = {"plant": args.plant, "trials": trials, "controller": args.controller,
           "mpc_options": mpc_options, "loop_options": loop_options,
           "scenarios": earlier_scenarios(args, label, trials)}
    for name in args.scenarios:
        duration = 0.3 if args.smoke else None
        rep = montecarlo.run(name, trials, args.first_seed, duration, config, controller,
                             batch=args.batch, out_dir=os.path.join(reports, label),
                             progress=progress_printer(name))
        out["scenarios"][name] = {
            **summary(rep), "success_low_vs_high_third_of_each_factor": factor_split(rep)}
        write(f"montecarlo_{label}", out, args)


if __name__ == "__main__":
    main()
