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

    from dash_jax import DashParams, actuation, dynamics, plots

    params = DashParams.default().validate()
    weight = float(params.total_mass * params.gravity)
    alloc = actuation.allocate(params, args.thrust_ratio * weight, jnp.array([0.0, 0.0, 0.02]))
    wrench = actuation.body_wrench(params, alloc.motor_speeds, alloc.vane_angles)
    dt, n = 0.001, int(args.duration / 0.001)

    def step(x, _):
        q, _ = dynamics.split(x)
        tau = dynamics.generalized_force(params, q, wrench.force, wrench.moment)
        x = dynamics.free_step(params, x, tau, dt)
        return x, x

    x0 = dynamics.make_state((0.0, 0.0, 1.0))
    print(f"free flight: thrust {float(alloc.thrust):.2f} N ({args.thrust_ratio:.2f} x weight),"
          f" motors {float(alloc.motor_speeds[0]):.0f} rad/s (PWM {float(alloc.pwm[0]):.0f} us),"
          f" vanes {np.round(np.asarray(alloc.vane_angles), 4)} rad")
    start = time.perf_counter()
    _, xs = jax.jit(lambda x: jax.lax.scan(step, x, None, length=n))(x0)
    xs = np.asarray(xs)
    print(f"simulated {args.duration:.1f} s in {time.perf_counter() - start:.2f} s")
    t = np.arange(1, n + 1) * dt
    expected = 0.5 * (args.thrust_ratio - 1) * float(params.gravity) * args.duration**2
    print(f"height gain {xs[-1, 2] - 1.0:+.4f} m (point-mass prediction {expected:+.4f} m), "
          f"yaw rate {xs[-1, 13]:.3f} rad/s")
    os.makedirs(args.out, exist_ok=True)
    path = plots.trajectory_figure(t, xs, "free flight", os.path.join(args.out, "flight.png"))
    print(f"plot saved to {path}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="dash-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("flight", help="free flight under an allocated thrust and moment")
    p.add_argument("--thrust-ratio", type=float, default=1.05)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--out", default="results")
    p.set_defaults(func=_flight)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
