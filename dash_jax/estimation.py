"""Online estimates: the thrust gain, how much acceleration the robot's actuators really
produce against what the model predicts (offset-free MPC); and the flight controller's
attitude filter (`fuse_attitude`, a complementary filter of the attitude measurement and
the gyro), which the simulator runs for the attitude the robot's software reads.

The model maps a command u = [T_p, alpha_1..4] to a body wrench linear in T_p
(`actuation.control_wrench`), so a robot whose rotors give c times the modelled thrust
and whose mass is s times the modelled mass accelerates, in flight, exactly as the
model would under the wrench scaled by k = c / s: translation (F / m) and rotation (the
inertia scales with the mass) alike; gravity is unchanged. The Monte Carlo harness draws
both errors (`montecarlo.Distributions`: mass +-10 %, thrust coefficients +-10 %), and a
heavier robot failed the traverse three times as often as a lighter one (success in the
heaviest third of the trials 25 % against 75 % in the lightest,
`benchmarks/results/montecarlo_lcp_cold1_margin50_cpu.json`): a plan that expects 10 %
more acceleration than it gets sinks and falls short at every flight.

The estimate k is a scalar carried by the controller (`mpc.ControllerState`) and used by
its model (the plan, the delay prediction, the hover thrust of the cold starts and of
the fallback). Update, once per tick, from the one-tick prediction error of the linear
velocity: the last plan predicted v at this tick (its knot 1), the new measurement
predicts it again (`mpc.Controller.predict`); with the wrench scaled by k the model
predicts an increment k a_u dt, a_u = R f(u) / m the acceleration the command u gives
at k = 1, so the error is (k_true - k) a_u dt and

    k <- clip(k + rate * s . dv / (s . s + (S_FLOOR g dt)^2),  k_min, k_max),  s = a_u dt

(a normalised least-mean-squares step: one update moves k a fraction `rate` of the way
to the value that explains the error, less where the thrust is too small to tell, as in
ballistic flight at idle thrust). It runs only where the model's error is the gain's:
in flight (the foot at least `FLIGHT_CLEARANCE` above the terrain in the last plan's
knots 0 and 1 and in the new prediction: in stance the spring's and the contact's
errors dominate), with the thrust steady over the last two commands (the rotors' lag,
which the model does not have, makes a step look like a gain error), and on a regular
tick with usable inputs. A push in flight is horizontal and the thrust vertical near
upright, so it moves k little; the clip bounds what any disturbance can do.

Measured: the estimate is right (a fly run with a 10 % heavier robot settles at 0.909 =
1 / 1.1 within 2 s; in hopping it moves only while the thrust is up, and 2 cm/s of
velocity noise leaves it within about 5 % of the truth at rate 0.1), but the Monte
Carlo harness did not get better with it, so `mpc.MPCConfig.thrust_gain_rate` is 0 (off)
by default; the figures are in `mpc.MPCConfig`'s docstring.
"""

from __future__ import annotations

import jax.numpy as jnp

from dash_jax import actuation, dynamics, quat, state
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain, signed_distance

FLIGHT_CLEARANCE = 0.02  # [m] foot height above the terrain that counts as flight here
STEADY_THRUST = 0.1  # the two last commands' thrusts differ by at most this x weight
S_FLOOR = 0.2  # the sensitivity's floor, as a fraction of gravity (the step's scale)


def scaled_control(u, gain):
    """u = [T_p, alpha] with T_p multiplied by the gain: the command the model integrates
    (the wrench is linear in T_p, so this scales the whole wrench)."""
    return u.at[..., 0].multiply(gain)


def in_flight(params: DashParams, terrain: Terrain, x):
    """Is the foot of x at least `FLIGHT_CLEARANCE` above the terrain?"""
    foot = dynamics.foot_position(params, state.split(x)[0])
    return signed_distance(terrain, foot)[0] > FLIGHT_CLEARANCE


def command_acceleration(params: DashParams, x, u):
    """(3,) [m/s^2] world-frame linear acceleration the command u gives the robot at x
    at gain 1 (the actuator force over the total mass; gravity not included)."""
    force = actuation.control_wrench(params, u)[:3]
    R = quat.to_matrix(quat.normalize(state.quaternion(x)))
    return R @ force / params.total_mass


def update_thrust_gain(params: DashParams, terrain: Terrain, gain, x_planned, x_start,
                       x_now, sent, dt, rate, limits, ok):
    """The new thrust gain (scalar; see the module docstring).

    x_start, x_planned: the last plan's knots 0 and 1 (x_planned is its prediction for
    now); x_now: the new prediction for the same time; sent (2, 5): the last two
    commands, newest first (the one that acted over the tick and the one before); dt
    [s]: the tick; rate: the step's fraction (0: no update); limits: (k_min, k_max);
    ok: the caller's gate (usable inputs, regular tick, a fresh plan)."""
    weight = params.total_mass * params.gravity
    steady = jnp.abs(sent[0, 0] - sent[1, 0]) <= STEADY_THRUST * weight
    flight = (in_flight(params, terrain, x_start) & in_flight(params, terrain, x_planned)
              & in_flight(params, terrain, x_now))
    s = command_acceleration(params, x_start, 0.5 * (sent[0] + sent[1])) * dt
    dv = state.velocity(x_now) - state.velocity(x_planned)
    floor = (S_FLOOR * params.gravity * dt) ** 2
    step = rate * jnp.dot(s, dv) / (jnp.dot(s, s) + floor)
    use = ok & steady & flight & jnp.isfinite(step)
    new = jnp.clip(gain + jnp.where(use, step, 0.0), limits[0], limits[1])
    return jnp.where(jnp.isfinite(new), new, gain)


def fuse_attitude(prior, q_measured, omega_measured, dt: float, time_constant: float):
    """One step of a complementary attitude filter, the flight controller's estimator
    that the attitude loop reads (PX4's, on the robot; `sim` models it). Returns
    (q, q_next): the estimate now, the prior moved towards the measured attitude
    q_measured (4,) by the fraction k = dt / (time_constant + dt) of their rotation
    vector (`quat.difference`), and its prediction one step dt [s] on with the gyro's
    body rate omega_measured (3,) [rad/s] (`quat.integrate`), the next step's prior.

    A low-pass of the attitude measurement and a high-pass of the integrated gyro in
    one: with white measurement noise sigma_a and gyro noise sigma_g (per sample), the
    error's variance is about ((sigma_g dt)^2 + k^2 sigma_a^2) / (2 k). The harness's
    largest noise (0.5 degree, 0.02 rad/s at 5 ms steps) is best at time_constant 0.43 s,
    0.05 degree; 0.2 s gives 0.06 degree and follows a gyro bias (which the simulated
    gyro does not have) twice as fast. time_constant 0 (static): the measurement as it
    is, no filter. A non-finite measurement keeps the prior, a non-finite rate the
    estimate (the prediction holds still)."""
    prior = quat.normalize(prior)
    if time_constant <= 0:
        q = quat.normalize(q_measured)
    else:
        k = dt / (time_constant + dt)
        q = quat.normalize(quat.retract(prior, k * quat.difference(q_measured, prior)))
    q = jnp.where(jnp.all(jnp.isfinite(q)), q, prior)
    q_next = quat.integrate(q, omega_measured, dt)
    return q, jnp.where(jnp.all(jnp.isfinite(q_next)), q_next, q)


def blend_prediction(params: DashParams, terrain: Terrain, x_measured, x_model, weights,
                     ok):
    """A predict-correct filter of the state (a fixed-gain observer): x_measured moved
    towards x_model, the last plan's prediction for the same time, by `weights` (14,)
    on the tangent difference (`state.difference`; 0 keeps the measurement, 1 the
    model), where `ok` and both states are in flight (`in_flight`). In stance the
    contact and spring errors of the model are larger than the sensors' noise, so the
    measurement is kept."""
    flight = in_flight(params, terrain, x_measured) & in_flight(params, terrain, x_model)
    w = jnp.where(ok & flight, jnp.asarray(weights, x_measured.dtype), 0.0)
    blended = state.retract(x_measured, w * state.difference(x_model, x_measured))
    return jnp.where(jnp.all(jnp.isfinite(blended)), blended, x_measured)


__all__ = ["update_thrust_gain", "fuse_attitude", "blend_prediction", "scaled_control", "in_flight",
           "command_acceleration", "FLIGHT_CLEARANCE", "STEADY_THRUST", "S_FLOOR"]
