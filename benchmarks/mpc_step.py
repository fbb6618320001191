"""Benchmark of the CI-MPC: tick latency, compile time, closed-loop speed, batch throughput.

    python benchmarks/mpc_step.py                 # CPU, float64 and float32
    python benchmarks/mpc_step.py --smoke --dtypes float64    # CI: tiny, to a temp folder
    python benchmarks/mpc_step.py --compile-only              # start-up times only
    python benchmarks/mpc_step.py --skip-ticks --skip-compile --duration 0.09 \
        --sizes 4096 8192                                     # GPU: batch throughput only

Writes benchmarks/results/mpc_step_<backend>.json with
- tick latency of the jitted `Controller.step` (median, p99, iterations per tick),
  replayed on the states of a closed-loop `hop` and `traverse` run, float64 and float32;
- jit compile time of `Controller.step`, cold and from JAX's persistent compilation
  cache (two fresh processes sharing a cache folder), and the same through
  `aot.compiled_step` (the exported tick: the second process neither traces nor
  compiles);
- closed-loop simulation speed (simulated seconds per wall second, plant at 5 ms);
- batched throughput: controllers stepped per second for 1 .. 4096 robots (vmapped; on
  CPU batches above 256 run as chunks of 256, see contact_step.py);
- executed XLA operations of the compiled `Controller.step` (`_hlo.py`: a figure that
  does not depend on machine load): the whole tick and one solver iteration (the
  iteration loop's operations per trip), data-dependent inner loops (Lemke's pivots,
  the box QP) counted once per entry.

Each of the three programs (the closed-loop tick, `Controller.step`, its vmap) is jitted
once and shared by both scenarios and every batch size of one chunk. `--smoke`: 0.09 s
of closed loop (3 ticks), one batch of 2, no compile-time measurement. `--skip-ticks`:
no tick latency and no operation count (each is a compile of the tick of its own; the
throughput's states still come from the closed-loop hop run), written to
mpc_step_throughput_<backend>.json so the full file stays. A run stopped by SIGINT or
SIGTERM (e.g. `timeout`) writes what it measured so far, marked "interrupted".
"""

import argparse
import dataclasses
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
from _hlo import compiled_ops  # noqa: E402
from _timing import add_output_args, cast, interrupt_on_sigterm, write  # noqa: E402

from dash_jax import DashParams, metrics, mpc, scenarios, sim  # noqa: E402

CHUNK = 256
SMOKE = {"duration": 0.09, "sizes": [2]}


@dataclasses.dataclass(frozen=True)
class Programs:
    """The jitted programs of the benchmark, each compiled once per dtype and shape."""

    controller: mpc.Controller
    tick: object  # sim.make_tick, jitted
    step: object  # Controller.step, jitted
    batched_step: object  # vmap of Controller.step over states and controller states, jitted

    @staticmethod
    def make(controller):
        return Programs(controller, jax.jit(sim.make_tick(controller, sim.SimConfig())),
                        jax.jit(controller.step),
                        jax.jit(jax.vmap(controller.step, in_axes=(None, 0, None, 0))))


def _signature(tree):
    """Shapes and dtypes of a pytree's leaves: equal signatures share a compiled program."""
    return tuple((jnp.shape(a), str(jnp.result_type(a))) for a in jax.tree.leaves(tree))


def closed_loop(programs, params, name, duration, compiled: set):
    """Run scenario `name` in the closed loop; `compiled` holds the task signatures the
    tick was already compiled for (a scenario whose task differs in shape compiles its
    own), updated here."""
    controller = programs.controller
    sc = scenarios.SCENARIOS[name](params, duration=duration)
    signature = _signature(sc.task)
    includes_compile = signature not in compiled
    compiled.add(signature)
    start = time.perf_counter()
    res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration,
                       tick_fn=programs.tick)
    wall = time.perf_counter() - start
    s = metrics.summarize(res)
    return sc, res, {"simulated_s": sc.duration, "wall_s": wall,
                     "wall_includes_compile": includes_compile,
                     "real_time_factor_after_compile": s["real_time_factor"],
                     "hops": s["hops"]}


def tick_latency(programs, sc, res, dtype):
    """Replay the run's measured states through the jitted controller, in order."""
    controller = programs.controller
    task = cast(sc.task, dtype)
    step = programs.step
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


def compile_time(cache_dir, exported=False):
    """Seconds to have a compiled `Controller.step` and run it once in a fresh process:
    jax.jit (trace, lower, compile), or with exported=True `aot.compiled_step` (its
    export file and the persistent cache in cache_dir: a second start loads the export
    and the compiled program, with no tracing)."""
    code = (
        "import time, jax\n"
        "jax.config.update('jax_enable_x64', True)\n"
        f"jax.config.update('jax_compilation_cache_dir', {cache_dir!r})\n"
        "jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)\n"
        "from dash_jax import DashParams, aot, mpc, scenarios\n"
        "p = DashParams.default(); sc = scenarios.hop(p)\n"
        "c = mpc.Controller(mpc.MPCConfig()); cs = jax.jit(c.init)(sc.task, sc.x0)\n"
        "jax.block_until_ready(cs)\n"
        "t = time.perf_counter()\n"
        + ("step = aot.compiled_step(c, sc.task, sc.x0, cs, "
           f"{cache_dir!r})[0]\n" if exported else "step = jax.jit(c.step)\n")
        + "jax.block_until_ready(step(sc.task, sc.x0, 0.0, cs))\n"
        "print(time.perf_counter() - t)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def throughput(programs, sc, res, sizes, dtype, out):
    controller = programs.controller
    task = cast(sc.task, dtype)
    gpu = jax.devices()[0].platform == "gpu"
    n = int(round(controller.config.dt / res.plant_dt))
    pool = np.asarray(res.X[n - 1::n], dtype)
    x0 = jnp.asarray(sc.x0, dtype)
    cs0 = controller.init(task, x0)
    step = programs.batched_step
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


def startup_times():
    """The four start-up times [s]: jax.jit cold and with the persistent cache, and
    `aot.compiled_step` cold and with its export file and the persistent cache (two
    fresh processes sharing one cache folder each)."""
    times = {}
    for exported, names in ((False, ("cold", "persistent_cache")),
                            (True, ("aot_export_cold", "aot_export_and_persistent_cache"))):
        with tempfile.TemporaryDirectory() as cache:
            for name in names:
                times[name] = compile_time(cache, exported)
    return times


def run_compile_only(args):
    """--compile-only: the start-up times and the operation counts, to
    mpc_compile_<backend>.json (the other figures of mpc_step_<backend>.json kept)."""
    controller = mpc.Controller(mpc.MPCConfig())
    results = {"xla_ops_float64": xla_ops(Programs.make(controller), DashParams.default()),
               "compile_s": startup_times()}
    write("mpc_compile", results, args)


def run(args):
    if args.compile_only:
        return run_compile_only(args)
    params = DashParams.default()
    cfg = mpc.MPCConfig()
    duration = args.duration if args.duration is not None else (
        SMOKE["duration"] if args.smoke else 6.0)
    sizes = args.sizes or (SMOKE["sizes"] if args.smoke else [1, 16, 256, 1024, 4096])
    skip_compile = args.skip_compile or args.smoke
    dtypes = [jnp.dtype(d) for d in args.dtypes]
    results = {"mpc": {"horizon": cfg.horizon, "dt": cfg.dt, "iterations": cfg.iterations,
                       "solver": cfg.contact.solver},
               "closed_loop_duration_s": duration}
    if args.skip_ticks:
        results["skip_ticks"] = True
    try:
        _run(Programs.make(mpc.Controller(cfg)), params, results, duration, sizes,
             skip_compile, dtypes, args.skip_ticks)
    except KeyboardInterrupt:  # SIGINT or SIGTERM: a partial run says so
        results["interrupted"] = True
        raise
    finally:  # ... and still writes what it measured
        results["note"] = ("tick latency replays the closed-loop states; the goal is a "
                           "median of 2 ms on the CPU (15 x inside the 30 ms tick)")
        write("mpc_step_throughput" if args.skip_ticks else "mpc_step", results, args)


def xla_ops(programs, params):
    """Executed operations of the compiled float64 `Controller.step` (`_hlo.py`)."""
    sc = scenarios.hop(params)
    task = cast(sc.task, jnp.float64)
    x0 = jnp.asarray(sc.x0, jnp.float64)
    cs = programs.controller.init(task, x0)
    ops = compiled_ops(programs.step, task, x0, jnp.asarray(0.0, jnp.float64), cs)
    per_trip = ops["largest_dynamic_loop_ops_per_trip"]
    return {"tick": ops["ops_dynamic_loops_once"],
            "iteration": per_trip[0] if per_trip else None,
            "dynamic_loops": ops["dynamic_loops"],
            "largest_dynamic_loop_ops_per_trip": per_trip,
            "note": "data-dependent inner loops counted at one trip per entry"}


def _run(programs, params, results, duration, sizes, skip_compile, dtypes, skip_ticks):
    if not skip_ticks:  # counted on the compiled tick: one more compile of it
        results["xla_ops_float64"] = xla_ops(programs, params)
        print("xla ops", results["xla_ops_float64"], flush=True)
    loops, compiled = {}, set()
    for name in ("hop", "traverse"):
        sc, res, info = closed_loop(programs, params, name, duration, compiled)
        loops[name] = (sc, res)
        results[f"closed_loop_{name}"] = info
        for dtype in () if skip_ticks else dtypes:
            key = f"tick_{name}_{dtype.name}"
            results[key] = tick_latency(programs, sc, res, dtype)
            print(key, results[key], flush=True)
    if not skip_compile:
        results["compile_s"] = startup_times()
        print("compile", results["compile_s"], flush=True)
    sc, res = loops["hop"]
    for dtype in dtypes:
        key = f"throughput_{dtype.name}"
        results[key] = {}
        throughput(programs, sc, res, sizes, dtype, results[key])


if __name__ == "__main__":
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--duration", type=float, default=None,
                        help="closed-loop seconds per scenario (default 6; smoke 0.09)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None,
                        help="batch sizes (default 1 16 256 1024 4096; smoke 2)")
    parser.add_argument("--dtypes", nargs="+", choices=("float64", "float32"),
                        default=["float64", "float32"])
    parser.add_argument("--compile-only", action="store_true",
                        help="only the start-up times (jit and aot.compiled_step, cold and "
                             "cached) and the operation counts, to mpc_compile_<backend>.json")
    parser.add_argument("--skip-ticks", action="store_true",
                        help="skip the tick latencies (closed loop and throughput only)")
    parser.add_argument("--skip-compile", action="store_true",
                        help="skip the cold / cached compile-time measurement (smoke: "
                             "always skipped)")
    interrupt_on_sigterm()
    run(parser.parse_args())
