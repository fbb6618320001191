import dataclasses

import jax
import numpy as np
import pytest

from dash_jax import DashParams
from dash_jax.params import component_layout, mass_properties


def test_default_mass_is_component_table(params):
    assert abs(float(params.total_mass) - 3.272) < 1e-12
    assert abs(sum(c.mass for c in component_layout()) - 3.272) < 1e-12
    # the leg (fixed + moving) is the paper's 542 g
    leg = sum(c.mass for c in component_layout() if "leg" in c.name)
    assert abs(leg - 0.542) < 1e-12


def test_inertia_from_layout_is_parallel_axis():
    comps = component_layout()
    m, com, I = mass_properties(comps)
    # a point-mass reference computed independently from positions alone must be a lower
    # bound of each diagonal entry (the solids only add their own inertia)
    Ipts = sum(c.mass * ((np.asarray(c.position) - com) @ (np.asarray(c.position) - com)
                         * np.eye(3) - np.outer(np.asarray(c.position) - com,
                                                np.asarray(c.position) - com))
               for c in comps)
    assert np.all(np.diag(I) >= np.diag(Ipts) - 1e-15)
    np.testing.assert_allclose(I, I.T)
    assert np.all(np.linalg.eigvalsh(I) > 0)


def test_body_frame_at_rigid_com_and_geometry(params):
    assert np.allclose(params.leg_com[:2], 0) and params.leg_com[2] < 0
    # height check: top of the robot is 4 ft above the foot
    assert abs(float(params.height) - 1.2192) < 1e-9
    assert float(params.vane_arm_l) > 0
    assert float(params.thrust_max) > 1.5 * float(params.total_mass * params.gravity)
    assert 0 < float(params.thrust_min) < 0.15 * float(params.total_mass * params.gravity)


def test_params_is_pytree(params):
    leaves = jax.tree_util.tree_leaves(params)
    assert len(leaves) == len(dataclasses.fields(DashParams))
    doubled = jax.tree_util.tree_map(lambda a: 2 * np.asarray(a), params)
    assert float(doubled.body_mass) == 2 * float(params.body_mass)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("body_mass", -1.0, "body_mass must be positive"),
        ("leg_mass", 0.0, "leg_mass must be positive"),
        ("spring_stiffness", float("nan"), "spring_stiffness must be finite"),
        ("friction", -0.1, "friction must be non-negative"),
        ("body_inertia", np.diag([0.1, 0.1, -0.01]), "body_inertia must be positive definite"),
        ("body_inertia", np.array([[0.1, 0.02, 0], [0, 0.1, 0], [0, 0, 0.1]]), "symmetric"),
        ("body_inertia", np.diag([0.01, 0.01, 0.5]), "triangle inequality"),
        ("motor_speed_min", 3000.0, "motor_speed_min"),
        ("pwm_max", 900.0, "pwm_min"),
        ("spring_rest", 0.5, "spring_rest"),
        ("motor_speed_max", 500.0, "cannot lift"),
        ("leg_com", np.zeros(2), "leg_com must have shape"),
    ],
)
def test_validate_names_field_and_value(params, field, value, message):
    bad = dataclasses.replace(params, **{field: value})
    with pytest.raises(ValueError, match=message):
        bad.validate()


def test_undefined_derived_fields_are_reported():
    with pytest.raises(ValueError, match="body_inertia"):
        DashParams().validate()
