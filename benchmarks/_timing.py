"""Shared helpers of the benchmark scripts (not part of the library): timing, the
`--smoke` / `--out` options every script takes, and the JSON writer."""

import argparse
import json
import os
import platform
import signal
import tempfile
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
CHECKOUT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def warn_if_not_checkout():
    """Warn when `dash_jax` is imported from somewhere other than this checkout: a script
    run as `python benchmarks/x.py` has benchmarks/ on its path, not the checkout, so a
    non-editable install (an older copy) would silently be the library measured."""
    import dash_jax

    source = os.path.dirname(os.path.dirname(os.path.realpath(dash_jax.__file__)))
    if source != os.path.realpath(CHECKOUT):
        warnings.warn(f"dash_jax is imported from {source}, not from this checkout "
                      f"({CHECKOUT}): results describe that copy; `pip install -e .` or "
                      f"PYTHONPATH={CHECKOUT} measures this one", stacklevel=1)


warn_if_not_checkout()


def timeit(fn, *args, repeats=50, warmup=3):
    """Median and p99 wall time [s] of fn(*args) with results blocked on."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return {"median_s": float(np.median(times)), "p99_s": float(np.percentile(times, 99)),
            "repeats": repeats}


def cast(tree, dtype):
    """Every floating leaf of `tree` as a jax array of `dtype` (other leaves kept)."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(
        jnp.asarray(a).dtype, jnp.floating) else a, tree)


def device_name():
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def add_output_args(parser: argparse.ArgumentParser):
    """--smoke (tiny sizes; CI runs it) and --out (the JSON folder)."""
    parser.add_argument("--smoke", action="store_true",
                        help="tiny sizes and few repetitions, to check that the script runs; "
                             "writes to --out or a temporary folder, never to "
                             "benchmarks/results/")
    parser.add_argument("--out", default=None,
                        help="folder of the JSON (default $DASH_BENCH_OUT, else "
                             "benchmarks/results/; with --smoke a temporary folder)")
    return parser


def output_dir(args) -> str:
    """The folder a run writes to: --out, else a fresh temporary folder for a smoke run
    (its numbers are not results), else $DASH_BENCH_OUT or benchmarks/results/."""
    if args.out:
        return args.out
    if args.smoke:
        return tempfile.mkdtemp(prefix="dash_bench_smoke_")
    return os.environ.get("DASH_BENCH_OUT", RESULTS)


def interrupt_on_sigterm():
    """Make SIGTERM raise KeyboardInterrupt, as SIGINT does, so a run stopped by
    `timeout` (which sends SIGTERM) unwinds through its `finally` blocks and still
    writes what it measured. The handler runs once the Python interpreter gets control,
    i.e. after the XLA program in flight returns."""

    def handler(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one cannot cut the write
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def write(name, payload, args=None):
    """Write `payload` (plus device, versions, CPU and the smoke flag) to
    <output_dir(args)>/<name>_<backend>.json (without args: $DASH_BENCH_OUT, else
    benchmarks/results/)."""
    payload = {"device": device_name(), "jax": jax.__version__,
               "cpu": platform.processor() or platform.machine(),
               **({} if args is None else {"smoke": args.smoke}), **payload}
    out = os.environ.get("DASH_BENCH_OUT", RESULTS) if args is None else output_dir(args)
    os.makedirs(out, exist_ok=True)
    backend = jax.devices()[0].platform
    path = os.path.join(out, f"{name}_{backend}.json")
    with open(path + ".part", "w") as f:  # replaced whole: never a truncated result file
        json.dump(payload, f, indent=2)
    os.replace(path + ".part", path)
    print(json.dumps(payload, indent=2))
    print(f"wrote {path}")
    return path
