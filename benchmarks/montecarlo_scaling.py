"""Scaling of the sharded Monte Carlo over the devices of one process: traverse trials
per second on 1, 2, 4 and 8 devices, and whether every trial's result stays the same.

    python benchmarks/montecarlo_scaling.py                  # GPUs: 8192 trials, 1.5 s
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
        python benchmarks/montecarlo_scaling.py --small --trials 16 --duration 0.6 \\
        --devices 1 2 4                                      # CPU: 4 forced host devices
    python benchmarks/montecarlo_scaling.py --smoke          # 4 trials of 0.3 s, --small

For each device count k it runs `montecarlo.run("traverse", trials, seed=0, duration,
devices=jax.local_devices()[:k], batch=batch_per_device * k)` and writes
benchmarks/results/montecarlo_scaling_<backend>.json, rewritten after every count, with
per count:
- wall_s: the whole run, compile included;
- compile_s: the first batch's wall time minus a steady batch's (the median of the
  later batches): tracing and XLA compilation of the sharded program, or its load from
  JAX's persistent cache when one is set (`compilation_cache` says which);
- trials_per_s: the steady throughput, trials of the later batches over their wall
  time. It is the harness's end to end rate: drawing, building and evaluating trials on
  the host (one thread) are included, as in `dash-jax montecarlo`;
- scaling_efficiency: (trials_per_s[k] / trials_per_s[1]) / k;
and `identical_across_device_counts`: whether every trial's success and metrics are the
same on every count as on one device (floats equal to `RTOL` relative, `ATOL`
absolute, the tolerances of tests/test_montecarlo.py), with the largest difference.
One device is the reference unless --devices leaves it out (to measure 1 in one call
and 2 4 8 in another, into another --out): then the smallest count measured is
(`reference_devices`), and the efficiency is (trials_per_s[k] / trials_per_s[ref]) /
(k / ref).

The trials are short (1.5 s by default, a traverse trial lasts 22 s): this measures
throughput, and their success means nothing (the strip is never reached); the rates at
full length come from benchmarks/montecarlo_baseline.py. Every batch of a count has the
same size (trials a multiple of the batch; a shorter last batch would compile again),
and a count runs at least two batches so that its steady rate and compile time exist.

JAX fixes its devices when it starts: on a CPU, force several host devices with
XLA_FLAGS as above. They share the CPU's cores, so a CPU run checks that sharding
changes no trial, not how the harness scales; `--smoke` measures the devices there are
(one on CI).
"""

import argparse
import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, device_name, write  # noqa: E402

from dash_jax import montecarlo, mpc  # noqa: E402

SCENARIO = "traverse"
COUNTS = (1, 2, 4, 8)  # device counts measured by default (those that exist)
BATCH_PER_DEVICE = {"cpu": 2}  # trials per device and batch; 256 on other platforms
GPU_BATCH_PER_DEVICE = 256
SMALL = {"horizon": 5, "iterations": 2}  # MPCConfig of --small (tests/test_montecarlo.py)
SMOKE = {"trials": 4, "duration": 0.3, "batch_per_device": 1}
RTOL, ATOL = 1e-9, 1e-12  # equal floats across device counts


def counts_to_run(requested, available, trials, per_device):
    """The device counts to measure: `requested`, else those of `COUNTS` that exist and
    give at least two batches. ValueError for a count that does not exist, does not
    divide the trials into equal batches, or gives a single batch."""
    if requested is None:
        return [k for k in COUNTS if k <= available and trials >= 2 * per_device * k]
    for k in requested:
        if not 1 <= k <= available:
            raise ValueError(f"--devices {k}: this process has {available} device(s) "
                             "(on a CPU set XLA_FLAGS=--xla_force_host_platform_device_"
                             "count=N before starting)")
        if trials % (per_device * k) or trials < 2 * per_device * k:
            raise ValueError(f"--trials {trials} must be a multiple of the batch "
                             f"{per_device * k} (--batch-per-device {per_device} x {k} "
                             "devices) and at least two batches")
    return sorted(set(requested))


def measure(trials, duration, controller, devices, batch):
    """(report, timing) of one `montecarlo.run` over `devices`: the wall time after
    every batch gives the first batch's time and the steady ones'."""
    marks = []
    start = time.perf_counter()
    rep = montecarlo.run(SCENARIO, trials, seed=0, duration=duration, controller=controller,
                         batch=batch, devices=devices,
                         progress=lambda done, total, rep: marks.append(time.perf_counter()))
    ends = np.asarray(marks) - start
    first, steady = float(ends[0]), np.diff(ends)
    timing = {"devices": len(devices), "device": rep["device"], "batch": batch,
              "batches": len(ends), "wall_s": float(ends[-1]), "first_batch_s": first,
              "steady_batch_s": float(np.median(steady)),
              "compile_s": first - float(np.median(steady)),
              "trials_per_s": (trials - batch) / float(ends[-1] - first)}
    print(f"{len(devices)} device(s): {timing['trials_per_s']:.2f} trials/s, compile "
          f"{timing['compile_s']:.1f} s, wall {timing['wall_s']:.1f} s", flush=True)
    return rep, timing


def largest_difference(reference, other):
    """(equal, largest difference) of two runs' per-trial success and metrics."""
    worst = {"relative": 0.0, "absolute": 0.0, "seed": None, "field": None}
    equal = True
    for a, b in zip(reference, other, strict=True):
        fields = [("success", a["success"], b["success"])] + [
            (k, v, b["metrics"][k]) for k, v in a["metrics"].items()]
        for field, x, y in fields:
            if isinstance(x, float) and isinstance(y, float):
                if x == y or (math.isnan(x) and math.isnan(y)):
                    continue
                diff = abs(x - y)
                rel = diff / max(abs(x), abs(y))
                if diff > ATOL + RTOL * max(abs(x), abs(y)):
                    equal = False
                if rel > worst["relative"]:
                    worst = {"relative": rel, "absolute": diff, "seed": a["seed"],
                             "field": field}
            elif x != y:
                equal = False
                worst = {"relative": math.inf, "absolute": None, "seed": a["seed"],
                         "field": field, "values": [x, y]}
    return equal, worst


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--trials", type=int, default=8192,
                        help="traverse trials per device count (smoke 4)")
    parser.add_argument("--duration", type=float, default=1.5,
                        help="[s] of each trial (smoke 0.3); a throughput measurement")
    parser.add_argument("--devices", type=int, nargs="+", default=None,
                        help="device counts (default 1 2 4 8, those that exist)")
    parser.add_argument("--batch-per-device", type=int, default=None,
                        help=f"trials per device and batch (default "
                             f"{BATCH_PER_DEVICE['cpu']} on a CPU, {GPU_BATCH_PER_DEVICE} "
                             f"otherwise; smoke {SMOKE['batch_per_device']})")
    parser.add_argument("--small", action="store_true",
                        help=f"MPCConfig{SMALL} instead of the harness's controller "
                             "(quick CPU checks)")
    args = parser.parse_args(argv)
    if args.smoke:
        args.small = True
    trials = SMOKE["trials"] if args.smoke else args.trials
    duration = SMOKE["duration"] if args.smoke else args.duration
    local = jax.local_devices()
    per_device = args.batch_per_device or (
        SMOKE["batch_per_device"] if args.smoke
        else BATCH_PER_DEVICE.get(local[0].platform, GPU_BATCH_PER_DEVICE))
    counts = counts_to_run(args.devices, len(local), trials, per_device)
    if not counts:
        raise ValueError(f"--trials {trials} gives no device count two batches of "
                         f"--batch-per-device {per_device} per device")
    controller = (mpc.Controller(mpc.MPCConfig(**SMALL)) if args.small
                  else montecarlo.harness_controller())
    out = {"scenario": SCENARIO, "device": device_name(), "available_devices": len(local),
           "trials": trials, "duration_s": duration,
           "ticks": int(round(duration / controller.config.dt)),
           "batch_per_device": per_device, "reference_devices": counts[0],
           "controller": "small" if args.small else "harness",
           "mpc": {"horizon": controller.config.horizon,
                   "iterations": controller.config.iterations},
           "compilation_cache": jax.config.jax_compilation_cache_dir,
           "identical_tolerance": {"rtol": RTOL, "atol": ATOL}, "counts": []}
    reference = None
    for k in counts:
        rep, timing = measure(trials, duration, controller, local[:k], per_device * k)
        if reference is None:
            reference = rep["results"]
            out["identical_across_device_counts"], out["largest_difference"] = True, {
                "devices": k, "relative": 0.0, "absolute": 0.0, "seed": None,
                "field": None}
        equal, worst = largest_difference(reference, rep["results"])
        base = out["counts"][0]["trials_per_s"] if out["counts"] else timing["trials_per_s"]
        timing["scaling_efficiency"] = timing["trials_per_s"] / base / (k / counts[0])
        timing["identical_to_one_device"], timing["largest_difference"] = equal, worst
        out["counts"].append(timing)
        out["identical_across_device_counts"] &= equal
        if worst["relative"] > out["largest_difference"]["relative"]:
            out["largest_difference"] = {"devices": k, **worst}
        write("montecarlo_scaling", out, args)
    if not out["identical_across_device_counts"]:
        print(f"sharding changed a trial: {out['largest_difference']}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
