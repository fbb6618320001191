"""Every CLI scenario at its full duration, in the ideal loop: the figures the README quotes.

    python benchmarks/scenarios.py                 # hop, hover, fly, traverse, compare
    python benchmarks/scenarios.py --plant mujoco  # the same on MuJoCo (C)
    python benchmarks/scenarios.py --smoke         # 0.3 s of each, JSON to a temp folder
    python benchmarks/scenarios.py --mpc thrust_floor=6.0  # MPCConfig() but that field
    python benchmarks/scenarios.py --only traverse --knobs cap=3000  # other cost weights
    python benchmarks/scenarios.py --only traverse --traverse-accel 0  # the step reference

Writes benchmarks/results/scenarios_<plant>[_<field><value>...][_<knob><value>...]_<backend>.json
(--knobs: every scenario's weights `task.Weights.tuned` with those knobs): for each
scenario its summary (`metrics.summarize`, plus `metrics.passage` for traverse) and its
acceptance checks (`scenarios.check`), and the compare figure, hop over hover injected
effort over the same 10 s (the paper's 26.78 %). One controller (`MPCConfig()`, with
--mpc's fields) and one compiled closed-loop tick serve every scenario, as in the CLI;
float64, plant steps of 5 ms (MuJoCo and MJX integrate them at 1 ms), attitude loop on,
ideal loop otherwise.
"""

import argparse
import dataclasses
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402
from montecarlo_baseline import config_overrides, overrides_suffix, weight_setting  # noqa: E402

from dash_jax import DashParams, mpc, plants, scenarios, sim  # noqa: E402
from dash_jax import task as task_lib  # noqa: E402

KINDS = {"lcp": plants.LCPPlant, "mujoco": plants.MuJoCoPlant, "mjx": plants.MJXPlant}

PAPER_RATIO = 0.2678  # hopping / hovering injected effort, paper Sec. VI-A
DURATIONS = {"hop": 10.0, "hover": 10.0, "fly": 8.0, "traverse": 14.0}


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--plant", choices=sorted(KINDS), default="lcp")
    parser.add_argument("--only", nargs="+", default=list(DURATIONS),
                        help="scenarios to run (compare needs hop and hover)")
    parser.add_argument("--mpc", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="MPCConfig fields other than the default (Python literals); "
                             "the file name gains _<field><value>")
    parser.add_argument("--knobs", default="default",
                        help='cost weights: "default" or knob=value,... (task.Weights.tuned); '
                             "the file name gains _<knob><value>")
    parser.add_argument("--traverse-accel", type=float, default=None, metavar="A",
                        help="the traverse reference speeds up from rest at A [m/s^2] "
                             "(scenarios.traverse's accel; default scenarios.TRAVERSE_ACCEL); "
                             "the file name gains _traverse_accel<A>")
    args = parser.parse_args(argv)
    extra = config_overrides(args.mpc)
    # the traverse's reference ramp: --traverse-accel, else scenarios.traverse's default
    accel = (scenarios.TRAVERSE_ACCEL if args.traverse_accel is None
             else args.traverse_accel)
    knobs = weight_setting(args.knobs)
    params = DashParams.default().validate()
    controller = mpc.Controller(mpc.MPCConfig(**extra))
    config = sim.SimConfig(plant_kind=KINDS[args.plant]())
    tick = (jax.jit(sim.make_tick(controller, config)) if config.plant_kind.jittable
            else sim.make_host_tick(controller, config))
    out = {"mpc_config": {"horizon": controller.config.horizon, "dt": controller.config.dt,
                          "iterations": controller.config.iterations},
           "mpc_overrides": extra, "weight_knobs": knobs,
           "traverse_accel": accel,
           "plant": args.plant, "plant_dt": config.plant_dt, "scenarios": {}}
    for name in args.only:
        duration = 0.3 if args.smoke else DURATIONS[name]
        kwargs = {"accel": accel} if name == "traverse" else {}
        sc = scenarios.SCENARIOS[name](params, duration=duration, **kwargs)
        if knobs:
            sc = dataclasses.replace(sc, task=dataclasses.replace(
                sc.task, weights=task_lib.Weights.tuned(**knobs)))
        start = time.perf_counter()
        res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration, config,
                           tick_fn=tick)
        wall = time.perf_counter() - start
        summary = scenarios.evaluate(name, res, sc)
        checks = {k: (c["value"], c["passed"]) for k, c in summary["checks"].items()}
        summary["wall_s"] = wall
        out["scenarios"][name] = summary
        print(f"{name}: {duration} s simulated in {wall:.1f} s, checks "
              f"{'pass' if all(ok for _, ok in checks.values()) else 'FAIL'}", flush=True)
    if {"hop", "hover"} <= set(args.only):
        hop, hover = out["scenarios"]["hop"], out["scenarios"]["hover"]
        ratio = hop["injected_effort_Ns"] / hover["injected_effort_Ns"]
        out["compare"] = {"duration_s": hop["duration_s"], "ratio": ratio,
                          "paper_ratio": PAPER_RATIO, "passed": ratio <= PAPER_RATIO}
    write(f"scenarios_{args.plant}" + overrides_suffix(extra) + overrides_suffix(knobs)
          + ("" if args.traverse_accel is None else f"_traverse_accel{accel}"), out, args)


if __name__ == "__main__":
    main()
