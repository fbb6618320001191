"""The MuJoCo twin of a `DashParams`: MJCF text, MuJoCo and MJX models.

The twin has the same two bodies as `dynamics.py`: a free base whose frame is at the
rigid part's COM, and a child body on a slide joint along base +z carrying the lower leg
and foot. Its qpos/qvel are exactly `dynamics`' q/v. The spring is the joint's
`stiffness`/`springref`, the damper its `damping`, the travel stops its `range`. The foot
is a sphere of radius `foot_radius` whose lowest point is the model's foot point, with a
site `foot` there. MuJoCo's contacts and limits are soft (solref/solimp); `stiff=True`
picks the stiffest settings the timestep allows, for cross-checks against the LCP model.

For a closed-loop plant (`plants.MuJoCoPlant`, `plants.MJXPlant`) `make_mjcf` can also
build the terrain (`terrain=`: its ground height and its active boxes as box geoms) and
the collision geometry of the rest of the robot (`body_collision=True`), so that a tipped
robot lies on the ground instead of sinking through it:

    duct wall   RIM_POINTS vertical capsules of radius BODY_GEOM_RADIUS at equal angles
                (0, 45, 90 deg ... from body +x, the vane axes), inside the duct's
                envelope: axes at duct_radius - BODY_GEOM_RADIUS, spanning
                DUCT_BOTTOM_HEIGHT .. DUCT_TOP_HEIGHT above the foot
    top         a sphere of radius BODY_GEOM_RADIUS whose top is `params.height` above
                the foot (the IMU)

Capsules and spheres, because MJX 3.17 collides them with both planes and boxes
(`collision_driver._COLLISION_FUNC`: plane-capsule, capsule-box, plane-sphere,
sphere-box), whereas a cylinder duct has no box collision there. A capsule lying on the
ground is a line contact along the duct's length, as the real duct's side is. Robot geoms
have contype 1 / conaffinity 2 and terrain geoms the reverse, so only robot-terrain pairs
are checked. `plants.collision_points` are the points of the same envelope (the rims and
the top) at which `plants.body_clearance` measures crashes.
"""

from __future__ import annotations

import numpy as np

from dash_jax.params import DashParams

# the duct's span along the robot axis, heights above the foot with the leg extended
# (params.component_layout: the 0.30 m "duct body" shell centred 0.95 m above the foot)
DUCT_BOTTOM_HEIGHT = 0.80  # [m]
DUCT_TOP_HEIGHT = 1.10  # [m]
RIM_POINTS = 8  # capsules of the duct wall, and points on each rim in `plants`
BODY_GEOM_RADIUS = 0.01  # [m] duct-wall capsules and top sphere (the duct's lip)
ROBOT_GEOM = 'contype="1" conaffinity="2"'
TERRAIN_GEOM = 'contype="2" conaffinity="1"'


def _vec(a) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.ravel(a))


def _fullinertia(inertia) -> str:
    I = np.asarray(inertia, dtype=float)
    return _vec([I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])


def make_mjcf(
    params: DashParams,
    *,
    timestep: float = 0.001,
    foot_radius: float = 0.01,
    leg_limits: bool = True,
    contact: bool = True,
    stiff: bool = True,
    base_height: float = 1.0,
    terrain=None,
    body_collision: bool = False,
) -> str:
    """MJCF string of the robot on a ground plane at z = 0.

    leg_limits=False removes the travel stops (for free-flight comparisons in which the
    leg must move freely); contact=False disables every contact. terrain: a
    `terrain.Terrain` (concrete values): the plane at its ground height and a box geom
    for each active box (inactive slots are left out, so the number of geoms, and with it
    the MJX model's structure, is the number of active boxes); None: the plane at z = 0.
    body_collision=True adds the duct-wall capsules and the top sphere (module
    docstring); False keeps the foot as the only colliding part of the robot.
    """
    params.validate()
    if timestep <= 0:
        raise ValueError(f"timestep must be positive, got {timestep!r}")
    if foot_radius <= 0:
        raise ValueError(f"foot_radius must be positive, got {foot_radius!r}")
    foot = np.asarray(params.foot_offset, dtype=float)
    sphere = foot + np.array([0.0, 0.0, foot_radius])
    # soft-constraint time constant: MuJoCo needs >= 2 timesteps to stay stable
    solref = f"{2.0 * timestep:.6g} 1" if stiff else "0.02 1"
    solimp = "0.99 0.999 0.0001" if stiff else "0.9 0.95 0.001"
    limited = "true" if leg_limits else "false"
    flag = "" if contact else '<flag contact="disable"/>'
    mu = f"{float(params.friction):.6g} 0 0"
    ground, boxes = _terrain_geoms(terrain, mu)
    body = _body_geoms(params, mu) if body_collision else ""
    return f"""<mujoco model="dash">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.9g}" gravity="0 0 {-float(params.gravity):.17g}"
          integrator="Euler" cone="elliptic">{flag}</option>
  <default>
    <geom solref="{solref}" solimp="{solimp}" condim="3"/>
  </default>
  <worldbody>
    <geom name="ground" type="plane" size="20 20 0.1" pos="0 0 {ground:.17g}" friction="{mu}"
          {TERRAIN_GEOM}/>{boxes}
    <body name="base" pos="0 0 {base_height:.9g}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{float(params.body_mass):.17g}"
                fullinertia="{_fullinertia(params.body_inertia)}"/>
      <geom name="duct" type="cylinder" size="{float(params.duct_radius):.6g} 0.15"
            contype="0" conaffinity="0" mass="0" rgba="0.6 0.6 0.7 0.4"/>{body}
      <body name="leg" pos="0 0 0">
        <joint name="leg" type="slide" axis="0 0 1" limited="{limited}"
               range="0 {float(params.leg_travel):.17g}"
               stiffness="{float(params.spring_stiffness):.17g}"
               springref="{float(params.spring_rest):.17g}"
               damping="{float(params.spring_damping):.17g}"
               solreflimit="{solref}" solimplimit="{solimp}"/>
        <inertial pos="{_vec(params.leg_com)}" mass="{float(params.leg_mass):.17g}"
                  fullinertia="{_fullinertia(params.leg_inertia)}"/>
        <geom name="foot" type="sphere" size="{foot_radius:.9g}" pos="{_vec(sphere)}"
              mass="0" friction="{mu}" {ROBOT_GEOM}/>
        <site name="foot" pos="{_vec(foot)}"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _terrain_geoms(terrain, mu: str) -> tuple[float, str]:
    """(ground height [m], MJCF of the active boxes) of a `Terrain`, or (0, "")."""
    if terrain is None:
        return 0.0, ""
    ground = float(np.asarray(terrain.ground_height))
    centers = np.asarray(terrain.box_center, dtype=float)
    halves = np.asarray(terrain.box_half_size, dtype=float)
    active = np.asarray(terrain.box_active, dtype=float) > 0
    if not np.isfinite(ground):
        raise ValueError(f"Terrain.ground_height must be finite, got {ground!r}")
    if not (np.all(np.isfinite(centers[active])) and np.all(halves[active] > 0)):
        raise ValueError("Terrain: active boxes need finite centres and positive half "
                         f"sizes, got box_center={centers[active].tolist()}, "
                         f"box_half_size={halves[active].tolist()}")
    geoms = [f"""
    <geom name="box{k}" type="box" pos="{_vec(centers[k])}" size="{_vec(halves[k])}"
          friction="{mu}" {TERRAIN_GEOM} rgba="0.5 0.4 0.3 1"/>"""
             for k in np.flatnonzero(active)]
    return ground, "".join(geoms)


def _body_geoms(params: DashParams, mu: str) -> str:
    """MJCF of the duct-wall capsules and the top sphere, in the base frame."""
    r = BODY_GEOM_RADIUS
    foot_z = float(np.asarray(params.foot_offset, dtype=float)[2])
    axis = float(params.duct_radius) - r
    bottom, top = foot_z + DUCT_BOTTOM_HEIGHT + r, foot_z + DUCT_TOP_HEIGHT - r
    geoms = []
    for k in range(RIM_POINTS):
        angle = 2.0 * np.pi * k / RIM_POINTS
        x, y = axis * np.cos(angle), axis * np.sin(angle)
        geoms.append(f"""
      <geom name="duct{k}" type="capsule" fromto="{_vec([x, y, bottom, x, y, top])}"
            size="{r:.9g}" mass="0" friction="{mu}" {ROBOT_GEOM} rgba="0.6 0.6 0.7 1"/>""")
    top_z = foot_z + float(params.height) - r
    geoms.append(f"""
      <geom name="top" type="sphere" size="{r:.9g}" pos="0 0 {top_z:.17g}" mass="0"
            friction="{mu}" {ROBOT_GEOM}/>""")
    return "".join(geoms)


def load_model(params: DashParams, **kwargs):
    """A `mujoco.MjModel` of `make_mjcf(params, **kwargs)`."""
    import mujoco

    return mujoco.MjModel.from_xml_string(make_mjcf(params, **kwargs))


def load_mjx(params: DashParams, **kwargs):
    """(MjModel, mjx.Model): the C model and its MJX copy on the default JAX device."""
    from mujoco import mjx

    model = load_model(params, **kwargs)
    return model, mjx.put_model(model)
