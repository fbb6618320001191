"""Benchmark of the deploy loop against its SITL twin: latency, jitter, deadline misses.

    python benchmarks/deploy_loop.py                  # 60 s hop, the robot's limits
    python benchmarks/deploy_loop.py --duration 20    # the 20 s acceptance hop
    python benchmarks/deploy_loop.py --smoke          # 3 s, to a temporary folder

Runs `dash_jax.deploy.sitl` and `dash-jax deploy` as two processes on loopback UDP
(`dash_jax.deploy.stack`) with examples/sitl.toml (the README's SITL configuration; its
tick budget is two periods, since the emulator shares the machine) and writes
benchmarks/results/deploy_loop_<duration>s_<backend>.json with, from the deploy log:
- end-to-end latency, state packet in -> actuator packet out: the attitude path (the
  newest ATTITUDE_QUATERNION in -> the SET_ACTUATOR_CONTROL_TARGET computed from it out)
  and the MPC path (the state packet a tick was computed from in -> the first actuator
  packet carrying that tick's command out), median and p99 [ms];
- jitter of both loops: the period's median, p99 and standard deviation [ms];
- deadline misses: MPC ticks longer than the MPC period (30 ms: the robot's deadline)
  and than the configuration's budget, attitude ticks started more than a period late,
  per minute, and the compiled step's time (median, p99);
- the hop acceptance checks (`scenarios.check`) on the emulator's true trajectory over
  the armed window;
- why ticks miss: the same compiled step timed again in this process, alone on the
  machine, on the logged ticks' states and times in order (`offline_tick`), against the
  tick inside the loop.
The emulator shares this machine's cores with the controller, as SITL on the robot's
computer would not: a figure of this machine, not of the robot's i7.
"""

import argparse
import dataclasses
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402

from dash_jax import metrics, scenarios, sim  # noqa: E402
from dash_jax.deploy import log as log_lib  # noqa: E402
from dash_jax.deploy import stack  # noqa: E402

EXAMPLE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples",
                       "sitl.toml")


def stats(values):
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99)),
            "std_ms": float(np.std(v)), "max_ms": float(np.max(v)), "n": int(v.size)}


def main(argv=None):
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--duration", type=float, default=60.0, help="hop time [s]")
    parser.add_argument("--cache", default=None, help="compilation cache folder")
    args = parser.parse_args(argv)
    duration = 3.0 if args.smoke else args.duration
    folder = tempfile.mkdtemp(prefix="dash_deploy_loop_")
    run = stack.run(folder, deploy={"task": {"duration_s": duration}}, cache=args.cache,
                    timeout=duration + 600.0, base=EXAMPLE)  # a cold compile: up to 290 s
    print(run.deploy_output[-3000:])
    if run.deploy_log is None:
        raise SystemExit(f"deploy wrote no log; output:\n{run.deploy_output}")
    data = log_lib.read(run.deploy_log)
    att, ticks = data.att, data.ticks
    events = [{k: e[k] for k in ("t", "event", "reason", "detail")} for e in data.events]
    if not ticks:  # not armed (refused: the warm-up was over the budget, or no vehicle)
        write(f"deploy_loop_{duration:g}s", {"duration_s": duration, "armed": False,
                                             "deploy_exit_code": run.deploy_code,
                                             "events": events, "footer": data.footer}, args)
        return
    armed = (att["t"] >= 0) & (att["phase"] == "NOMINAL")
    minutes = duration / 60.0
    period_ms = data.header["mpc_dt"] * 1e3
    mpc_periods = np.diff(ticks["t"]) * 1e3
    out = {
        "duration_s": duration, "armed": True, "deploy_exit_code": run.deploy_code,
        "events": events,
        "latency_attitude_path": stats(att["latency_att_ms"][armed]),
        "latency_mpc_path": stats(att["latency_mpc_ms"][armed]),
        "attitude_period": stats(att["period_ms"][armed]),
        "mpc_period": stats(mpc_periods),
        "mpc_tick": stats(ticks["tick_ms"]), "mpc_solve": stats(ticks["solve_ms"]),
        "mpc_deadline_misses": int(np.sum(ticks["tick_ms"] > period_ms)),
        "mpc_deadline_misses_per_min": float(np.sum(ticks["tick_ms"] > period_ms) / minutes),
        "mpc_over_config_budget": int(np.sum(ticks["late"] > 0)),
        "mpc_ticks": int(ticks["t"].size),
        "attitude_deadline_misses": int(data.footer["att_deadline_misses"]),
        "attitude_deadline_misses_per_min": float(data.footer["att_deadline_misses"]
                                                  / minutes),
        "footer": data.footer,
    }
    path = os.path.join(run.sitl_folder, "sitl_result.npz")
    if os.path.exists(path):
        result = sim.SimResult.load(path)
        run_part = result.window(result.t <= duration)
        summary = metrics.summarize(run_part)
        summary.update(scenarios.recentre(run_part))
        out["plant_summary"] = {k: summary[k] for k in (
            "crashed", "hops", "hops_per_s", "max_tilt_deg", "horizontal_drift_m",
            "recentre_error_m")}
        out["hop_checks"] = {k: {"value": v, "passed": ok}
                             for k, (v, ok) in scenarios.check("hop", summary).items()}
    out["offline_tick"] = offline_ticks(data, 20 if args.smoke else 300)
    write(f"deploy_loop_{duration:g}s", out, args)


def offline_ticks(data, n):
    """The compiled step on the first n logged ticks' (state, time, state time), in
    order with its own controller state, with nothing else running: its wall time."""
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from dash_jax import DashParams, mpc

    cfg = data.header["config"]
    controller = mpc.Controller(dataclasses.replace(
        mpc.MPCConfig(), actuation_latency=cfg["actuation_latency_ms"] * 1e-3,
        max_state_age=cfg["max_state_age_ms"] * 1e-3))
    task = scenarios.SCENARIOS[data.header["scenario"]](DashParams.default()).task
    X, T, S = (data.ticks[k][:n] for k in ("x", "t", "state_time"))
    cs = jax.jit(controller.init)(task, jnp.asarray(X[0]))
    step = jax.jit(controller.step)
    jax.block_until_ready(step(task, jnp.asarray(X[0]), T[0], cs, S[0]))
    times = []
    for x, t, ts in zip(X, T, S, strict=True):
        start = time.perf_counter()
        out = jax.block_until_ready(step(task, jnp.asarray(x), t, cs, ts))
        times.append((time.perf_counter() - start) * 1e3)
        cs = out[1]
    return stats(times)


if __name__ == "__main__":
    main()
