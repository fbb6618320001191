"""The state of DASH: its layout, named parts, tangent space and validity.

The one module that knows where each quantity sits in the state vector

    x = [q, v] (15,)
    q = [p (3, world, body origin), quat (4, w-x-y-z, world <- body), s (1, leg)]
    v = [p_dot (3, world), omega (3, body), s_dot (1)]

exactly MuJoCo's qpos/qvel for a free joint plus a slide joint (`mjx_model.make_mjcf`).
The leg coordinate s is the compression of the prismatic leg along body +z [m].

The tangent space has 14 dimensions, d = [dp (3), dtheta (3, body rotation vector),
ds, dv (3), domega (3), ds_dot]; `difference` and `retract` are its log and exp maps
(x1 = x0 (+) d). Cost weights and noise levels are vectors on it, built by name with
`tangent`.

Every accessor works on a single state (15,) or a batch [..., 15].
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dash_jax import quat

NQ, NV = 8, 7
NX, NDX = NQ + NV, 2 * NV

# parts of the configuration q (8,) and the velocity v (7,)
Q_POSITION, Q_QUATERNION, Q_LEG = slice(0, 3), slice(3, 7), 7
V_LINEAR, V_ANGULAR, V_LEG = slice(0, 3), slice(3, 6), 6

# parts of the state x (15,)
POSITION, QUATERNION, LEG = slice(0, 3), slice(3, 7), NQ - 1
VELOCITY, BODY_RATE, LEG_RATE = slice(NQ, NQ + 3), slice(NQ + 3, NQ + 6), NX - 1

# parts of a tangent vector d (14,)
D_POSITION, D_ROTATION, D_LEG = slice(0, 3), slice(3, 6), 6
D_VELOCITY, D_BODY_RATE, D_LEG_RATE = slice(7, 10), slice(10, 13), 13


def split(x):
    """x [..., 15] -> q [..., 8], v [..., 7]."""
    return x[..., :NQ], x[..., NQ:]


def join(q, v):
    """q [..., 8], v [..., 7] -> x [..., 15]."""
    return jnp.concatenate([q, v], axis=-1)


def position(x):
    """Base position [..., 3] [m, world]."""
    return x[..., POSITION]


def quaternion(x):
    """Orientation [..., 4] (w-x-y-z, world <- body); not renormalised."""
    return x[..., QUATERNION]


def leg(x):
    """Leg compression s [...] [m]."""
    return x[..., LEG]


def velocity(x):
    """Base velocity [..., 3] [m/s, world]."""
    return x[..., VELOCITY]


def body_rate(x):
    """Angular velocity [..., 3] [rad/s, body frame]."""
    return x[..., BODY_RATE]


def leg_rate(x):
    """Leg compression rate s_dot [...] [m/s]."""
    return x[..., LEG_RATE]


def make_state(position=(0.0, 0.0, 1.0), quaternion=(1.0, 0.0, 0.0, 0.0), leg=0.0,
               velocity=(0.0, 0.0, 0.0), angular_velocity=(0.0, 0.0, 0.0), leg_rate=0.0,
               dtype=float):
    """x (15,) from named parts: world position [m], quaternion (w-x-y-z), leg [m], world
    velocity [m/s], body rate [rad/s], leg rate [m/s]."""
    parts = [position, quaternion, [leg], velocity, angular_velocity, [leg_rate]]
    return jnp.concatenate([jnp.asarray(p, dtype=dtype).reshape(-1) for p in parts])


def replace(x, *, position=None, quaternion=None, leg=None, velocity=None,
            body_rate=None, leg_rate=None):
    """x (15,) with the named parts replaced (the others kept)."""
    parts = ((POSITION, position), (QUATERNION, quaternion), (LEG, leg),
             (VELOCITY, velocity), (BODY_RATE, body_rate), (LEG_RATE, leg_rate))
    for index, value in parts:
        if value is not None:
            x = x.at[..., index].set(value)
    return x


TANGENT_PARTS = ("position", "rotation", "leg", "velocity", "body_rate", "leg_rate")


def tangent(position=0.0, rotation=0.0, leg=0.0, velocity=0.0, body_rate=0.0,
            leg_rate=0.0, dtype=float):
    """A tangent-space vector d (14,) from named parts, each a scalar (every axis) or a
    3-vector: weights of a cost, noise levels or a perturbation (numpy, host side)."""
    d = np.zeros(NDX, dtype)
    d[D_POSITION], d[D_ROTATION], d[D_LEG] = position, rotation, leg
    d[D_VELOCITY], d[D_BODY_RATE], d[D_LEG_RATE] = velocity, body_rate, leg_rate
    return d


def difference(x1, x0):
    """d (14,) with x1 = x0 (+) d: [dp, body rotation vector of q0^-1 q1, ds, dv]."""
    q1, v1 = split(x1)
    q0, v0 = split(x0)
    return jnp.concatenate([q1[Q_POSITION] - q0[Q_POSITION],
                            quat.difference(q1[Q_QUATERNION], q0[Q_QUATERNION]),
                            q1[Q_LEG:] - q0[Q_LEG:], v1 - v0])


def retract(x, d):
    """x (+) d for a tangent vector d (14,); the inverse of `difference`."""
    q, v = split(x)
    qn = jnp.concatenate([q[Q_POSITION] + d[D_POSITION],
                          quat.retract(q[Q_QUATERNION], d[D_ROTATION]),
                          q[Q_LEG:] + d[D_LEG:D_LEG + 1]])
    return join(qn, v + d[NV:])


def normalized(x):
    """x with its quaternion scaled to unit length."""
    return x.at[..., QUATERNION].set(quat.normalize(x[..., QUATERNION]))


def is_valid(x):
    """True where x (15,) is usable: every entry finite and the quaternion unit to within
    `quat.UNIT_TOLERANCE`. Traceable; a NaN in x gives False, never a NaN."""
    q = x[..., QUATERNION]
    norm = jnp.linalg.norm(jnp.where(jnp.isfinite(q), q, 0.0), axis=-1)
    return jnp.all(jnp.isfinite(x), axis=-1) & (jnp.abs(norm - 1.0) <= quat.UNIT_TOLERANCE)


def check_shape(x, name: str = "state"):
    """Raise ValueError unless x has NX entries in its last axis (outside jit)."""
    if np.shape(x)[-1:] != (NX,):
        raise ValueError(f"{name} must have {NX} entries [p, quat, s, p_dot, omega, s_dot], "
                         f"got shape {np.shape(x)}")


__all__ = ["NQ", "NV", "NX", "NDX", "POSITION", "QUATERNION", "LEG", "VELOCITY", "BODY_RATE",
           "LEG_RATE", "Q_POSITION", "Q_QUATERNION", "Q_LEG", "V_LINEAR", "V_ANGULAR", "V_LEG",
           "D_POSITION", "D_ROTATION", "D_LEG", "D_VELOCITY", "D_BODY_RATE", "D_LEG_RATE",
           "TANGENT_PARTS", "split", "join", "position", "quaternion", "leg", "velocity",
           "body_rate", "leg_rate", "make_state", "replace", "tangent", "difference", "retract",
           "normalized", "is_valid", "check_shape"]
