"""dash_jax's FDDP against Crocoddyl's on DASH's flight-only rigid body.

    pip install '.[bench]' && python benchmarks/vs_crocoddyl.py
    python benchmarks/vs_crocoddyl.py --smoke     # CI: tiny, to a temp folder

The same problem in both: a 6-DoF free flyer (Pinocchio's SE(3) state, body-frame twist,
body-wrench input u = [F, tau] with full actuation), the paper's horizon N = 20 and
dt = 0.03 s, Crocoddyl's Euler discretisation (v+ = v + dt a, q+ = q * exp6(dt v+)),
and weighted-quadratic costs on the state difference log6(M_ref^-1 M), v - v_ref and on
u - u_hover. Writes benchmarks/results/vs_crocoddyl_<backend>.json with the optimal
costs, per-iteration times, iterations to converge, warm-started 5-iteration solve times
(all measured in the same run, ratios included) and batched dash_jax throughput.

Without crocoddyl a full run stops at once (exit 2: it would compare nothing). A smoke
run (`--smoke`: 1 and 2 iterations instead of 1, 5 and 10, a batch of 2, 2 repetitions)
then runs dash_jax's side only and records that crocoddyl was skipped.
"""

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, timeit, write  # noqa: E402

from dash_jax import DashParams, ilqr, quat  # noqa: E402
from dash_jax.dynamics import skew  # noqa: E402

N, DT = 20, 0.03
params = DashParams.default()
MASS = float(params.total_mass)
INERTIA = np.asarray(params.body_inertia)
# Crocoddyl 3.2.1's DifferentialActionModelFreeFwdDynamics returned accelerations without
# the model's gravity here (xout = aba(u) + R^T g, although pin.aba itself includes it),
# so the comparison runs in zero gravity in both; gravity is a constant force and does
# not change the solvers' work.
G = 0.0
W_STATE = np.array([10.0] * 3 + [5.0] * 3 + [1.0] * 3 + [0.5] * 3)
W_TERMINAL = 10.0 * W_STATE
W_CONTROL = np.array([0.01] * 3 + [1.0] * 3)
U_HOVER = np.array([0.0, 0.0, MASS * G, 0.0, 0.0, 0.0])  # zero with G = 0
# fixed: iteration budgets timed (per-iteration cost from the first and last); warm: the
# budget of the warm-started solve (one of `fixed`); batch: robots side by side, solved
# with `batch_iterations`
FULL = {"fixed": (1, 5, 10), "warm": 5, "generic": (1, 10), "batches": (1, 64, 1024, 8192),
        "batch_iterations": 10, "repeats": 30}
SMOKE = {"fixed": (1, 2), "warm": 2, "generic": (1, 2), "batches": (2,),
         "batch_iterations": 2, "repeats": 2}


# ------------------------------------------------------------------ SE(3) in JAX ------
def _V(phi):
    th2 = phi @ phi
    small = th2 < 1e-10
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 0.5 - th2 / 24, (1 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    b = jnp.where(small, 1 / 6 - th2 / 120, (th - jnp.sin(th)) / jnp.where(small, 1.0, th**3))
    S = skew(phi)
    return jnp.eye(3) + a * S + b * S @ S


def _V_inv(phi):
    th2 = phi @ phi
    small = th2 < 1e-10
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    c = jnp.where(small, 1 / 12 + th2 / 720,
                  (1 - th * jnp.sin(th) / (2 * (1 - jnp.cos(th)))) / jnp.where(small, 1.0, th2))
    S = skew(phi)
    return jnp.eye(3) - 0.5 * S + c * S @ S


def se3_retract(x, dx):
    """x = [p (3), quat w-x-y-z (4), v (3), w (3)] (+) dx, Pinocchio's integrate."""
    R = quat.to_matrix(x[3:7])
    p = x[:3] + R @ (_V(dx[3:6]) @ dx[:3])
    qn = quat.normalize(quat.retract(x[3:7], dx[3:6]))
    return jnp.concatenate([p, qn, x[7:] + dx[6:]])


def se3_difference(x1, x0):
    """log6(M0^-1 M1) and v1 - v0: Pinocchio's difference for a free flyer."""
    R0 = quat.to_matrix(x0[3:7])
    phi = quat.difference(x1[3:7], x0[3:7])
    dp = R0.T @ (x1[:3] - x0[:3])
    return jnp.concatenate([_V_inv(phi) @ dp, phi, x1[7:] - x0[7:]])


def free_flyer(x, u, k, data):
    """Crocoddyl's Euler step of the free flyer with body twist (v, w) and wrench u."""
    del k, data
    R = quat.to_matrix(x[3:7])
    v, w = x[7:10], x[10:13]
    g_body = R.T @ jnp.array([0.0, 0.0, -G])
    I = jnp.asarray(INERTIA)
    a_lin = (u[:3] + MASS * g_body) / MASS - jnp.cross(w, v)
    a_ang = jnp.linalg.solve(I, u[3:] - jnp.cross(w, I @ w))
    v_next = jnp.concatenate([v + DT * a_lin, w + DT * a_ang])
    x_mid = jnp.concatenate([x[:7], v_next])
    return se3_retract(x_mid, jnp.concatenate([DT * v_next, jnp.zeros(6)]))


X_REF = jnp.asarray(np.concatenate([[0.0, 0.0, 1.0], [1, 0, 0, 0], np.zeros(6)]))


def running(x, u, k, data):
    """Crocoddyl's IntegratedActionModelEuler weighs the running cost by dt."""
    r = se3_difference(x, data)
    du = u - jnp.asarray(U_HOVER)
    return DT * (0.5 * r @ (jnp.asarray(W_STATE) * r)
                 + 0.5 * du @ (jnp.asarray(W_CONTROL) * du))


def terminal(x, data):
    r = se3_difference(x, data)
    return 0.5 * r @ (jnp.asarray(W_TERMINAL) * r)


def running_residual(x, u, k, data):
    """The same running cost as least-squares residuals (dash_jax's fast path)."""
    r = se3_difference(x, data) * jnp.sqrt(DT * jnp.asarray(W_STATE))
    du = (u - jnp.asarray(U_HOVER)) * jnp.sqrt(DT * jnp.asarray(W_CONTROL))
    return jnp.concatenate([r, du])


def terminal_residual(x, data):
    return se3_difference(x, data) * jnp.sqrt(jnp.asarray(W_TERMINAL))


PROBLEM_GENERIC = ilqr.Problem(free_flyer, running, terminal, horizon=N, nx=13, nu=6,
                               ndx=12, difference=se3_difference, retract=se3_retract)
PROBLEM = ilqr.Problem(free_flyer, None, None, horizon=N, nx=13, nu=6, ndx=12,
                       difference=se3_difference, retract=se3_retract,
                       running_residual=running_residual,
                       terminal_residual=terminal_residual)


def initial_state(seed=0):
    rng = np.random.default_rng(seed)
    qt = np.asarray(quat.from_axis_angle(jnp.asarray(rng.normal(size=3)), 0.4))
    return np.concatenate([[0.4, -0.3, 0.7], qt, rng.normal(size=6) * 0.3])


# ------------------------------------------------------------------ Crocoddyl ----------
def crocoddyl_problem(x0):
    import crocoddyl
    import pinocchio as pin

    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    model.appendBodyToJoint(jid, pin.Inertia(MASS, np.zeros(3), INERTIA), pin.SE3.Identity())
    model.gravity.linear = np.array([0.0, 0.0, -G])
    state = crocoddyl.StateMultibody(model)
    actuation = crocoddyl.ActuationModelFull(state)

    def pin_state(x):  # w-x-y-z -> x-y-z-w
        return np.concatenate([x[:3], x[4:7], x[3:4], x[7:]])

    xref = pin_state(np.asarray(X_REF))

    def costs(weights, with_control):
        cm = crocoddyl.CostModelSum(state, actuation.nu)
        cm.addCost("state", crocoddyl.CostModelResidual(
            state, crocoddyl.ActivationModelWeightedQuad(weights),
            crocoddyl.ResidualModelState(state, xref, actuation.nu)), 1.0)
        if with_control:
            cm.addCost("control", crocoddyl.CostModelResidual(
                state, crocoddyl.ActivationModelWeightedQuad(W_CONTROL),
                crocoddyl.ResidualModelControl(state, U_HOVER)), 1.0)
        return cm

    run = crocoddyl.IntegratedActionModelEuler(
        crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation,
                                                         costs(W_STATE, True)), DT)
    term = crocoddyl.IntegratedActionModelEuler(
        crocoddyl.DifferentialActionModelFreeFwdDynamics(state, actuation,
                                                         costs(W_TERMINAL, False)), 0.0)
    problem = crocoddyl.ShootingProblem(pin_state(x0), [run] * N, term)
    return crocoddyl.SolverFDDP(problem)


def have_crocoddyl() -> bool:
    try:
        import crocoddyl  # noqa: F401
        import pinocchio  # noqa: F401
    except ImportError:
        return False
    return True


def per_iteration(times: dict) -> float:
    """Seconds per iteration from the solve times {budget: seconds} of the smallest and
    largest budget (what the budgets share, setup and the first iteration, cancels)."""
    lo, hi = min(times), max(times)
    return (times[hi] - times[lo]) / (hi - lo)


def run(args):
    sizes = SMOKE if args.smoke else FULL
    croc = have_crocoddyl()
    if not croc and not args.smoke:
        print("vs_crocoddyl: crocoddyl is not installed (pip install '.[bench]'); nothing to "
              "compare against. --smoke runs dash_jax's side only.", file=sys.stderr)
        raise SystemExit(2)
    repeats = sizes["repeats"]
    out = {"horizon": N, "dt": DT}
    x0 = initial_state()
    U0 = np.tile(U_HOVER, (N, 1))
    cfg = ilqr.ILQRConfig(max_iterations=100, tolerance=1e-12, mu_init=1e-9)
    solve = jax.jit(lambda x0, U: ilqr.solve(PROBLEM, x0, U, X_REF, cfg))
    sol = solve(jnp.asarray(x0), jnp.asarray(U0))
    out["dash_jax_cost"] = float(sol.cost)
    out["dash_jax_iterations"] = int(sol.iterations)
    out["dash_jax_status"] = int(sol.status)

    def fixed_budget(problem, iters):
        c = ilqr.ILQRConfig(max_iterations=iters, tolerance=0.0, mu_init=1e-9)
        return jax.jit(lambda x0, U: ilqr.solve(problem, x0, U, X_REF, c).U)

    solvers = {iters: fixed_budget(PROBLEM, iters) for iters in sizes["fixed"]}
    fixed = {iters: timeit(f, jnp.asarray(x0), jnp.asarray(U0), repeats=repeats)
             for iters, f in solvers.items()}
    per_iter = per_iteration({k: v["median_s"] for k, v in fixed.items()})
    out["dash_jax_per_iteration_s"] = per_iter
    generic = {iters: timeit(fixed_budget(PROBLEM_GENERIC, iters), jnp.asarray(x0),
                             jnp.asarray(U0), repeats=repeats)["median_s"]
               for iters in sizes["generic"]}
    out["dash_jax_per_iteration_generic_hessian_s"] = per_iteration(generic)
    out["dash_jax_solve_fixed_iterations"] = {str(k): v for k, v in fixed.items()}
    # warm start: the converged plan shifted by one knot, a short fixed budget
    warm_iters = sizes["warm"]
    U_warm = jnp.concatenate([sol.U[1:], sol.U[-1:]])
    x1 = sol.X[1]
    out[f"dash_jax_warm_{warm_iters}_iterations"] = timeit(solvers[warm_iters], x1, U_warm,
                                                           repeats=repeats)

    # batched throughput of fixed-budget solves
    gpu = jax.devices()[0].platform == "gpu"
    cb = ilqr.ILQRConfig(max_iterations=sizes["batch_iterations"], tolerance=0.0,
                         mu_init=1e-9)
    batched = jax.jit(jax.vmap(lambda x0: ilqr.solve(PROBLEM, x0, jnp.asarray(U0), X_REF,
                                                     cb).U))
    throughput = {}
    for n in sizes["batches"]:
        X0 = jnp.asarray(np.stack([initial_state(s) for s in range(min(n, 64))]))
        X0 = jnp.tile(X0, (max(1, n // X0.shape[0]), 1))[:n]
        chunk = n if gpu else min(n, 256)

        def run_batch(X0, chunk=chunk):
            return [batched(X0[i:i + chunk]) for i in range(0, X0.shape[0], chunk)]

        t = timeit(run_batch, X0, repeats=1 if n >= 1024 else min(10, repeats),
                   warmup=0 if n > 1024 else 1)
        throughput[str(n)] = {"solves_per_second": n / t["median_s"], **t, "chunk": chunk}
        print(n, throughput[str(n)], flush=True)
    out[f"batched_{sizes['batch_iterations']}_iteration_solves"] = throughput

    if not croc:
        out["crocoddyl"] = ("skipped: not installed (pip install '.[bench]'); no comparison "
                            "was made")
        print("vs_crocoddyl: crocoddyl is not installed, so only dash_jax's side ran; "
              "no comparison was made", flush=True)
        write("vs_crocoddyl", out, args)
        return
    solver = crocoddyl_problem(x0)
    us = [U_HOVER.copy() for _ in range(N)]
    xs = solver.problem.rollout(us)
    solver.th_stop = 1e-12
    solver.solve(xs, us, 100, False, 1e-9)
    out["crocoddyl_cost"] = float(solver.cost)
    out["crocoddyl_iterations"] = int(solver.iter)
    out["cost_relative_difference"] = abs(out["dash_jax_cost"] - solver.cost) / solver.cost

    def croc_fixed(iters, xs_init, us_init, x_start):
        s = crocoddyl_problem(x_start)
        times = []
        for _ in range(repeats):
            s.th_stop = 1e-300  # run the whole budget
            t = time.perf_counter()
            s.solve(xs_init, us_init, iters, False, 1e-9)
            times.append(time.perf_counter() - t)
        return float(np.median(times))

    croc_times = {iters: croc_fixed(iters, xs, us, x0) for iters in (min(sizes["fixed"]),
                                                                      max(sizes["fixed"]))}
    out["crocoddyl_per_iteration_s"] = per_iteration(croc_times)
    out[f"crocoddyl_solve_{max(croc_times)}_iterations_s"] = croc_times[max(croc_times)]
    us_warm = [np.asarray(u) for u in solver.us[1:]] + [np.asarray(solver.us[-1])]
    xs_warm = [np.asarray(x) for x in solver.xs[1:]] + [np.asarray(solver.xs[-1])]
    t_warm = croc_fixed(warm_iters, xs_warm, us_warm, np.asarray(x1))
    out[f"crocoddyl_warm_{warm_iters}_iterations_s"] = t_warm
    out["ratio_per_iteration_dash_over_crocoddyl"] = per_iter / out["crocoddyl_per_iteration_s"]
    out[f"ratio_warm{warm_iters}_dash_over_crocoddyl"] = (
        out[f"dash_jax_warm_{warm_iters}_iterations"]["median_s"] / t_warm)
    write("vs_crocoddyl", out, args)


if __name__ == "__main__":
    run(add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
        .parse_args())
