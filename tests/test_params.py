"""Checks of params.py against references it does not compute itself: the paper's mass
table, hand-computed inertias, point-cloud quadrature of each solid and the MuJoCo twin."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

from dash_jax import DashParams, mjx_model
from dash_jax.params import Component, component_layout, mass_properties

PAPER_TOTAL_MASS = 3.272  # [kg] Table I, total row (3272 g)
PAPER_LEG_MASS = 0.542  # [kg] Table I, leg row (542 g), fixed guide + moving lower leg
PAPER_HEIGHT = 1.2192  # [m] paper: 4 ft, foot to top
MASS_ATOL = 1e-12  # [kg] a sum of 15 three-digit masses: rounding only
HAND_ATOL = 1e-12  # [kg m^2, m] hand-computed cases with exact binary inputs
QUAD_RTOL = 1e-12  # quadrature below is exact for second moments: rounding only
MUJOCO_RTOL = 1e-10  # MJCF printed with 17 digits, MuJoCo's eigen-decomposition round trip
ANGLES = 16  # uniform angles integrate cos^2, sin^2, cos sin exactly from 3 on


def _gauss(lo, hi, n=4):
    """Gauss-Legendre nodes and weights on [lo, hi]: exact for polynomials of degree < 2n."""
    x, w = np.polynomial.legendre.leggauss(n)
    return lo + (x + 1) * (hi - lo) / 2, w * (hi - lo) / 2


def _point_cloud(c: Component):
    """Points (k, 3) [m] and masses (k,) [kg] equivalent to the solid `c` (see `Component`).

    Uniform density on the line, surface or volume that the shape names, as a quadrature
    rule in Cartesian or polar coordinates (area weight r dr dtheta); with Gauss-Legendre
    along each length and uniform angles, every first and second moment is exact.
    """
    theta = 2 * np.pi * np.arange(ANGLES) / ANGLES
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    if c.shape == "point":
        pts, w = np.zeros((1, 3)), np.ones(1)
    elif c.shape == "rod":
        z, w = _gauss(-c.dims[0] / 2, c.dims[0] / 2)
        pts = np.stack([0 * z, 0 * z, z], axis=1)
    elif c.shape in ("shell", "cylinder", "disc"):
        r = c.dims[0]
        height = 0.0 if c.shape == "disc" else c.dims[1]
        rho, w_rho = (np.array([r]), np.ones(1)) if c.shape == "shell" else _gauss(0.0, r)
        z, w_z = _gauss(-height / 2, height / 2) if height > 0 else (np.zeros(1), np.ones(1))
        pts = np.array([[rr * u, rr * v, zz] for rr in rho for u, v in ring for zz in z])
        w = np.array([wr * rr * wz for rr, wr in zip(rho, w_rho, strict=True)
                      for _ in ring for wz in w_z])
    elif c.shape == "box":
        axes = [_gauss(-a / 2, a / 2) for a in c.dims]
        pts = np.stack(np.meshgrid(*(x for x, _ in axes), indexing="ij"), -1).reshape(-1, 3)
        w = np.einsum("i,j,k->ijk", *(w for _, w in axes)).ravel()
    else:
        raise ValueError(f"no quadrature for shape {c.shape!r}")
    return pts + np.asarray(c.position), c.mass * w / w.sum()


def _point_masses_inertia(pts, w):
    """Mass, COM and inertia about the COM of point masses, by definition: sum m (r.r 1 - r r^T)."""
    mass = w.sum()
    com = w @ pts / mass
    r = pts - com
    inertia = np.einsum("k,kl->", w, r * r) * np.eye(3) - np.einsum("k,ki,kj->ij", w, r, r)
    return mass, com, inertia


def test_component_table_adds_up_to_the_paper(params):
    comps = component_layout()
    assert abs(sum(c.mass for c in comps) - PAPER_TOTAL_MASS) < MASS_ATOL
    leg = sum(c.mass for c in comps if "leg" in c.name)
    assert abs(leg - PAPER_LEG_MASS) < MASS_ATOL
    # the default robot carries all of it, split between the two bodies
    assert abs(float(params.total_mass) - PAPER_TOTAL_MASS) < MASS_ATOL
    moving = sum(c.mass for c in comps if c.moving)
    assert abs(float(params.leg_mass) - moving) < MASS_ATOL
    assert 0 < moving < PAPER_LEG_MASS  # only part of the leg row moves with the slide


def test_mass_properties_of_two_point_masses():
    """Hand-computed inertias of point masses: off-axis (products of inertia) and axial."""
    pair = [Component("a", 1.0, "point", (), (1.0, 0.0, 0.0)),
            Component("b", 1.0, "point", (), (0.0, 1.0, 0.0))]
    m, com, inertia = mass_properties(pair)
    assert m == 2.0
    np.testing.assert_allclose(com, [0.5, 0.5, 0.0], atol=HAND_ATOL)
    # r = +-(0.5, -0.5, 0): I_xx = I_yy = sum m y^2 = 0.5, I_zz = 1, I_xy = -sum m x y = 0.5
    np.testing.assert_allclose(inertia, [[0.5, 0.5, 0], [0.5, 0.5, 0], [0, 0, 1]],
                               atol=HAND_ATOL)
    # two masses on the z axis: I_xx = I_yy = m1 m2 / (m1 + m2) d^2 = 1*3/4 * 2^2 = 3
    axial = [Component("a", 1.0, "point", (), (0.0, 0.0, 0.0)),
             Component("b", 3.0, "point", (), (0.0, 0.0, 2.0))]
    m, com, inertia = mass_properties(axial)
    np.testing.assert_allclose(com, [0, 0, 1.5], atol=HAND_ATOL)
    np.testing.assert_allclose(inertia, np.diag([3.0, 3.0, 0.0]), atol=HAND_ATOL)


@pytest.mark.parametrize("component", component_layout(), ids=lambda c: c.name)
def test_solid_inertia_matches_quadrature(component):
    m, com, inertia = mass_properties([component])
    _, com_ref, inertia_ref = _point_masses_inertia(*_point_cloud(component))
    np.testing.assert_allclose(com, component.position, atol=HAND_ATOL)
    np.testing.assert_allclose(com_ref, component.position, atol=HAND_ATOL)
    scale = np.linalg.norm(inertia_ref)
    assert np.linalg.norm(inertia - inertia_ref) < QUAD_RTOL * scale, (inertia, inertia_ref)


def test_layout_inertia_matches_quadrature():
    """All 15 solids together: exercises the parallel-axis sum on the real layout."""
    comps = component_layout()
    clouds = [_point_cloud(c) for c in comps]
    pts = np.concatenate([p for p, _ in clouds])
    w = np.concatenate([w for _, w in clouds])
    m_ref, com_ref, inertia_ref = _point_masses_inertia(pts, w)
    m, com, inertia = mass_properties(comps)
    assert abs(m - m_ref) < MASS_ATOL
    np.testing.assert_allclose(com, com_ref, atol=HAND_ATOL)
    assert np.linalg.norm(inertia - inertia_ref) < QUAD_RTOL * np.linalg.norm(inertia_ref)


@pytest.mark.parametrize("leg", [0.0, 0.1])
def test_mujoco_twin_has_the_layout_mass_properties(params, leg):
    """MuJoCo's own bodies (mass, principal inertia, iquat, ipos) recombined about the COM.

    At leg = 0 the twin must reproduce `mass_properties(component_layout())` with the foot
    at the layout origin; at leg = 0.1 m the moving solids shift up by 0.1 m.
    """
    model = mjx_model.load_model(params)
    data = mujoco.MjData(model)
    data.qpos[:] = [0.3, -0.2, 2.0, 1.0, 0.0, 0.0, 0.0, leg]
    mujoco.mj_forward(model, data)
    base = model.body("base").id
    bodies = [base, model.body("leg").id]
    assert abs(model.body_subtreemass[base] - PAPER_TOTAL_MASS) < MASS_ATOL
    assert abs(np.sum(model.body_mass) - PAPER_TOTAL_MASS) < MASS_ATOL
    mass = model.body_mass[bodies]
    com = mass @ data.xipos[bodies] / mass.sum()
    np.testing.assert_allclose(com, data.subtree_com[base], rtol=MUJOCO_RTOL)
    inertia = np.zeros((3, 3))
    for b in bodies:
        R = data.ximat[b].reshape(3, 3)
        r = data.xipos[b] - com
        inertia += R @ np.diag(model.body_inertia[b]) @ R.T + model.body_mass[b] * (
            r @ r * np.eye(3) - np.outer(r, r))
    # the layout at the same leg position, in the frame with the foot (at s = 0) at 0
    foot0 = data.site("foot").xpos - data.xmat[base].reshape(3, 3) @ [0, 0, leg]
    comps = [c._replace(position=np.add(c.position, [0, 0, leg])) if c.moving else c
             for c in component_layout()]
    m_ref, com_ref, inertia_ref = mass_properties(comps)
    assert abs(mass.sum() - m_ref) < MASS_ATOL
    np.testing.assert_allclose(com - foot0, com_ref, rtol=MUJOCO_RTOL, atol=1e-12)
    np.testing.assert_allclose(inertia, inertia_ref, rtol=MUJOCO_RTOL,
                               atol=MUJOCO_RTOL * np.abs(inertia_ref).max())


def test_body_frame_at_rigid_com_and_geometry(params):
    rigid = [c for c in component_layout() if not c.moving]
    # body frame = layout frame shifted by foot_offset: the rigid solids' first moment there
    # must vanish (origin at their COM)
    moment = sum(c.mass * (np.asarray(c.position) + params.foot_offset) for c in rigid)
    np.testing.assert_allclose(moment, 0.0, atol=1e-12)
    assert np.allclose(params.leg_com[:2], 0) and params.leg_com[2] < 0
    # the lower leg + foot solid is centred 0.225 m above the foot
    np.testing.assert_allclose(params.leg_com - params.foot_offset, [0, 0, 0.225], atol=1e-12)
    # the vanes sit l below the COM (paper's l, eq. for the roll/pitch moments)
    vanes = next(c for c in rigid if c.name == "vanes")
    np.testing.assert_allclose(float(params.vane_arm_l),
                               -(vanes.position[2] + params.foot_offset[2]), atol=1e-12)
    assert abs(float(params.height) - PAPER_HEIGHT) < 1e-9
    # (8.3e-6 + 7.1e-6) N/(rad/s)^2 * 1900^2 = 55.594 N, by hand
    assert abs(float(params.thrust_max) - 55.594) < 1e-9
    assert float(params.thrust_max) > 1.5 * float(params.total_mass * params.gravity)
    assert 0 < float(params.thrust_min) < 0.15 * float(params.total_mass * params.gravity)


def test_params_is_differentiable_pytree(params):
    leaves = jax.tree_util.tree_leaves(params)
    assert len(leaves) == len(dataclasses.fields(DashParams))
    doubled = jax.tree_util.tree_map(lambda a: 2 * np.asarray(a), params)
    assert float(doubled.body_mass) == 2 * float(params.body_mass)
    # derived properties trace through jit and differentiate with respect to the leaves
    grad = jax.jit(jax.grad(lambda p: p.total_mass * p.gravity))(params)
    assert float(grad.body_mass) == float(params.gravity)
    assert float(grad.leg_mass) == float(params.gravity)
    assert float(grad.gravity) == pytest.approx(PAPER_TOTAL_MASS, abs=MASS_ATOL)
    assert float(grad.spring_stiffness) == 0.0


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
