"""Benchmark of the contact time step: one step, step + Jacobians, batches of 4096.

    python benchmarks/contact_step.py                      # CPU (or JAX's default device)
    python benchmarks/contact_step.py --smoke --dtypes float64   # CI: tiny, to a temp folder

Writes benchmarks/results/contact_step_<backend>.json. On CPU the batch of 4096 runs as
16 vmapped calls of 256 states: one vmapped program of >= 1000 of these while-loop
solves stalls XLA's CPU runtime on jaxlib 0.10 (see the tests); on GPU it is one call.
`--smoke` runs a batch of 64 in chunks of 32 with 3 repetitions of each timing.
"""

import argparse
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _timing import add_output_args, timeit, write  # noqa: E402

from dash_jax import DashParams, contact, dynamics, state, terrain  # noqa: E402

DT = 0.03
WRENCH = (0.0, 0.0, 20.0, 0.0, 0.0, 0.0)  # body force [N] and moment [N m]
FULL = {"batch": 4096, "chunk": 256, "repeats": 50, "batch_repeats": 10, "jac_repeats": 5}
SMOKE = {"batch": 64, "chunk": 32, "repeats": 3, "batch_repeats": 2, "jac_repeats": 2}


def states(params, n, dtype, seed=0):
    """n states around a touchdown (foot just above or below the ground, moving down and
    forward) and the same body wrench for each."""
    rng = np.random.default_rng(seed)
    x = state.make_state((0, 0, 0), leg=0.02, velocity=(0.3, 0, -0.5), leg_rate=0.5)
    x = state.replace(x, position=state.position(x).at[2].set(
        -dynamics.foot_position(params, state.split(x)[0])[2]))
    # perturb every part but the orientation (the quaternion stays unit and upright)
    scale = state.tangent(position=0.01, leg=0.01, velocity=0.01, body_rate=0.01,
                          leg_rate=0.01)
    d = jnp.asarray(rng.normal(size=(n, state.NDX)) * scale)
    X = jax.vmap(state.retract, (None, 0))(x, d)
    drop = jnp.asarray(rng.uniform(-0.005, 0.03, n))
    X = state.replace(X, position=state.position(X).at[:, 2].add(drop))
    U = jnp.tile(jnp.asarray(WRENCH), (n, 1))
    return X.astype(dtype), U.astype(dtype)


def run(args):
    sizes = SMOKE if args.smoke else FULL
    n = sizes["batch"]
    results = {}
    ter = terrain.flat()
    gpu = jax.devices()[0].platform == "gpu"
    chunk = n if gpu else sizes["chunk"]
    for dtype in (jnp.dtype(d) for d in args.dtypes):
        params = DashParams.default().astype(dtype)
        for solver in ("lemke", "pgs"):
            cfg = contact.ContactConfig(solver=solver)

            def f(x, u, cfg=cfg, params=params):
                return contact.step(params, x, u, DT, ter, cfg)[0]

            step = jax.jit(f)
            jac = jax.jit(jax.jacrev(f, argnums=(0, 1)))
            batched = jax.jit(jax.vmap(f))
            batched_jac = jax.jit(jax.vmap(jax.jacrev(f, argnums=(0, 1))))
            X, U = states(params, n, dtype)
            x, u = X[0], U[0]

            def batch(X, U, g=batched):
                return [g(X[i:i + chunk], U[i:i + chunk]) for i in range(0, n, chunk)]

            def batch_jac(X, U, g=batched_jac):
                return [g(X[i:i + chunk], U[i:i + chunk]) for i in range(0, n, chunk)]

            key = f"{solver}_{dtype.name}"
            r = results[key] = {
                "step": timeit(step, x, u, repeats=sizes["repeats"]),
                "step_and_jacobians": timeit(jac, x, u, repeats=sizes["repeats"]),
                f"batch_{n}_step": timeit(batch, X, U, repeats=sizes["batch_repeats"]),
                f"batch_{n}_step_and_jacobians": timeit(batch_jac, X, U,
                                                        repeats=sizes["jac_repeats"]),
                "batch_chunk": chunk,
            }
            r["steps_per_second_batched"] = n / r[f"batch_{n}_step"]["median_s"]
            print(key, {k: v for k, v in r.items() if k != "batch_chunk"}, flush=True)
    write("contact_step", {"dt": DT, "batch": n, "results": results}, args)


if __name__ == "__main__":
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    parser.add_argument("--dtypes", nargs="+", choices=("float64", "float32"),
                        default=["float64", "float32"])
    run(parser.parse_args())
