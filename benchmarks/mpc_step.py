"""Benchmark of the CI-MPC: tick latency, compile time, closed-loop speed, batch throughput.

    python benchmarks/mpc_step.py                 # CPU, float64 and float32
    python benchmarks/mpc_step.py --duration 2 --sizes 1 16   # smoke run

Writes benchmarks/results/mpc_step_<backend>.json with
- tick latency of the jitted `Controller.step` (median, p99, iterations per tick),
  replayed on the states of a closed-loop `hop` and `traverse` run, float64 and float32;
- jit compile time of `Controller.step`, cold and from JAX's persistent compilation
  cache (two fresh processes sharing a cache folder);
- closed-loop simulation speed (simulated seconds per wall second, plant at 5 ms);
- batched throughput: controllers stepped per second for 1 .. 4096 robots (vmapped; on
  CPU batches above 256 run as chunks of 256, see contact_step.py).
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import write  # noqa: E402

from dash_jax import DashParams, mpc, scenarios, sim  # noqa: E402

CHUNK = 256


def _cast(tree, dtype):
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(
        jnp.asarray(a).dtype, jnp.floating) else a, tree)


def closed_loop(params, name, duration):
    controller = mpc.Controller(mpc.MPCConfig())
    sc = scenarios.SCENARIOS[name](params, duration=duration)
    start = time.perf_counter()
    res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration)
    wall = time.perf_counter() - start
    s = sim.summarize(res)
    return sc, res, {"simulated_s": sc.duration, "wall_s_including_compile": wall,
                     "real_time_factor_after_compile": s["real_time_factor"],
                     "hops": s["hops"]}


def tick_latency(params, sc, res, dtype):
    """Replay the run's measured states through the jitted controller, in order."""
    controller = mpc.Controller(mpc.MPCConfig())
    task = _cast(sc.task, dtype)
    step = jax.jit(controller.step)
    n = int(round(controller.config.dt / res.plant_dt))
    states = np.asarray(res.X[n - 1::n], dtype)
    x0 = jnp.asarray(sc.x0, dtype)
    cs = controller.init(task, x0)
    jax.block_until_ready(step(task, x0, jnp.asarray(0.0, dtype), cs))
    times, iters = [], []
    for i, x in enumerate(states):
        t = time.perf_counter()
        _, cs, info = step(task, jnp.asarray(x), jnp.asarray(i * controller.config.dt, dtype),
                           cs)
        jax.block_until_ready(cs.U)
        times.append(time.perf_counter() - t)
        iters.append(int(info.iterations))
    times = np.asarray(times)
    return {"median_ms": float(np.median(times) * 1e3),
            "p99_ms": float(np.percentile(times, 99) * 1e3),
            "iterations_mean": float(np.mean(iters)), "ticks": len(times),
            "median_ms_per_iteration": float(np.median(times / np.maximum(iters, 1)) * 1e3)}


def compile_time(cache_dir):
    """Seconds to trace + compile + run one `Controller.step` in a fresh process."""
    code = (
        "import time, jax\n"
        "jax.config.update('jax_enable_x64', True)\n"
        f"jax.config.update('jax_compilation_cache_dir', {cache_dir!r})\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
        "from dash_jax import DashParams, mpc, scenarios\n"
        "p = DashParams.default(); sc = scenarios.hop(p)\n"
        "c = mpc.Controller(mpc.MPCConfig()); cs = c.init(sc.task, sc.x0)\n"
        "t = time.perf_counter()\n"
        "jax.block_until_ready(jax.jit(c.step)(sc.task, sc.x0, 0.0, cs))\n"
        "print(time.perf_counter() - t)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def throughput(params, sc, res, sizes, dtype, out):
    controller = mpc.Controller(mpc.MPCConfig())
    task = _cast(sc.task, dtype)
    gpu = jax.devices()[0].platform == "gpu"
    n = int(round(controller.config.dt / res.plant_dt))
    pool = np.asarray(res.X[n - 1::n], dtype)
    x0 = jnp.asarray(sc.x0, dtype)
    cs0 = controller.init(task, x0)
    step = jax.jit(jax.vmap(controller.step, in_axes=(None, 0, None, 0)))
    for size in sizes:
        chunk = size if gpu else min(size, CHUNK)
        X = jnp.asarray(pool[np.arange(size) % len(pool)])
        cs = jax.tree.map(lambda a: jnp.broadcast_to(a, (chunk,) + a.shape), cs0)
        t_now = jnp.asarray(0.0, dtype)
        jax.block_until_ready(step(task, X[:chunk], t_now, cs))  # compile this size
        start = time.perf_counter()
        for lo in range(0, size, chunk):
            jax.block_until_ready(step(task, X[lo:lo + chunk], t_now, cs))
        wall = time.perf_counter() - start
        out[str(size)] = {"wall_s": wall, "controllers_per_s": size / wall, "chunk": chunk}
        print(f"  batch {size}: {size / wall:.1f} controller steps/s", flush=True)
    return out


def run(duration: float, sizes, skip_compile: bool):
    params = DashParams.default()
    cfg = mpc.MPCConfig()
    results = {"mpc": {"horizon": cfg.horizon, "dt": cfg.dt, "iterations": cfg.iterations,
                       "solver": cfg.contact.solver},
               "closed_loop_duration_s": duration}
    try:
        _run(params, results, duration, sizes, skip_compile)
    finally:  # a partial run (time limit: send SIGINT) still writes what it measured
        results["note"] = ("tick latency replays the closed-loop states; the goal is a "
                           "median of 2 ms on the CPU (15 x inside the 30 ms tick)")
        write("mpc_step", results)


def _run(params, results, duration, sizes, skip_compile):
    loops = {}
    for name in ("hop", "traverse"):
        sc, res, info = closed_loop(params, name, duration)
        loops[name] = (sc, res)
        results[f"closed_loop_{name}"] = info
        for dtype in (jnp.float64, jnp.float32):
            key = f"tick_{name}_{jnp.dtype(dtype).name}"
            results[key] = tick_latency(params, sc, res, dtype)
            print(key, results[key], flush=True)
    if not skip_compile:
        with tempfile.TemporaryDirectory() as cache:
            cold = compile_time(cache)
            warm = compile_time(cache)
        results["compile_s"] = {"cold": cold, "persistent_cache": warm}
        print("compile", results["compile_s"], flush=True)
    sc, res = loops["hop"]
    for dtype in (jnp.float64, jnp.float32):
        key = f"throughput_{jnp.dtype(dtype).name}"
        results[key] = {}
        throughput(params, sc, res, sizes, dtype, results[key])


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--duration", type=float, default=6.0,
                        help="closed-loop seconds per scenario")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 256, 1024, 4096])
    parser.add_argument("--skip-compile", action="store_true",
                        help="skip the cold / cached compile-time measurement")
    args = parser.parse_args()
    run(args.duration, args.sizes, args.skip_compile)
