"""The MPC tick of two versions of the library, timed interleaved in one process.

    python benchmarks/tick_compare.py --base edc4ccf                 # hop and traverse
    python benchmarks/tick_compare.py --base HEAD~1 --scenarios hop --rounds 8
    python benchmarks/tick_compare.py --base HEAD~1 --tag _starts    # ..._starts_cpu.json
    python benchmarks/tick_compare.py --mpc cold_starts_per_tick=0    # a setting against HEAD
    python benchmarks/tick_compare.py --smoke                        # CI: HEAD against itself

Timings on a shared machine drift by 20 to 40 % between runs, so a change to the tick
is measured against its baseline in the same process: `git archive <base>` exports the
base revision's `dash_jax` to a temporary folder as the package `dash_jax_base` (every
`dash_jax` import renamed), and both versions' `Controller.step` (default `MPCConfig`,
float64) are compiled side by side. Each version first runs its own model-following
loop from the scenario's start (each tick from the last plan's knot 1, `--ticks`
ticks), which records the states and controller states it is replayed on; then the
versions replay their ticks in alternating order for `--rounds` rounds, so a load
change hits both alike. Writes benchmarks/results/tick_compare<tag>_<backend>.json: per
scenario the median and p90 tick of each version, the ratio of the medians (this
version over the base), and whether the two loops ended in the same state bit for bit
(a change that only regroups arithmetic can still move the last bits, which a closed
loop then amplifies: such a change is judged by the Monte Carlo harness, not here).
--mpc FIELD=VALUE items replace `MPCConfig` fields of this version's controller only, so
a setting is timed against the default (with --base HEAD, the default of this code).
"""

import argparse
import importlib
import os
import re
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402
from montecarlo_baseline import config_overrides  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BASE_PACKAGE = "dash_jax_base"


def export_base(rev: str, folder: str) -> str:
    """`dash_jax` at git revision `rev` written to folder/dash_jax_base, its imports
    renamed; returns the revision's full hash."""
    full = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    archive = subprocess.run(["git", "archive", full, "dash_jax"], cwd=ROOT, check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", folder], input=archive, check=True)
    os.rename(os.path.join(folder, "dash_jax"), os.path.join(folder, BASE_PACKAGE))
    pattern = re.compile(r"\bdash_jax\b")
    for dirpath, _, files in os.walk(os.path.join(folder, BASE_PACKAGE)):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                with open(path) as f:
                    text = f.read()
                with open(path, "w") as f:
                    f.write(pattern.sub(BASE_PACKAGE, text))
    return full


def model_loop(package: str, scenario: str, ticks: int, overrides=None):
    """(jitted step, task, [(x, controller state, t)] of each tick, final state): the
    version's controller (`MPCConfig` with `overrides`) following its own plan (x = the
    last plan's knot 1)."""
    root = importlib.import_module(package)
    mpc = importlib.import_module(f"{package}.mpc")
    scenarios = importlib.import_module(f"{package}.scenarios")
    sc = getattr(scenarios, scenario)(root.DashParams.default())
    ctrl = mpc.Controller(mpc.MPCConfig(**(overrides or {})))
    step = jax.jit(ctrl.step)
    x = jnp.asarray(sc.x0)
    cs = ctrl.init(sc.task, x)
    replay = []
    for k in range(ticks):
        t = jnp.asarray(ctrl.config.dt * k)
        replay.append((x, cs, t))
        _, cs, _ = step(sc.task, x, t, cs)
        x = cs.X[1]
    return step, sc.task, replay, np.asarray(x)


def compare(scenario: str, ticks: int, rounds: int, overrides=None):
    versions = {tag: model_loop(pkg, scenario, ticks, over)
                for tag, pkg, over in (("base", BASE_PACKAGE, None),
                                       ("this", "dash_jax", overrides))}
    times = {"base": [], "this": []}
    for r in range(rounds):
        for tag in (("base", "this") if r % 2 == 0 else ("this", "base")):
            step, task, replay, _ = versions[tag]
            for x, cs, t in replay:
                start = time.perf_counter()
                jax.block_until_ready(step(task, x, t, cs))
                times[tag].append(time.perf_counter() - start)
    out = {tag: {"median_ms": float(np.median(v) * 1e3),
                 "p90_ms": float(np.percentile(v, 90) * 1e3), "ticks": len(v)}
           for tag, v in times.items()}
    end_base, end_this = versions["base"][3], versions["this"][3]
    out["ratio_of_medians"] = out["this"]["median_ms"] / out["base"]["median_ms"]
    out["same_final_state"] = bool(np.array_equal(end_base, end_this))
    out["final_state_max_difference"] = float(np.max(np.abs(end_base - end_this)))
    print(f"{scenario}: base {out['base']['median_ms']:.2f} ms, this "
          f"{out['this']['median_ms']:.2f} ms, ratio {out['ratio_of_medians']:.3f}, "
          f"same final state {out['same_final_state']}", flush=True)
    return out


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    parser.add_argument("--base", default="HEAD", help="git revision of the baseline")
    parser.add_argument("--scenarios", nargs="+", default=["hop", "traverse"])
    parser.add_argument("--ticks", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--tag", default="", help="suffix of the JSON name")
    parser.add_argument("--mpc", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="MPCConfig overrides of this version's controller")
    args = parser.parse_args(argv)
    overrides = config_overrides(args.mpc)
    if args.smoke:
        args.scenarios, args.ticks, args.rounds = ["hop"], 3, 2
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(["git", "status", "--porcelain", "dash_jax"], cwd=ROOT,
                                check=True, capture_output=True, text=True).stdout.strip())
    with tempfile.TemporaryDirectory(prefix="dash_tick_base_") as folder:
        full = export_base(args.base, folder)
        sys.path.insert(0, folder)
        results = {sc: compare(sc, args.ticks, args.rounds, overrides)
                   for sc in args.scenarios}
    write("tick_compare" + args.tag,
          {"base": full, "this": head, "this_has_uncommitted_changes": dirty,
           "this_mpc_options": overrides,
           "ticks": args.ticks, "rounds": args.rounds, "scenarios": results}, args)


if __name__ == "__main__":
    main()
