"""Inner attitude loop: quaternion geometric attitude control (paper, Fig. 3 architecture).

The MPC plans the orientation q_d and body rate omega_d at the next knot; between MPC
ticks this loop, run at the plant rate, turns the attitude error into a body moment

    q_e = q_d^* (x) q                       (body-frame error, w-x-y-z)
    e_R = 2 sign(q_e,w) vec(q_e)            (shortest way round; ~ rotation vector)
    tau = tau_ff - K_R e_R - K_w (omega - R_e^T omega_d) + omega x J omega

with the gains set per axis from a natural frequency and damping ratio,
K_R = J w_n^2 and K_w = 2 zeta w_n J (J: the rigid body's inertia). tau_ff is the MPC's
planned vane moment. The moment goes to the vanes through `actuation.allocate`, which
scales the angles down together when they saturate (the moment direction is kept).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from dash_jax import actuation, quat
from dash_jax.params import DashParams


@dataclasses.dataclass(frozen=True)
class AttitudeGains:
    """natural_frequency [rad/s] and damping ratio of the closed attitude loop (static)."""

    natural_frequency: float = 12.0
    damping: float = 0.8

    def __post_init__(self):
        if not (self.natural_frequency > 0 and self.damping > 0):
            raise ValueError(f"AttitudeGains must be positive, got {self}")


def attitude_error(q, q_desired):
    """e_R (3,) [rad, body]: rotation taking q_desired to q (both w-x-y-z, world <- body)."""
    qe = quat.multiply(quat.conjugate(q_desired), q)
    sign = jnp.where(qe[0] < 0, -1.0, 1.0)
    return 2.0 * sign * qe[1:]


def moment(params: DashParams, q, omega, q_desired, omega_desired, gains: AttitudeGains,
           feedforward=None):
    """Body moment tau (3,) [N m] from orientation q (4,), body rate omega (3,) [rad/s],
    and the desired orientation (4,) and body rate (3,) (desired body frame)."""
    J = params.body_inertia
    e_R = attitude_error(q, q_desired)
    qe = quat.multiply(quat.conjugate(q_desired), q)
    omega_d = quat.rotate(quat.conjugate(qe), omega_desired)  # in the current body frame
    wn, zeta = gains.natural_frequency, gains.damping
    tau = -(J @ (wn**2 * e_R)) - J @ (2.0 * zeta * wn * (omega - omega_d))
    tau = tau + jnp.cross(omega, J @ omega)
    if feedforward is not None:
        tau = tau + feedforward
    return tau


def vane_angles(params: DashParams, thrust, q, omega, q_desired, omega_desired,
                gains: AttitudeGains, feedforward=None):
    """Vane angles (4,) [rad] realising `moment` at propeller thrust T_p [N].

    A non-finite measurement (q or omega) gives the feedforward moment alone (the MPC's
    planned vanes), or zero moment without one: never a NaN vane angle."""
    tau = moment(params, q, omega, q_desired, omega_desired, gains, feedforward)
    safe = jnp.zeros(3, tau.dtype) if feedforward is None else feedforward
    safe = jnp.where(jnp.all(jnp.isfinite(safe)), safe, 0.0)
    tau = jnp.where(jnp.all(jnp.isfinite(tau)), tau, safe)
    return actuation.allocate(params, thrust, tau).vane_angles


class InnerCommand(NamedTuple):
    """One inner-loop step: speed_command [rad/s] (equal for both motors, to the ESCs),
    vane_angles (4,) [rad] (servo targets), speed_estimate [rad/s] (the rotor model's
    new state, `actuation.speed_lead`)."""

    speed_command: jnp.ndarray
    vane_angles: jnp.ndarray
    speed_estimate: jnp.ndarray


def inner_loop(params: DashParams, thrust, vane_feedforward, q_desired, omega_desired, q,
               omega, speed_estimate, rotor_lead: float, dt: float, gains: AttitudeGains,
               use_attitude: bool = True) -> InnerCommand:
    """The loop between MPC ticks, as the simulator and the robot run it.

    From the MPC's command (thrust T_p [N], its vanes (4,) [rad] as the feedforward
    moment, the attitude target q_desired (4,) w-x-y-z world <- body and omega_desired
    (3,) [rad/s, body]) and the IMU's q (4,) and omega (3,): the motor speed command with
    the rotor-lag lead (`actuation.speed_lead`, time constant rotor_lead [s], static; 0:
    none) and the vane targets of `vane_angles`. The vanes' moment scales with the thrust
    the rotors make now, so with the lead on the allocation uses the rotor model's
    thrust rather than the commanded one. use_attitude=False (static) sends the MPC's
    vanes as they are."""
    speed_target = actuation.motor_command(params, thrust).motor_speeds[0]
    speed_cmd, estimate = actuation.speed_lead(params, speed_target, speed_estimate,
                                               rotor_lead, dt)
    thrust_now = (actuation.propeller_thrust(params, jnp.stack([estimate, estimate]))
                  if rotor_lead > 0 else thrust)
    if use_attitude:
        ff = actuation.thrust_wrench(params, thrust, vane_feedforward).moment
        target = vane_angles(params, thrust_now, q, omega, q_desired, omega_desired, gains,
                             feedforward=ff)
    else:
        target = vane_feedforward
    return InnerCommand(speed_cmd, target, estimate)


__all__ = ["AttitudeGains", "attitude_error", "moment", "vane_angles", "InnerCommand",
           "inner_loop"]
