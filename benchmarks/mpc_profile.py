"""Where one MPC tick's time goes: the parts of an FDDP iteration timed on their own.

    python benchmarks/mpc_profile.py
    python benchmarks/mpc_profile.py --smoke      # CI: 2 repetitions, to a temp folder

At the hop scenario's first tick (float64), from the iterate that tick's solve starts
at (the previous controls shifted by one knot, clipped to the bounds and rolled out from
the measured state, as `Controller.solve` and `ilqr.solve_box` do), times:

- rollout: one rollout of the LCP model over the horizon (`ilqr.rollout`);
- line_search_trials: the line search's FDDP trials exactly as `ilqr` runs them,
  `ilqr.forward_pass` vmapped over `MPCConfig.line_search`: u = clip(U + alpha k +
  K dx), gaps closed by the fraction alpha, with the K and k of the backward pass at
  this iterate (those of a one-iteration solve from it). Each trial rolls out the LCP
  model along a perturbation of the current plan, so it meets the plan's contacts;
- line_search_merit: the augmented cost of those trials (what the acceptance test uses);
- linearize: the step values and their vmapped Jacobians (one vjp through the LCP's
  custom_vjp per knot, its pullback vmapped over the tangent rows);
- cost_terms: the cost derivatives (`ilqr.cost_terms`);
- linearize_cost_terms_backward: both, then the backward pass (Riccati recursion and
  box QPs) at the solver's initial regularisation, in one program (XLA schedules the
  three together, so it is not the sum of its parts: a bound on what the backward
  pass adds);
- tick: a whole `Controller.step`.

The JSON also records, per step length, the knots of the trial whose foot is in
contact. Writes benchmarks/results/mpc_profile_<backend>.json.
"""

import argparse
import dataclasses
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, cast, timeit, write  # noqa: E402

from dash_jax import (  # noqa: E402
    DashParams,
    actuation,
    dynamics,
    ilqr,
    mpc,
    scenarios,
    state,
    terrain,
)


def contact_knots(params, ground, X):
    """Number of knots of X [N+1, 15] whose foot is within mpc.CONTACT_DISTANCE."""
    phi = jax.vmap(lambda x: terrain.signed_distance(
        ground, dynamics.foot_position(params, state.split(x)[0]))[0])(X)
    return int(jnp.sum(phi < mpc.CONTACT_DISTANCE))


def run(args):
    repeats = 2 if args.smoke else 30
    dtype = jnp.float64
    params = DashParams.default()
    sc = scenarios.hop(params)
    ctrl = mpc.Controller(mpc.MPCConfig())
    cfg = ctrl.config
    prob = ctrl.problem
    task = cast(sc.task, dtype)
    x0 = jnp.asarray(sc.x0, dtype)
    t0 = jnp.asarray(0.0, dtype)
    cs = ctrl.init(task, x0)
    data, _ = ctrl.govern_reference(task, x0, t0)

    # the first iterate of the tick's solve (Controller.solve, ilqr.solve_box)
    lower, upper = actuation.control_bounds(task.params, dtype)
    U0 = jnp.clip(jnp.concatenate([cs.U[1:], cs.U[-1:]]), lower, upper)
    lam = jnp.concatenate([cs.multipliers[1:], cs.multipliers[-1:]])

    def rollout(U):
        return ilqr.rollout(prob, x0, U, data)

    X0 = jax.jit(rollout)(U0)
    # the MPC passes no X_init, so its iterates are rollouts: no defects
    gaps = jnp.zeros((cfg.horizon + 1, prob.tangent_size), dtype)
    # K, k of the backward pass at (X0, U0): the last (only) one of a 1-iteration solve
    one = dataclasses.replace(cfg.ilqr_config(), max_iterations=1)
    first = jax.jit(lambda x, U, lam: ilqr.solve_box(prob, x, U, lower, upper, data, one,
                                                     multipliers=lam))(x0, U0, lam)
    alphas = jnp.asarray(cfg.line_search, dtype)
    penalty = cfg.al_penalty

    def trials(X, U, K, k):
        return jax.vmap(lambda a: ilqr.forward_pass(prob, X, U, K, k, gaps, a, lower, upper,
                                                    data))(alphas)

    def merit(Xs, Us):
        return jax.vmap(lambda X, U: ilqr.total_cost(prob, X, U, data, lam, penalty))(Xs, Us)

    def backward(X, U, k_prev):  # the Riccati pass with box QPs, from its inputs
        _, A, B = ilqr.linearize(prob)(X, U, data)
        terms = ilqr.cost_terms(prob, X, U, data, lam, penalty)
        bw = ilqr._backward(A, B, terms, gaps, U, lower, upper, cfg.mu_init, k_prev,
                            cfg.ilqr_config().box_iterations, True)
        return bw.K, bw.k

    X_try, U_try = jax.jit(trials)(X0, U0, first.K, first.k)
    parts = {
        "rollout": (rollout, U0),
        "line_search_trials": (trials, X0, U0, first.K, first.k),
        "line_search_merit": (merit, X_try, U_try),
        "linearize": (lambda X, U: ilqr.linearize(prob)(X, U, data), X0, U0),
        "cost_terms": (lambda X, U: ilqr.cost_terms(prob, X, U, data, lam, penalty), X0, U0),
        "linearize_cost_terms_backward": (backward, X0, U0, first.k),
        "tick": (ctrl.step, task, x0, t0, cs),
    }
    results = {"iterations_per_tick": cfg.iterations, "horizon": cfg.horizon,
               "line_search": list(cfg.line_search),
               "first_iteration_solver_status": int(first.status),
               "trial_contact_knots": {
                   str(a): contact_knots(params, task.terrain, X)
                   for a, X in zip(cfg.line_search, X_try, strict=True)},
               "iterate_contact_knots": contact_knots(params, task.terrain, X0)}
    for name, (fn, *fn_args) in parts.items():
        t = timeit(jax.jit(fn), *fn_args, repeats=repeats, warmup=1 if args.smoke else 3)
        results[name] = {"median_ms": t["median_s"] * 1e3, "p99_ms": t["p99_s"] * 1e3,
                         "repeats": repeats}
        print(name, results[name], flush=True)
    write("mpc_profile", results, args)


if __name__ == "__main__":
    run(add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
        .parse_args())
