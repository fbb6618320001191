"""Actuation model of DASH (paper, Sec. IV-A): motor speeds and vane angles -> body wrench.

    T_p   = [0, 0, c1 W1^2 + c2 W2^2]                         (eq. 1, propeller thrust)
    tau_p = [0, 0, c3 (W1^2 - W2^2)]                          (eq. 2, coaxial yaw moment)
    F_i   = 0.5 rho A c4 T_p alpha_i                          (eq. 3 with V_o^2 ~ T_p)
    tau_v = 0.5 rho A c4 T_p [[-l, 0, l, 0], [0, -l, 0, l], [h, h, h, h]] alpha
    T = T_p + sum_i F_i,   tau = tau_p + tau_v                (body frame)

The vane geometry is explicit (`vane_geometry`): vane i sits at radius h from the thrust
axis and depth l below the COM, and its force is tangential (perpendicular to its radius,
in the horizontal plane of the body). With those positions `sum_i r_i x F_i` is exactly
the paper's matrix, which reads `l` as the lever for roll/pitch and `h` as the lever for
yaw (the test `test_vane_moment_is_cross_product` shows it).

The paper enforces equal motor speeds (W1 = W2, so tau_p = 0); `allocate` does the same.

The controller's decision variables and the plant's actuator input are one vector,
u = [T_p, alpha_1..4] (`NU` = 5): propeller thrust [N] at equal motor speeds and the four
vane angles [rad]. `control_wrench` maps it to the body wrench the time stepper takes,
`control_bounds` gives its box and `idle_control` the cheapest command the motors can hold.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from dash_jax.params import DashParams

# [s] rotor speed time constant of the ESC and the 10-inch coaxial rotors. Brushless
# rotors of this size spin up with time constants of 20 to 50 ms under ESC speed control
# (larger props are slower); 30 ms is the middle of that range. Not measured on DASH:
# `sysid.fit_trajectory` identifies it from logged speed commands ("motor_time_constant").
MOTOR_TIME_CONSTANT = 0.03

NU = 5  # u = [T_p, alpha_1..4]

class Wrench(NamedTuple):
    force: jnp.ndarray  # (3,) [N], body frame
    moment: jnp.ndarray  # (3,) [N m], body frame, about the body origin (COM)


class MotorCommand(NamedTuple):
    """Equal motor speeds (2,) [rad/s] within their limits and their ESC pulses (2,) [us]."""

    motor_speeds: jnp.ndarray
    pwm: jnp.ndarray


class Allocation(NamedTuple):
    """Result of `allocate`; every field is an array so it vmaps.

    motor_speeds: (2,) [rad/s], equal; vane_angles: (4,) [rad]; pwm: (2,) [us];
    thrust: achieved propeller thrust T_p [N]; moment: achieved body moment (3,) [N m];
    thrust_saturated, vanes_saturated: bool scalars.
    """

    motor_speeds: jnp.ndarray
    vane_angles: jnp.ndarray
    pwm: jnp.ndarray
    thrust: jnp.ndarray
    moment: jnp.ndarray
    thrust_saturated: jnp.ndarray
    vanes_saturated: jnp.ndarray


def propeller_thrust(params: DashParams, motor_speeds):
    """Scalar T_p [N] of eq. (1). motor_speeds: (2,) [rad/s], (upper, lower)."""
    return params.c1 * motor_speeds[0] ** 2 + params.c2 * motor_speeds[1] ** 2


def coaxial_moment(params: DashParams, motor_speeds):
    """(3,) [N m] body-frame yaw moment of eq. (2)."""
    mz = params.c3 * (motor_speeds[0] ** 2 - motor_speeds[1] ** 2)
    return jnp.stack([jnp.zeros_like(mz), jnp.zeros_like(mz), mz])


def vane_moment_matrix(params: DashParams):
    """(3, 4) [m]: the paper's l/h matrix, tau_v = vane_gain * T_p * L @ alpha."""
    l, h = params.vane_arm_l, params.vane_arm_h
    z = jnp.zeros_like(jnp.asarray(l))
    return jnp.array([[-l, z, l, z], [z, -l, z, l], [h, h, h, h]])


def vane_geometry(params: DashParams):
    """Positions (4, 3) [m] and unit force directions (4, 3), body frame, of the vanes.

    Vane i is at radius h and depth l below the COM: 1 on -x, 2 on -y, 3 on +x, 4 on +y;
    a positive angle pushes it tangentially, counter-clockwise seen from above.
    """
    l, h = params.vane_arm_l, params.vane_arm_h
    one = jnp.ones_like(jnp.asarray(l))
    zero = 0.0 * one
    positions = jnp.array(
        [[-h, zero, -l], [zero, -h, -l], [h, zero, -l], [zero, h, -l]]
    )
    directions = jnp.array(
        [[zero, -one, zero], [one, zero, zero], [zero, one, zero], [-one, zero, zero]]
    )
    return positions, directions


def vane_forces(params: DashParams, thrust, vane_angles):
    """(4, 3) [N] body-frame force of each vane for propeller thrust T_p and angles (4,)."""
    _, directions = vane_geometry(params)
    magnitude = params.vane_gain * thrust * vane_angles
    return magnitude[:, None] * directions


def thrust_wrench(params: DashParams, thrust, vane_angles) -> Wrench:
    """Body wrench from propeller thrust T_p [N] (equal speeds) and vane angles (4,) [rad].

    This is the map the MPC differentiates: its decision variables are (T_p, alpha).
    """
    _, directions = vane_geometry(params)
    gain = params.vane_gain * thrust
    force = jnp.stack([0.0 * thrust, 0.0 * thrust, thrust]) + gain * (vane_angles @ directions)
    moment = gain * (vane_moment_matrix(params) @ vane_angles)
    return Wrench(force, moment)


def control_wrench(params: DashParams, u):
    """Body wrench (6,) [force (3) N, moment (3) N m, body frame] of u = [T_p, alpha (4)]:
    the input of `contact.step`."""
    w = thrust_wrench(params, u[0], u[1:])
    return jnp.concatenate([w.force, w.moment])


def control_bounds(params: DashParams, dtype=float):
    """(lower (5,), upper (5,)) of u = [T_p, alpha_1..4]: [T_min, T_max] and
    +-vane_angle_max."""
    a = params.vane_angle_max
    lower = jnp.stack([params.thrust_min, -a, -a, -a, -a]).astype(dtype)
    upper = jnp.stack([params.thrust_max, a, a, a, a]).astype(dtype)
    return lower, upper


def idle_control(params: DashParams, dtype=float):
    """u_idle = [T_min, 0, 0, 0, 0]: the cheapest command the motors can hold (the
    zero of the paper's injected effort |T - T_min|)."""
    return jnp.zeros(NU, dtype).at[0].set(params.thrust_min)


def body_wrench(params: DashParams, motor_speeds, vane_angles) -> Wrench:
    """Total body force T and moment tau (paper, Sec. IV-A) from motor speeds (2,) [rad/s]
    and vane angles (4,) [rad]."""
    thrust = propeller_thrust(params, motor_speeds)
    w = thrust_wrench(params, thrust, vane_angles)
    return Wrench(w.force, w.moment + coaxial_moment(params, motor_speeds))


def motor_speed_for_thrust(params: DashParams, thrust):
    """Equal speed W [rad/s] giving T_p = (c1 + c2) W^2; thrust clipped at zero."""
    return jnp.sqrt(jnp.maximum(thrust, 0.0) / params.thrust_coefficient)


def lag_factor(time_constant, dt):
    """a of one step dt [s] of a first-order lag x+ = x + a (target - x) with time
    constant [s] (exact for a constant target): 1 - exp(-dt / time_constant), 1 (instant)
    for a time constant of 0."""
    tau = jnp.asarray(time_constant)
    return jnp.where(tau > 0, -jnp.expm1(-dt / jnp.maximum(tau, 1e-12)), 1.0)


def speed_lead(params: DashParams, target, estimate, time_constant, dt):
    """Rotor-lag compensation of the inner loop: (speed command, new estimate) [rad/s].

    The rotors follow their speed command with a first-order lag; a loop that sends the
    target speed itself gets the MPC's thrust changes one time constant late (30 ms, a
    whole MPC tick). This one keeps an estimate of the rotor speed (the same first-order
    model with the loop's `time_constant` [s], stepped by dt [s]) and sends the command
    that brings the estimate to `target` in one step, clipped to the speeds of
    [T_min, T_max]: the rotors then reach the target as fast as their range allows.
    time_constant 0 sends the target (no lead)."""
    lo = motor_speed_for_thrust(params, params.thrust_min)
    hi = motor_speed_for_thrust(params, params.thrust_max)
    a = lag_factor(time_constant, dt)
    command = jnp.clip(estimate + (target - estimate) / a, lo, hi)
    return command, estimate + a * (command - estimate)


def esc_pwm(params: DashParams, motor_speeds):
    """Affine ESC map, speed [rad/s] -> PWM pulse [us], clipped to [pwm_min, pwm_max]."""
    pwm = params.esc_pwm_offset + params.esc_pwm_gain * motor_speeds
    return jnp.clip(pwm, params.pwm_min, params.pwm_max)


def esc_speed(params: DashParams, pwm):
    """Inverse of `esc_pwm` inside its limits: PWM [us] -> motor speed [rad/s]."""
    pwm = jnp.clip(pwm, params.pwm_min, params.pwm_max)
    return jnp.maximum(pwm - params.esc_pwm_offset, 0.0) / params.esc_pwm_gain


def motor_command(params: DashParams, thrust) -> MotorCommand:
    """Equal motor speeds for propeller thrust T_p [N], clipped to [T_min, T_max] (so the
    speeds stay within their limits), and their PWM pulses."""
    speed = motor_speed_for_thrust(params, jnp.clip(thrust, params.thrust_min,
                                                    params.thrust_max))
    speeds = jnp.stack([speed, speed])
    return MotorCommand(speeds, esc_pwm(params, speeds))


def allocate(params: DashParams, thrust, moment) -> Allocation:
    """Map a desired propeller thrust T_p [N] and body moment (3,) [N m] to commands.

    Motor speeds are equal (the paper's choice, so tau_p = 0) and clipped to the speed
    limits; the moment is made by the vanes with the minimum-norm angles
    alpha = pinv(L) tau / (vane_gain T_p). If an angle exceeds `vane_angle_max`, all angles
    are scaled down together, which keeps the moment's direction and reports saturation.
    """
    dtype = jnp.result_type(thrust, moment, float)
    thrust = jnp.asarray(thrust, dtype)
    moment = jnp.asarray(moment, dtype)
    motors = motor_command(params, thrust)
    t_achieved = propeller_thrust(params, motors.motor_speeds)
    L = vane_moment_matrix(params).astype(dtype)
    alpha = jnp.linalg.pinv(L) @ moment / (params.vane_gain * t_achieved)
    peak = jnp.max(jnp.abs(alpha))
    scale = jnp.minimum(1.0, params.vane_angle_max / jnp.maximum(peak, 1e-30))
    alpha = alpha * scale
    achieved = thrust_wrench(params, t_achieved, alpha).moment
    return Allocation(
        motor_speeds=motors.motor_speeds,
        vane_angles=alpha,
        pwm=motors.pwm,
        thrust=t_achieved,
        moment=achieved,
        thrust_saturated=(thrust < params.thrust_min) | (thrust > params.thrust_max),
        vanes_saturated=scale < 1.0,
    )
