"""The MuJoCo twin of a `DashParams`: MJCF text, MuJoCo and MJX models.

The twin has the same two bodies as `dynamics.py`: a free base whose frame is at the
rigid part's COM, and a child body on a slide joint along base +z carrying the lower leg
and foot. Its qpos/qvel are exactly `dynamics`' q/v. The spring is the joint's
`stiffness`/`springref`, the damper its `damping`, the travel stops its `range`. The foot
is a sphere of radius `foot_radius` whose lowest point is the model's foot point, with a
site `foot` there. MuJoCo's contacts and limits are soft (solref/solimp); `stiff=True`
picks the stiffest settings the timestep allows, for cross-checks against the LCP model.
"""

from __future__ import annotations

import numpy as np

from dash_jax.params import DashParams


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
) -> str:
    """MJCF string of the robot on a ground plane at z = 0.

    leg_limits=False removes the travel stops (for free-flight comparisons in which the
    leg must move freely); contact=False disables every contact.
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
    return f"""<mujoco model="dash">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.9g}" gravity="0 0 {-float(params.gravity):.17g}"
          integrator="Euler" cone="elliptic">{flag}</option>
  <default>
    <geom solref="{solref}" solimp="{solimp}" condim="3"/>
  </default>
  <worldbody>
    <geom name="ground" type="plane" size="20 20 0.1" friction="{float(params.friction):.6g} 0 0"/>
    <body name="base" pos="0 0 {base_height:.9g}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{float(params.body_mass):.17g}"
                fullinertia="{_fullinertia(params.body_inertia)}"/>
      <geom name="duct" type="cylinder" size="{float(params.duct_radius):.6g} 0.15"
            contype="0" conaffinity="0" mass="0" rgba="0.6 0.6 0.7 0.4"/>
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
              mass="0" friction="{float(params.friction):.6g} 0 0"/>
        <site name="foot" pos="{_vec(foot)}"/>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def load_model(params: DashParams, **kwargs):
    """A `mujoco.MjModel` of `make_mjcf(params, **kwargs)`."""
    import mujoco

    return mujoco.MjModel.from_xml_string(make_mjcf(params, **kwargs))


def load_mjx(params: DashParams, **kwargs):
    """(MjModel, mjx.Model): the C model and its MJX copy on the default JAX device."""
    from mujoco import mjx

    model = load_model(params, **kwargs)
    return model, mjx.put_model(model)
