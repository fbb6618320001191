"""Plants: the LCP model, MuJoCo C and MJX behind one interface, compared on the same runs.

Four scenarios of STEPS plant steps of DT each, run on every kind (MJX and LCP vmapped
over them under one compilation each, MuJoCo C in a host loop), on one terrain: flat
ground plus a box away from the other scenarios.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dash_jax import actuation, contact, dynamics, mjx_model, plants, quat, state, terrain
from dash_jax import params as params_lib

DT = 0.005  # [s] plant step (the simulator's default)
STEPS = 100  # 0.5 s
BOX_CENTER, BOX_HALF = (3.0, 0.0, 0.1), (0.4, 0.4, 0.1)  # top 0.2 m, 3 m from the origin
BOX_TOP = BOX_CENTER[2] + BOX_HALF[2]
DROP = 0.3  # [m] foot height above the surface at release
FLIGHT, HOP, TIPPED, ON_BOX = range(4)  # the scenarios, in batch order

# MJX against C on the same MjModel, no contact: the same float64 algorithms, rounding only
# (observed 3e-15 m after 500 steps)
MJX_C_FLIGHT_ATOL = 1e-9  # [m, -]
# LCP (5 ms) against MuJoCo (1 ms): semi-implicit Euler's position error a t dt / 2 differs
# by a t (DT - 1 ms) / 2 = 2 mm at the flight's a = 2 m/s^2 after 0.5 s (observed 2.0 mm)
LCP_FLIGHT_ATOL = 4e-3  # [m]
LCP_FLIGHT_QUAT_ATOL = 1e-3  # [-] same O(dt) term on the rotation (observed 4e-4)
# touchdown: the LCP closes the contact in the step the foot would cross the surface,
# MuJoCo one of its 1 ms steps after the foot is below it; at 1.5 m/s a plant step is
# 7.5 mm of fall
TOUCHDOWN_ATOL = DT + 1e-9  # [s] at most one plant step apart
LIFTOFF_ATOL = 2 * DT  # [s] soft (MuJoCo) vs hard (LCP) contact over one stance
# MJX against C through impacts: same model and solver, contact solutions converge to the
# solver tolerance, not to rounding
MJX_C_CONTACT_ATOL = 1e-6  # [m, -]
REST_CLEARANCE_ATOL = 3e-3  # [m] soft-contact penetration of a robot lying on its side
SINK_ATOL = 0.02  # [m] the base of a robot lying on its side stays above r - this
SURFACE_ATOL = 3e-3  # [m] foot height in stance above the surface it stands on
CAPSULE_GAP = (np.sqrt(2.0) - 1.0) * mjx_model.BODY_GEOM_RADIUS  # rim corner to capsule
GEOMETRY_ATOL = 1e-12  # [m]


@pytest.fixture(scope="module")
def world():
    return terrain.with_boxes([(BOX_CENTER, BOX_HALF)])


@pytest.fixture(scope="module")
def scenarios(params):
    """(X0 [4, 15], U [4, STEPS, 5]) in batch order FLIGHT, HOP, TIPPED, ON_BOX."""
    foot_z = float(params.foot_offset[2])
    weight = float(params.total_mass * params.gravity)
    idle = np.asarray(actuation.idle_control(params))
    flight = state.make_state((0, 0, 2.0), velocity=(0.3, 0, 0.5),
                              angular_velocity=(0.2, -0.1, 0.3))
    hop = state.make_state((0, 0, DROP - foot_z))
    # on its side: body z along world -y, the duct-wall capsule at -90 deg lowest
    side = quat.from_axis_angle(jnp.array([1.0, 0, 0]), np.pi / 2)
    tipped = state.make_state((0, 0, float(params.duct_radius) + 0.002), quaternion=side)
    on_box = state.make_state((BOX_CENTER[0], BOX_CENTER[1], BOX_TOP + DROP - foot_z))
    U = np.zeros((4, STEPS, 5))
    U[FLIGHT] = [1.2 * weight, 0.05, -0.03, 0.02, 0.0]
    U[HOP] = U[ON_BOX] = idle
    return jnp.stack([flight, hop, tipped, on_box]), jnp.asarray(U)


def batched_rollout(kind):
    """jit(vmap(rollout)): (stacked plants, X0 [B, 15], U [B, T, 5]) -> PlantStep [B, T]."""

    def rollout(pl, x0, U):
        def body(s, u):
            return kind.step(pl, s, u, DT)

        return jax.lax.scan(body, kind.init(pl, x0), U)[1]

    return jax.jit(jax.vmap(rollout))


def host_rollout(kind, pl, x0, U):
    """The same on the host (MuJoCo C): PlantStep of numpy arrays [T, ...]."""
    s = kind.init(pl, x0)
    out = []
    for u in np.asarray(U):
        s, r = kind.step(pl, s, u, DT)
        out.append(r)
    return plants.PlantStep(*map(np.array, zip(*out, strict=True)))


@pytest.fixture(scope="module")
def base_plant(params, world):
    return plants.plant(params, world)


@pytest.fixture(scope="module")
def mjx_kind():
    return plants.MJXPlant()


@pytest.fixture(scope="module")
def mjx_rollout(mjx_kind):
    return batched_rollout(mjx_kind)


@pytest.fixture(scope="module")
def mjx_plant(mjx_kind, base_plant):
    return mjx_kind.prepare(base_plant)


@pytest.fixture(scope="module")
def lcp_rollout():
    return batched_rollout(plants.LCPPlant())


@pytest.fixture(scope="module")
def runs(base_plant, mjx_plant, lcp_rollout, mjx_rollout, scenarios):
    """PlantStep [4, STEPS] of every kind on the four scenarios."""
    X0, U = scenarios
    lcp = lcp_rollout(plants.stack([base_plant] * 4), X0, U)
    mjx = mjx_rollout(plants.stack([mjx_plant] * 4), X0, U)
    mj = [host_rollout(plants.MuJoCoPlant(), base_plant, x0, u) for x0, u in zip(X0, U,
                                                                                strict=True)]
    mj = plants.PlantStep(*map(np.stack, zip(*mj, strict=True)))
    return {name: jax.tree.map(np.asarray, r) for name, r in
            (("lcp", lcp), ("mjx", mjx), ("mujoco", mj))}


KINDS = ("lcp", "mjx", "mujoco")


_FOOT_HEIGHTS = jax.jit(jax.vmap(lambda p, x: dynamics.foot_position(p, state.split(x)[0])[2],
                                 in_axes=(None, 0)))


def foot_heights(params, X):
    """Foot-point heights [T] [m] of states X [T, 15]."""
    return np.asarray(_FOOT_HEIGHTS(params, jnp.asarray(X)))


def first(mask):
    """Index of the first True entry (mask must have one)."""
    assert np.any(mask)
    return int(np.argmax(mask))


# --- construction ---------------------------------------------------------------------


def test_plant_pads_pushes_and_schedules_them(params, world):
    pl = plants.plant(params, world, [(0.1, (1.0, 0.0, 0.0)), (0.2, (0.0, 2.0, 0.0))])
    assert pl.push_times.shape == (3,) and pl.push_velocity.shape == (3, 3)
    assert np.isinf(pl.push_times[-1]) and pl.model is None
    assert plants.plant(params, world).push_times.shape == (1,)
    np.testing.assert_array_equal(plants.pushes_due(pl, 0.1, DT), [1.0, 0, 0])
    np.testing.assert_array_equal(plants.pushes_due(pl, 0.1 + DT, DT), [0, 0, 0])


def test_stack_rejects_plants_of_different_structure(params, world):
    with pytest.raises(ValueError, match="same structure"):
        plants.stack([plants.plant(params, world), plants.plant(params, world, [(0.1, (1, 0, 0))])])


def test_kinds_validate_their_settings(base_plant, scenarios):
    with pytest.raises(ValueError, match="timestep"):
        plants.MJXPlant(timestep=0.0)
    with pytest.raises(ValueError, match="prepare"):
        plants.MJXPlant().init(base_plant, scenarios[0][0])
    kind = plants.MuJoCoPlant()
    s = kind.init(base_plant, scenarios[0][0])
    with pytest.raises(ValueError, match="whole multiple"):
        kind.step(base_plant, s, np.zeros(5), 0.0025)
    assert plants.LCPPlant().jittable and plants.MJXPlant().jittable
    assert not kind.jittable
    hash(plants.MJXPlant()), hash(plants.LCPPlant())  # static arguments


def test_duct_span_is_the_layouts_duct():
    duct = next(c for c in params_lib.component_layout() if c.name == "duct body")
    _, height = duct.dims
    assert plants.DUCT_BOTTOM_HEIGHT == pytest.approx(duct.position[2] - height / 2)
    assert plants.DUCT_TOP_HEIGHT == pytest.approx(duct.position[2] + height / 2)


def test_collision_points_lie_on_the_twins_body_geoms(params):
    """Each point is on the surface of a duct-wall capsule or the top sphere, or (a rim
    corner) within (sqrt 2 - 1) r_capsule of it: the two definitions are one envelope."""
    points = np.asarray(plants.collision_points(params))
    n = plants.RIM_POINTS
    assert points.shape == (2 * n + 1, 3)
    foot_z = float(params.foot_offset[2])
    np.testing.assert_allclose(np.linalg.norm(points[:2 * n, :2], axis=1), params.duct_radius)
    np.testing.assert_allclose(points[:n, 2], foot_z + plants.DUCT_BOTTOM_HEIGHT)
    np.testing.assert_allclose(points[n:2 * n, 2], foot_z + plants.DUCT_TOP_HEIGHT)
    np.testing.assert_allclose(points[-1], [0, 0, foot_z + params.height])

    model = mjx_model.load_model(params, body_collision=True)
    base = model.body("base").id
    gaps = np.full(len(points), np.inf)
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != base or model.geom_contype[g] == 0:
            continue
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, model.geom_quat[g])
        axis = R.reshape(3, 3)[:, 2] * (model.geom_size[g, 1]
                                        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
                                        else 0.0)
        a, b = model.geom_pos[g] - axis, model.geom_pos[g] + axis
        t = np.clip((points - a) @ (b - a) / max((b - a) @ (b - a), 1e-30), 0, 1)
        d = np.linalg.norm(points - (a + t[:, None] * (b - a)), axis=1) - model.geom_size[g, 0]
        gaps = np.minimum(gaps, d)
    assert np.all(gaps >= -GEOMETRY_ATOL), gaps
    assert np.all(gaps <= CAPSULE_GAP + GEOMETRY_ATOL), gaps
    assert abs(gaps[-1]) < GEOMETRY_ATOL  # the top touches the sphere's top


# --- agreement ------------------------------------------------------------------------


def test_free_flight_agrees_on_every_kind(runs):
    lcp, mjx, mj = (runs[k].x[FLIGHT] for k in KINDS)
    for r in runs.values():
        assert np.all(r.status[FLIGHT] == contact.StepStatus.OK)
        assert np.all(r.mode[FLIGHT] == 0)
    np.testing.assert_allclose(mjx, mj, rtol=0, atol=MJX_C_FLIGHT_ATOL)
    np.testing.assert_allclose(state.position(lcp), state.position(mj), rtol=0,
                               atol=LCP_FLIGHT_ATOL)
    np.testing.assert_allclose(state.quaternion(lcp), state.quaternion(mj), rtol=0,
                               atol=LCP_FLIGHT_QUAT_ATOL)
    # it really flew: the wrench moved it far more than the tolerance
    assert np.linalg.norm(state.position(mj[-1]) - state.position(mj[0])) > 0.3


def test_dropped_robot_hops_on_every_kind(params, runs):
    touchdown, liftoff = {}, {}
    for name, r in runs.items():
        mode = r.mode[HOP]
        assert np.all(r.status[HOP] == contact.StepStatus.OK), name
        touchdown[name] = first(mode > 0)
        liftoff[name] = touchdown[name] + first(mode[touchdown[name]:] == 0)
        # in the air again after the stance: the foot above the ground
        assert foot_heights(params, r.x[HOP][liftoff[name] + 5:]).min() > 0, name
    for name in ("mjx", "mujoco"):
        assert abs(touchdown[name] - touchdown["lcp"]) * DT <= TOUCHDOWN_ATOL, touchdown
        assert abs(liftoff[name] - liftoff["lcp"]) * DT <= LIFTOFF_ATOL, liftoff
    # step k spans [k DT, (k + 1) DT]; Euler falls a t DT / 2 = 6 mm ahead of the parabola
    fall = np.sqrt(2 * DROP / (params.gravity - params.thrust_min / params.total_mass))
    assert abs((touchdown["lcp"] + 0.5) * DT - fall) <= DT
    np.testing.assert_allclose(runs["mjx"].x[HOP], runs["mujoco"].x[HOP], rtol=0,
                               atol=MJX_C_CONTACT_ATOL)


def test_tipped_robot_lies_on_the_ground_on_mujoco_and_mjx(params, runs):
    r = float(params.duct_radius)
    for name in ("mjx", "mujoco"):
        run = runs[name]
        assert np.all(run.status[TIPPED] == contact.StepStatus.OK)
        assert np.all(np.abs(run.body_clearance[TIPPED][STEPS // 2:]) < REST_CLEARANCE_ATOL)
        assert state.position(run.x[TIPPED])[:, 2].min() > r - SINK_ATOL, name
        assert np.all(run.mode[TIPPED] == 0)  # lying on the duct, the foot in the air
        assert np.abs(state.velocity(run.x[TIPPED][-1])).max() < 1e-2  # at rest
    # the LCP model has no body contact: the duct falls through the ground
    assert runs["lcp"].body_clearance[TIPPED][-1] < -0.5 * r


def test_body_clearance_is_the_least_distance_of_the_body_points(params, runs):
    """A pose whose duct is 5 cm under the ground has clearance -5 cm; the LCP plant,
    whose body has no contact, reports the clearance of its state at every step, and it
    goes negative as the tipped robot sinks."""
    clearance = jax.jit(plants.body_clearance)
    world = runs["lcp"]
    r = float(params.duct_radius)
    side = quat.from_axis_angle(jnp.array([1.0, 0, 0]), np.pi / 2)
    sunk = state.make_state((0, 0, r - 0.05), quaternion=side)
    ground = terrain.flat()
    np.testing.assert_allclose(clearance(params, ground, sunk), -0.05, rtol=0, atol=1e-12)
    upright = state.make_state((0, 0, 2.0))
    foot_z = float(params.foot_offset[2])
    np.testing.assert_allclose(clearance(params, ground, upright),
                               2.0 + foot_z + plants.DUCT_BOTTOM_HEIGHT, rtol=0, atol=1e-12)
    X, reported = world.x[TIPPED], world.body_clearance[TIPPED]
    box_world = terrain.with_boxes([(BOX_CENTER, BOX_HALF)])
    expected = np.asarray(jax.vmap(lambda x: clearance(params, box_world, x))(X))
    np.testing.assert_allclose(reported, expected, rtol=0, atol=1e-12)
    below = state.position(X)[:, 2] < r
    assert np.any(below) and np.all(reported[below] < 0)


def test_foot_lands_on_a_terrain_box(params, runs):
    for name, r in runs.items():
        mode = r.mode[ON_BOX]
        k = first(mode > 0)
        stance = np.flatnonzero(mode > 0)
        heights = foot_heights(params, r.x[ON_BOX][stance])
        assert np.all(np.abs(heights - BOX_TOP) < SURFACE_ATOL), (name, heights)
        fall = np.sqrt(2 * DROP / (params.gravity - params.thrust_min / params.total_mass))
        assert abs(k * DT - fall) <= 2 * DT, name


# --- pushes, batches, bad input -------------------------------------------------------


def test_add_velocity_pushes_the_base(base_plant, mjx_kind, mjx_plant, scenarios):
    x0 = scenarios[0][FLIGHT]
    dv = np.array([0.5, -0.2, 0.1])
    for kind, pl in ((plants.LCPPlant(), base_plant), (mjx_kind, mjx_plant),
                     (plants.MuJoCoPlant(), base_plant)):
        s = kind.add_velocity(kind.init(pl, x0), dv)
        x = np.asarray(kind.observe(s))
        np.testing.assert_allclose(state.velocity(x), state.velocity(x0) + dv, rtol=0,
                                   atol=1e-15)
        np.testing.assert_array_equal(state.position(x), state.position(x0))
        np.testing.assert_array_equal(state.body_rate(x), state.body_rate(x0))
    # and the step moves with it (MuJoCo C, host)
    kind = plants.MuJoCoPlant()
    u = scenarios[1][FLIGHT, 0]
    _, plain = kind.step(base_plant, kind.init(base_plant, x0), u, DT)
    _, pushed = kind.step(base_plant, kind.add_velocity(kind.init(base_plant, x0), dv), u, DT)
    np.testing.assert_allclose(state.position(pushed.x) - state.position(plain.x), dv * DT,
                               rtol=0, atol=1e-12)


def test_vmapped_mjx_plants_with_different_masses(params, world, mjx_kind, mjx_rollout,
                                                  scenarios):
    """One compiled step over four robots of different masses: each follows its own
    physics (its MuJoCo C run), and the four differ."""
    scales = (0.8, 0.9, 1.1, 1.2)
    batch = [plants.plant(dataclasses.replace(params, body_mass=s * params.body_mass), world)
             for s in scales]
    X0, U = scenarios
    x0 = jnp.stack([X0[HOP]] * 4)
    out = mjx_rollout(plants.stack([mjx_kind.prepare(p) for p in batch]), x0,
                      jnp.stack([U[HOP]] * 4))
    X = np.asarray(out.x)
    for i in (0, 3):
        c = host_rollout(plants.MuJoCoPlant(), batch[i], x0[i], U[HOP])
        np.testing.assert_allclose(X[i], c.x, rtol=0, atol=MJX_C_CONTACT_ATOL)
    height = state.position(X)[:, :, 2]
    for i in range(3):
        assert np.abs(height[i] - height[i + 1]).max() > 1e-3, i


def test_non_finite_input_gives_bad_input(base_plant, mjx_plant, lcp_rollout, mjx_rollout,
                                          scenarios, runs):
    """In a batch: a NaN start state (robot 0) and a NaN command at one step (robot 2)
    give BAD_INPUT there, the state held, no exception, the other robots untouched."""
    X0, U = scenarios
    x0 = jnp.stack([X0[HOP].at[0].set(jnp.nan), X0[HOP], X0[HOP], X0[HOP]])
    U = jnp.stack([U[HOP]] * 4).at[2, 10].set(jnp.nan)
    for name, rollout, pl in (("lcp", lcp_rollout, base_plant),
                              ("mjx", mjx_rollout, mjx_plant)):
        out = jax.tree.map(np.asarray, rollout(plants.stack([pl] * 4), x0, U))
        assert np.all(out.status[0] == contact.StepStatus.BAD_INPUT), name
        assert np.all(out.status[2, 10] == contact.StepStatus.BAD_INPUT), name
        np.testing.assert_array_equal(out.x[2, 10], out.x[2, 9])  # state unchanged
        assert np.all(np.delete(out.status[2], 10) == contact.StepStatus.OK), name
        for i in (1, 3):
            np.testing.assert_allclose(out.x[i], runs[name].x[HOP], rtol=0, atol=1e-12)

    kind = plants.MuJoCoPlant()
    bad_x = np.asarray(X0[HOP]).copy()
    bad_x[state.VELOCITY] = [0, 0, np.inf]
    for x, u in ((bad_x, U[1, 0]), (X0[HOP], U[2, 10])):
        _, r = kind.step(base_plant, kind.init(base_plant, x), u, DT)
        assert int(r.status) == contact.StepStatus.BAD_INPUT
        np.testing.assert_array_equal(r.x, np.asarray(x))


def test_mujoco_instability_gives_bad_input(base_plant, scenarios, tmp_path, monkeypatch):
    """A finite state MuJoCo rejects (|qvel| beyond mjMAXVAL): BAD_INPUT, old state back."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to ./MUJOCO_LOG.TXT
    x = np.asarray(scenarios[0][HOP]).copy()
    x[state.VELOCITY] = [0, 0, 1e11]
    kind = plants.MuJoCoPlant()
    s, r = kind.step(base_plant, kind.init(base_plant, x), np.zeros(5), DT)
    assert int(r.status) == contact.StepStatus.BAD_INPUT
    np.testing.assert_array_equal(r.x, x)
