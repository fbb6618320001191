"""Contact-implicit MPC of DASH (paper, Sec. V-B and V-C).

At every control tick the MPC solves, by box-constrained iLQR/FDDP (`ilqr.solve_box`),

    min_U  sum_{k=0}^{N} ||x_k (-) x_ref,k||^2_Q + Q_E (E(x_k) - E_ref)^2
           + sum_{k=0}^{N-1} ||u_k - u_idle||^2_R
    s.t.   x_0 = measured state,  x_{k+1} = LCP(x_k, wrench(u_k))      (contact.step)
           u_min <= u_k <= u_max
           ||p_frame(x_k) - c_j|| >= alpha_j   for every active obstacle j and frame

and executes the first control. There is no mode logic: the contact schedule is whatever
the LCP dynamics produce along the optimised trajectory; hopping or flying emerges from
the costs, the references and the keep-out constraints.

Choices the paper leaves open, made here:
- Decision variables u = [T_p, alpha_1..4]: total propeller thrust [N] (equal motor
  speeds, tau_p = 0 as in the paper's identification) and the four vane angles [rad],
  mapped to the body wrench by `actuation.control_wrench`; the model step is
  `contact.actuated_step`, the same physics as the simulated plant. Bounds [T_min, T_max]
  and +-vane_angle_max (`actuation.control_bounds`).
- Control regularisation is about u_idle = [T_min, 0, 0, 0, 0], the cheapest command the
  motors can hold, so R penalises the *injected* thrust (the paper's effort measure).
- The tracking error lives in the 14-dim tangent space (`state.difference`).
- Keep-out frames: the body origin (COM) and the foot. Each obstacle is a sphere
  (centre, radius alpha); unused slots are switched off, so their number is static.
- Receding horizon: the previous controls shifted by one knot warm start the next solve,
  and so do the augmented-Lagrangian multipliers, which makes the dual update run across
  control ticks. The shifted controls are rolled out from the measured state (single
  shooting: the first iterate has no defects); the previous *state* trajectory is not
  passed to FDDP as `X_init`: tried (shifted, started at the measured state, with 2
  iterations per tick), it crashed 50 of 50 hop and 47 of 50 fly Monte Carlo trials
  that the single-shooting start passes or survives (`montecarlo_baseline.py`, LCP
  plant, seeds 0 to 49), and in the ideal loop it hopped less.
- Several starts (`MPCConfig.cold_starts`): besides the warm start, constant
  hover-thrust and minimum-thrust guesses are solved side by side (vmap), one of them
  per tick in turn (`MPCConfig.cold_starts_per_tick`), and the cheaper feasible plan is
  executed. The contact problem has local minima: a warm
  plan that lands keeps landing while a plan that stays in flight and pitches back can
  cost a third as much, and a plan that hovers keeps hovering where landing and hopping
  cost less; a fresh start can find the other. This is the "several warm starts, cheaper plan kept"
  lever of the robustness issue, with the cost as the only judge (no mode logic).
- Delay compensation: the state a tick receives is `t - state_time` old, and the
  command it computes acts only `MPCConfig.actuation_latency` (an estimate) after the
  tick. The commands that act in between are known (the last two sent, kept in
  `ControllerState.sent`): `predict` rolls the model forward over that window with
  them, and the plan starts from the predicted state at t + latency, with the reference
  taken at that time too. Without it the plan starts from where the robot was and its
  first control acts where the robot is no longer. In the ideal loop (no latency, a
  current state) the window is empty and the prediction changes nothing.
- The task (weights, reference, obstacles, terrain, parameters) is `task.Task`.
- References are piecewise-linear position paths (`task.Reference`): position hold is one
  waypoint, a velocity command two; the reference velocity is the path's slope and the
  orientation is upright with the reference yaw. The reference is moved to within
  `MPCConfig.max_reference_distance` of the robot, and the energy target to within the
  energy of lifting the robot that far (a reference governor); the controller says so.
- Safety: a non-finite, non-unit-quaternion or stale state, non-finite task data (the
  reference, an obstacle, the weights, terrain or parameters) or a failed solve never
  produce a NaN: the controller returns the previous plan shifted by one knot (while one
  is left) or an upright gentle-descent command, and reports the reason in
  `ControlInfo.status`.

- Estimation (`estimation`; both off by default, measured in `MPCConfig`): a thrust
  gain learnt from the last plan's one-tick prediction error in flight (`estimate`),
  and a predict-correct blend of the predicted state with the last plan's prediction in
  flight (`filter`).

`Controller.step` runs eight stages, each a method: `check_inputs`, `predict`,
`estimate`, `filter`, `govern_reference`, `solve`, `choose_plan` (solution or fallback)
and `status`.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, contact, dynamics, estimation, ilqr, quat, state
from dash_jax import task as task_lib
from dash_jax.params import DashParams
from dash_jax.task import Task
from dash_jax.terrain import signed_distance

CONTACT_DISTANCE = 2e-3  # [m] a plan's foot this close to the terrain counts as in contact


class ControlStatus(enum.IntEnum):
    OK = 0
    REFERENCE_LIMITED = 1  # the reference was moved closer to the robot (governor)
    INFEASIBLE = 2  # the plan violates a keep-out constraint by more than the tolerance
    SOLVER_FAILED = 3  # non-finite or failed solve: fallback command
    BAD_STATE = 4  # NaN/inf state or non-unit quaternion: fallback command
    STALE_STATE = 5  # the state is older than max_state_age: fallback command
    BAD_REFERENCE = 6  # non-finite reference: fallback command
    BAD_OBSTACLES = 7  # non-finite obstacle data: fallback command
    BAD_TASK = 8  # non-finite weights, terrain or parameters: fallback command

    @classmethod
    def uses_fallback(cls, status) -> bool:
        return int(status) >= cls.SOLVER_FAILED


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Static settings (changing one recompiles).

    horizon N and dt [s] (paper: 20 x 0.03 s; 30 knots were tried for the flight after
    a hard push and not kept: default distributions, same seeds, successes / crashes hop
    seeds 0 to 399 362 / 7 against 348 / 5, p = 0.098, traverse seeds 0 to 249 178 / 9
    against 195 / 12, p = 0.05, at 1.5 times the knots;
    `benchmarks/results/montecarlo_factors_lcp_s33h30_{hop400,traverse250}_gpu.json`,
    one NVIDIA H100, `--mpc horizon=30`, against `..._s32rot_{hop1000,traverse700}_gpu.json`,
    one H200); iterations: iLQR iterations per tick (2:
    the Monte Carlo harness, 24 seeds of each scenario under the default distributions,
    found 2 as robust as 6, at a third of the tick:
    `benchmarks/results/montecarlo_lcp_it{2,6}_cpu.json`; 1 iteration, today's other
    defaults, hop seeds 0 to 95: 83 / 1 successes / crashes against 90 / 1, 11 trials
    succeeding with 2 alone and 4 with 1 alone, p = 0.12,
    `benchmarks/results/montecarlo_factors_lcp_s30it1_hop96_cpu.json`, made by `python
    benchmarks/montecarlo_factors.py --trials 96 --scenarios hop --arms all --mpc
    iterations=1`, against `..._s29att1000_hop96_cpu.json`; its tick took 0.59 times as
    long, 100 replayed hop states interleaved in one process, a script not committed;
    again with session 32's defaults, one NVIDIA H100, same seeds as the default's H200
    runs: hop seeds 0 to 699 618 / 17 against 604 / 12 (p = 0.22), but traverse seeds
    0 to 499 335 / 44 against 390 / 22 (99 seeds pass with 2 alone, 44 with 1 alone,
    p = 5e-6; crashes p = 0.001):
    `benchmarks/results/montecarlo_factors_lcp_s34it1_{hop700,traverse500}_gpu.json`
    against `..._s32rot_{hop1000,traverse700}_gpu.json`; the traverse needs the second
    iteration. Three iterations (1.5 times the iterations), traverse seeds 0 to 539:
    423 / 14 against 426 / 22 (success p = 0.85, crashes p = 0.18; seeds 0 to 299 gave
    7 against 14 crashes, 300 to 539 7 against 8), not adopted:
    `..._s34it3_traverse300_gpu.json`, `..._s34it3b_traverse240_gpu.json`);
    tolerance: the solve
    stops early once the expected cost decrease of a full step is below this (absolute,
    cost units); line_search: step lengths tried; contact: the model's time stepper (its
    rho is the gradient relaxation of Sec. V-C); al_penalty: keep-out penalty;
    keep_out_margin [m]: the plan keeps this much farther from every obstacle than its
    radius alpha, because the augmented Lagrangian enforces the constraint only
    approximately within a tick, the plant runs between the knots and the real loop
    tracks the plan with an error. 0.08 by default: against 0.05, traverse, 150 trials
    of the default distributions with the attitude filter, one NVIDIA H100, successes /
    crashes 67 / 17 against 53 / 25, keep-out violations 10 against 20 (seed by seed
    successes 31 / 17, p = 0.06; violations 6 / 16, p = 0.05), and with the capture
    term (`task.Weights` cap 3000, 10000) violations 10 against 27 and 14 against 33
    (p = 0.002, 0.001) (`benchmarks/results/montecarlo_factors_lcp_af_caps_kom08_trav_gpu_gpu.json`
    against `montecarlo_factors_lcp_af_caps_trav_gpu_gpu.json`, made by `python
    benchmarks/montecarlo_factors.py --trials 150 --scenarios traverse --arms all
    --knobs default cap=3000 cap=10000 --batch 450 --mpc keep_out_margin=0.08`); the
    ideal-loop traverse passes every check with it (8 hops before the strip, 10 after,
    0.855 s of flight over it, the body 0.063 m clear of the keep-out against 0.034;
    `benchmarks/results/scenarios_lcp_keep_out_margin0.08_cpu.json`, made by `python
    benchmarks/scenarios.py --only traverse --mpc keep_out_margin=0.08` before the
    change);
    violation_tolerance [m]: violation of the true radius by the plan reported as
    INFEASIBLE; max_reference_distance [m]: the reference governor; max_state_age [s];
    fallback_descent [m/s^2]: downward acceleration of the fallback command;
    mu_init: the solver's initial Levenberg-Marquardt regularisation;
    compensate_delay: predict the measured state forward to when the command acts
    (`Controller.predict`); actuation_latency [s]: the controller's estimate of the time
    from its tick to the command acting (compute, link, ESC): 0 for the ideal loop, where
    commands act at once (the prediction then covers the state's age only); the Monte
    Carlo harness sets the middle of the latencies it draws (`montecarlo.harness_controller`),
    the deploy configuration the robot's measured latency;
    cold_starts: thrusts, as multiples of the model's weight, of constant-thrust,
    zero-vane guesses solved side by side with the warm start (`Controller.solve`;
    empty: the warm start alone). Default (1.0, 0.0), a hover-thrust and a
    minimum-thrust start, with cold_start_clearance 0.08 (since session 31): one NVIDIA
    H100 or H200, default distributions, same seeds, successes / crashes against the
    hover start alone: traverse with the reference ramp (`scenarios.TRAVERSE_ACCEL`
    0.4) seeds 0 to 999 789 / 31 against 784 / 40 (ramp alone) and 699 / 31 (neither;
    p = 1e-8 on successes, crashes 23 / 23 seed by seed), keep-out violations 34
    against 43 and 40; hop seeds 0 to 499 429 / 9 against 428 / 13; fly seeds 0 to 299
    288 / 0 against 288 / 0, seed by seed the same
    (`benchmarks/results/montecarlo_factors_lcp_s31{acc04csc_traverse1000,
    acc04_traverse1000,csc_hop500,csc_fly300}_gpu.json` against
    `montecarlo_factors_lcp_s31def_{traverse,hop,fly}1000_gpu.json`, made by `python
    benchmarks/montecarlo_factors.py --trials N --batch N --scenarios S --arms all
    --save-reports --mpc "cold_starts=(1.0,0.0)" cold_start_clearance=0.08
    [--traverse-accel 0.4]`; the csc hop and fly arms on an H200, the rest on an H100);
    hop seeds 0 to 95 on this 2-core CPU 91 / 1 against 90 / 1
    (`montecarlo_factors_lcp_s31csc_hop96_cpu.json`). The third start makes the tick
    1.44 times as long on hop and 1.42 on traverse (medians 15.8 against 11.0 ms and
    18.0 against 12.7 ms, interleaved in one process on this 2-core CPU; traverse's
    ratio includes the ramp reference, which the base ran without;
    `benchmarks/results/tick_compare_starts_cpu.json`, `python
    benchmarks/tick_compare.py --base 37f7656 --tag _starts`): the vmapped solve's
    cost grows with its width. History: one hover-thrust start: the Monte Carlo
    harness (24 seeds per scenario, default distributions, same seeds) counted
    successes / crashes hop 4 / 4, traverse 10 / 10, fly 12 / 0 against 2 / 5, 9 / 14,
    12 / 0 for the warm start alone (`benchmarks/results/montecarlo_lcp_cold1_margin50_cpu.json`
    against `montecarlo_lcp_default_cpu.json`; with no margin, `montecarlo_lcp_cold1_cpu.json`:
    5 / 1, 9 / 7, 14 / 0, but the ideal-loop hop hovered); seeds 24 to 47 gave hop 8 / 2
    against 6 / 7 and traverse 7 / 13 against 7 / 11 (`*_from24_cpu.json`): over 48 seeds
    hop crashes halve (12 -> 6), traverse is unchanged within what they can tell (25 ->
    23). Adding a minimum-thrust start as well (1.0, 0.0) gave traverse 7 successes and
    8 crashes, with 13 keep-out violations (its landing plans reach into the strip), so
    it is not the default. Again with today's other defaults (cold_start_margin 150,
    vane margin 0.8), same seeds: it ends the hover trap of a robot stronger than its
    model (`montecarlo.factor_arms` "model", hop, 12 seeds: 12 successes against 10, the
    two that hovered the whole run hop; `montecarlo_seeds_hop_model_cs10_00_cpu.json`),
    on the default distributions hop seeds 0 to 23 give 13 / 2 against 12 / 4
    (successes / crashes), but traverse 5 / 7 against 7 / 5, keep-out violations 11
    against 6 (`montecarlo_seeds_{hop,traverse}_cs10_00_cpu.json`): still not the
    default. With the velocity filter and the capture term (2-core CPU, default
    distributions): hop seeds 0 to 47 42 / 2 against 44 / 0; the 26 seeds that failed
    hop on one H100 (`montecarlo_factors_lcp_s26sf05k_hop_gpu.json`) 12 / 1 against
    9 / 2, seed 142's whole-run hover ended but the robots that fly about 2 s after a
    hard push still did
    (`benchmarks/results/montecarlo_factors_lcp_s27cs10_00_{hop48,hopfail}_cpu.json`
    against `montecarlo_factors_lcp_s26sf05_hop48_cpu.json` and
    `montecarlo_factors_lcp_s27gap_hopfail_cpu.json`): not the default. The tick costs
    more (`benchmarks/results/mpc_step_cpu.json`);
    cold_start_margin [cost units]: a cold start's plan replaces the warm start's only
    where it costs at least this much less (`Controller.best_start`): hysteresis for plan
    continuity, in the units of the task's cost (`task.Weights`). Without it the
    ideal-loop hop hovered: at its fifth tick, before the first hop, the hover plan cost
    13.8 less than the hop plan (198 against 212), and it stayed hovering; that was the
    largest saving the hover start offered over 200 ticks of that hop, while at the
    traverse runaway (`Controller.solve`) a better start saved about 3000 (same state,
    same weights: 5760 against 2806 with 2 iterations). Relative margins (10 %,
    20 %) were tried and judged by the Monte Carlo harness: they undid the gain. 150
    by default, with the vane margin (see vane_margin: at 50 the margined plans took
    the hover start's flight on the traverse's approach and kept it);
    cold_start_clearance [m]: how much of the keep-out margin a cold start's plan must
    keep to replace the warm start's: its violation is measured against the true radius
    plus this, the warm start's against the true radius (`Controller.best_start`). 0.08
    by default (the whole keep-out margin; see cold_starts). Why it exists: a replay
    of a traverse trial with the minimum-thrust start (seed 8, `cold_starts=(1.0,
    0.0)`) took that start's plan 5 times where it entered the margined radius by
    0.084 to 0.100 m, within 0.02 m of the true one (2 iterations do not enforce the
    margin; 3 times the warm plan kept 0.064 m or more), and the robot entered the
    keep-out 0.18 s after one such switch
    (`benchmarks/results/start_costs_traverse8_choose_cpu.json`, `python
    benchmarks/start_costs.py --scenario traverse --seed 8 --choose`). Traverse seeds 0
    to 47 on this 2-core CPU, successes / crashes / trials with a keep-out violation:
    that start alone 23 / 0 / 12 against 33 / 0 / 2 for the then default (the hover
    start alone; seed by seed p = 0.013), with a clearance of 0.08 32 / 0 / 1
    (`benchmarks/results/montecarlo_factors_lcp_s28{cs10_00,csc}_traverse48_cpu.json`
    against `montecarlo_factors_lcp_s26sf05_traverse48_cpu.json`, variant 1);
    cold_starts_per_tick: how many of the cold starts each tick solves beside the warm
    start, in turn (`Controller.start_thrusts`; 0, or at least their number: all of them
    every tick, so the default serves `cold_starts=()` and a single start alike). The
    vmapped solve costs about in proportion to its width on a CPU, so 1 of the 2 default
    starts (width 2, not 3) makes the tick 0.76 times as long on hop and 0.68 on
    traverse (medians interleaved in one process on this 2-core CPU, 60 model-following
    ticks x 6 rounds; `benchmarks/results/tick_compare_rotation_cpu.json`, made by
    `python benchmarks/tick_compare.py --mpc cold_starts_per_tick=1 --tag _rotation` at
    85921e8, when 0 was the default; now `--base 85921e8` alone compares the same),
    while each start still comes every other tick. The turn is counted by the
    controller state (`ControllerState.turn`), not taken from the tick's time, so ticks
    that overrun (on the robot, t is clock time) still alternate the starts; in the
    harness's loop, ticks at i dt from 0, both give the same starts (session 33). 1 by
    default since session 32, judged by the Monte Carlo harness, default distributions,
    same seeds, successes / crashes with it against every start every tick: hop seeds 0
    to 999 867 / 19 against 864 / 19 (47 trials succeed with it alone, 44 without it
    alone, p = 0.83; both on one NVIDIA H200), traverse seeds 0 to 699 547 / 27 against
    552 / 21 (63 / 68, p = 0.73; crashes 20 / 14 seed by seed, p = 0.39; keep-out
    violations 18 against 24; it on an H200, the baseline on an H100)
    (`benchmarks/results/montecarlo_factors_lcp_s32rot_{hop1000,traverse700}_gpu.json`
    against `montecarlo_factors_lcp_s31csc_hop500_gpu.json`,
    `montecarlo_factors_lcp_s32def5xx_hop500_gpu.json` (seeds 500 to 999) and
    `montecarlo_factors_lcp_s31acc04csc_traverse1000_gpu.json`, made by `python
    benchmarks/montecarlo_factors.py --trials N --batch N --scenarios S --arms all
    --save-reports --mpc cold_starts_per_tick=1` before the change; every start every
    tick is now `--mpc cold_starts_per_tick=0`); on this 2-core CPU hop seeds 0 to 95 87
    / 1 against 91 / 1 (p = 0.22), traverse seeds 0 to 47 34 / 1 against 36 / 2
    (`montecarlo_factors_lcp_s32{rot,def}_traverse48_cpu.json`,
    `montecarlo_factors_lcp_s32rot_hop96_cpu.json` against
    `montecarlo_factors_lcp_s31csc_hop96_cpu.json`). No difference either way that these
    samples can tell; every ideal-loop scenario passes its checks with it
    (`benchmarks/results/scenarios_lcp_cold_starts_per_tick1_cpu.json`, traverse 8 hops
    before the strip, 10 after, 0.745 s over it; hop effort 15.1 % of hovering). A
    throwaway patch of the same idea with the controller of session 19 (24 seeds per
    scenario, `montecarlo_lcp_cold_start_turns_cpu.json`) was not kept then;
    thrust_gain_rate: the step of the online thrust gain estimate (`estimation`; 0: off,
    the model's thrust as identified), thrust_gain_limits (k_min, k_max) its range.
    Off by default: the estimate is right (a fly run with a 10 % heavier robot settles at
    0.909 = 1 / 1.1 within 2 s, `tests/test_estimation.py` checks convergence), but the
    Monte Carlo harness (24 seeds, default distributions) did not get better with it:
    rate 0.1 hop 5 / 8, traverse 9 / 12, fly 12 / 0 (successes / crashes) against 3 / 4
    (`montecarlo_lcp_return_time0.0_cpu.json`, hop's re-centring check), 10 / 10, 12 / 0
    off; rate 0.03 traverse 7 / 10
    (`benchmarks/results/montecarlo_lcp_thrust_gain_rate{0.1,0.03}_cpu.json`). The
    feedback already absorbs a steady thrust error (fly with the 10 % heavier robot:
    velocity RMS 0.015 m/s with and without it); it is there for a robot whose thrust
    drifts (a battery's sag), to be judged on it. Nor does it stop the hovering of a
    robot stronger than its model: on hop's model-error arm (`montecarlo.factor_arms`
    "model", 12 seeds) two trials hover the whole run with it (seeds 2, 3) as without it
    (2, 11; T/W 1.10 and 1.17 of the model's;
    `benchmarks/results/montecarlo_seeds_hop_model_tg01_cpu.json`). Again with the
    state filter and the capture term, where traverse's crashes were the robots weaker
    than their model: rate 0.1, seeds 0 to 255 of the default distributions, one NVIDIA
    H100, successes / crashes traverse 161 / 25 against 170 / 16 (crashes 20 with it
    alone, 11 without it alone, p = 0.15; keep-out violations 20 against 7), hop
    236 / 10 against 230 / 3 (p = 0.09)
    (`benchmarks/results/montecarlo_factors_lcp_s26tg01_{traverse,hop}_gpu.json`, made by
    `python benchmarks/montecarlo_factors.py --trials 256 --scenarios traverse --arms
    all --batch 256 --save-reports --mpc thrust_gain_rate=0.1`, against the arm
    `cap=10000` of `montecarlo_factors_lcp_s26sf05k_{traverse,hop}_gpu.json`): more
    crashes, not fewer;
    return_time [s], return_speed [m/s]: the horizontal reference velocity gains the
    robot's offset from the reference's first knot over return_time, at most
    return_speed (0: off), so the plan that heads back to a hold point at that speed
    pays no velocity cost (`govern_reference`). Off by default: hopping in place, 24
    seeds, the robot was back within 0.1 m 3 s after the push in 5, 5 and 4 trials of
    24 with return_time off, 1 s and 2 s (successes / crashes 3 / 4, 5 / 5, 4 / 5;
    `benchmarks/results/montecarlo_lcp_return_time{0.0,1.0,2.0}_cpu.json`). Again
    with today's defaults: in the ideal loop a 0.5 m/s push (hop, 3 s) left 0.072 m of
    error from 3 s after it with return_time off, 0.085 at 1 s and 0.053 at 0.5 s (both
    overshoot: the velocity changes only at touchdowns, about a hop late), 0.017 at 2 s
    (a throwaway run); in the real loop, hop seeds 0 to 23 of the default distributions,
    2 s gave successes / crashes 8 / 0 against 12 / 4, re-centring failing in 16 trials
    against 12 (`benchmarks/results/montecarlo_seeds_hop_rt2_cpu.json`): the delays and
    model errors leave the real loop no room for more position gain;
    state_filter: (position, attitude, velocity, body rate) weights of the last plan's
    prediction against the measurement-based one in flight (`filter`; 0: the
    measurement alone). (0, 0, 0.5, 0.5) by default: velocity and body rate half from
    the plan (it was off). A fixed-gain observer: with white measurement noise the
    blend leaves (1 - w) / (1 + w) of its variance, a third at 0.5, at the price of a
    lag of w / (1 - w) ticks behind a push and of the plan's model error (a thrust
    10 % off biases the velocity by about a tick's worth of its acceleration, 0.03
    m/s). Why: fly's failures were the velocity noise (velocity RMS after the push
    failing in 21 % of the quarter of trials with the most velocity noise against 1 %
    of the least, body-rate noise 17 % against 2 %;
    `benchmarks/results/montecarlo_factors_lcp_s25vm065_fly500_gpu.json`), and the
    feedback of the capture term (`task.Weights`) amplified it. Judged by the Monte
    Carlo harness, default distributions, seeds 0 to 255, one NVIDIA H200, successes /
    crashes with the filter against without (the 500-trial run's first 256 seeds): fly
    256 / 0 against 235 / 0 (21 seeds succeed with it alone, none without it alone,
    exact sign test p = 1e-6), hop 187 / 19 against 194 / 16 (p = 0.4), traverse
    181 / 8 against 184 / 12 (p = 0.8; but 11 trials hop fewer than 3 times after the
    strip with it alone, 2 without it alone); with the capture term at 10000 / m^2,
    fly 249 / 0 against 166 / 0 (p = 2e-25)
    (`benchmarks/results/montecarlo_factors_lcp_s26sf05_{fly,hop,traverse}_gpu.json`
    against `montecarlo_factors_lcp_s25vm065_{fly,hop,trav}500_gpu.json`, the
    per-trial reports beside them, made by `python benchmarks/montecarlo_factors.py
    --trials 256 --scenarios fly --arms all --knobs default cap=3000 cap=10000
    --batch 768 --save-reports --mpc "state_filter=(0.0,0.0,0.5,0.5)"`). The ideal
    loop passes every check with it (traverse 9 hops before the strip, 11 after, speed
    windows 0.039 m/s off; `scenarios_lcp_state_filter0.0-0.0-0.5-0.5_cpu.json`).
    Earlier, at 24 seeds and other defaults, nothing could be told apart: velocity and
    body rate at 0.5, successes / crashes hop 9 / 5 against 3 / 4 off on seeds 0 to 23
    but 5 / 5 against 6 / 2 on seeds 24 to 47, traverse 9 / 10 against 10 / 10, fly
    14 / 0 against 12 / 0 (`benchmarks/results/montecarlo_lcp_state_filter_v05{,_from24}_cpu.json`
    against `montecarlo_lcp_return_time0.0_cpu.json`, `montecarlo_lcp_hop_from24_cpu.json`,
    `montecarlo_lcp_cold1_margin50_cpu.json`); with the attitude too, (0, 0.5, 0.5,
    0.5): on the noise alone (`montecarlo.factor_arms` "noise", hop, 12 seeds) 12
    successes against 9, the largest error after 3 s 0.089 m against 0.287
    (`benchmarks/results/montecarlo_seeds_hop_noise_sf_rvw05_cpu.json`), on the
    default distributions, hop seeds 0 to 23, 10 / 2 against 12 / 4
    (`montecarlo_seeds_hop_sf_rvw05_cpu.json`);
    vane_margin: the plans count on this fraction of the vanes' identified effect (c4,
    `planning_task`): a robustness margin for what the vanes lose between plan and robot
    (the servos' slew, the rotors' lag under the vanes' thrust-proportional force,
    latency; the vanes are at their stops at 5 % of a hop's plant steps and 24 % of a
    traverse's), so a plan that needs a moment asks for it with more angle or more
    thrust. 0.65 by default (it was 0.8). Why: in traverse's failures the factor that
    told most was the vanes' drawn effectiveness (speed windows failing in 74 % of the
    quarter of trials with the weakest vanes against 21 % of the strongest,
    `benchmarks/results/montecarlo_factors_lcp_af_caps_kom08_trav_gpu_gpu.json`), and
    more inertia failed more too: the plans counted on pitch authority the robot did not
    have. Judged by the Monte Carlo harness, default distributions, seeds 0 to 499, on
    one NVIDIA H200, successes / crashes with 0.65 against 0.8: traverse 354 / 22
    against 214 / 54 (seed by seed 173 successes with 0.65 alone, 33 with 0.8 alone,
    exact sign test p = 4e-24; crashes 14 against 46, p = 4e-5; speed windows failing
    111 against 253, fewer than 3 hops before the strip 32 against 58, keep-out
    violations 27 against 20, p = 0.36), hop 369 / 36 against 358 / 37 (p = 0.36), fly
    465 / 0 against 473 / 0 (velocity RMS after the push failing 35 against 27, p =
    0.06) (`benchmarks/results/montecarlo_factors_lcp_s25vm065_{trav,hop,fly}500_gpu.json`
    against `montecarlo_factors_lcp_s25vm08_{trav,hop,fly}500_gpu.json`, the per-trial
    reports beside them, made by `python benchmarks/montecarlo_factors.py --trials 500
    --scenarios traverse --arms all --knobs default cap=10000 --batch 1000 --mpc
    vane_margin=0.65 --save-reports`, and without `--mpc` and the capture arm for 0.8).
    0.5 gave the same within what 150 and 200 trials tell (traverse
    113 / 4 against 108 / 4 of 150 at 0.65, hop 147 / 9 against 152 / 10 of 200;
    `montecarlo_factors_lcp_s25vm05_{trav,hop}_gpu.json`, `..._s25vm065_{trav,hop}_gpu.json`).
    In the ideal loop the traverse passes every check with 0.65 (9 hops before the strip,
    10 after, speed windows 0.022 m/s off against 0.056; `scenarios_lcp_cpu.json`).
    History: 0.8 came in together with a cold_start_margin of 150 (at 50 the margin
    made the ideal-loop traverse, the README's first command, fly its approach to the
    strip instead of hopping it, 0 hops before it; at 150 it hops 9 times before the
    strip and 11 after and passes every check, the speed windows too, 0.054 m/s). The
    two together against the previous defaults (margin 1, cold_start_margin 50), the
    same seeds of the default distributions on this 2-core CPU, successes / crashes:
    hop 23 / 4 against 8 / 11 of 48, traverse 10 / 10 against 3 / 17 of 48, fly 20 / 0
    against 22 / 0 of 24; seed by seed 25 trials succeed with the new defaults alone and
    5 with the old alone (exact sign test p = 0.0003), 4 crash with the new alone and 18
    with the old alone (p = 0.004)
    (`benchmarks/results/montecarlo_seeds_{hop,traverse}_vm08_csm150{,_from24}_cpu.json`,
    `montecarlo_seeds_fly_vm08_csm150_cpu.json`, made by `python
    benchmarks/montecarlo_seeds.py hop --trials 24 [--first-seed 24] --mpc-b
    vane_margin=0.8 cold_start_margin=150.0 --tag vm08_csm150[_from24]`, run before
    this change: arm "a" there is the previous default). Before it, at 1000
    trials per scenario on one NVIDIA H100, default distributions, margin 1
    (`benchmarks/results/montecarlo_models_lcp_gpu.json`, arm "mass x1"): hop 25.8 %
    successes / 17.7 % crashes, traverse 3.6 / 37.7, fly 78.5 / 0, with hop's success
    rising from 10 % to 45 % from the lowest to the highest sixth of the drawn vane
    effectiveness (0.85 to 1.15) and its crashes falling from 26 % to 12 %. The margin
    alone (cold_start_margin 50), seeds 0 to 23, successes / crashes: hop 10 / 3
    against 4 / 4, traverse 6 / 5 against 1 / 8, fly 22 / 0 against 22 / 0
    (`benchmarks/results/montecarlo_lcp_vane_margin0.8_cpu.json`, its "paired").
    Rerunning 48 seeds of the GPU run's hop (32 that crashed, 16 that succeeded;
    `benchmarks/results/montecarlo_seeds_hop_vane_margin0.8_cpu.json`, made by
    `benchmarks/montecarlo_seeds.py`) both ways: 16 / 7 against 10 / 20 (crashes: 16
    seeds without the margin alone, 3 with it alone, p = 0.004). With the margin alone
    the ideal traverse flew its approach (311 N s of injected effort against 227;
    `benchmarks/results/scenarios_lcp_vane_margin0.8_cpu.json`) and 6 of 24 traverse
    trials hopped fewer than 3 times before the strip against 2; with cold_start_margin
    150 as well, 5 of 48 against 9 of 48 for the previous defaults. The hysteresis of 150
    alone (margin 1), seeds 0 to 23: hop 4 / 7, traverse 1 / 12 against 12 / 4 and 7 / 5
    for both (`benchmarks/results/montecarlo_seeds_{hop,traverse}_vm1_csm150_cpu.json`):
    no better than the previous default. A margin of 0.9
    (cold_start_margin 50) kept the ideal traverse hopping (5 hops before) but gave
    traverse 1 / 6 on seeds 0 to 23 (throwaway run). Tried and not the lever (hop, the
    same 48 seeds, throwaway runs): a stiffer attitude loop alone (its K_R and K_w times
    1.25, which is what the margin does to the inner loop if given to it) 9 / 18 against
    10 / 20; a lower vane-angle weight (R 0.3 instead of 1) 4 / 7 against 7 / 8 on 24
    others;
    thrust_floor [N]: the plans' thrust is at least this (`plan_bounds`; 0: the motors'
    own T_min, 2.46 N), so the vanes, whose moment is proportional to the thrust, keep
    some authority in every flight phase. Why: a hop trial that tipped over (seed 15 of
    the default distributions: a robot 10 % short of its model's thrust-to-weight,
    started tilted 4.7 degrees) righted its start tilt at 44 N, then planned 3 to 10 N
    for the descent, where the vanes, at their stops, could not brake the rotation: it
    landed 0.16 rad tilted, the rigid leg kicked it sideways, and with the vanes at
    their stops at 5 to 28 N of thrust it never came upright; with a floor of 8 N the
    same trial hops on, never past 0.1 rad. Off by default: at 6 N against the default,
    same seeds of the default distributions on a 2-core CPU, successes / crashes hop
    28 / 2 against 23 / 4 of 48, traverse 13 / 9 against 10 / 10 of 48, fly 22 / 0
    against 20 / 0 of 24; seed by seed 20 trials succeed with the floor alone and 10
    without it alone (exact sign test p = 0.10), crashes 7 against 10 (p = 0.63)
    (`benchmarks/results/montecarlo_seeds_{hop,traverse}_tf6{,_from24}_cpu.json`,
    `montecarlo_seeds_fly_tf6_cpu.json`); but ideal-loop hopping in place then injects
    26.2 % of the hovering effort against 15.1 % (the paper's 26.78 % is the limit;
    `scenarios_lcp_thrust_floor6.0_cpu.json` as committed before session 33). Floors of
    8 N and 4 N, hop seeds 0 to 23: 15 / 1 and 10 / 0 against 12 / 4
    (`montecarlo_seeds_hop_tf8_vs_tf4_cpu.json`).
    Again with session 32's defaults, at 6 N, default distributions, same seeds,
    successes / crashes: hop seeds 0 to 499 429 / 5 against 428 / 9 (45 trials succeed
    with the floor alone, 44 without it alone, p = 1), traverse seeds 0 to 199 162 / 8
    against 156 / 10 (23 / 17, p = 0.43), the floor on one NVIDIA H100, the default on
    one H200 (`benchmarks/results/montecarlo_factors_lcp_s33tf6_{hop500,traverse200}_gpu.json`
    against `..._s32rot_{hop1000,traverse700}_gpu.json`, `--mpc thrust_floor=6.0`); the
    ideal-loop hop injects 26.1 % of the hovering effort
    (`scenarios_lcp_thrust_floor6.0_cpu.json`, rerun). Still off. A warning on how
    such levers are screened: 48 seeds picked from the default's 1000-trial report (32
    it failed, 16 it passed; `benchmarks/montecarlo_seeds.py --pick failed:0:32
    succeeded:0:16 --mpc-b thrust_floor=6.0`) gave 35 / 1 against 17 / 3 on this CPU
    (p = 3e-4; `montecarlo_seeds_hop_s33tf6_hopfail_cpu.json`), the CPU matching the
    GPU's outcomes seed by seed in 47 of 48 (default) and 42 of 48 (floor): a sample
    of one arm's failures shows the other arm's rescues and hides its losses.
    """

    horizon: int = 20
    dt: float = 0.03
    iterations: int = 2
    tolerance: float = 1e-8
    line_search: tuple = (1.0, 0.5, 0.25, 0.1)
    contact: contact.ContactConfig = contact.ContactConfig(rho=1e-2)
    al_penalty: float = 1e3
    keep_out_margin: float = 0.08
    violation_tolerance: float = 0.02
    max_reference_distance: float = 1.0
    max_state_age: float = 0.1
    fallback_descent: float = 1.0
    mu_init: float = 1e-4
    compensate_delay: bool = True
    actuation_latency: float = 0.0
    cold_starts: tuple = (1.0, 0.0)
    cold_start_margin: float = 150.0
    cold_start_clearance: float = 0.08
    cold_starts_per_tick: int = 1
    thrust_gain_rate: float = 0.0
    thrust_gain_limits: tuple = (0.8, 1.25)
    return_time: float = 0.0
    return_speed: float = 0.3
    state_filter: tuple = (0.0, 0.0, 0.5, 0.5)
    vane_margin: float = 0.65
    thrust_floor: float = 0.0

    def __post_init__(self):
        def need(ok, name, rule):
            if not ok:
                raise ValueError(f"MPCConfig.{name} must be {rule}, got "
                                 f"{getattr(self, name)!r}")

        need(isinstance(self.horizon, int) and self.horizon >= 2, "horizon", "an int >= 2")
        need(isinstance(self.iterations, int) and self.iterations >= 1, "iterations",
             "an int >= 1")
        for name in ("dt", "al_penalty", "max_reference_distance", "max_state_age",
                     "mu_init", "vane_margin"):
            value = getattr(self, name)
            need(isinstance(value, (int, float)) and np.isfinite(value) and value > 0, name,
                 "a finite positive number")
        for name in ("tolerance", "keep_out_margin", "violation_tolerance",
                     "fallback_descent", "actuation_latency", "cold_start_margin",
                     "cold_start_clearance", "return_time", "return_speed", "thrust_floor"):
            value = getattr(self, name)
            need(isinstance(value, (int, float)) and np.isfinite(value) and value >= 0, name,
                 "a finite number >= 0")
        need(isinstance(self.contact, contact.ContactConfig), "contact", "a ContactConfig")
        need(self.actuation_latency <= self.dt, "actuation_latency",
             f"at most one tick (dt = {self.dt})")
        need(isinstance(self.thrust_gain_rate, (int, float))
             and 0.0 <= self.thrust_gain_rate <= 1.0, "thrust_gain_rate", "in [0, 1]")
        lim = self.thrust_gain_limits
        need(isinstance(lim, tuple) and len(lim) == 2 and all(
            isinstance(v, (int, float)) and np.isfinite(v) for v in lim)
             and 0.0 < lim[0] <= 1.0 <= lim[1], "thrust_gain_limits",
             "a tuple (k_min, k_max) with 0 < k_min <= 1 <= k_max")
        need(isinstance(self.state_filter, tuple) and len(self.state_filter) == 4 and all(
            isinstance(v, (int, float)) and 0.0 <= v <= 1.0 for v in self.state_filter),
             "state_filter", "a tuple of 4 weights in [0, 1]")
        need(isinstance(self.cold_starts, tuple) and all(
            isinstance(f, (int, float)) and np.isfinite(f) and f >= 0
            for f in self.cold_starts), "cold_starts",
             "a tuple of finite thrust-to-weight ratios >= 0")
        need(isinstance(self.cold_starts_per_tick, int)
             and not isinstance(self.cold_starts_per_tick, bool)
             and self.cold_starts_per_tick >= 0, "cold_starts_per_tick", "an int >= 0")
        # the line search's own rules live in ILQRConfig, which names the field
        self.ilqr_config()

    def ilqr_config(self) -> ilqr.ILQRConfig:
        return ilqr.ILQRConfig(max_iterations=self.iterations, tolerance=self.tolerance,
                               line_search=self.line_search, al_iterations=1,
                               al_penalty=self.al_penalty, mu_init=self.mu_init)


# --------------------------------------------------------------------------------------
# the optimal control problem
# --------------------------------------------------------------------------------------
class ProblemData(NamedTuple):
    """The traced data of one solve: the task, X_ref [N+1, 15], its reference states
    at the knots (`task.reference_states`), and the thrust gain the model's commands
    are scaled by (`estimation`; 1: the nominal model)."""

    task: Task
    X_ref: jnp.ndarray
    thrust_gain: jnp.ndarray = 1.0


@jax.custom_jvp
def energy(params: DashParams, q, v):
    """`dynamics.mechanical_energy` [J] whose tangent is its gradient, taken once in
    reverse mode, dotted with the tangent: the cost's residual Jacobian is forward mode
    (`ilqr.cost_terms`, one tangent per state and control direction, 19), and through the
    plain function the energy's derivative was evaluated once per direction (0.45 of
    the 0.6 ms that the cost terms of 20 knots took on this CPU). Its value, first and
    second derivatives (in the state and in the parameters) equal those of
    `dynamics.mechanical_energy` (tests/test_mpc.py)."""
    return dynamics.mechanical_energy(params, q, v)


@energy.defjvp
def _energy_jvp(primals, tangents):
    value, pullback = jax.vjp(dynamics.mechanical_energy, *primals)
    grads = jax.tree_util.tree_leaves(pullback(jnp.ones_like(value)))
    dots = [jnp.sum(g * t) for g, t in zip(grads, jax.tree_util.tree_leaves(tangents),
                                           strict=True)
            if t.dtype != jax.dtypes.float0]
    return value, sum(dots, jnp.zeros_like(value))


# [m/s] below this reference speed the capture term's along-track factor fades out
# (`task.Weights`): the direction of a still reference is not defined
CAPTURE_SPEED_FLOOR = 0.05


@functools.lru_cache(maxsize=16)
def make_problem(config: MPCConfig) -> ilqr.Problem:
    """The iLQR `Problem` of the MPC (static in config; everything else in `ProblemData`).
    Cached: equal configs share one Problem, so jitted code traced with it is reused."""

    def residual(x, k, data: ProblemData):
        w = data.task.weights
        params = data.task.params
        dx = state.difference(x, data.X_ref[k])
        q, v = state.split(x)
        e = energy(params, q, v) - data.task.reference.energy
        return jnp.concatenate([jnp.sqrt(2.0 * w.state) * dx,
                                jnp.sqrt(2.0 * w.energy)[None] * e[None]])

    def running_residual(x, u, k, data: ProblemData):
        w = data.task.weights
        du = u - actuation.idle_control(data.task.params, u.dtype)
        return jnp.concatenate([residual(x, k, data), jnp.sqrt(2.0 * w.control) * du])

    def terminal_residual(x, data: ProblemData):
        w = data.task.weights
        ref = data.X_ref[config.horizon]
        weight, tau, along = w.capture[0], w.capture[1], w.capture[2]
        e = (state.position(x) - state.position(ref)
             + tau * (state.velocity(x) - state.velocity(ref)))[:2]
        v_ref = state.velocity(ref)[:2]
        d = v_ref / jnp.maximum(jnp.linalg.norm(v_ref), CAPTURE_SPEED_FLOOR)
        capture = e + (jnp.sqrt(along) - 1.0) * (e @ d) * d  # task.Weights: P e
        return jnp.concatenate([jnp.sqrt(w.terminal) * residual(x, config.horizon, data),
                                jnp.sqrt(2.0 * weight) * capture])

    def dynamics_fn(x, u, k, data: ProblemData):
        x_next, _ = contact.actuated_step(data.task.params, x,
                                          estimation.scaled_control(u, data.thrust_gain),
                                          config.dt, data.task.terrain, config.contact)
        return x_next

    def constraints(x, u, k, data: ProblemData):
        return task_lib.keep_out(data.task.params, data.task.obstacles,
                                 x) + config.keep_out_margin

    return ilqr.Problem(dynamics=dynamics_fn, running_cost=None, terminal_cost=None,
                        horizon=config.horizon, nx=state.NX, nu=actuation.NU, ndx=state.NDX,
                        constraints=constraints, difference=state.difference,
                        retract=state.retract, running_residual=running_residual,
                        terminal_residual=terminal_residual)


# --------------------------------------------------------------------------------------
# the controller
# --------------------------------------------------------------------------------------
class Command(NamedTuple):
    """What goes to the robot. thrust [N] (T_p), vane_angles (4,) [rad], motor_speeds (2,)
    [rad/s], pwm (2,) [us]; attitude target for the inner loop: orientation (4,) w-x-y-z
    world <- body and angular_velocity (3,) [rad/s, body]."""

    thrust: jnp.ndarray
    vane_angles: jnp.ndarray
    motor_speeds: jnp.ndarray
    pwm: jnp.ndarray
    orientation: jnp.ndarray
    angular_velocity: jnp.ndarray

    @property
    def control(self):
        """u = [T_p, alpha_1..4] (5,) of this command."""
        return jnp.concatenate([self.thrust[None], self.vane_angles])


class ControllerState(NamedTuple):
    """Carried between ticks. U [N, 5] and X [N+1, 15]: the last plan; multipliers
    [N, nc]; age: ticks since the last good solve; t: time of the last tick [s];
    sent [2, 5]: the controls of the last two commands, newest first (`predict`);
    thrust_gain: the model's thrust gain estimate (`estimation`, 1 at the start);
    turn (int32): the index of the first cold start the next tick solves
    (`Controller.start_thrusts`), advanced by `cold_starts_per_tick` modulo their
    number on every tick, whatever the tick's time (0 where every start is solved on
    every tick; `Controller.next_turn`)."""

    U: jnp.ndarray
    X: jnp.ndarray
    multipliers: jnp.ndarray
    age: jnp.ndarray
    t: jnp.ndarray
    sent: jnp.ndarray
    thrust_gain: jnp.ndarray
    turn: jnp.ndarray


class ControlInfo(NamedTuple):
    """X [N+1, 15], U [N, 5]: the plan; contact [N+1] bool: predicted foot contact
    (foot within `CONTACT_DISTANCE` of the terrain) at each knot; cost; solver_status
    (ILQRStatus); iterations; max_violation [m]: the plan's deepest entry into a keep-out
    sphere of the true radius (inf on a fallback); status (ControlStatus); thrust_gain:
    the gain the plan's model used (`estimation`)."""

    X: jnp.ndarray
    U: jnp.ndarray
    contact: jnp.ndarray
    cost: jnp.ndarray
    solver_status: jnp.ndarray
    iterations: jnp.ndarray
    max_violation: jnp.ndarray
    status: jnp.ndarray
    thrust_gain: jnp.ndarray


class InputCheck(NamedTuple):
    """Stage 1 of a tick. Bool scalars state_ok, fresh, reference_ok, obstacles_ok,
    model_ok; x (15,): the measured state, or the plan's prediction where unusable."""

    state_ok: jnp.ndarray
    fresh: jnp.ndarray
    reference_ok: jnp.ndarray
    obstacles_ok: jnp.ndarray
    model_ok: jnp.ndarray
    x: jnp.ndarray

    @property
    def usable(self):
        return (self.state_ok & self.fresh & self.reference_ok & self.obstacles_ok
                & self.model_ok)


class Plan(NamedTuple):
    """Stage 4 of a tick: the plan executed, U [N, 5], X [N+1, 15], multipliers [N, nc],
    and whether it is the new solution (solved) or the fallback."""

    U: jnp.ndarray
    X: jnp.ndarray
    multipliers: jnp.ndarray
    solved: jnp.ndarray


def _shift(A):
    return jnp.concatenate([A[1:], A[-1:]], axis=0)


def _sanitized(tree):
    """`tree` with every non-finite entry set to zero, so no NaN of unusable task data
    reaches the solver (its answer is then discarded by `choose_plan`)."""
    return jax.tree.map(lambda a: jnp.where(jnp.isfinite(a), a, jnp.zeros_like(a)), tree)


@dataclasses.dataclass(frozen=True)
class Controller:
    """The receding-horizon controller. `init` and `step` are pure and jittable
    (`jax.jit(controller.step)`); a Controller is hashable and static.

    Usage:
        ctrl = Controller(MPCConfig())
        cs = ctrl.init(task, x0)
        command, cs, info = ctrl.step(task, x, t, cs)
    """

    config: MPCConfig = MPCConfig()

    @property
    def problem(self) -> ilqr.Problem:
        return make_problem(self.config)

    def validate(self, task: Task, x=None):
        """Check the task (`Task.validate`) and the state's shape outside jit; raises
        ValueError naming the field."""
        task.validate()
        if x is not None:
            state.check_shape(x)
            if np.ndim(x) != 1:
                raise ValueError(f"state must have shape ({state.NX},), got {np.shape(x)}")
        return self

    def constant_thrust_controls(self, params: DashParams, thrust, dtype=float):
        """[N, 5]: propeller thrust T_p [N] (clipped to its bounds) at every knot, vanes at
        zero. Serves the cold controller state, the cold starts and the fallback."""
        t = jnp.clip(thrust, params.thrust_min, params.thrust_max)
        u = jnp.zeros(actuation.NU, dtype).at[0].set(t)
        return jnp.tile(u, (self.config.horizon, 1))

    def fallback_controls(self, params: DashParams, dtype=float, thrust_gain=1.0):
        """[N, 5]: upright gentle descent (thrust below weight by fallback_descent, the
        model's thrust divided by the thrust gain estimate)."""
        return self.constant_thrust_controls(
            params, params.total_mass * (params.gravity - self.config.fallback_descent)
            / thrust_gain, dtype)

    def planning_task(self, task: Task) -> Task:
        """The task with the model the plans count on: the vanes' coefficient c4 times
        `MPCConfig.vane_margin` (1: the parameters as given). Everything the controller
        computes from its model (plans, the delay prediction, the cold starts) uses it;
        the inner attitude loop keeps the task's own parameters."""
        margin = self.config.vane_margin
        if margin == 1.0:
            return task
        p = task.params
        return dataclasses.replace(task, params=dataclasses.replace(p, c4=p.c4 * margin))

    def init(self, task: Task, x0, t=0.0) -> ControllerState:
        """A cold controller state: hover-thrust controls rolled out from x0 (or from a
        hover state where x0 is unusable)."""
        task = self.planning_task(task)
        x0 = jnp.asarray(x0)
        dtype = x0.dtype
        params = task.params
        N = self.config.horizon
        U = self.constant_thrust_controls(params, params.total_mass * params.gravity, dtype)
        x_safe = jnp.where(state.is_valid(x0), x0, state.make_state(dtype=dtype))
        X = ilqr.rollout(self.problem, x_safe, U, self.problem_data(task, t, dtype))
        nc = len(task_lib.KEEP_OUT_FRAMES) * task.obstacles.radius.shape[0]
        return ControllerState(U, X, jnp.zeros((N, nc), dtype), jnp.asarray(0),
                               jnp.asarray(t, dtype), jnp.tile(U[0], (2, 1)),
                               jnp.asarray(1.0, dtype), jnp.asarray(0, jnp.int32))

    def problem_data(self, task: Task, t, dtype=float) -> ProblemData:
        """The solver's data at time t [s]: the task and its reference at the knots."""
        X_ref = task_lib.reference_states(task.reference, t, self.config.horizon,
                                          self.config.dt, dtype)
        return ProblemData(task, X_ref)

    # ---- the stages of a tick ----------------------------------------------------------
    def check_inputs(self, task: Task, x, t, state_time, cs: ControllerState) -> InputCheck:
        """Stage 1: is the state valid and fresh, the task data finite? Where not, the
        plan's prediction for this tick stands in for x."""
        # an array even for Python floats t and state_time: `~` of a Python bool is -2,
        # which `status` would read as stale
        fresh = jnp.asarray(t - state_time) <= self.config.max_state_age
        check = InputCheck(state.is_valid(x), fresh,
                           task_lib.reference_finite(task), task_lib.obstacles_finite(task),
                           task_lib.model_finite(task), x)
        return check._replace(x=jnp.where(check.usable, x, cs.X[1]))

    def predict(self, task: Task, check: InputCheck, t, state_time, cs: ControllerState):
        """Stage 2: the state when this tick's command will act, t + actuation_latency,
        from the state measured at `state_time`: the model (`contact.actuated_step`) under
        the commands already sent. The newest (sent at cs.t) acts from cs.t + latency, the
        one before it until then; the span before the switch is taken in two steps, the
        one after (at most one tick) in one. Returns (x, time the plan starts). The
        measured state itself where compensation is off, the input is unusable (x is then
        the last plan's prediction) or a step is not finite."""
        cfg = self.config
        x = check.x
        latency = jnp.asarray(cfg.actuation_latency, x.dtype)
        if not cfg.compensate_delay:
            return x, jnp.asarray(t, x.dtype)
        t_end = t + latency
        switch = cs.t + latency
        older = jnp.clip(jnp.minimum(switch, t_end) - state_time, 0.0, None)
        newer = jnp.clip(t_end - jnp.maximum(state_time, switch), 0.0, None)

        def advance(x, step):
            u, dt = step
            x_next, info = contact.actuated_step(
                task.params, x, estimation.scaled_control(u, cs.thrust_gain),
                jnp.maximum(dt, 1e-9), task.terrain, cfg.contact)
            ok = (dt > 1e-6) & (info.status == contact.StepStatus.OK)
            return jnp.where(ok, x_next, x), None

        # one scan over the three spans: one copy of the step in the compiled program
        controls = jnp.stack([cs.sent[1], cs.sent[1], cs.sent[0]])
        spans = jnp.stack([0.5 * older, 0.5 * older, newer])
        y, _ = jax.lax.scan(advance, x, (controls, spans))
        use = check.usable & state.is_valid(y)
        return jnp.where(use, y, x), jnp.where(use, t_end, jnp.asarray(t, x.dtype))

    def govern_reference(self, task: Task, x, t):
        """Stage 3: the reference governor. Returns (solver data, limited): the reference
        path moved to within `max_reference_distance` of the robot and the energy target
        to within the energy of lifting it that far; limited says whether either moved.
        Non-finite task data is replaced by zeros (`check_inputs` has flagged it)."""
        cfg = self.config
        dtype = x.dtype
        params = task.params
        X_ref = self.problem_data(task, t, dtype).X_ref
        offset = state.position(X_ref) - state.position(x)[None]
        dist = jnp.linalg.norm(offset, axis=1, keepdims=True)
        scale = jnp.minimum(1.0, cfg.max_reference_distance / jnp.maximum(dist, 1e-9))
        X_ref = state.replace(X_ref, position=state.position(x)[None] + scale * offset)
        if cfg.return_time > 0:
            back = offset[0, :2] * scale[0] / cfg.return_time
            speed = jnp.linalg.norm(back)
            back = back * jnp.minimum(1.0, cfg.return_speed / jnp.maximum(speed, 1e-9))
            v_ref = state.velocity(X_ref).at[:, :2].add(back[None])
            X_ref = state.replace(X_ref, velocity=v_ref)
        q_now, v_now = state.split(x)
        e_now = dynamics.mechanical_energy(params, q_now, v_now)
        e_span = params.total_mass * params.gravity * cfg.max_reference_distance
        e_ref = jnp.clip(task.reference.energy, e_now - e_span, e_now + e_span)
        limited = jnp.any(scale < 1.0) | (e_ref != task.reference.energy)
        task = dataclasses.replace(task, reference=dataclasses.replace(
            task.reference, energy=e_ref))
        return _sanitized(ProblemData(task, X_ref)), limited

    def start_thrusts(self, turn=0, dtype=float):
        """The thrust-to-weight ratios of the cold starts a tick solves: every one of
        `cold_starts`, or, with `cold_starts_per_tick` k > 0, k of them in turn: those
        from index `turn` (`ControllerState.turn`, mod their number) on."""
        factors = jnp.asarray(self.config.cold_starts, dtype)
        k = self._starts_in_turn()
        if not k:
            return factors
        return factors[(jnp.asarray(turn, jnp.int32) + jnp.arange(k)) % len(factors)]

    def next_turn(self, turn):
        """`ControllerState.turn` after a tick: advanced by `cold_starts_per_tick` modulo
        the number of cold starts (0 where every start is solved on every tick). Kept in
        [0, n), so it never overflows."""
        k = self._starts_in_turn()
        if not k:
            return jnp.zeros_like(turn)
        return (turn + k) % len(self.config.cold_starts)

    def _starts_in_turn(self) -> int:
        """How many cold starts a tick solves in turn: `cold_starts_per_tick`, or 0 where
        that means every start on every tick (0, or at least their number)."""
        n, k = len(self.config.cold_starts), self.config.cold_starts_per_tick
        return k if 0 < k < n else 0

    def solve(self, x, data: ProblemData, cs: ControllerState) -> ilqr.ILQRSolution:
        """Stage 4: box-constrained FDDP from x, warm-started with the previous controls
        and multipliers shifted by one knot, and, side by side (vmap), from each of the
        tick's cold starts (`start_thrusts` of `cs.turn`: constant thrust, zero vanes). The
        cheapest solution is kept (`best_start`).

        Why several starts: the problem is not convex (contact), and the warm start
        stays in its local minimum. States of a traverse trial whose speed ran away
        (0.65 m/s against 0.3, 5 deg of forward pitch, descending), re-solved offline
        with 30 iterations: from a hover-thrust start the plan lands and accelerates
        (cost 4326), from a full-thrust start it stays in flight, pitches back and slows
        to 0.34 m/s (1295). With 2 iterations, one tick earlier, the hover start found a
        flight plan that pitches back (2189; the closed loop logged 4457, with that run's
        own weights). The closed-loop effect is in `MPCConfig`'s docstring."""
        lower, upper = self.plan_bounds(data.task.params, x.dtype)
        U_warm = jnp.clip(_shift(cs.U), lower, upper)
        multipliers = _shift(cs.multipliers)
        config = self.config.ilqr_config()
        if not self.config.cold_starts:
            return ilqr.solve_box(self.problem, x, U_warm, lower, upper, data, config,
                                  multipliers=multipliers)
        params = data.task.params
        weight = params.total_mass * params.gravity / data.thrust_gain
        cold = jax.vmap(lambda f: self.constant_thrust_controls(params, f * weight, x.dtype))(
            self.start_thrusts(cs.turn, x.dtype))
        sols = jax.vmap(lambda U0: ilqr.solve_box(
            self.problem, x, U0, lower, upper, data, config,
            multipliers=multipliers))(jnp.concatenate([U_warm[None], cold]))
        best = self.best_start(sols)
        return jax.tree.map(lambda a: a[best], sols)

    def plan_bounds(self, params: DashParams, dtype=float):
        """(lower (5,), upper (5,)) of the plans' controls: `actuation.control_bounds`
        with the thrust at least `MPCConfig.thrust_floor`."""
        lower, upper = actuation.control_bounds(params, dtype)
        floor = jnp.minimum(jnp.asarray(self.config.thrust_floor, dtype), upper[0])
        return lower.at[0].set(jnp.maximum(lower[0], floor)), upper

    def best_start(self, sols: ilqr.ILQRSolution):
        """Index of the solution to keep among those of several starts (leading axis, the
        warm start first): the cheapest of those that are finite and within
        `violation_tolerance` of every keep-out radius, the warm start's cost counted
        `cold_start_margin` lower; where none is feasible, the least violating finite
        one. A cold start's radius is the true one plus `cold_start_clearance`, the warm
        start's the true one: a plan that replaces the running one must keep that much
        of the keep-out margin."""
        violation, finite, feasible = self.start_feasibility(sols)
        discount = jnp.zeros_like(sols.cost).at[0].set(self.config.cold_start_margin)
        score = jnp.where(feasible, sols.cost - discount, jnp.inf)
        fallback = jnp.argmin(jnp.where(finite, violation, jnp.inf))
        return jnp.where(jnp.any(feasible), jnp.argmin(score), fallback)

    def start_feasibility(self, sols: ilqr.ILQRSolution):
        """(violation [m], finite, feasible) per start (leading axis, the warm start
        first), as `best_start` judges them: violation of the true radius, plus
        `cold_start_clearance` for a cold start."""
        cfg = self.config
        clearance = jnp.full_like(sols.max_violation, cfg.cold_start_clearance).at[0].set(0.0)
        violation = jnp.maximum(sols.max_violation - cfg.keep_out_margin + clearance, 0.0)
        finite = ((sols.status != ilqr.ILQRStatus.NONFINITE) & jnp.isfinite(sols.cost)
                  & jnp.isfinite(violation))
        return violation, finite, finite & (violation <= cfg.violation_tolerance)

    def choose_plan(self, sol: ilqr.ILQRSolution, usable, params: DashParams,
                    cs: ControllerState, thrust_gain=1.0) -> Plan:
        """Stage 5: the solution if the inputs were usable and it is finite; otherwise the
        previous plan shifted by one knot, or the gentle descent once that is used up."""
        solved = usable & (sol.status != ilqr.ILQRStatus.NONFINITE) & jnp.all(
            jnp.isfinite(sol.U)) & jnp.all(jnp.isfinite(sol.X))
        lower, upper = actuation.control_bounds(params, cs.U.dtype)
        shifted = jnp.clip(_shift(cs.U), lower, upper)
        fallback_U = jnp.where(cs.age < self.config.horizon - 1, shifted,
                               self.fallback_controls(params, cs.U.dtype, thrust_gain))
        return Plan(jnp.where(solved, sol.U, fallback_U), jnp.where(solved, sol.X, _shift(cs.X)),
                    jnp.where(solved, sol.multipliers, _shift(cs.multipliers)), solved)

    def estimate(self, task: Task, check: InputCheck, x_plan, t, cs: ControllerState):
        """Stage 2b: the thrust gain estimate updated from this tick's one-tick prediction
        error (`estimation.update_thrust_gain`): the last plan's knot 1 against the new
        prediction x_plan, where they are comparable (`plan_comparable`)."""
        cfg = self.config
        if cfg.thrust_gain_rate == 0:
            return cs.thrust_gain  # off: none of the estimate in the compiled tick
        return estimation.update_thrust_gain(
            task.params, task.terrain, cs.thrust_gain, cs.X[1], cs.X[0], x_plan, cs.sent,
            cfg.dt, cfg.thrust_gain_rate, cfg.thrust_gain_limits,
            self.plan_comparable(check, t, cs))

    def plan_comparable(self, check: InputCheck, t, cs: ControllerState):
        """Does the last plan's knot 1 predict the state at this tick's plan start? On a
        regular tick (t one `dt` after the last, within a quarter tick) after a solved
        one, with usable inputs."""
        regular = jnp.abs(t - cs.t - self.config.dt) <= 0.25 * self.config.dt
        return check.usable & regular & (cs.age == 0)

    def filter(self, task: Task, check: InputCheck, x_plan, t, cs: ControllerState):
        """Stage 2c: the predicted state blended with the last plan's knot 1 in flight
        (`estimation.blend_prediction`) by `state_filter` = (position, attitude,
        velocity, body rate) weights of the model, where `plan_comparable`."""
        cfg = self.config
        if not any(cfg.state_filter):
            return x_plan
        p, r, v, w = cfg.state_filter
        weights = state.tangent(position=p, rotation=r, velocity=v, body_rate=w)
        return estimation.blend_prediction(task.params, task.terrain, x_plan, cs.X[1],
                                           weights, self.plan_comparable(check, t, cs))

    def status(self, check: InputCheck, plan: Plan, violation, limited):
        """Stage 6: the ControlStatus of the tick (the first reason that applies)."""
        return jnp.select(
            [~check.state_ok, ~check.fresh, ~check.reference_ok, ~check.obstacles_ok,
             ~check.model_ok, ~plan.solved, violation > self.config.violation_tolerance,
             limited],
            [ControlStatus.BAD_STATE, ControlStatus.STALE_STATE, ControlStatus.BAD_REFERENCE,
             ControlStatus.BAD_OBSTACLES, ControlStatus.BAD_TASK,
             ControlStatus.SOLVER_FAILED, ControlStatus.INFEASIBLE,
             ControlStatus.REFERENCE_LIMITED],
            ControlStatus.OK).astype(jnp.int32)

    def step(self, task: Task, x, t, controller_state: ControllerState, state_time=None):
        """One tick at time t [s] from the measured state x (15,) taken at `state_time`
        (default t). Returns (Command, ControllerState, ControlInfo)."""
        cs = controller_state
        task = self.planning_task(task)
        x = jnp.asarray(x)
        state_time = t if state_time is None else state_time
        check = self.check_inputs(task, x, t, state_time, cs)
        x_plan, t_plan = self.predict(task, check, t, state_time, cs)
        gain = self.estimate(task, check, x_plan, t, cs)
        x_plan = self.filter(task, check, x_plan, t, cs)
        data, limited = self.govern_reference(task, x_plan, t_plan)
        data = data._replace(thrust_gain=gain)
        sol = self.solve(x_plan, data, cs)
        plan = self.choose_plan(sol, check.usable, task.params, cs, gain)
        violation = jnp.maximum(sol.max_violation - self.config.keep_out_margin, 0.0)
        status = self.status(check, plan, violation, limited)
        new_state = ControllerState(plan.U, plan.X, plan.multipliers,
                                    jnp.where(plan.solved, 0, cs.age + 1),
                                    jnp.asarray(t, x.dtype),
                                    jnp.stack([plan.U[0], cs.sent[0]]), gain,
                                    self.next_turn(cs.turn))
        params = task.params
        phi = jax.vmap(lambda xk: signed_distance(
            data.task.terrain, dynamics.foot_position(params, state.split(xk)[0]))[0])(plan.X)
        info = ControlInfo(plan.X, plan.U, phi < CONTACT_DISTANCE,
                           jnp.where(plan.solved, sol.cost, jnp.inf), sol.status,
                           sol.iterations, jnp.where(plan.solved, violation, jnp.inf), status,
                           gain)
        return self.command(params, plan.X, plan.U), new_state, info

    def command(self, params: DashParams, X, U) -> Command:
        """The first control of a plan as a `Command`, with the planned orientation and
        rate at knot 1 as the attitude target. Always finite."""
        u = U[0]
        motors = actuation.motor_command(params, u[0])
        return Command(u[0], u[1:], motors.motor_speeds, motors.pwm,
                       quat.normalize(state.quaternion(X[1])), state.body_rate(X[1]))


__all__ = ["Controller", "MPCConfig", "Command", "ControllerState", "ControlInfo",
           "ControlStatus", "InputCheck", "Plan", "ProblemData", "make_problem",
           "CONTACT_DISTANCE"]
