"""aot: the exported controller tick equals the jitted one, loads without tracing, and is
never reused for another program."""

import os

import jax
import numpy as np
import pytest

from dash_jax import aot, mpc, scenarios

# a small program: the export, its compile and the reference compile stay quick on CPU
CONFIG = mpc.MPCConfig(horizon=4, iterations=1)


@pytest.fixture(scope="module")
def setup(params, tmp_path_factory):
    sc = scenarios.hop(params)
    controller = mpc.Controller(CONFIG)
    cs = jax.jit(controller.init)(sc.task, sc.x0)
    folder = str(tmp_path_factory.mktemp("aot"))
    step, path, loaded = aot.compiled_step(controller, sc.task, sc.x0, cs, folder)
    return sc, controller, cs, folder, step, path, loaded


def test_exported_tick_equals_the_jitted_tick(setup):
    sc, controller, cs, _, step, path, loaded = setup
    assert not loaded and os.path.exists(path)
    x = sc.x0
    cs_ref = cs_aot = cs
    jitted = jax.jit(controller.step)
    for i in range(3):
        t = 0.03 * i
        ref = jitted(sc.task, x, t, cs_ref)
        out = step(sc.task, x, t, cs_aot)
        for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert type(out[0]) is mpc.Command and type(out[1]) is mpc.ControllerState
        cs_ref, cs_aot = ref[1], out[1]
        x = np.asarray(ref[2].X[1])


def test_second_start_loads_the_file_and_a_damaged_one_is_exported_again(setup):
    sc, controller, cs, folder, _, path, _ = setup
    with open(path, "rb") as f:
        written = f.read()
    exported, path2, loaded = aot.exported_step(controller, sc.task, sc.x0, cs, folder)
    assert loaded and path2 == path
    # (compared as bools: a failed comparison of two 600 kB texts would diff them)
    same = exported.mlir_module() == aot.load_step(written, len(exported.in_avals)
                                                   ).mlir_module()
    assert same
    with open(path, "wb") as f:
        f.write(b"not an export")
    again, path3, loaded = aot.exported_step(controller, sc.task, sc.x0, cs, folder)
    assert not loaded and path3 == path
    assert again.in_avals == exported.in_avals and again.out_avals == exported.out_avals
    with pytest.raises(ValueError, match="arrays"):
        aot.load_step(written, len(exported.in_avals) + 1)


def test_another_program_gets_another_file(setup, params):
    """Another configuration, another task layout (obstacle slots) or another dtype is
    another program: its own key, never the stale export."""
    sc, controller, cs, folder, _, path, _ = setup
    leaves, tree = jax.tree.flatten(aot._args(sc.task, sc.x0, 0.0, cs, 0.0))
    key = aot._key(controller, leaves, tree)
    other = mpc.Controller(mpc.MPCConfig(horizon=4, iterations=2))
    assert aot._key(other, leaves, tree) != key
    leaves32 = [np.asarray(a, np.float32) if np.issubdtype(np.asarray(a).dtype, np.floating)
                else a for a in leaves]
    assert aot._key(controller, leaves32, tree) != key
    import dataclasses

    from dash_jax import task as task_lib

    three = dataclasses.replace(sc.task, obstacles=task_lib.obstacles(slots=3))
    cs3 = jax.jit(controller.init)(three, sc.x0)
    leaves3, tree3 = jax.tree.flatten(aot._args(three, sc.x0, 0.0, cs3, 0.0))
    assert aot._key(controller, leaves3, tree3) != key
    assert os.path.basename(path).startswith("controller_step-")
