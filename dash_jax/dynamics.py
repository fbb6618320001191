"""The 7-DoF rigid-body model of DASH (paper, Sec. IV-B, eq. 7-10).

Configuration q (8,) = [p (3, world, body origin), quat (4, w-x-y-z, world <- body),
s (1, leg compression along body +z)] and velocity v (7,) = [p_dot (3, world),
omega (3, body), s_dot (1)]: exactly MuJoCo's qpos/qvel for a free joint plus a slide
joint (`mjx_model.make_mjcf`). State x = [q, v] (15,), tangent dimension 14; the layout
lives in `state.py`.

Two bodies: the rigid part (mass m_b, inertia I_b about the body origin, its COM) and the
lower leg (mass m_l, inertia I_l about its COM r_l(s) = leg_com + s e_z). With
J_i = [I, -R [r_i]x, R a_i] the Jacobian of COM i (a_l = e_z, a_b = 0):

    M(q)    = sum_i m_i J_i^T J_i + diag(0, I_b + I_l, 0)
    h(q, v) = sum_i m_i J_i^T (R c_i + g e_z) + [0, w x (I_b + I_l) w, 0]
              + [0, 0, k (s - s_rest) + b s_dot]
    c_i     = w x (w x r_i) + 2 w x (s_dot a_i)      (J_i_dot v, body frame)

so that M v_dot + h = u_r + J^T f (eq. 7) with u_r = [R T, tau, 0] for body-frame thrust
T and moment tau. `h` carries gravity, Coriolis/centrifugal terms and the leg's spring
and damper (MuJoCo keeps the last two in qfrc_passive with the opposite sign).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from dash_jax import linalg, quat
from dash_jax.params import DashParams
from dash_jax.state import NV, Q_LEG, Q_POSITION, Q_QUATERNION, V_ANGULAR, V_LEG, V_LINEAR, split

EZ = (0.0, 0.0, 1.0)


def skew(r):
    """[r]x (3, 3) with [r]x a = r x a."""
    return jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _ez(dtype):
    return jnp.asarray(EZ, dtype=dtype)


def _point_jacobian(R, r, axis):
    """(3, 7) Jacobian of the world velocity of body point r (body frame)."""
    return jnp.concatenate([jnp.eye(3, dtype=R.dtype), -R @ skew(r), (R @ axis)[:, None]], 1)


def _leg_com(params, q):
    return params.leg_com + q[Q_LEG] * _ez(q.dtype)


def mass_matrix(params: DashParams, q):
    """M(q) (7, 7) [kg, kg m, kg m^2], MuJoCo's `mj_fullM` for the same model."""
    R = quat.to_matrix(q[Q_QUATERNION])
    ez = _ez(q.dtype)
    Jb = _point_jacobian(R, jnp.zeros(3, q.dtype), jnp.zeros(3, q.dtype))
    Jl = _point_jacobian(R, _leg_com(params, q), ez)
    rot = jnp.zeros((NV, NV), q.dtype).at[V_ANGULAR, V_ANGULAR].set(
        params.body_inertia + params.leg_inertia)
    return params.body_mass * Jb.T @ Jb + params.leg_mass * Jl.T @ Jl + rot


def spring_force(params: DashParams, q, v):
    """Spring + damper force on the leg coordinate [N], as it enters h (k(s - s0) + b s_dot)."""
    stretch = q[Q_LEG] - params.spring_rest
    return params.spring_stiffness * stretch + params.spring_damping * v[V_LEG]


def bias_forces(params: DashParams, q, v, *, include_damping: bool = True):
    """h(q, v) (7,): gravity, Coriolis/centrifugal, leg spring (and damper).

    Equals MuJoCo's `qfrc_bias - qfrc_spring - qfrc_damper`. `include_damping=False` leaves
    the damper out (the time stepper treats it implicitly, as MuJoCo's Euler integrator).
    """
    R = quat.to_matrix(q[Q_QUATERNION])
    ez = _ez(q.dtype)
    w, sd = v[V_ANGULAR], v[V_LEG]
    g = params.gravity * ez
    h = jnp.zeros(NV, q.dtype)
    # rigid part: COM at the origin, so c_b = 0
    h = h.at[V_LINEAR].add(params.body_mass * g)
    rl = _leg_com(params, q)
    Jl = _point_jacobian(R, rl, ez)
    cl = jnp.cross(w, jnp.cross(w, rl)) + 2.0 * jnp.cross(w, sd * ez)
    h = h + params.leg_mass * Jl.T @ (R @ cl + g)
    inertia = params.body_inertia + params.leg_inertia
    h = h.at[V_ANGULAR].add(jnp.cross(w, inertia @ w))
    if include_damping:
        leg = spring_force(params, q, v)
    else:
        leg = params.spring_stiffness * (q[Q_LEG] - params.spring_rest)
    return h.at[V_LEG].add(leg)


def foot_position(params: DashParams, q):
    """(3,) [m] world position of the foot point (bottom of the foot)."""
    R = quat.to_matrix(q[Q_QUATERNION])
    return q[Q_POSITION] + R @ (params.foot_offset + q[Q_LEG] * _ez(q.dtype))


def foot_jacobian(params: DashParams, q):
    """(3, 7) world-frame Jacobian of the foot point: foot velocity = J(q) v (mj_jac)."""
    R = quat.to_matrix(q[Q_QUATERNION])
    ez = _ez(q.dtype)
    return _point_jacobian(R, params.foot_offset + q[Q_LEG] * ez, ez)


def leg_limit_gaps(params: DashParams, q):
    """(2,) [m] distances to the travel stops: [s - 0, leg_travel - s], >= 0 when inside."""
    return jnp.stack([q[Q_LEG], params.leg_travel - q[Q_LEG]])


def leg_limit_jacobian(dtype=float):
    """(2, 7) rows whose product with v is the rate of the gaps of `leg_limit_gaps`."""
    return jnp.zeros((2, NV), dtype).at[0, V_LEG].set(1.0).at[1, V_LEG].set(-1.0)


def generalized_force(params: DashParams, q, force, moment):
    """u_r (7,) = [R T, tau, 0] for a body-frame force T (3,) [N] and moment tau (3,) [N m]."""
    del params
    R = quat.to_matrix(q[Q_QUATERNION])
    return jnp.concatenate([R @ force, moment, jnp.zeros(1, q.dtype)])


def forward_dynamics(params: DashParams, q, v, tau):
    """v_dot (7,) = M^-1 (tau - h): free motion (no contact) under generalised force tau."""
    return linalg.spd_solve(mass_matrix(params, q), tau - bias_forces(params, q, v))


def implicit_mass_matrix(params: DashParams, q, dt):
    """M + dt b e_s e_s^T: the leg damper taken at the new velocity (MuJoCo's Euler)."""
    return mass_matrix(params, q).at[V_LEG, V_LEG].add(dt * params.spring_damping)


def free_velocity(params: DashParams, q, v, tau, dt, extra=None):
    """Velocity after dt with no contact: (M + dt B)(v+ - v) = dt (tau - h(q, v)).

    Semi-implicit Euler with the damper implicit, exactly MuJoCo's Euler integrator; the
    spring and all other forces are explicit. Returns (v+, M + dt B), or with `extra`
    (7, m) also (M + dt B)^-1 extra from the same factorization (the contact step's
    M^-1 G^T): (v+, M + dt B, (M + dt B)^-1 extra).
    """
    Mt = implicit_mass_matrix(params, q, dt)
    rhs = dt * (tau - bias_forces(params, q, v))
    if extra is None:
        return v + linalg.spd_solve(Mt, rhs), Mt
    sol = linalg.spd_solve(Mt, jnp.concatenate([rhs[:, None], extra], axis=1))
    return v + sol[:, 0], Mt, sol[:, 1:]


def free_step(params: DashParams, x, tau, dt):
    """x+ (15,) of a contact-free step under generalised force tau (7,) over dt [s]."""
    q, v = split(x)
    v_plus, _ = free_velocity(params, q, v, tau, dt)
    return jnp.concatenate([integrate_configuration(q, v_plus, dt), v_plus])


def mechanical_energy(params: DashParams, q, v):
    """E = 1/2 v^T M v + sum_i m_i g z_i + 1/2 k (s - s_rest)^2 [J]."""
    R = quat.to_matrix(q[Q_QUATERNION])
    kinetic = 0.5 * v @ mass_matrix(params, q) @ v
    z_leg = q[Q_POSITION][2] + (R @ _leg_com(params, q))[2]
    potential = params.gravity * (params.body_mass * q[Q_POSITION][2] + params.leg_mass * z_leg)
    spring = 0.5 * params.spring_stiffness * (q[Q_LEG] - params.spring_rest) ** 2
    return kinetic + potential + spring


class Impact(NamedTuple):
    v_plus: jnp.ndarray  # (7,) post-impact velocity
    impulse: jnp.ndarray  # (m,) impulse on the constraint rows


def impact_map(params: DashParams, q, v, J):
    """Plastic impact (paper, eq. 9-10): M (v+ - v-) = J^T lam, J v+ = 0.

    J: (m, 7) rows of the constraint that closes (the foot Jacobian at touchdown, a leg
    stop row at lift-off). The kinetic energy lost is 1/2 (J v)^T (J M^-1 J^T)^-1 (J v).
    """
    M = mass_matrix(params, q)
    MinvJt = linalg.spd_solve(M, J.T)
    lam = -linalg.spd_solve(J @ MinvJt, J @ v)
    return Impact(v + MinvJt @ lam, lam)


def integrate_configuration(q, v, dt):
    """q+ = q (+) dt v: positions and leg by Euler, quaternion on the manifold."""
    return jnp.concatenate([q[Q_POSITION] + dt * v[V_LINEAR],
                            quat.integrate(q[Q_QUATERNION], v[V_ANGULAR], dt),
                            q[Q_LEG:] + dt * v[V_LEG:]])


def standing_height(params: DashParams):
    """Base height [m] of the upright robot with its foot on z = 0 and the leg at s = 0."""
    return -params.foot_offset[2]
