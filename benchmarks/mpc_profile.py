"""Where one MPC tick's time goes: the parts of an iLQR iteration timed on their own.

    python benchmarks/mpc_profile.py

Times, at the hop scenario's first tick (float64): one rollout of the LCP model over the
horizon, the line search's vmapped rollouts, the vmapped linearisation (jacrev through
the LCP's custom_vjp), the cost derivatives, and a whole tick. The backward pass is what
an iteration costs beyond these. Writes benchmarks/results/mpc_profile_<backend>.json.
"""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import timeit, write  # noqa: E402

from dash_jax import DashParams, ilqr, mpc, scenarios  # noqa: E402


def run():
    params = DashParams.default()
    sc = scenarios.hop(params)
    ctrl = mpc.Controller(mpc.MPCConfig())
    prob = ctrl.problem
    cs = ctrl.init(sc.task, sc.x0)
    data = ctrl._data(sc.task, 0.0, jnp.float64)
    x0 = jnp.asarray(sc.x0)
    alphas = jnp.asarray(ctrl.config.line_search)
    lam = jnp.zeros_like(cs.multipliers)
    parts = {
        "rollout": (lambda U: ilqr.rollout(prob, x0, U, data), cs.U),
        "line_search_rollouts": (lambda U: jax.vmap(
            lambda a: ilqr.rollout(prob, x0, U * a, data))(alphas), cs.U),
        "linearize": (lambda X, U: ilqr.linearize(prob)(X, U, data), cs.X, cs.U),
        "cost_terms": (lambda X, U: ilqr._cost_terms(prob, X, U, data, lam,
                                                     ctrl.config.al_penalty), cs.X, cs.U),
        "tick": (lambda x: ctrl.step(sc.task, x, 0.0, cs)[1].U, x0),
    }
    results = {"iterations_per_tick": ctrl.config.iterations}
    for name, (fn, *args) in parts.items():
        t = timeit(jax.jit(fn), *args, repeats=30)
        results[name] = {"median_ms": t["median_s"] * 1e3, "p99_ms": t["p99_s"] * 1e3}
    write("mpc_profile", results)


if __name__ == "__main__":
    run()
