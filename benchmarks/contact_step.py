"""Benchmark of the contact time step: one step, step + Jacobians, batches of 4096.

    python benchmarks/contact_step.py            # CPU (or whatever JAX's default is)

Writes benchmarks/results/contact_step_<backend>.json. On CPU the batch of 4096 runs as
16 vmapped calls of 256 states: one vmapped program of >= 1000 of these while-loop
solves stalls XLA's CPU runtime on jaxlib 0.10 (see the tests); on GPU it is one call.
"""

import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from _timing import timeit, write  # noqa: E402

from dash_jax import DashParams, contact, dynamics, terrain  # noqa: E402

BATCH = 4096


def states(params, n, dtype, seed=0):
    rng = np.random.default_rng(seed)
    x = dynamics.make_state((0, 0, 0), leg=0.02, velocity=(0.3, 0, -0.5), leg_rate=0.5)
    x = x.at[2].set(-dynamics.foot_position(params, x[:8])[2])
    X = jnp.tile(x, (n, 1)) + jnp.asarray(rng.normal(size=(n, 15)) * 0.01).at[:, 3:7].set(0)
    X = X.at[:, 2].add(jnp.asarray(rng.uniform(-0.005, 0.03, n)))
    U = jnp.tile(jnp.array([0.0, 0, 20.0, 0, 0, 0]), (n, 1))
    return X.astype(dtype), U.astype(dtype)


def run():
    results = {}
    ter = terrain.flat()
    gpu = jax.devices()[0].platform == "gpu"
    for dtype in (jnp.float64, jnp.float32):
        params = DashParams.default().astype(dtype)
        for solver in ("lemke", "pgs"):
            cfg = contact.ContactConfig(solver=solver)
            step = jax.jit(lambda x, u: contact.step(params, x, u, 0.03, ter, cfg)[0])
            jac = jax.jit(jax.jacrev(lambda x, u: contact.step(params, x, u, 0.03, ter,
                                                               cfg)[0], argnums=(0, 1)))
            X, U = states(params, BATCH, dtype)
            x, u = X[0], U[0]
            chunk = BATCH if gpu else 256
            batched = jax.jit(jax.vmap(lambda x, u: contact.step(params, x, u, 0.03, ter,
                                                                 cfg)[0]))
            batched_jac = jax.jit(jax.vmap(jax.jacrev(
                lambda x, u: contact.step(params, x, u, 0.03, ter, cfg)[0], argnums=(0, 1))))

            def batch(X, U, f=batched):
                return [f(X[i:i + chunk], U[i:i + chunk]) for i in range(0, BATCH, chunk)]

            def batch_jac(X, U, f=batched_jac):
                return [f(X[i:i + chunk], U[i:i + chunk]) for i in range(0, BATCH, chunk)]

            key = f"{solver}_{jnp.dtype(dtype).name}"
            results[key] = {
                "step": timeit(step, x, u),
                "step_and_jacobians": timeit(jac, x, u),
                f"batch_{BATCH}_step": timeit(batch, X, U, repeats=10),
                f"batch_{BATCH}_step_and_jacobians": timeit(batch_jac, X, U, repeats=5),
                "batch_chunk": chunk,
            }
            r = results[key]
            r["steps_per_second_batched"] = BATCH / r[f"batch_{BATCH}_step"]["median_s"]
            print(key, {k: v for k, v in r.items() if k != "batch_chunk"}, flush=True)
    write("contact_step", {"dt": 0.03, "batch": BATCH, "results": results})


if __name__ == "__main__":
    run()
