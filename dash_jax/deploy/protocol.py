"""What the deploy loop and its SITL twin say to each other over MAVLink (pymavlink).

The robot (paper, Sec. III): an onboard computer runs the MPC and the attitude loop; a
PX4 flight controller drives the two ESCs and the four vane servos; the attitude and
body rate come from PX4's estimator (IMU), the position and velocity from motion capture.

Links (UDP, MAVLink 2, `pymavlink.mavutil` connection strings):
- PX4 <-> onboard computer (`PX4_URL`): PX4 sends HEARTBEAT (1 Hz), ATTITUDE_QUATERNION
  (#31, the estimator's attitude and body rate, at the rate the deploy loop asks with
  MAV_CMD_SET_MESSAGE_INTERVAL), HIGHRES_IMU (#105), COMMAND_ACK and, when a leg
  sensor is fitted, NAMED_VALUE_FLOAT "LEG" (compression [m]). The onboard computer sends
  HEARTBEAT, COMMAND_LONG (MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_DO_SET_MODE to OFFBOARD,
  MAV_CMD_COMPONENT_ARM_DISARM) and the actuator stream SET_ACTUATOR_CONTROL_TARGET
  (#139) at the attitude-loop rate, which is also offboard mode's proof of life.
- motion capture -> onboard computer (`MOCAP_URL`): ODOMETRY (#331), position and
  velocity in the local NED frame (a mocap bridge, e.g. VRPN to MAVLink, differentiates
  the positions; its pose fields are sent but the attitude used is PX4's).

Assumed PX4: v1.13 (the last release whose offboard mode takes SET_ACTUATOR_CONTROL_TARGET
over MAVLink; v1.14 moved direct actuator setpoints to ROS 2 only), an airframe whose
mixer passes actuator-control group 3 through: channel 0, 1 -> the two ESCs, 2..5 -> the
vane servos 1..4 (`ACTUATOR_GROUP`, `CHANNELS`). Each value is in [-1, 1]: an ESC's
pulse is 1500 + 500 u [us] (PWM_MAIN_MIN 1000, PWM_MAIN_MAX 2000), a vane's angle
u * vane_angle_max [rad]. README, "Deploying on DASH", lists the parameters.

Frames: the library's world frame is x forward, y left, z up and its body frame x, y
through the vanes, z along the thrust axis (FLU); MAVLink's are NED and FRD. Both pairs
differ by a half turn about x, F = diag(1, -1, -1), so a vector maps as F v and a
quaternion (w, x, y, z) world <- body as (w, x, -y, -z) (F R F). The conversions are their
own inverses.
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

PX4_URL = "127.0.0.1:14540"  # PX4's offboard API port
MOCAP_URL = "127.0.0.1:14570"
PX4_SYSTEM, PX4_COMPONENT = 1, mavlink.MAV_COMP_ID_AUTOPILOT1
ONBOARD_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER
MOCAP_COMPONENT = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
LEG_SENSOR_NAME = "LEG"

ACTUATOR_GROUP = 3  # PX4 v1.13: actuator-control group 3 is the offboard group
CHANNELS = 8  # SET_ACTUATOR_CONTROL_TARGET.controls
MOTOR_CHANNELS, VANE_CHANNELS = slice(0, 2), slice(2, 6)
PWM_CENTER, PWM_SPAN = 1500.0, 500.0  # [us] u = (pwm - center) / span

# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h)
PX4_MAIN_MODE = {"MANUAL": 1, "AUTO": 4, "OFFBOARD": 6}
PX4_AUTO_SUB_MODE = {"LAND": 6}
OFFBOARD_MIN_RATE = 2.0  # [Hz] setpoint stream PX4 needs in offboard mode
OFFBOARD_PROOF_S = 1.0  # [s] of stream before PX4 accepts offboard
_F = np.array([1.0, -1.0, -1.0])


def px4_custom_mode(main: str, sub: str | None = None) -> int:
    """PX4's custom_mode word of a main mode (and AUTO sub mode) name."""
    sub_mode = 0 if sub is None else PX4_AUTO_SUB_MODE[sub]
    return PX4_MAIN_MODE[main] << 16 | sub_mode << 24


def px4_mode_name(custom_mode: int) -> str:
    """Inverse of `px4_custom_mode`: "OFFBOARD", "AUTO.LAND", ... ("UNKNOWN(n)")."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for name, value in PX4_MAIN_MODE.items():
        if value == main:
            for sub_name, sub_value in PX4_AUTO_SUB_MODE.items():
                if name == "AUTO" and sub == sub_value:
                    return f"AUTO.{sub_name}"
            return name
    return f"UNKNOWN({custom_mode})"


def is_armed(base_mode: int) -> bool:
    return bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


# ---- frames ----------------------------------------------------------------------------
def vector_to_mavlink(v):
    """(..., 3) world (x fwd, y left, z up) or body FLU -> NED or FRD; its own inverse."""
    return np.asarray(v, float) * _F


vector_from_mavlink = vector_to_mavlink


def quaternion_to_mavlink(q):
    """(4,) w-x-y-z world <- body (FLU) -> NED <- FRD (MAVLink's q1..q4); its own inverse."""
    q = np.asarray(q, float)
    return np.array([q[0], q[1], -q[2], -q[3]])


quaternion_from_mavlink = quaternion_to_mavlink


# ---- actuators -------------------------------------------------------------------------
def encode_actuators(pwm, vane_angles, vane_angle_max: float) -> np.ndarray:
    """SET_ACTUATOR_CONTROL_TARGET.controls (8,) from ESC pulses pwm (2,) [us] and vane
    angles (4,) [rad], each clipped to [-1, 1]. A non-finite input raises ValueError: the
    caller must have replaced it (the deploy loop's watchdog) before anything is sent."""
    pwm, vanes = np.asarray(pwm, float), np.asarray(vane_angles, float)
    if pwm.shape != (2,) or vanes.shape != (4,):
        raise ValueError(f"pwm must be (2,) and vane_angles (4,), got {pwm.shape}, "
                         f"{vanes.shape}")
    if not (np.all(np.isfinite(pwm)) and np.all(np.isfinite(vanes))):
        raise ValueError(f"non-finite actuator command: pwm {pwm}, vanes {vanes}")
    u = np.zeros(CHANNELS)
    u[MOTOR_CHANNELS] = (pwm - PWM_CENTER) / PWM_SPAN
    u[VANE_CHANNELS] = vanes / vane_angle_max
    return np.clip(u, -1.0, 1.0)


def decode_actuators(controls, vane_angle_max: float):
    """(pwm (2,) [us], vane angles (4,) [rad]) of controls (8,): `encode_actuators`'s
    inverse inside the range."""
    u = np.asarray(controls, float)
    return PWM_CENTER + PWM_SPAN * u[MOTOR_CHANNELS], vane_angle_max * u[VANE_CHANNELS]


def disarmed_actuators() -> np.ndarray:
    """controls (8,) of stopped motors (1000 us) and centred vanes."""
    return encode_actuators([PWM_CENTER - PWM_SPAN] * 2, np.zeros(4), 1.0)


__all__ = ["PX4_URL", "MOCAP_URL", "PX4_SYSTEM", "PX4_COMPONENT", "ONBOARD_COMPONENT",
           "MOCAP_COMPONENT", "LEG_SENSOR_NAME", "ACTUATOR_GROUP", "CHANNELS",
           "MOTOR_CHANNELS", "VANE_CHANNELS", "PWM_CENTER", "PWM_SPAN", "PX4_MAIN_MODE",
           "PX4_AUTO_SUB_MODE", "OFFBOARD_MIN_RATE", "OFFBOARD_PROOF_S", "px4_custom_mode",
           "px4_mode_name", "is_armed", "vector_to_mavlink", "vector_from_mavlink",
           "quaternion_to_mavlink", "quaternion_from_mavlink", "encode_actuators",
           "decode_actuators", "disarmed_actuators", "mavlink"]
