"""Ahead-of-time compiled controller ticks that load in a fresh process without tracing.

JAX's persistent compilation cache skips XLA's compile but not Python's tracing and
lowering of `Controller.step`, which take seconds on their own (the real-time issue
measured 5.4 s of tracing and 1.4 s of lowering against a 2 s budget for a cached
start). `compiled_step` removes both: the first start exports the traced tick
(`jax.export`, StableHLO) to a file in the cache folder; later starts deserialize it and
compile it, which the persistent cache answers.

The file is keyed by everything that changes the program: the controller's
configuration, the shapes and dtypes of the tick's inputs (the task's obstacle slots,
the reference's waypoints, the dtype), the JAX version and the source of every
`dash_jax` module, so an edited library, another JAX or another task layout never runs
a stale export; it is then traced and exported again. A damaged file is re-exported.

Inputs and outputs cross the export as flat lists of arrays: the tick's pytrees (Task,
ControllerState, the outputs' NamedTuples) are flattened here and rebuilt on the other
side from this process's own definitions, so no pytree registry is serialized.
"""

from __future__ import annotations

import hashlib
import os
import pathlib

import jax
import jax.numpy as jnp

from dash_jax import mpc

SUFFIX = ".jaxexport"


def _source_digest() -> str:
    """SHA-256 of every module of the package (sorted by path)."""
    root = pathlib.Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _output_tree():
    """The tree structure of `Controller.step`'s output, built without tracing it."""
    return jax.tree.structure((mpc.Command(*[0] * len(mpc.Command._fields)),
                               mpc.ControllerState(*[0] * len(mpc.ControllerState._fields)),
                               mpc.ControlInfo(*[0] * len(mpc.ControlInfo._fields))))


def _key(controller: mpc.Controller, leaves, in_tree) -> str:
    avals = [(tuple(jnp.shape(a)), str(jnp.result_type(a))) for a in leaves]
    text = repr((controller.config, avals, str(in_tree), jax.__version__,
                 jax.default_backend(), _source_digest()))
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _args(task, x, t, cs, state_time):
    return (task, x, jnp.asarray(t, x.dtype), cs, jnp.asarray(state_time, x.dtype))


def export_step(controller: mpc.Controller, task, x, t, cs, state_time=None) -> bytes:
    """The serialized export of `controller.step` for inputs shaped as these."""
    args = _args(task, x, t, cs, t if state_time is None else state_time)
    leaves, in_tree = jax.tree.flatten(args)

    def flat(*flat_leaves):
        return jax.tree.leaves(controller.step(*jax.tree.unflatten(in_tree, flat_leaves)))

    return jax.export.export(jax.jit(flat))(*leaves).serialize()


def load_step(data: bytes, in_leaves: int):
    """The `jax.export.Exported` of `export_step`'s bytes (its `.call` takes the tick's
    flattened inputs; `compiled_step` wraps it); ValueError where it takes another number
    of input arrays than `in_leaves`."""
    exported = jax.export.deserialize(bytearray(data))
    if len(exported.in_avals) != in_leaves:
        raise ValueError(f"the exported tick takes {len(exported.in_avals)} arrays, these "
                         f"inputs have {in_leaves}")
    return exported


def exported_step(controller: mpc.Controller, task, x, cs, cache_dir, t=0.0):
    """The export of the tick for inputs shaped as (task, x, cs): loaded from its file in
    `cache_dir` (module docstring) where one is there and readable, else traced,
    exported and written. Returns (jax.export.Exported, path, whether it was loaded)."""
    x = jnp.asarray(x)
    args = _args(task, x, t, cs, t)
    leaves, in_tree = jax.tree.flatten(args)
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"controller_step-{_key(controller, leaves, in_tree)}"
                                   f"{SUFFIX}")
    if os.path.exists(path):
        try:
            with open(path, "rb") as f:
                return load_step(f.read(), len(leaves)), path, True
        except Exception:  # a damaged or foreign file: export again
            pass
    data = export_step(controller, *args)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return load_step(data, len(leaves)), path, False


def compiled_step(controller: mpc.Controller, task, x, cs, cache_dir, t=0.0):
    """The tick compiled for inputs shaped as (task, x, cs), through `exported_step` and
    JAX's persistent cache (which the caller points at a folder). Returns (step, path of
    the export, whether it was loaded): step(task, x, t, cs, state_time) -> (Command,
    ControllerState, ControlInfo)."""
    exported, path, loaded = exported_step(controller, task, x, cs, cache_dir, t)
    leaves = jax.tree.leaves(_args(task, jnp.asarray(x), t, cs, t))
    call = jax.jit(exported.call).lower(*leaves).compile()
    out_tree = _output_tree()

    def step(task, x, t, cs, state_time=None):
        flat = jax.tree.leaves(_args(task, jnp.asarray(x), t, cs,
                                     t if state_time is None else state_time))
        return jax.tree.unflatten(out_tree, call(*flat))

    return step, path, loaded


__all__ = ["compiled_step", "exported_step", "export_step", "load_step"]
