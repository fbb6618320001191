"""The simulated robot (the "plant") behind one interface: LCP model, MuJoCo or MJX.

A closed-loop simulator holds a `Plant` (what the robot and its world are: parameters,
terrain, scheduled pushes and, for MJX, the model) and one plant kind, a static object
that says how the physics is computed:

    kind        pstate            physics of one `step(plant, pstate, u, dt)`
    LCPPlant    x (15,)           one `contact.actuated_step` of dt (the MPC's model)
    MJXPlant    mjx.Data          round(dt / timestep) `mjx.step`s (lax.scan)
    MuJoCoPlant MuJoCoState       round(dt / timestep) `mujoco.mj_step`s (host, numpy)

Every kind has `init(plant, x0) -> pstate`, `observe(pstate) -> x (15,)`,
`step(plant, pstate, u, dt) -> (pstate, PlantStep)` under a constant actuator command
u = [T_p, alpha_1..4] (5,) and `add_velocity(pstate, dv) -> pstate` (a push), and the
attribute `jittable` (False for MuJoCo C, whose steps run on the host).

MuJoCo and MJX run the twin of `mjx_model.make_mjcf(params, terrain=..., body_collision=
True)`: foot sphere, duct-wall capsules, top sphere, terrain plane and boxes, soft stiff
contacts (`stiff=True`) at a 1 ms step. The body wrench of u (`actuation.control_wrench`,
body frame, about the base origin) enters as the base's `xfrc_applied`: world-frame force
R F and torque R tau, which MuJoCo applies at the body's COM `xipos`, here the base
origin (the base's inertial frame sits at its origin). R is recomputed from the
quaternion at every MuJoCo step, so the wrench turns with the body as in the LCP model.

What a step reports (`PlantStep`) means the same on every kind: the foot's contact mode,
a status, and `body_clearance`, the least signed distance (`terrain.signed_distance`) of
the robot's `collision_points` other than the foot (duct rims, top) to the terrain, from
the state alone. A crash (a body part other than the foot touching the ground) is
`body_clearance <= 0` whatever computed the physics. The LCP model has no body contact,
so there it goes negative as the duct sinks; on MuJoCo/MJX the body geoms hold it near 0.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, contact, mjx_model, quat, state
from dash_jax.mjx_model import DUCT_BOTTOM_HEIGHT, DUCT_TOP_HEIGHT, RIM_POINTS
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain, signed_distance

TIMESTEP_TOLERANCE = 1e-9  # [s] dt must be a whole number of MuJoCo timesteps to this


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plant:
    """What the plant is made of (traced data).

    params: the robot; terrain: ground and boxes; push_times (P,) [s] and push_velocity
    (P, 3) [m/s, world]: a velocity change added to the base at those times (P >= 1,
    unused slots at t = inf); model: the `mjx.Model` of params and terrain for `MJXPlant`
    (`MJXPlant.prepare`), else None.
    """

    params: DashParams
    terrain: Terrain
    push_times: Any
    push_velocity: Any
    model: Any = None


def plant(params: DashParams, terrain: Terrain, pushes=()) -> Plant:
    """A plant from [(time, (dvx, dvy, dvz)), ...] pushes, padded with one inf-time entry
    so that P >= 1 (one array shape whatever the number of pushes, plus one)."""
    times = np.array([p[0] for p in pushes] + [np.inf])
    dv = np.array([p[1] for p in pushes] + [(0.0, 0.0, 0.0)], float)
    return Plant(params, terrain, times, dv)


def pushes_due(pl: Plant, t, dt):
    """Sum (3,) [m/s, world] of the pushes scheduled in [t, t + dt)."""
    due = (pl.push_times >= t) & (pl.push_times < t + dt)
    return jnp.sum(jnp.where(due[:, None], pl.push_velocity, 0.0), axis=0)


def stack(plants) -> Plant:
    """One `Plant` whose leaves have a leading axis [B, ...], for `jax.vmap` over a batch.

    The plants must have the same structure: the same number of pushes and of terrain box
    slots and, for MJX, models with the same static part (same number of active boxes,
    same geoms); their values (masses, stiffness, box positions ...) may differ.
    """
    plants = list(plants)
    shapes = {(jax.tree.structure(p), tuple(np.shape(a) for a in jax.tree.leaves(p)))
              for p in plants}
    if len(shapes) != 1:
        raise ValueError("plants to stack must have the same structure and shapes (number "
                         "of pushes, terrain box slots, active boxes, MJX model geoms); got "
                         f"{len(shapes)} different ones")
    return jax.tree.map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *plants)


class PlantStep(NamedTuple):
    """What one plant step reports.

    x (15,): state after the step; mode int32: foot contact during the step, 0 flight,
    > 0 contact (`contact.ContactMode` on the LCP plant; 1 on MuJoCo/MJX when the foot
    geom touched the terrain at any MuJoCo step); status int32 (`contact.StepStatus`; on
    MuJoCo/MJX OK, or BAD_INPUT when the input or the new state was non-finite or MuJoCo
    warned, and then the state is the one before the step); body_clearance [m]: least
    signed distance of the non-foot collision points to the terrain after the step.
    """

    x: Any
    mode: Any
    status: Any
    body_clearance: Any


def collision_points(params: DashParams):
    """(M, 3) [m, body frame] points of the robot's envelope other than the foot, M = 17.

    RIM_POINTS points on each duct rim, the bottom one DUCT_BOTTOM_HEIGHT and the top one
    DUCT_TOP_HEIGHT above the foot (leg extended), at radius `duct_radius` and the angles
    of the MuJoCo twin's duct-wall capsules (0, 45, ... deg from body +x), and the robot's
    top, `height` above the foot on the axis. Body-frame z = foot_offset z + height above
    the foot. The rims are the duct's extreme points along and across its axis, so a
    tipped or rolled robot touches the ground first at (or within a capsule radius of)
    one of them; the top is where an inverted robot lands. Traceable in params.
    """
    dtype = jnp.result_type(params.duct_radius, params.foot_offset, float)
    angle = 2.0 * jnp.pi * jnp.arange(RIM_POINTS, dtype=dtype) / RIM_POINTS
    r = jnp.asarray(params.duct_radius, dtype)
    foot_z = jnp.asarray(params.foot_offset, dtype)[2]

    def rim(height):
        z = jnp.full((RIM_POINTS,), foot_z + height, dtype)
        return jnp.stack([r * jnp.cos(angle), r * jnp.sin(angle), z], axis=1)

    top = jnp.stack([0.0 * r, 0.0 * r, foot_z + params.height])[None].astype(dtype)
    return jnp.concatenate([rim(DUCT_BOTTOM_HEIGHT), rim(DUCT_TOP_HEIGHT), top], axis=0)


def body_clearance(params: DashParams, terrain: Terrain, x):
    """min over `collision_points` of the terrain's signed distance [m] at state x (15,):
    > 0 clear, <= 0 a part other than the foot touches or is inside the terrain."""
    R = quat.to_matrix(quat.normalize(state.quaternion(x)))
    points = state.position(x) + collision_points(params).astype(x.dtype) @ R.T
    phi, _ = jax.vmap(lambda p: signed_distance(terrain, p))(points)
    return jnp.min(phi)


def _base_wrench(x, wrench):
    """xfrc_applied row (6,) of the base: [R F, R tau] (world frame, at the base COM)."""
    R = quat.to_matrix(quat.normalize(state.quaternion(x)))
    return jnp.concatenate([R @ wrench[:3], R @ wrench[3:]])


def _substeps(dt, timestep: float) -> int:
    """Number of MuJoCo steps in dt (a Python number, whole multiple of timestep)."""
    if not isinstance(dt, (int, float, np.floating)):
        raise ValueError(f"dt must be a Python number for MuJoCo/MJX plants (it sets the "
                         f"number of MuJoCo steps), got {type(dt).__name__}")
    n = int(round(float(dt) / timestep))
    if n < 1 or abs(n * timestep - float(dt)) > TIMESTEP_TOLERANCE:
        raise ValueError(f"dt = {dt!r} must be a positive whole multiple of the MuJoCo "
                         f"timestep {timestep!r}")
    return n


def _check_timestep(timestep: float, name: str):
    if not timestep > 0:
        raise ValueError(f"{name}.timestep must be positive, got {timestep!r}")


def _mjcf_options(timestep: float) -> dict:
    return dict(timestep=timestep, stiff=True, body_collision=True)


# --- LCP ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LCPPlant:
    """The complementarity model `contact.actuated_step`, one step per `step` call (dt
    = the simulator's plant step). pstate is x (15,). Only the foot has contact: the body
    passes through the ground, which `body_clearance` reports."""

    contact: contact.ContactConfig = contact.ContactConfig()
    jittable = True

    def init(self, pl: Plant, x0):
        state.check_shape(x0)
        return jnp.asarray(x0)

    def observe(self, pstate):
        return pstate

    def step(self, pl: Plant, pstate, u, dt):
        x, info = contact.actuated_step(pl.params, pstate, u, dt, pl.terrain, self.contact)
        return x, PlantStep(x, info.mode, info.status,
                            body_clearance(pl.params, pl.terrain, x))

    def add_velocity(self, pstate, dv):
        return state.replace(pstate, velocity=state.velocity(pstate) + dv)


# --- MJX ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MJXPlant:
    """MuJoCo XLA: pstate is an `mjx.Data`; `step` runs round(dt / timestep) `mjx.step`s
    in a `lax.scan` (dt a Python number). Jittable and vmappable over stacked plants
    (`stack`) whose `model`s come from `prepare`. Changing `timestep` recompiles and needs
    a new `prepare`."""

    timestep: float = 0.001
    jittable = True

    def __post_init__(self):
        _check_timestep(self.timestep, "MJXPlant")

    def prepare(self, pl: Plant) -> Plant:
        """pl with `model` set to the `mjx.Model` of pl.params and pl.terrain (on the
        host, concrete values, current JAX precision)."""
        from mujoco import mjx

        model = mjx_model.load_model(pl.params, terrain=pl.terrain,
                                     **_mjcf_options(self.timestep))
        return dataclasses.replace(pl, model=mjx.put_model(model))

    def _model(self, pl: Plant):
        if pl.model is None:
            raise ValueError("Plant.model is None: build it with MJXPlant.prepare(plant)")
        return pl.model

    def init(self, pl: Plant, x0):
        from mujoco import mjx

        state.check_shape(x0)
        m = self._model(pl)
        d = mjx.make_data(m)
        q, v = state.split(jnp.asarray(x0, d.qpos.dtype))
        return d.replace(qpos=q, qvel=v)

    def observe(self, pstate):
        return state.join(pstate.qpos, pstate.qvel)

    def step(self, pl: Plant, pstate, u, dt):
        import mujoco
        from mujoco import mjx

        n = _substeps(dt, self.timestep)
        m = self._model(pl)
        base = mjx.name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
        foot = mjx.name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "foot")
        d0 = pstate
        x0 = self.observe(d0)
        u = jnp.asarray(u, x0.dtype)
        ok = state.is_valid(x0) & jnp.all(jnp.isfinite(u))
        # sanitised inputs: a NaN never reaches the solver's loops
        wrench = actuation.control_wrench(pl.params, jnp.where(ok, u, 0.0))
        q0, v0 = state.split(x0)
        d = d0.replace(qpos=jnp.where(ok, q0, m.qpos0), qvel=jnp.where(ok, v0, 0.0))

        def one(d, _):
            x = self.observe(d)
            xfrc = jnp.zeros_like(d.xfrc_applied).at[base].set(
                _base_wrench(x, wrench))
            d = mjx.step(m, d.replace(xfrc_applied=xfrc))
            # contacts of the collision pass at the start of this step; MJX keeps every
            # candidate contact, the touching ones have dist < 0 (MJX 3.17 has them only
            # in Data._impl, no public field)
            c = d._impl.contact
            touch = jnp.any((c.dist < 0) & ((c.geom1 == foot) | (c.geom2 == foot)))
            return d, touch

        d, touch = jax.lax.scan(one, d, None, length=n)
        x = self.observe(d)
        good = ok & jnp.all(jnp.isfinite(x))
        d = jax.tree.map(lambda new, old: jnp.where(good, new, old), d, d0)
        x = self.observe(d)
        status = jnp.where(good, contact.StepStatus.OK, contact.StepStatus.BAD_INPUT)
        mode = (good & jnp.any(touch)).astype(jnp.int32)
        return d, PlantStep(x, mode, status.astype(jnp.int32),
                            body_clearance(pl.params, pl.terrain, x))

    def add_velocity(self, pstate, dv):
        return pstate.replace(qvel=pstate.qvel.at[state.V_LINEAR].add(dv))


# --- MuJoCo (C) -----------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class MuJoCoState:
    """Mutable host-side state of `MuJoCoPlant`: the C model and data (MjModel, MjData)
    and the ids of the base body and the foot geom."""

    model: Any
    data: Any
    base: int
    foot: int


_control_wrench = jax.jit(actuation.control_wrench)
_body_clearance = jax.jit(body_clearance)
_is_valid = jax.jit(state.is_valid)


def _valid_host(x) -> bool:
    """`state.is_valid` of a host state (numpy)."""
    return bool(np.all(np.isfinite(x))) and bool(_is_valid(x))


@dataclasses.dataclass(frozen=True)
class MuJoCoPlant:
    """MuJoCo C on the host: pstate a `MuJoCoState` built in `init` from plant.params and
    plant.terrain; `step` runs round(dt / timestep) `mj_step`s in numpy and returns numpy
    numbers. Not jittable; `step` mutates pstate and returns it."""

    timestep: float = 0.001
    jittable = False

    def __post_init__(self):
        _check_timestep(self.timestep, "MuJoCoPlant")

    def init(self, pl: Plant, x0) -> MuJoCoState:
        import mujoco

        state.check_shape(x0)
        model = mjx_model.load_model(pl.params, terrain=pl.terrain,
                                     **_mjcf_options(self.timestep))
        data = mujoco.MjData(model)
        q, v = state.split(np.asarray(x0, float))
        data.qpos[:], data.qvel[:] = q, v
        return MuJoCoState(model, data, model.body("base").id, model.geom("foot").id)

    def observe(self, pstate: MuJoCoState):
        return np.concatenate([pstate.data.qpos, pstate.data.qvel])

    def step(self, pl: Plant, pstate: MuJoCoState, u, dt):
        import mujoco

        n = _substeps(dt, self.timestep)
        model, data = pstate.model, pstate.data
        x0 = self.observe(pstate)
        u = np.asarray(u, float)
        ok = _valid_host(x0) and bool(np.all(np.isfinite(u)))
        touch, good = False, ok
        if ok:
            force, moment = np.split(np.asarray(_control_wrench(pl.params, u)), 2)
            warnings = data.warning.number.copy()
            R = np.zeros(9)
            for _ in range(n):
                mujoco.mju_quat2Mat(R, data.qpos[state.Q_QUATERNION])
                Rm = R.reshape(3, 3)
                data.xfrc_applied[:] = 0.0
                data.xfrc_applied[pstate.base, :3] = Rm @ force
                data.xfrc_applied[pstate.base, 3:] = Rm @ moment
                mujoco.mj_step(model, data)
                # contacts of the collision pass at the start of this step
                ncon = data.ncon
                if ncon:
                    geoms = data.contact.geom[:ncon]
                    touch |= bool(np.any((data.contact.dist[:ncon] < 0)
                                         & np.any(geoms == pstate.foot, axis=1)))
            warned = np.any(data.warning.number > warnings)
            good = not warned and bool(np.all(np.isfinite(data.qpos))
                                       and np.all(np.isfinite(data.qvel)))
        if not good:  # MuJoCo resets its data on instability: put the old state back
            q, v = state.split(x0)
            data.qpos[:], data.qvel[:] = q, v
            data.xfrc_applied[:] = 0.0
            touch = False
        x = self.observe(pstate)
        status = contact.StepStatus.OK if good else contact.StepStatus.BAD_INPUT
        clearance = np.asarray(_body_clearance(pl.params, pl.terrain, x))
        return pstate, PlantStep(x, np.int32(touch), np.int32(status), clearance)

    def add_velocity(self, pstate: MuJoCoState, dv):
        pstate.data.qvel[state.V_LINEAR] += np.asarray(dv, float)
        return pstate


__all__ = ["Plant", "plant", "pushes_due", "stack", "PlantStep", "collision_points",
           "body_clearance", "LCPPlant", "MJXPlant", "MuJoCoPlant", "MuJoCoState",
           "DUCT_BOTTOM_HEIGHT", "DUCT_TOP_HEIGHT", "RIM_POINTS", "TIMESTEP_TOLERANCE"]
