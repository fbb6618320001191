"""The program that runs on the robot and its software-in-the-loop twin.

- `protocol`: the MAVLink messages, frames and actuator encoding both sides share;
- `sitl`: a plant emulator speaking PX4's and the motion capture's MAVLink over UDP;
- `config`: the deploy TOML file, validated;
- `runtime`: the deploy loop: MPC and attitude clocks, watchdogs, failsafe, logs.

Nothing here is imported by `dash_jax` itself: the deploy stack uses `mpc`, `sim` and
`scenarios`, never the other way round.
"""
