"""The `dash-jax` command line: scenarios with progress output, summaries and plots."""

from __future__ import annotations

import argparse
import os
import sys
import time


def _flight(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from dash_jax import DashParams, actuation, dynamics, plots, state

    params = DashParams.default().validate()
    weight = float(params.total_mass * params.gravity)
    alloc = actuation.allocate(params, args.thrust_ratio * weight, jnp.array([0.0, 0.0, 0.02]))
    wrench = actuation.body_wrench(params, alloc.motor_speeds, alloc.vane_angles)
    dt, n = 0.001, int(args.duration / 0.001)

    def step(x, _):
        q, _ = state.split(x)
        tau = dynamics.generalized_force(params, q, wrench.force, wrench.moment)
        x = dynamics.free_step(params, x, tau, dt)
        return x, x

    x0 = state.make_state((0.0, 0.0, 1.0))
    print(f"free flight: thrust {float(alloc.thrust):.2f} N ({args.thrust_ratio:.2f} x weight),"
          f" motors {float(alloc.motor_speeds[0]):.0f} rad/s (PWM {float(alloc.pwm[0]):.0f} us),"
          f" vanes {np.round(np.asarray(alloc.vane_angles), 4)} rad")
    start = time.perf_counter()
    _, xs = jax.jit(lambda x: jax.lax.scan(step, x, None, length=n))(x0)
    xs = np.asarray(xs)
    print(f"simulated {args.duration:.1f} s in {time.perf_counter() - start:.2f} s")
    t = np.arange(1, n + 1) * dt
    expected = 0.5 * (args.thrust_ratio - 1) * float(params.gravity) * args.duration**2
    print(f"height gain {state.position(xs[-1])[2] - 1.0:+.4f} m (point-mass prediction "
          f"{expected:+.4f} m), yaw rate {state.body_rate(xs[-1])[2]:.3f} rad/s")
    os.makedirs(args.out, exist_ok=True)
    path = plots.trajectory_figure(t, xs, "free flight", os.path.join(args.out, "flight.png"))
    print(f"plot saved to {path}")
    return 0


def _progress(name: str, quiet: bool, plant_dt: float):
    """A one-line progress bar on stderr: tick, simulated time, touchdowns, status."""
    state = {"modes": [], "start": time.perf_counter()}

    def report(i, ticks, log):
        import numpy as np

        from dash_jax.metrics import contact_phases

        state["modes"].append(np.asarray(log.mode))
        if quiet or (i % 10 and i != ticks - 1):
            return
        hops = contact_phases(np.concatenate(state["modes"]), plant_dt).size
        done = (i + 1) / ticks
        bar = "#" * int(30 * done) + "-" * (30 - int(30 * done))
        from dash_jax.mpc import ControlStatus

        sys.stderr.write(f"\r{name} [{bar}] {100 * done:5.1f}%  tick {i + 1}/{ticks}  "
                         f"hops {hops:3d}  status "
                         f"{ControlStatus(int(log.status)).name:<17s} "
                         f"{time.perf_counter() - state['start']:6.1f} s")
        if i == ticks - 1:
            sys.stderr.write("\n")
        sys.stderr.flush()

    return report


def _setup(args):
    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _run_scenario(args, name, duration=None, tick_fn=None, params=None):
    import jax
    import numpy as np

    from dash_jax import DashParams, metrics, mpc, scenarios, sim

    params = DashParams.default().validate() if params is None else params
    kwargs = {} if duration is None else {"duration": duration}
    scenario = scenarios.SCENARIOS[name](params, **kwargs)
    pushes = [(p[0], p[1:]) for p in (args.push or [])]
    plant = sim.plant(params, scenario.plant.terrain, pushes)
    overrides = {} if args.iterations is None else {"iterations": args.iterations}
    controller = mpc.Controller(mpc.MPCConfig(**overrides))
    config = sim.SimConfig(plant_dt=args.plant_dt, inner_loop=not args.direct_vanes,
                           latency_steps=args.latency_steps,
                           noise=tuple(args.noise) if args.noise else (0.0,) * 4)
    if tick_fn is None:
        tick_fn = jax.jit(sim.make_tick(controller, config))
    x0 = np.asarray(scenario.x0, np.float32 if args.float32 else np.float64)
    print(f"{name}: {scenario.description}; {scenario.duration:.1f} s, MPC N = "
          f"{controller.config.horizon} x {controller.config.dt} s, plant dt "
          f"{config.plant_dt * 1e3:.1f} ms, attitude loop "
          f"{'off (MPC vanes)' if args.direct_vanes else 'on'}")
    result = sim.simulate(controller, scenario.task, plant, x0, scenario.duration, config,
                          seed=args.seed, progress=_progress(name, args.quiet, config.plant_dt),
                          tick_fn=tick_fn)
    summary = metrics.summarize(result)
    if name == "traverse":
        summary.update(scenarios.phases_around(result, scenario))
    summary["checks"] = {k: {"value": v, "passed": bool(ok)} for k, (v, ok) in
                         scenarios.check(name, summary).items()}
    out = os.path.join(args.out, name)
    os.makedirs(out, exist_ok=True)
    result.save(os.path.join(out, f"{name}.npz"), os.path.join(out, f"{name}.json"), summary)
    from dash_jax import plots

    figures = [] if args.no_plots else plots.scenario_figures(result, name, out)
    return result, summary, figures, tick_fn


_SHOWN = [("hops", "hops", "{:d}"), ("injected effort", "injected_effort_Ns", "{:.2f} N s"),
          ("mean injected thrust", "mean_injected_thrust_N", "{:.2f} N"),
          ("max tilt", "max_tilt_deg", "{:.2f} deg"),
          ("horizontal drift", "horizontal_drift_m", "{:.3f} m"),
          ("steady position error", "steady_position_error_m", "{:.4f} m"),
          ("steady velocity RMS error", "steady_velocity_rms_mps", "{:.4f} m/s"),
          ("min keep-out clearance", "min_clearance_m", "{:.3f} m"),
          ("hops before / after obstacle", ("hops_before", "hops_after"), "{} / {}"),
          ("flight over obstacle", "flight_over_obstacle_s", "{:.2f} s"),
          ("MPC tick median / p99", ("solve_time_median_ms", "solve_time_p99_ms"),
           "{:.1f} / {:.1f} ms"),
          ("real-time factor", "real_time_factor", "{:.2f} x")]


def _print_summary(name, summary, figures):
    print(f"\n{name} summary")
    for label, key, fmt in _SHOWN:
        keys = key if isinstance(key, tuple) else (key,)
        if any(summary.get(k) is None for k in keys):
            continue
        print(f"  {label:<30s} {fmt.format(*[summary[k] for k in keys])}")
    print(f"  {'controller status':<30s} {summary['controller_status']}")
    print(f"  {'plant step status':<30s} {summary['plant_step_status']}")
    for label, check in summary["checks"].items():
        print(f"  [{'PASS' if check['passed'] else 'FAIL'}] {label} "
              f"({check['value']:.4g})")
    for path in figures:
        print(f"  plot: {path}")


def _scenario(args) -> int:
    _setup(args)
    _, summary, figures, _ = _run_scenario(args, args.command, args.duration)
    _print_summary(args.command, summary, figures)
    print(f"  results: {os.path.join(args.out, args.command)}")
    return 0 if all(c["passed"] for c in summary["checks"].values()) else 1


PAPER_RATIO = 0.2678  # hopping effort / hovering effort, paper Sec. VI-A


def _compare(args) -> int:
    import json

    _setup(args)
    results, summaries, tick = {}, {}, None
    for name in ("hop", "hover"):
        result, summary, figures, tick = _run_scenario(args, name, args.duration, tick)
        _print_summary(name, summary, figures)
        results[name], summaries[name] = result, summary
    # same window for both: the whole run (both start standing on the ground)
    ratio = summaries["hop"]["injected_effort_Ns"] / summaries["hover"]["injected_effort_Ns"]
    from dash_jax import plots

    path = plots.effort_comparison_figure(results, os.path.join(args.out, "compare.png"))
    report = {"hop_effort_Ns": summaries["hop"]["injected_effort_Ns"],
              "hover_effort_Ns": summaries["hover"]["injected_effort_Ns"],
              "ratio": ratio, "paper_ratio": PAPER_RATIO, "duration_s": args.duration}
    with open(os.path.join(args.out, "compare.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    print(f"\ncompare: hopping injects {100 * ratio:.2f} % of the hovering effort "
          f"(paper: {100 * PAPER_RATIO:.2f} %) over {args.duration:.1f} s")
    print(f"  plot: {path}\n  results: {os.path.join(args.out, 'compare.json')}")
    return 0 if ratio <= PAPER_RATIO else 1


def _add_sim_options(p, default_duration):
    p.add_argument("--duration", type=float, default=default_duration,
                   help="simulated time [s]")
    p.add_argument("--out", default="results", help="output folder")
    p.add_argument("--plant-dt", type=float, default=0.005, help="plant step [s]")
    p.add_argument("--iterations", type=int, default=None,
                   help="iLQR iterations per tick (default: MPCConfig's)")
    p.add_argument("--direct-vanes", action="store_true",
                   help="apply the MPC's vane angles (no attitude loop)")
    p.add_argument("--latency-steps", type=int, default=0,
                   help="plant steps the previous command is held after each tick")
    p.add_argument("--noise", type=float, nargs=4, metavar=("POS", "ATT", "VEL", "RATE"),
                   help="measurement noise standard deviations")
    p.add_argument("--push", type=float, nargs=4, action="append",
                   metavar=("T", "DVX", "DVY", "DVZ"), help="velocity push at time T")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--float32", action="store_true", help="run in float32")
    p.add_argument("--cache", default=None, help="JAX persistent compilation cache folder")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="dash-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    helps = {"hop": ("in-place hopping with position hold", 10.0),
             "hover": ("take off and hover with position hold", 8.0),
             "fly": ("flight tracking a 0.5 m/s velocity reference", 8.0),
             "traverse": ("0.3 m/s command across a strip it may not land on: hop, fly "
                          "over, hop", 14.0)}
    for name, (text, duration) in helps.items():
        p = sub.add_parser(name, help=text)
        _add_sim_options(p, duration)
        p.set_defaults(func=_scenario)
    p = sub.add_parser("compare", help="hopping vs hovering injected effort")
    _add_sim_options(p, 10.0)
    p.set_defaults(func=_compare)
    p = sub.add_parser("flight", help="free flight under an allocated thrust and moment")
    p.add_argument("--thrust-ratio", type=float, default=1.05)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--out", default="results")
    p.set_defaults(func=_flight)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
