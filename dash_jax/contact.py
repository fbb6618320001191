"""Complementarity time stepping x+ = LCP(x, u) (paper, Sec. V-A, eq. 11-17).

One step of length dt (Stewart-Trinkle / Anitescu-Potra, velocity level):

    (M + dt B)(v+ - v) = dt (u_r - h(q, v)) + G^T lam          (semi-implicit Euler)
    q+ = q (+) dt v+                                          (quaternion on SO(3))

with the damper B implicit (as MuJoCo's Euler) and the impulse rows G of

    normal        phi/dt + n^T J v+            >= 0  _|_  lam_n >= 0      (linearised phi)
    friction      D^T J v+ + e eta             >= 0  _|_  beta  >= 0      (max. dissipation)
    friction cone mu lam_n - e^T beta           >= 0  _|_  eta   >= 0
    travel stops  gap/dt + J_lim v+            >= 0  _|_  lam_l >= 0      (s >= 0, s <= s_max)

D holds `friction_directions` unit tangents spanning the contact plane, so the friction
impulse D beta lies in a polyhedral cone; eta is the sliding speed. The LCP variables are
z = [lam_n, beta (nd), eta, lam_l (2)] (nd + 4 of them). The travel stops are
unilateral rows of the same LCP, so leg-stop impacts are plastic like the foot's.

Gradients come from `lcp.solve`'s custom_vjp with the normal and stop rows relaxed by
`ContactConfig.rho`; everything else (M, h, J, phi, the terrain normal) is plain autodiff.

Bad input (NaN/inf state or input, a quaternion off the unit sphere by more than
`quat.UNIT_TOLERANCE`, dt <= 0 when traced) never reaches the arithmetic: `step` then
returns the state unchanged with `StepInfo.status = BAD_INPUT`.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dash_jax import actuation, dynamics, lcp, state
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain, signed_distance


class StepStatus(enum.IntEnum):
    OK = 0
    BAD_INPUT = 1  # NaN/inf state or input, non-unit quaternion, dt <= 0: state unchanged
    LCP_FAILED = 2  # the LCP solver did not converge; the step used its last iterate


class ContactMode(enum.IntEnum):
    FLIGHT = 0
    STICK = 1
    SLIDE = 2


class StepInfo(NamedTuple):
    """Record of one step. normal_impulse [N s]; friction_impulse (3,) [N s, world];
    limit_impulse (2,) [N s] at the extension / compression stop; signed_distance [m] at
    the start of the step; mode (ContactMode); lcp (LCPSolution); status (StepStatus)."""

    normal_impulse: jnp.ndarray
    friction_impulse: jnp.ndarray
    limit_impulse: jnp.ndarray
    signed_distance: jnp.ndarray
    mode: jnp.ndarray
    lcp: lcp.LCPSolution
    status: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class ContactConfig:
    """Static settings of the time stepper (changing one recompiles).

    solver: 'lemke' or 'pgs'; friction_directions: >= 4 tangents of the polyhedral cone;
    rho: relaxation of the normal and stop rows in the gradient (0 = exact);
    pgs_sweeps / pgs_tolerance: PGS budget; mode_threshold: impulse [N s] above which a
    contact counts as closed in `StepInfo.mode`.
    """

    solver: str = "lemke"
    friction_directions: int = 4
    rho: float = 1e-6
    pgs_sweeps: int = 30
    pgs_tolerance: float = 1e-10
    mode_threshold: float = 1e-9

    def __post_init__(self):
        if self.friction_directions < 4:
            raise ValueError("ContactConfig.friction_directions must be >= 4, got "
                             f"{self.friction_directions!r}")
        if self.rho < 0:
            raise ValueError(f"ContactConfig.rho must be >= 0, got {self.rho!r}")
        self.lcp_config()  # validates the solver name

    def lcp_config(self) -> lcp.LCPConfig:
        nd = self.friction_directions
        blocks = ((0, nd + 2), (nd + 2, nd + 3), (nd + 3, nd + 4))
        return lcp.LCPConfig(method=self.solver, sweeps=self.pgs_sweeps,
                             tolerance=self.pgs_tolerance, blocks=blocks)

    def relax_mask(self, dtype):
        nd = self.friction_directions
        return jnp.zeros(nd + 4, dtype).at[0].set(1.0).at[nd + 2:].set(1.0)


def tangent_directions(normal, count: int):
    """(3, count) unit tangents at equal angles around `normal` (3,)."""
    helper = jnp.where(jnp.abs(normal[2]) < 0.9, jnp.array([0.0, 0.0, 1.0], normal.dtype),
                       jnp.array([1.0, 0.0, 0.0], normal.dtype))
    t1 = jnp.cross(helper, normal)
    t1 = t1 / jnp.linalg.norm(t1)
    t2 = jnp.cross(normal, t1)
    angles = 2 * jnp.pi * jnp.arange(count) / count
    return t1[:, None] * jnp.cos(angles) + t2[:, None] * jnp.sin(angles)


class ContactLCP(NamedTuple):
    """The LCP of one step and what maps its solution back to velocities.

    M (nz, nz), q (nz,); G (nr, 7) impulse rows [n^T J; D^T J; J_lim] (nr = nd + 3);
    Minv_Gt (7, nr); v_free (7,); D (3, nd); normal (3,); phi scalar.
    """

    M: jnp.ndarray
    q: jnp.ndarray
    G: jnp.ndarray
    Minv_Gt: jnp.ndarray
    v_free: jnp.ndarray
    D: jnp.ndarray
    normal: jnp.ndarray
    phi: jnp.ndarray


def generalized_input(params: DashParams, q, u):
    """u_r (7,) from the body wrench u = [force (3), moment (3)] (body frame)."""
    return dynamics.generalized_force(params, q, u[:3], u[3:])


def build_lcp(params: DashParams, q, v, u, dt, terrain: Terrain,
              config: ContactConfig) -> ContactLCP:
    """Assemble the step's LCP (module docstring) at configuration q, velocity v."""
    nd = config.friction_directions
    tau = generalized_input(params, q, u)
    foot = dynamics.foot_position(params, q)
    phi, normal = signed_distance(terrain, foot)
    J = dynamics.foot_jacobian(params, q)
    D = tangent_directions(normal, nd)
    J_lim = dynamics.leg_limit_jacobian(q.dtype)
    G = jnp.concatenate([(normal @ J)[None], D.T @ J, J_lim], axis=0)
    v_free, _, Minv_Gt = dynamics.free_velocity(params, q, v, tau, dt, extra=G.T)
    A = G @ Minv_Gt
    nz = nd + 4
    Mz = jnp.zeros((nz, nz), q.dtype)
    rows = jnp.r_[0, 1 + jnp.arange(nd), nd + 2, nd + 3]  # LCP index of each G row
    Mz = Mz.at[rows[:, None], rows[None, :]].set(A)
    Mz = Mz.at[1:nd + 1, nd + 1].set(1.0)  # + e eta
    Mz = Mz.at[nd + 1, 0].set(params.friction).at[nd + 1, 1:nd + 1].set(-1.0)
    gaps = dynamics.leg_limit_gaps(params, q)
    qz = jnp.zeros(nz, q.dtype)
    qz = qz.at[rows].set(G @ v_free)
    qz = qz.at[0].add(phi / dt).at[nd + 2:].add(gaps / dt)
    return ContactLCP(Mz, qz, G, Minv_Gt, v_free, D, normal, phi)


def open_contact_guess(prob: ContactLCP, nd: int):
    """The LCP's solution when the foot is off the ground, in closed form: no foot
    impulse (lam_n = beta = 0); each travel stop's impulse from its own row alone,
    lam_l = max(0, -q_l / M_ll) (in flight the preloaded leg rests on its extension
    stop); the slack eta (the sliding speed: any value making every friction row
    w >= 0) at the least such value. It is the solution when the normal row and the
    other stop's row come out w >= 0, which `lcp.solve` checks (`lcp.is_solution`),
    pivoting only where the check fails, so a step in flight costs no Lemke pivot.
    Where both are solutions the impulses agree (the stops' rows have a positive
    diagonal); only the undetermined eta may differ, which moves no state."""
    stops = slice(nd + 2, nd + 4)
    M, q = prob.M, prob.q
    diagonal = jnp.stack([M[nd + 2, nd + 2], M[nd + 3, nd + 3]])  # (not jnp.diagonal: a cond)
    lam = jnp.maximum(0.0, -q[stops] / diagonal)
    w_friction = q[1:nd + 1] + M[1:nd + 1, stops] @ lam
    eta = jnp.maximum(0.0, -jnp.min(w_friction))
    return jnp.zeros_like(q).at[nd + 1].set(eta).at[stops].set(lam)


def _impulses(z, nd):
    """Impulses on the G rows (nd + 3,) from the LCP solution (drops eta)."""
    return jnp.concatenate([z[:nd + 1], z[nd + 2:]])


def input_ok(x, u, dt=1.0):
    """True where a step's input is usable: a valid state (`state.is_valid`), a finite
    input u and a finite dt > 0."""
    return state.is_valid(x) & jnp.all(jnp.isfinite(u)) & jnp.isfinite(dt) & (dt > 0)


def _check_static(x, u, dt):
    state.check_shape(x)
    if u.shape[-1] != 6:
        raise ValueError(f"input must be a body wrench of 6 entries, got shape {u.shape}")
    if isinstance(dt, (int, float)) and not dt > 0:
        raise ValueError(f"dt must be positive, got {dt!r}")


def step(params: DashParams, x, u, dt, terrain: Terrain,
         config: ContactConfig = ContactConfig()):
    """One time step. x (15,) state; u (6,) body wrench [T (3) N, tau (3) N m], body frame;
    dt [s]. Returns (x+ (15,), StepInfo)."""
    x = jnp.asarray(x)
    u = jnp.asarray(u, x.dtype)
    _check_static(x, u, dt)
    ok = input_ok(x, u, dt)
    safe_x = state.make_state((0.0, 0.0, 100.0), dtype=x.dtype)
    xs = jnp.where(ok, x, safe_x)
    us = jnp.where(ok, u, 0.0)
    dts = jnp.where(ok, dt, 1e-3).astype(x.dtype)
    q, v = state.split(state.normalized(xs))
    nd = config.friction_directions
    prob = build_lcp(params, q, v, us, dts, terrain, config)
    sol = lcp.solve(prob.M, prob.q, config.lcp_config(), rho=config.rho,
                    relax=config.relax_mask(x.dtype),
                    warm_start=jax.lax.stop_gradient(open_contact_guess(prob, nd)))
    impulses = _impulses(sol.z, nd)
    v_next = prob.v_free + prob.Minv_Gt @ impulses
    q_next = dynamics.integrate_configuration(q, v_next, dts)
    x_next = state.join(q_next, v_next)
    x_next = jnp.where(ok, x_next, x)
    lam_n = sol.z[0]
    closed = lam_n > config.mode_threshold
    sliding = closed & (sol.z[nd + 1] > 1e-7)
    mode = jnp.where(sliding, ContactMode.SLIDE, jnp.where(closed, ContactMode.STICK,
                                                           ContactMode.FLIGHT))
    status = jnp.where(~ok, StepStatus.BAD_INPUT,
                       jnp.where(sol.status == lcp.LCPStatus.SOLVED, StepStatus.OK,
                                 StepStatus.LCP_FAILED))
    info = StepInfo(lam_n, prob.D @ sol.z[1:nd + 1], sol.z[nd + 2:], prob.phi,
                    mode.astype(jnp.int32), sol, status.astype(jnp.int32))
    return x_next, info


def actuated_step(params: DashParams, x, u, dt, terrain: Terrain,
                  config: ContactConfig = ContactConfig()):
    """One step under the actuator command u = [T_p, alpha_1..4] (5,) (thrust [N], vane
    angles [rad]) instead of a wrench: x+ = LCP(x, wrench(u)) (paper eq. 17), the model
    the MPC plans with and the plant's physics. Returns (x+ (15,), StepInfo)."""
    return step(params, x, actuation.control_wrench(params, jnp.asarray(u)), dt, terrain,
                config)


def rollout(params: DashParams, x0, U, dt, terrain: Terrain,
            config: ContactConfig = ContactConfig()):
    """Roll out U (N, 6) from x0 (15,) with `lax.scan`: returns (X (N+1, 15), StepInfo with
    a leading axis N)."""

    def body(x, u):
        x_next, info = step(params, x, u, dt, terrain, config)
        return x_next, (x_next, info)

    _, (X, infos) = jax.lax.scan(body, x0, U)
    return jnp.concatenate([x0[None], X], axis=0), infos
