"""Unit quaternions (w, x, y, z), world <- body, and their tangent space.

The convention is MuJoCo's: `rotate(q, v)` maps a body-frame vector to the world frame,
angular velocity is expressed in the body frame, and integration multiplies on the right,
`q+ = q * exp(omega dt / 2)` (as `mju_quatIntegrate`).
"""

from __future__ import annotations

import jax.numpy as jnp

#: |q| - 1 beyond which a state quaternion is rejected rather than renormalised.
UNIT_TOLERANCE = 1e-3


def multiply(a, b):
    """Hamilton product a * b. a, b: [..., 4] (w, x, y, z)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conjugate(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def to_matrix(q):
    """Rotation matrix R (3, 3), world <- body, of a unit quaternion (4,)."""
    w, x, y, z = q
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotate(q, v):
    """R(q) v for a unit quaternion q (4,) and a vector v (3,)."""
    return to_matrix(q) @ v


def exp(phi):
    """Quaternion of the rotation vector phi (3,) [rad]: exp(phi/2) in quaternion terms.

    Uses the Taylor series near zero so that the value and its gradient stay finite.
    """
    theta2 = phi @ phi
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    half = 0.5 * theta
    sinc = jnp.where(small, 0.5 - theta2 / 48.0, jnp.sin(half) / jnp.where(small, 1.0, theta))
    cos = jnp.where(small, 1.0 - theta2 / 8.0, jnp.cos(half))
    return jnp.concatenate([cos[None], sinc * phi])


def log(q):
    """Rotation vector (3,) of a unit quaternion, in (-pi, pi]; inverse of `exp`."""
    q = jnp.where(q[0] < 0, -q, q)  # shortest rotation
    w, vec = q[0], q[1:]
    s2 = vec @ vec
    small = s2 < 1e-12
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    angle = 2.0 * jnp.arctan2(s, w)
    scale = jnp.where(small, 2.0 / w * (1.0 - s2 / (3.0 * w * w)), angle / s)
    return scale * vec


def integrate(q, omega, dt):
    """q * exp(omega dt): rotate by the body-frame angular velocity omega (3,) over dt."""
    return normalize(multiply(q, exp(omega * dt)))


def difference(q1, q0):
    """Body-frame rotation vector d with q1 = q0 * exp(d)."""
    return log(multiply(conjugate(q0), q1))


def retract(q, d):
    """q * exp(d); the inverse of `difference`."""
    return multiply(q, exp(d))


def normalize(q):
    return q / jnp.linalg.norm(q)


def from_axis_angle(axis, angle):
    axis = jnp.asarray(axis, dtype=jnp.result_type(float))
    return exp(axis / jnp.linalg.norm(axis) * angle)


def heading(q):
    """The upright attitude (4,) that keeps q's heading: the rotation about world z by
    q's yaw (ZYX Euler), w-x-y-z world <- body."""
    yaw = jnp.arctan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))
    zero = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zero, zero, jnp.sin(yaw / 2)])


def tilt(q):
    """Angle [rad] between the body z axis and world z (the robot's lean)."""
    zz = 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2)
    return jnp.arccos(jnp.clip(zz, -1.0, 1.0))
