"""The `dash-jax` command line: scenarios with progress output, summaries and plots."""

from __future__ import annotations

import argparse
import dataclasses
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
    """A tqdm progress bar on stderr: ticks, touchdowns so far, controller status."""
    from tqdm import tqdm

    state = {"modes": [], "bar": None}

    def report(i, ticks, log):
        import numpy as np

        from dash_jax.metrics import contact_phases
        from dash_jax.mpc import ControlStatus

        state["modes"].append(np.asarray(log.mode))
        if quiet:
            return
        if state["bar"] is None:
            state["bar"] = tqdm(total=ticks, desc=name, unit="tick", file=sys.stderr)
        bar = state["bar"]
        bar.update(1)
        if i % 10 == 0 or i == ticks - 1:
            hops = contact_phases(np.concatenate(state["modes"]), plant_dt).size
            bar.set_postfix(hops=hops, status=ControlStatus(int(log.status)).name,
                            refresh=False)
        if i == ticks - 1:
            bar.close()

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

    from dash_jax import mpc, plants, scenarios, sim

    params = model_params(args) if params is None else params
    scenario = scenarios.SCENARIOS[name](params, **scenario_kwargs(args, name, duration))
    pushes = [(p[0], p[1:]) for p in (args.push or [])]
    plant = plants.plant(plant_params(args, params), scenario.plant.terrain, pushes)
    controller = mpc.Controller(mpc_config(args))
    config = sim_config(args)
    if tick_fn is None:
        tick_fn = (jax.jit(sim.make_tick(controller, config)) if config.plant_kind.jittable
                   else sim.make_host_tick(controller, config))
    x0 = np.asarray(scenario.x0, np.float32 if args.float32 else np.float64)
    print(f"{name}: {scenario.description}; {scenario.duration:.1f} s, MPC N = "
          f"{controller.config.horizon} x {controller.config.dt} s, plant {args.plant} at "
          f"{config.plant_dt * 1e3:.1f} ms, attitude loop "
          f"{'off (MPC vanes)' if args.direct_vanes else 'on'}; latency "
          f"{args.latency_ms:g} ms, state delay {args.state_delay_ms:g} ms, motor lag "
          f"{config.motor_time_constant * 1e3:g} ms")
    result = sim.simulate(controller, scenario.task, plant, x0, scenario.duration, config,
                          seed=args.seed, progress=_progress(name, args.quiet, config.plant_dt),
                          tick_fn=tick_fn)
    summary = scenarios.evaluate(name, result, scenario)
    summary["loop"] = {"plant": args.plant, "plant_dt_s": config.plant_dt,
                       **{f.name: getattr(config, f.name) for f in dataclasses.fields(config)
                          if f.name not in ("gains", "plant_kind", "plant_dt")}}
    out = os.path.join(args.out, name)
    os.makedirs(out, exist_ok=True)
    result.save(os.path.join(out, f"{name}.npz"), os.path.join(out, f"{name}.json"), summary)
    from dash_jax import plots

    figures = [] if args.no_plots else plots.scenario_figures(result, name, out)
    return result, summary, figures, tick_fn


_SHOWN = [("hops", "hops", "{:d}"), ("injected effort", "injected_effort_Ns", "{:.2f} N s"),
          ("mean injected thrust", "mean_injected_thrust_N", "{:.2f} N"),
          ("max tilt", "max_tilt_deg", "{:.2f} deg"),
          ("max yaw rate", "max_yaw_rate_radps", "{:.2f} rad/s"),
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
    if summary.get("crashed"):
        print(f"  {'crash':<30s} {summary['crash_reason']} at {summary['crash_time_s']:.2f} s")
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


def scenario_kwargs(args, name, duration=None) -> dict:
    """The scenario's own parameters from the command line (those it takes). A traverse
    with --speed and no --obstacle-x places the strip as the default traverse does
    (`scenarios.traverse_layout`: the same lead time), and without --duration it lasts
    long enough to cross the strip and hop after it."""
    from dash_jax import scenarios

    kwargs = {} if duration is None else {"duration": duration}
    if args.start_velocity is not None:
        kwargs["start_velocity"] = tuple(args.start_velocity)
    if name in ("fly", "traverse") and args.speed is not None:
        kwargs["speed"] = args.speed
    if name == "traverse":
        for key in ("obstacle_x", "strip_length", "strip_width", "accel"):
            if getattr(args, key) is not None:
                kwargs[key] = getattr(args, key)
        # the default layout's lead at any --speed (`scenarios.traverse_layout`)
        x, run_s = scenarios.traverse_layout(args.speed, kwargs.get("strip_length"))
        if args.speed is not None:
            kwargs.setdefault("obstacle_x", x)
        if duration is None:
            kwargs["duration"] = run_s
    return kwargs


def model_params(args):
    """The controller's model: --params FILE (`DashParams.load`, e.g. `dash-jax identify`'s
    params.json), else the nominal robot."""
    from dash_jax import DashParams

    return DashParams.load(args.params) if args.params else DashParams.default().validate()


def plant_params(args, params):
    """The plant's parameters: --plant-params FILE, else the controller's, with the
    command line's model errors."""
    from dash_jax import DashParams

    if args.plant_params:
        params = DashParams.load(args.plant_params)

    scale = {"body_mass": args.plant_mass_scale, "leg_mass": args.plant_mass_scale,
             "spring_stiffness": args.plant_spring_scale,
             "c1": args.plant_thrust_scale, "c2": args.plant_thrust_scale,
             "c4": args.plant_vane_scale}
    changed = {k: getattr(params, k) * v for k, v in scale.items() if v != 1.0}
    if args.plant_friction is not None:
        changed["friction"] = args.plant_friction
    return dataclasses.replace(params, **changed).validate() if changed else params


def mpc_config(args):
    """`mpc.MPCConfig` from the command line's controller options (MPCConfig's defaults
    where an option is not given)."""
    from dash_jax import mpc

    overrides = {} if args.iterations is None else {"iterations": args.iterations}
    if args.no_delay_compensation:
        overrides["compensate_delay"] = False
    if args.latency_estimate_ms is not None:
        overrides["actuation_latency"] = args.latency_estimate_ms * 1e-3
    return mpc.MPCConfig(**overrides)


def sim_config(args):
    """`sim.SimConfig` from the command line's loop options."""
    from dash_jax import plants, sim

    kinds = {"lcp": plants.LCPPlant, "mujoco": plants.MuJoCoPlant, "mjx": plants.MJXPlant}
    return sim.SimConfig(
        plant_dt=args.plant_dt, inner_loop=not args.direct_vanes,
        plant_kind=kinds[args.plant](), actuation_latency=args.latency_ms * 1e-3,
        state_delay=args.state_delay_ms * 1e-3,
        max_state_delay=max(0.05, args.state_delay_ms * 1e-3),
        noise=tuple(args.noise) if args.noise else (0.0,) * 5,
        motor_time_constant=(sim.MOTOR_TIME_CONSTANT if args.motor_tau_ms is None
                             else args.motor_tau_ms * 1e-3) if args.actuator_dynamics
        else 0.0,
        servo_rate=(sim.SERVO_RATE if args.servo_rate is None else args.servo_rate)
        if args.actuator_dynamics else float("inf"),
        rotor_lead=(sim.MOTOR_TIME_CONSTANT if args.actuator_dynamics else 0.0)
        if args.rotor_lead_ms is None else args.rotor_lead_ms * 1e-3,
        attitude_filter=sim.attitude_filter_for(args.noise or ())
        if args.attitude_filter_ms is None else args.attitude_filter_ms * 1e-3)


def _add_sim_options(p, default_duration):
    p.add_argument("--duration", type=float, default=default_duration,
                   help="simulated time [s]")
    p.add_argument("--out", default="results", help="output folder")
    p.add_argument("--plant-dt", type=float, default=0.005, help="plant step [s]")
    p.add_argument("--iterations", type=int, default=None,
                   help="iLQR iterations per tick (default: MPCConfig's)")
    p.add_argument("--no-delay-compensation", action="store_true",
                   help="plan from the measured state as it is (no prediction over the "
                        "state's age and the latency)")
    p.add_argument("--latency-estimate-ms", type=float, default=None,
                   help="the controller's estimate of the actuation latency [ms] "
                        "(default: MPCConfig.actuation_latency)")
    p.add_argument("--direct-vanes", action="store_true",
                   help="apply the MPC's vane angles (no attitude loop)")
    p.add_argument("--plant", choices=("lcp", "mujoco", "mjx"), default="lcp",
                   help="the simulated robot: the LCP model, MuJoCo (C) or MJX")
    p.add_argument("--latency-ms", type=float, default=0.0,
                   help="actuation latency [ms] (at most one MPC tick)")
    p.add_argument("--state-delay-ms", type=float, default=0.0,
                   help="age of the state the MPC sees [ms]")
    p.add_argument("--noise", type=float, nargs=5,
                   metavar=("POS", "ATT", "VEL", "RATE", "LEG"),
                   help="measurement noise standard deviations [m, rad, m/s, rad/s, m]")
    p.add_argument("--actuator-dynamics", action="store_true",
                   help="rotor lag and servo rate limit on (documented values unless "
                        "--motor-tau-ms / --servo-rate)")
    p.add_argument("--motor-tau-ms", type=float, default=None,
                   help="rotor speed time constant [ms] (with --actuator-dynamics)")
    p.add_argument("--rotor-lead-ms", type=float, default=None,
                   help="the inner loop's rotor time constant for its rotor-lag "
                        "compensation [ms] (0: off; default: the documented rotor time "
                        "constant with --actuator-dynamics and in montecarlo, else off)")
    p.add_argument("--attitude-filter-ms", type=float, default=None,
                   help="time constant of the flight controller's attitude filter that "
                        "the attitude loop and the MPC read [ms] (0: the measured "
                        "attitude; default: sim.ATTITUDE_FILTER with --noise and in "
                        "montecarlo, else off)")
    p.add_argument("--servo-rate", type=float, default=None,
                   help="vane servo rate limit [rad/s] (with --actuator-dynamics)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="the controller's model: a parameter file (dash-jax identify's "
                        "params.json; default: the nominal robot)")
    p.add_argument("--plant-params", default=None, metavar="FILE",
                   help="the plant's parameters before the --plant-* errors (default: "
                        "the controller's)")
    p.add_argument("--plant-mass-scale", type=float, default=1.0,
                   help="plant mass / model mass")
    p.add_argument("--plant-spring-scale", type=float, default=1.0,
                   help="plant spring stiffness / model's")
    p.add_argument("--plant-thrust-scale", type=float, default=1.0,
                   help="plant thrust coefficients c1, c2 / model's")
    p.add_argument("--plant-vane-scale", type=float, default=1.0,
                   help="plant vane effectiveness c4 / model's")
    p.add_argument("--plant-friction", type=float, default=None, help="plant friction")
    p.add_argument("--start-velocity", type=float, nargs=3, metavar=("VX", "VY", "VZ"),
                   help="start velocity [m/s]")
    p.add_argument("--speed", type=float, default=None,
                   help="commanded speed [m/s] (fly, traverse)")
    p.add_argument("--obstacle-x", type=float, default=None,
                   help="strip centre [m] (traverse)")
    p.add_argument("--strip-length", type=float, default=None,
                   help="strip length along x [m] (traverse)")
    p.add_argument("--strip-width", type=float, default=None,
                   help="strip width [m] (traverse)")
    p.add_argument("--accel", type=float, default=None,
                   help="the reference speeds up from rest at this rate [m/s^2] "
                        "(traverse; default scenarios.TRAVERSE_ACCEL; 0: a step)")
    p.add_argument("--push", type=float, nargs=4, action="append",
                   metavar=("T", "DVX", "DVY", "DVZ"), help="velocity push at time T")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--float32", action="store_true", help="run in float32")
    p.add_argument("--cache", default=None, help="JAX persistent compilation cache folder")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _montecarlo_config(args):
    """The loop of `montecarlo` and its replays: the command line's, with the harness's
    rotor-lag compensation and attitude filter (`montecarlo.loop_config`) unless
    --rotor-lead-ms or --attitude-filter-ms is given, since the trials' rotors always
    lag and their sensors are noisy."""
    from dash_jax import montecarlo

    config = sim_config(args)
    harness = montecarlo.loop_config()
    if args.rotor_lead_ms is None:
        config = dataclasses.replace(config, rotor_lead=harness.rotor_lead)
    if args.attitude_filter_ms is None:
        config = dataclasses.replace(config, attitude_filter=harness.attitude_filter)
    return config


def _montecarlo_controller(args, dist):
    """The controller of `montecarlo` and its replays: the command line's options, with
    the harness's latency estimate (`montecarlo.harness_controller`) unless
    --latency-estimate-ms is given."""
    from dash_jax import montecarlo, mpc

    config = mpc_config(args)
    if args.latency_estimate_ms is None:
        config = dataclasses.replace(config, actuation_latency=montecarlo.harness_controller(
            dist).config.actuation_latency)
    return mpc.Controller(config)


def _montecarlo(args) -> int:
    import json

    _setup(args)
    import jax

    from dash_jax import montecarlo, plots, scenarios

    if args.accel is not None:  # every trial's traverse (`montecarlo.build`) and replay
        scenarios.TRAVERSE_ACCEL = args.accel
    out = os.path.join(args.out, "montecarlo")
    if args.replay is not None:
        return _replay(args, out)
    config = _montecarlo_config(args)
    dist = (montecarlo.Distributions.nominal() if args.nominal
            else montecarlo.Distributions())
    controller = _montecarlo_controller(args, dist)
    print(f"montecarlo {args.scenario}: {args.trials} trials, seeds {args.seed} .. "
          f"{args.seed + args.trials - 1}, plant {args.plant}, devices "
          f"{jax.local_devices()}")

    from tqdm import tqdm

    bar = None if args.quiet else tqdm(total=args.trials, desc=args.scenario, unit="trial",
                                       file=sys.stderr)

    def progress(done, total, rep):
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix(success=f"{100 * rep['success_rate']:.1f} %",
                            crashes=f"{100 * rep['crash_rate']:.1f} %")
            if done == total:
                bar.close()

    model = model_params(args)
    rep = montecarlo.run(args.scenario, args.trials, args.seed, args.duration, config,
                         controller, dist, args.batch, out, progress, params=model,
                         plant_params=plant_params(args, model))
    path = montecarlo.write_report(rep, out)
    lo, hi = rep["success_ci95"]
    clo, chi = rep["crash_ci95"]
    print(f"\n{args.scenario}: success {100 * rep['success_rate']:.1f} % "
          f"[{100 * lo:.1f}, {100 * hi:.1f}], crashes {100 * rep['crash_rate']:.1f} % "
          f"[{100 * clo:.1f}, {100 * chi:.1f}] (95 % intervals) of {rep['trials']} trials "
          f"on {rep['device']} in {rep['wall_s']:.0f} s")
    if rep["failed_checks"]:
        print("  failed checks: " + json.dumps(rep["failed_checks"]))
    for row in rep["failed"][:args.show]:
        print(f"  seed {row['seed']:6d}: {', '.join(row['failed_checks'])}"
              + (f" (crash: {row['crash_reason']})" if row["crash_reason"] else ""))
    if len(rep["failed"]) > args.show:
        print(f"  ... {len(rep['failed']) - args.show} more in {path}")
    if not args.no_plots:
        figure = os.path.join(out, f"{args.scenario}_factors.png")
        print(f"  plot: {plots.montecarlo_figure(rep, figure)}")
    print(f"  results: {path}\n  replay one: dash-jax montecarlo {args.scenario} --replay SEED")
    return 0


def _replay(args, out) -> int:
    """Rerun one Monte Carlo trial by its seed, with the scenario's summary and plots."""
    import json

    from dash_jax import montecarlo, plots, scenarios, sim

    dist = (montecarlo.Distributions.nominal() if args.nominal
            else montecarlo.Distributions())
    duration = args.duration or montecarlo.default_duration(args.scenario, dist)
    trial = montecarlo.draw(args.replay, args.scenario, duration, dist)
    model = model_params(args)
    sc, pl, cond, x0 = montecarlo.build(trial, args.scenario, duration, model,
                                        plant_params=plant_params(args, model))
    print(f"replay {args.scenario} seed {args.replay}: {json.dumps(trial.factors)}")
    controller = _montecarlo_controller(args, dist)
    config = _montecarlo_config(args)
    result = sim.simulate(controller, sc.task, pl, x0, duration, config, seed=args.replay,
                          progress=_progress(args.scenario, args.quiet, config.plant_dt),
                          conditions=cond)
    summary = scenarios.evaluate(args.scenario, result, sc)
    summary["trial"] = trial.factors
    name = f"{args.scenario}_seed{args.replay}"
    folder = os.path.join(out, name)
    os.makedirs(folder, exist_ok=True)
    result.save(os.path.join(folder, f"{name}.npz"), os.path.join(folder, f"{name}.json"),
                summary)
    figures = [] if args.no_plots else plots.scenario_figures(result, name, folder)
    _print_summary(name, summary, figures)
    return 0 if all(c["passed"] for c in summary["checks"].values()) else 1


def _deploy(args) -> int:
    """The deploy loop on the robot's computer (dash_jax.deploy.runtime)."""
    from dash_jax.deploy import config, runtime

    try:
        cfg = config.load(args.config)
    except config.ConfigError as e:
        print(f"dash-jax deploy: {e}", file=sys.stderr)
        return 64
    return runtime.main(cfg)


def _sitl(args) -> int:
    from dash_jax.deploy import sitl

    return sitl.main(args)


def _replay_log(args) -> int:
    """A deploy log's summary and plots, as for a simulated run."""
    from dash_jax import plots, scenarios
    from dash_jax.deploy import log

    _setup(args)
    data = log.read(args.log)
    name = data.header["scenario"]
    sc = scenarios.SCENARIOS[name](log.header_params(data.header))
    result = log.to_result(data, sc.task, data.header["mpc_dt"])
    summary = scenarios.evaluate(name, result, sc)
    summary["deploy"] = {"events": [{k: e[k] for k in ("t", "event", "reason", "detail")}
                                    for e in data.events], "footer": data.footer}
    stem = os.path.splitext(os.path.basename(args.log))[0]
    folder = os.path.join(args.out, stem)
    os.makedirs(folder, exist_ok=True)
    import json

    with open(os.path.join(folder, f"{stem}.json"), "w") as f:
        json.dump(summary, f, indent=2)
    figures = [] if args.no_plots else plots.scenario_figures(result, stem, folder)
    for e in data.events:
        t = "" if e["t"] is None else f" at t = {e['t']:.3f} s"
        print(f"  event {e['event']}{t}" + (f": {e['reason']}" if e["reason"] else ""))
    if data.footer is None:
        print("  (the log has no footer: the run was cut off)")
    _print_summary(f"{name} (deploy log {stem})", summary, figures)
    return 0 if all(c["passed"] for c in summary["checks"].values()) else 1


def trajectory_logs(paths, ground=None):
    """`sysid.TrajectoryLog`s from files: .npz (a `sim.SimResult` as `dash-jax hop` and
    the other scenario commands save it) or .jsonl (a `dash-jax deploy` log: the
    attitude records' assembled states, the speed sent and the vanes sent). The terrain
    is flat ground at height 0 (`ground` replaces it): a log's contacts are the foot's
    on the floor; the strips the traverse flies over are never touched."""
    from dash_jax import scenarios, sim, sysid, terrain
    from dash_jax.deploy import log as deploy_log

    ground = terrain.flat(0.0) if ground is None else ground
    out = []
    for path in paths:
        if path.endswith(".npz"):
            result = sim.SimResult.load(path)
        elif path.endswith(".jsonl"):
            data = deploy_log.read(path)
            sc = scenarios.SCENARIOS[data.header["scenario"]](
                deploy_log.header_params(data.header))
            result = deploy_log.to_result(data, sc.task, data.header["mpc_dt"])
        else:
            raise SystemExit(f"identify: {path}: a log is a .npz (simulation result) or a "
                             ".jsonl (deploy log)")
        out.append(sysid.TrajectoryLog.from_result(result, ground))
    if len({lg.dt for lg in out}) > 1:
        raise SystemExit(f"identify: the logs have different sample periods "
                         f"{sorted({lg.dt for lg in out})}: identify each rate apart")
    return out


def _identify(args) -> int:
    """Trajectory identification of logs: fitted parameters, report, plots."""
    import json

    import numpy as np
    from tqdm import tqdm

    from dash_jax import DashParams, plots, sysid

    _setup(args)
    params = DashParams.load(args.params) if args.params else DashParams.default()
    logs = trajectory_logs(args.logs)
    names = tuple(args.names) if args.names else sysid.default_names(logs)
    samples = sum(lg.X.shape[0] for lg in logs)
    print(f"identify: {len(logs)} log(s), {samples} samples at {logs[0].dt * 1e3:g} ms "
          f"({samples * logs[0].dt:.1f} s); fitting {', '.join(names)}")
    before = sysid.prediction_error(params, logs, args.horizon)
    bar = None if args.quiet else tqdm(total=args.iterations, desc="identify",
                                       unit="iter", file=sys.stderr)

    def progress(i, cost):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{cost:.4g}", refresh=False)

    priors = {}
    for text in args.prior or []:
        name, _, value = text.partition("=")
        try:
            priors[name] = float(value)
        except ValueError:
            raise SystemExit(f"identify: --prior takes NAME=SIGMA, got {text!r}") from None
    fit = sysid.fit_trajectory(params, logs, names, args.window, args.iterations,
                               prior_sigma=priors, progress=progress)
    if bar is not None:
        bar.close()
    after = sysid.prediction_error(fit.params, logs, args.horizon, fit.motor_time_constant)
    os.makedirs(args.out, exist_ok=True)
    params_path = os.path.join(args.out, "params.json")
    fit.save(params_path, logs=list(args.logs))
    rows = []
    print(f"{'parameter':22s} {'start':>12s} {'fitted':>12s} {'1 sigma':>10s}")
    for nm in names:
        start = sysid.start_value(params, nm)
        rows.append({"name": nm, "start": start, "fitted": fit.values[nm],
                     "sigma": fit.sigma[nm]})
        print(f"{nm:22s} {start:12.5g} {fit.values[nm]:12.5g} {fit.sigma[nm]:10.3g}")
    for i, a in enumerate(names):
        for j in range(i + 1, len(names)):
            if abs(fit.correlation[i, j]) > 0.9:
                print(f"  {a} and {names[j]} are correlated ({fit.correlation[i, j]:+.2f}):"
                      " the logs inform a combination of them (sysid.PRIOR_SIGMA)")
    report = {"logs": list(args.logs), "names": list(names), "table": rows,
              "priors": priors, "correlation": fit.correlation.tolist(),
              "window_steps": args.window, "windows": fit.windows,
              "cost_history": fit.cost_history.tolist(),
              "prediction_horizon_s": before["horizon_s"],
              "prediction_before": before["median"], "prediction_after": after["median"],
              "params_file": params_path}
    with open(os.path.join(args.out, "identify.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"prediction error over {before['horizon_s']:.2f} s windows (median of "
          f"{before['windows']}): position {before['median']['position_rms'] * 1e3:.1f} -> "
          f"{after['median']['position_rms'] * 1e3:.1f} mm, velocity "
          f"{before['median']['velocity_rms']:.3f} -> {after['median']['velocity_rms']:.3f}"
          f" m/s, tilt {np.degrees(before['median']['tilt_rms']):.3f} -> "
          f"{np.degrees(after['median']['tilt_rms']):.3f} deg")
    if not args.no_plots:
        path = plots.prediction_error_figure(before, after,
                                             os.path.join(args.out, "prediction_error.png"))
        print(f"plot saved to {path}")
    print(f"parameters saved to {params_path} (DashParams.load; --params of the other "
          "commands)")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="dash-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    from dash_jax.scenarios import DURATIONS

    helps = {"hop": "in-place hopping with position hold",
             "hover": "take off and hover with position hold",
             "fly": "flight tracking a velocity reference (0.5 m/s)",
             "traverse": "velocity command (0.3 m/s) across a strip it may not land on: "
                         "hop, fly over, hop"}
    for name, text in helps.items():
        p = sub.add_parser(name, help=text)
        # traverse: None, its duration follows --speed (`scenarios.traverse_layout`)
        _add_sim_options(p, None if name == "traverse" else DURATIONS[name])
        p.set_defaults(func=_scenario)
    p = sub.add_parser("compare", help="hopping vs hovering injected effort")
    _add_sim_options(p, 10.0)
    p.set_defaults(func=_compare)
    p = sub.add_parser("montecarlo", help="randomized closed-loop trials of a scenario: "
                       "success and crash rates")
    p.add_argument("scenario", choices=sorted(DURATIONS))
    _add_sim_options(p, None)
    p.add_argument("--trials", type=int, default=64,
                   help="trials, seeds --seed .. --seed + trials - 1, sharded over this "
                        "process's devices (processes on several hosts share no work: "
                        "give each its own --seed)")
    p.add_argument("--batch", type=int, default=None,
                   help="trials per compiled batch (default: 4 per CPU, 256 per GPU)")
    p.add_argument("--replay", type=int, default=None, metavar="SEED",
                   help="rerun the trial of this seed with plots")
    p.add_argument("--nominal", action="store_true",
                   help="no randomness (every trial the nominal scenario)")
    p.add_argument("--show", type=int, default=20, help="failed trials listed")
    p.set_defaults(func=_montecarlo)
    p = sub.add_parser("deploy", help="run the controller on the robot (or its SITL twin): "
                       "MAVLink to PX4, watchdogs, logs")
    p.add_argument("--config", required=True, help="deploy TOML file (examples/sitl.toml)")
    p.set_defaults(func=_deploy)
    p = sub.add_parser("sitl", help="software-in-the-loop twin: a plant that speaks PX4's "
                       "and the motion capture's MAVLink over UDP")
    from dash_jax.deploy import sitl

    sitl.add_arguments(p)
    p.set_defaults(func=_sitl)
    p = sub.add_parser("replay", help="summary and plots of a deploy log")
    p.add_argument("log", help="a deploy log (.jsonl)")
    p.add_argument("--out", default="results", help="output folder")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--float32", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=_replay_log)
    p = sub.add_parser("identify", help="fit the model's physical parameters to hop and "
                       "flight logs through the contact model")
    p.add_argument("logs", nargs="+", metavar="LOG",
                   help="simulation results (.npz) or deploy logs (.jsonl), one rate")
    p.add_argument("--out", default="results/identify", help="output folder")
    p.add_argument("--params", default=None,
                   help="the model to start from (a parameter file; default: nominal)")
    p.add_argument("--names", nargs="+", default=None,
                   help="parameters to fit (default: sysid.default_names)")
    from dash_jax import sysid

    p.add_argument("--prior", action="append", metavar="NAME=SIGMA",
                   help="a tighter prior on a fitted parameter, sigma in the fit's units "
                        "(log scale: 0.005 is 0.5 %%), for one measured apart: "
                        "mass_scale=0.005 for a weighed robot")
    p.add_argument("--window", type=int, default=sysid.WINDOW_STEPS,
                   help="window length [samples]")
    p.add_argument("--iterations", type=int, default=sysid.ITERATIONS,
                   help="Levenberg-Marquardt iterations")
    p.add_argument("--horizon", type=float, default=sysid.PREDICTION_HORIZON,
                   help="prediction-error window of the report [s]")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--float32", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--cache", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=_identify)
    p = sub.add_parser("flight", help="free flight under an allocated thrust and moment")
    p.add_argument("--thrust-ratio", type=float, default=1.05)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--out", default="results")
    p.set_defaults(func=_flight)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
