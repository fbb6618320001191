"""Shared timing helpers for the benchmark scripts (not part of the library)."""

import json
import os
import platform
import time

import jax
import numpy as np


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


def device_name():
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


def write(name, payload):
    payload = {"device": device_name(), "jax": jax.__version__,
               "cpu": platform.processor() or platform.machine(), **payload}
    here = os.path.dirname(os.path.abspath(__file__))
    out = os.environ.get("DASH_BENCH_OUT", os.path.join(here, "results"))
    os.makedirs(out, exist_ok=True)
    backend = jax.devices()[0].platform
    path = os.path.join(out, f"{name}_{backend}.json")
    with open(path, "w") as f:
        json.dump(payload, f, indent=2)
    print(json.dumps(payload, indent=2))
    print(f"wrote {path}")
    return path
