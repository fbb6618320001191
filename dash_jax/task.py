"""What the CI-MPC is asked to do: weights, references, keep-out obstacles (paper, Sec. V-B).

A `Task` is everything the controller is given besides the measured state, all of it
traced (changing a value does not recompile):

- `Weights`: the diagonal Q_x on the tangent-space tracking error, Q_E on the energy
  error, R on the injected control u - u_idle, and per-entry terminal factors;
- `Reference`: a piecewise-linear position path with a yaw and an energy target E_ref
  (`position_hold`, `velocity_command`, `waypoints`; `rest_energy` and `hop_energy` give
  the energy targets of hovering and hopping);
- `Obstacles`: keep-out zones on the body origin and the foot (`keep_out`), in a static
  number of slots: each is the set of points within alpha_j of an axis-aligned box
  [c_j - h_j, c_j + h_j] (h_j = 0: the paper's sphere ||p - c_j|| >= alpha_j; h_j along
  one axis: a capsule), so one zone covers a strip of any length;
- the terrain the model sees, and the physical parameters.

`Task.validate()` checks every field outside jit, with a ValueError naming it; `finite`
is the traced check the controller runs on every tick.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from dash_jax import actuation, dynamics, state
from dash_jax.params import DashParams
from dash_jax.terrain import Terrain


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Weights:
    """Cost weights (traced: changing them does not recompile).

    state (14,): diagonal of Q_x on the tangent error [dp (3) m, d_theta (3) rad body,
    ds m, dv (3) m/s, d_omega (3) rad/s body, ds_dot m/s] (`state.tangent` builds it by
    name); energy: Q_E [1/J^2]; control (5,): diagonal of R on u - u_idle [N, rad];
    terminal (15,): factors on the diagonal of Q_x (14 entries) and on Q_E (last entry)
    at knot N (`terminal_factors` builds it by name); capture (3,): [weight 1/m^2,
    time constant tau s, along-track factor a] of the terminal capture term
    weight * |P e|^2 at knot N, e = p_xy + tau v_xy - (p_ref_xy + tau v_ref_xy),
    which stands for the hops beyond the horizon: it prices the position error the
    robot will have about tau later, so a robot that ends the horizon moving towards
    its reference at |error| / tau pays nothing and one moving away pays for its error
    and its speed together. P = I + (sqrt(a) - 1) d d^T weighs the error along the
    reference's horizontal velocity a times the error across it, d = v_ref_xy /
    max(|v_ref_xy|, `mpc.CAPTURE_SPEED_FLOOR`) (so a still reference, hop's and hover's, is weighed
    alike in every direction, and the factor fades in below that speed). a = 1 (the
    default): isotropic.

    The capture term is on by default since the velocity filter (`WEIGHT_KNOBS` "cap"
    10000 / m^2, "tau" 0.5 s; it was off). With the terminal position (3000 / m^2) and
    velocity (6000 / (m/s)^2) weights alone the horizon's end asks for a return at about
    a quarter of the offset per second, too slow to be back within 0.1 m 3 s after a
    push. What kept it off was fly, whose velocity noise the term's feedback amplified
    (fly 336 / 500 successes with it against 465 without,
    `benchmarks/results/montecarlo_factors_lcp_s25vm065_fly500_gpu.json`), and the
    ideal-loop traverse (below); `mpc.MPCConfig.state_filter`, now on, removed both.
    Judged by the Monte Carlo harness with the filter, default distributions, seeds 0
    to 255, the settings in one compiled batch, successes / crashes with 10000 / m^2
    against without: on one NVIDIA H100, hop 230 / 3 against 186 / 15, traverse
    170 / 16 against 183 / 13, fly 126 / 0 against 128 / 0 of 128
    (`benchmarks/results/montecarlo_factors_lcp_s26sf05k_{hop,traverse,fly}_gpu.json`,
    made by `python benchmarks/montecarlo_factors.py --trials 256 --scenarios hop
    --arms all --knobs default cap=10000 cap=10000,tau=1.0 --batch 768
    --save-reports` before the change); on one NVIDIA H200, hop 232 / 4 against
    187 / 19 (seed by seed 50 successes with the term alone, 5 without it alone),
    traverse 169 / 18 against 181 / 8, fly 249 / 0 against 256 / 0
    (`montecarlo_factors_lcp_s26sf05_{hop,traverse,fly}_gpu.json`). So hop's success
    rises from 73 % to 90 % and its crashes fall from 6 to 7 % to 1.2 to 1.6 %, while traverse
    loses 5 points, mostly trials that fly the approach instead of hopping it (fewer
    than 3 hops before the strip in 43 trials against 24; 41 % of the quarter with the
    fastest commands, 28 % of the quarter strongest against its model): the term
    prices the position the hops lose at speed, and flight keeps up. Over the two
    scenarios crashes fall (19 against 28 of 512 on the H100). tau = 1 s gave the same
    for hop (232 / 4) and traverse 165 / 10, with fewer than 3 hops before the strip in
    51 trials. On this 2-core CPU, seeds 0 to 47, hop 44 / 0 against 36 / 3, traverse
    33 / 0 against 29 / 5 (`montecarlo_factors_lcp_s26sf05_{hop,traverse}48_cpu.json`:
    the CPU baselines). The ideal loop passes every check with it (traverse 9 hops
    before the strip, 11 after; hop's effort 15.1 % of hovering;
    `benchmarks/results/scenarios_lcp_cpu.json`).

    The along-track factor was tried for traverse's approach (the term prices the
    along-track error the hops lose at speed, and flight keeps up) and left at 1: on
    this 2-core CPU, seeds 0 to 47, a = 0.3 gave 26 / 2 and a = 0 28 / 4 against
    33 / 0 (`benchmarks/results/montecarlo_factors_lcp_s27capal_traverse48_cpu.json`,
    `python benchmarks/montecarlo_factors.py --trials 48 --scenarios traverse --arms
    all --knobs capal=0.3 capal=0 --save-reports`): fewer trials flew the approach (3
    with fewer than 3 hops before the strip at a = 0 against 9), more missed their
    speed windows (15 against 6) and crashed; hop and hover, still references, are
    unchanged by construction.

    History: with 10000 and without the filter the ideal-loop traverse (the README's
    first command) flew on after the strip, 0 hops after it (326 N s of injected
    effort), failing its check; with the minimum-thrust start as well
    (`MPCConfig.cold_starts` (1.0, 0.0)) it passed with 3 hops before the strip; at
    3000 it passed alone (7 hops before, 11 after, speed windows 0.049 m/s off;
    `benchmarks/results/scenarios_lcp_cap10000.0_cpu.json`,
    `scenarios_lcp_cold_starts1.0-0.0_cap10000.0_cpu.json`, `scenarios_lcp_cap3000.0_cpu.json`,
    made by `python benchmarks/scenarios.py --only traverse --knobs cap=10000 [--mpc
    "cold_starts=(1.0,0.0)"]`). Judged then (vane margin 1, no filter), same seeds, on
    one NVIDIA H100, successes / crashes with 10000 / m^2 against without: hop 225 / 20
    against 165 / 38 of 400 (seed by seed 91 successes with the term alone and 31
    without it alone, exact sign test p = 5e-8; crashes 16 against 34, p = 0.015;
    re-centring failing in 150 trials against 230), traverse 44 / 27 against 44 / 31 of
    150 (speed windows failing 86 against 96, but keep-out violations 40 against 27)
    (`benchmarks/results/montecarlo_factors_lcp_cap_gpu_gpu.json`,
    `montecarlo_factors_lcp_cap_trav_gpu_gpu.json`, the per-trial reports beside them).
    On this 2-core CPU, hop seeds 0 to 23 of the default distributions, 1000 and 3000 /
    m^2 gave 12 / 2 and 13 / 2 against 12 / 4 without the term
    (`benchmarks/results/montecarlo_factors_lcp_cap_hop_cpu.json`); 10000 gave 17 / 1,
    30000 15 / 1 and 10000 at tau = 1 s 15 / 1 against 13 / 4
    (`montecarlo_factors_lcp_cap2_hop_cpu.json`; the term-free arm of the two runs
    differs by one trial: the batches were composed differently, and the closed loop
    turns rounding into another trajectory). At 3000, traverse seeds 0 to 23 gave
    6 / 5 against 6 / 6, keep-out violations 5 against 7
    (`montecarlo_factors_lcp_cap3000_traverse_cpu.json`). The large run with the
    harness's attitude filter (`sim.ATTITUDE_FILTER`), one NVIDIA H100, the three
    settings in one compiled batch, successes / crashes: hop, of 400, 261 / 29 without
    the term, 301 / 24 at 3000 (71 successes with it alone, 31 without it alone,
    p = 1e-4; crashes p = 0.47), 313 / 13 at 10000 (p = 6e-7; crashes 5 against 21,
    p = 0.003); traverse, of 150, 53 / 25, 56 / 19 and 53 / 23, keep-out violations 20,
    27 and 33 (3000: 26 trials violate with it alone, 19 without it alone, p = 0.37;
    10000: 25 against 12, p = 0.047)
    (`benchmarks/results/montecarlo_factors_lcp_af_caps_{gpu,trav_gpu}_gpu.json`, made by
    `python benchmarks/montecarlo_factors.py --trials 400 --scenarios hop --arms all
    --knobs default cap=3000 cap=10000 --batch 1200`, then `--trials 150 --scenarios
    traverse --batch 450`). It stayed off then for traverse's keep-out violations;
    with the keep-out margin of 0.08 m (`mpc.MPCConfig.keep_out_margin`) and the filter
    they are as many with it as without (7 against 7 on the H100 run above).
    """

    state: jnp.ndarray
    energy: jnp.ndarray
    control: jnp.ndarray
    terminal: jnp.ndarray
    capture: jnp.ndarray = dataclasses.field(default_factory=lambda: np.array(
        [WEIGHT_KNOBS["cap"], WEIGHT_KNOBS["tau"], WEIGHT_KNOBS["capal"]], float))

    @staticmethod
    def default() -> Weights:
        """The one set used by every scenario (hop, hover, fly, traverse).

        Position, attitude and horizontal velocity are tracked; vertical velocity is
        not, so hopping (which needs it) costs only what its height error and energy
        error cost. Injected thrust is penalised (R on T_p - T_min), so passive hopping
        wins over hovering where contact is usable, while the energy target holds
        height in flight.

        Roll and pitch weigh as much as 7.1 cm of position per degree (1000 / rad^2 against
        the position's 60 / m^2), and at the end of the horizon five times more than the
        rest (terminal 50 against 10). The terminal knot stands in for the cost beyond the
        0.6 s horizon: the leg is rigid in the body, so every touchdown turns forward speed
        into body pitch rate (about v / 0.93 m, `notebooks/forward_hopping_pitch.ipynb`),
        which the vanes must undo in the next flight with only 0.026 N m of moment per
        newton of thrust. A plan that ends tilted or turning leaves a foot placement no
        later plan can recover from; without these weights hopping at 0.3 m/s pitches over
        within a few hops (`benchmarks/gait_sweep.py` sweeps them in closed loop).

        The roll-pitch weight is 1000 / rad^2 (it was 400). Why: of 1000 hop trials of the
        default distributions on one NVIDIA H100, 37 crashed, 34 of them after a push of 0.3
        m/s or more (8.4 % of those trials), mostly robots short of their model's thrust
        (`benchmarks/results/montecarlo_factors_lcp_s29def_hop1000_gpu.json`). A replay of
        one (seed 796, a 0.49 m/s push in stance,
        `benchmarks/results/start_costs_hop796_cpu.json`) launches towards the push, speeds
        up to 1.6 m/s in the flight that follows, lands 1 m out, takes off 9 degrees tilted
        and keeps tilting, 3.5 degrees a tick, to 86 degrees: the plans trade tilt for the
        position, velocity and capture terms, which at that offset and speed outweigh the
        tilt's cost many times over. On this 2-core CPU, those 37 seeds, successes /
        crashes: 23 / 3 at 1000 against 12 / 18 at 400 (seed by seed 17 succeed at 1000
        alone, 6 at 400 alone, p = 0.035; median largest tilt 9.5 against 54 degrees); a
        roll-pitch rate weight of 30 gave 23 / 7, a capture weight of 3000 15 / 14
        (`benchmarks/results/montecarlo_factors_lcp_s29knobs_hopcrash_cpu.json`, `python
        benchmarks/montecarlo_factors.py --seeds <its seeds> --scenarios hop --arms all
        --knobs default rate=30 att=1000 cap=3000` at 400). Unselected seeds do not change:
        hop seeds 0 to 95 90 / 1 at both, the same trials failing
        (`montecarlo_factors_lcp_s29att1000_hop96_cpu.json` against
        `montecarlo_factors_lcp_s26sf05_hop48_cpu.json`, arm cap=10000, and
        `montecarlo_factors_lcp_s28default_hop48to95_cpu.json`), traverse seeds 0 to 47 32 /
        0 against 33 / 0, one trial apart
        (`montecarlo_factors_lcp_s29att1000_traverse48_cpu.json` against
        `montecarlo_factors_lcp_s26sf05_traverse48_cpu.json`, arm cap=10000), fly seeds 0 to
        31 31 / 0 at both (`montecarlo_factors_lcp_s29att_fly32_cpu.json`). The ideal loop
        passes every check, hop unchanged (19 hops, 15.1 % of hovering's effort;
        `benchmarks/results/scenarios_lcp_cpu.json`). Not yet measured at the issue's 1000
        trials: no GPU could be started after the default's runs.

        The yaw rate weighs 5 / (rad/s)^2 (it was 0.2; yaw 2 / rad^2). Why: the hop
        trials that crashed did so 1.4 to 2.5 s after a push of 0.27 m/s or more, and a
        replay of one (seed 5 of the default distributions, `dash-jax montecarlo hop
        --replay 5`) spun up in yaw, 0.55 rad/s within 0.5 s of the start (the vanes at
        their stops and slew-limited, their yaw moments unbalanced) and 13.6 rad/s by
        4.8 s, the roll and pitch control lost as it spun; with a weight of 0.2 the plans
        let the spin grow and the attitude loop tracks their body rate, so nothing damps
        it. Judged by the Monte Carlo harness (attitude filter in the loop, this 2-core
        CPU, both weights in one compiled batch, `benchmarks/montecarlo_factors.py --knobs
        default yawrate=5`), successes / crashes with 5 against 0.2: hop seeds 0 to 47
        39 / 3 against 29 / 3 (12 seeds succeed with it alone, 2 without it alone, exact
        sign test p = 0.013; re-centring failing in 9 trials against 19), traverse seeds
        0 to 23 10 / 3 against 9 / 2, fly seeds 0 to 23 23 / 0 against 23 / 0
        (`benchmarks/results/montecarlo_factors_lcp_yawrate5_{hop,traverse,fly}_cpu.json`);
        16 hop seeds that crashed on the GPU (`montecarlo_factors_lcp_af_caps_gpu_gpu.json`)
        crashed 5 times against 12 on this CPU (a throwaway run). In the ideal loop hop,
        hover and fly are unchanged and traverse passes every check
        (`benchmarks/results/scenarios_lcp_yawrate5.0_cpu.json`). A yaw weight of 20 as
        well undid part of it (those 16 seeds: 9 crashes).

        The horizontal velocity weighs 30 / (m/s)^2 and, at the end of the horizon, 200
        times that, with the end position 50 times its running weight: the horizon sees
        about one hop, and a plan that leaves it with speed it did not plan for is the
        one that tips over a few hops later (after a push the tilted thrust adds speed
        at every hop). Judged by the Monte Carlo harness, same seeds, LCP plant
        (`benchmarks/montecarlo_factors.py`; results/montecarlo_factors_lcp_push_cpu.json
        and montecarlo_factors_lcp_all_cpu.json): pushes alone, 12 seeds, 1 success and
        8 crashes with the earlier 8 / 10 / 10 (velocity, its and the position's
        terminal factors) against 7 and 2; the default distributions, 12 seeds, hop 0
        and 7 against 2 and 0, traverse 3 and 8 against 7 and 5, fly 6 and 0 against 8
        and 0 (successes and crashes of 12).
        """
        return Weights.tuned()

    @staticmethod
    def tuned(**knobs) -> Weights:
        """`default()` with the named knobs (`WEIGHT_KNOBS`, their defaults) replaced:
        pos, att, rate, vel: x-y position, roll-pitch attitude and rate, x-y velocity
        weights of Q_x; R, vane: thrust and vane-angle weights; QE: Q_E; term: terminal
        factor of every other entry; tatt: terminal factor of roll-pitch and their rates;
        tpos, tvel: terminal factors of x-y position and velocity (None: `term`); cap,
        tau, capal: the terminal capture term's weight, time constant and along-track
        factor (`Weights`); yaw,
        yawrate: the yaw and yaw-rate weights of Q_x. Heights and the leg keep their
        weights. Weights are traced, so a sweep over knobs
        shares one compiled controller (benchmarks/gait_sweep.py,
        benchmarks/montecarlo_factors.py --knobs)."""
        unknown = set(knobs) - set(WEIGHT_KNOBS)
        if unknown:
            raise ValueError(f"Weights.tuned: unknown knobs {sorted(unknown)}; "
                             f"expected some of {list(WEIGHT_KNOBS)}")
        k = {**WEIGHT_KNOBS, **knobs}
        term = k["term"]
        tpos = term if k["tpos"] is None else k["tpos"]
        tvel = term if k["tvel"] is None else k["tvel"]
        q_x = state.tangent(position=(k["pos"], k["pos"], 60.0),
                            rotation=(k["att"], k["att"], k["yaw"]),
                            velocity=(k["vel"], k["vel"], 0.0),
                            body_rate=(k["rate"], k["rate"], k["yawrate"]))
        terminal = terminal_factors(term, rotation=(k["tatt"], k["tatt"], term),
                                    body_rate=(k["tatt"], k["tatt"], term),
                                    position=(tpos, tpos, term),
                                    velocity=(tvel, tvel, term))
        control = np.full(5, float(k["vane"]))  # u = [T_p, alpha_1..4]
        control[0] = k["R"]
        return Weights(q_x, np.asarray(float(k["QE"])), control, terminal,
                       np.array([k["cap"], k["tau"], k["capal"]], float))


# the knobs of `Weights.tuned` and their values in `Weights.default()`
WEIGHT_KNOBS = {"pos": 60.0, "att": 1000.0, "rate": 10.0, "vel": 30.0, "R": 0.02,
                "vane": 1.0, "QE": 3.0, "term": 10.0, "tatt": 50.0, "tpos": 50.0,
                "tvel": 200.0, "cap": 10000.0, "tau": 0.5, "capal": 1.0,
                "yaw": 2.0, "yawrate": 5.0}


def terminal_factors(base: float = 10.0, energy: float | None = None, **parts):
    """(15,) terminal factors: `base` on every tangent entry and on the energy term
    (unless `energy` is given), with the named parts (`state.TANGENT_PARTS`, each a
    scalar or 3-vector) overridden."""
    unknown = set(parts) - set(state.TANGENT_PARTS)
    if unknown:
        raise ValueError(f"terminal_factors: unknown parts {sorted(unknown)}; "
                         f"expected some of {state.TANGENT_PARTS}")
    d = state.tangent(**{name: parts.get(name, base) for name in state.TANGENT_PARTS})
    return np.append(d, base if energy is None else energy)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """A piecewise-linear position path and an energy target.

    times (W,) [s] increasing; positions (W, 3) [m, world]; yaw scalar [rad];
    energy: E_ref [J] (`dynamics.mechanical_energy` convention). Before the first and
    after the last waypoint the position is held.
    """

    times: jnp.ndarray
    positions: jnp.ndarray
    yaw: jnp.ndarray
    energy: jnp.ndarray


# Waypoints of every built-in reference (`position_hold`, `velocity_command`): one shape,
# so one compiled controller serves every scenario. 4: the ramped velocity command's knots.
REFERENCE_WAYPOINTS = 4


def position_hold(position, energy, yaw=0.0,
                  waypoints: int = REFERENCE_WAYPOINTS) -> Reference:
    """Hold `position` (3,) [m]; `waypoints` fixes the static path length W."""
    p = np.asarray(position, float)
    return Reference(np.arange(waypoints, dtype=float) * 1e3, np.tile(p, (waypoints, 1)),
                     np.asarray(yaw, float), np.asarray(energy, float))


def velocity_command(start, velocity, duration, energy, yaw=0.0, t0=0.0,
                     accel=0.0) -> Reference:
    """Move from `start` (3,) at `velocity` (3,) [m/s] for `duration` [s] from t0, then hold.

    accel [m/s^2]: 0, the reference moves at `velocity` from t0 (a step from rest); > 0,
    it speeds up from rest at about that rate, over t_r = |velocity| / accel, in two
    segments at 1/4 and 3/4 of the speed, each t_r / 2 long (the path of a constant
    acceleration through its three knots), and then moves at `velocity`, t_r / 2 behind
    the step's path. Either way the reference has `REFERENCE_WAYPOINTS` (4) waypoints,
    as `position_hold`'s, so every scenario and every trial of a batch share one
    compiled program: the step's path is padded after its end with two knots that hold
    its last position (1000 and 2000 s later), which leaves the path and its velocity
    bit for bit as they were up to t0 + duration (the first segment's endpoints are the
    same); after it the reference velocity is 0, the path held."""
    p0 = np.asarray(start, float)
    v = np.asarray(velocity, float)
    speed = float(np.linalg.norm(v))
    if not (np.isfinite(accel) and accel >= 0):
        raise ValueError(f"velocity_command: accel must be finite and >= 0, got {accel!r}")
    if accel == 0:
        end = p0 + v * duration
        return Reference(np.array([t0, t0 + duration, t0 + duration + 1e3,
                                   t0 + duration + 2e3]), np.stack([p0, end, end, end]),
                         np.asarray(yaw, float), np.asarray(energy, float))
    half = max(speed / accel, 1e-6) / 2
    if 2 * half >= duration:
        raise ValueError(f"velocity_command: the ramp ({2 * half:g} s) must end within "
                         f"duration ({duration:g} s)")
    times = np.array([t0, t0 + half, t0 + 2 * half, t0 + duration])
    positions = np.stack([p0, p0 + v * half / 4, p0 + v * half,
                          p0 + v * half + v * (duration - 2 * half)])
    return Reference(times, positions, np.asarray(yaw, float), np.asarray(energy, float))


def waypoints(times, positions, energy, yaw=0.0) -> Reference:
    """A path through `positions` (W, 3) [m] at `times` (W,) [s], W >= 2, increasing."""
    times = np.asarray(times, float)
    positions = np.asarray(positions, float)
    if times.ndim != 1 or positions.shape != (times.size, 3) or times.size < 2:
        raise ValueError(f"waypoints: need times (W,) and positions (W, 3) with W >= 2, "
                         f"got {times.shape} and {positions.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"waypoint times must increase, got {times.tolist()}")
    return Reference(times, positions, np.asarray(yaw, float), np.asarray(energy, float))


def reference_position(reference: Reference, t):
    """Reference position (3,) and velocity (3,) at time t [s] (piecewise linear)."""
    times, pos = jnp.asarray(reference.times), jnp.asarray(reference.positions)
    t = jnp.clip(t, times[0], times[-1])
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
    span = times[i + 1] - times[i]
    w = (t - times[i]) / span
    p = pos[i] + w * (pos[i + 1] - pos[i])
    slope = (pos[i + 1] - pos[i]) / span
    inside = (t > times[0]) & (t < times[-1])
    return p, jnp.where(inside, slope, 0.0)


def reference_states(reference: Reference, t, horizon: int, dt: float, dtype=float):
    """X_ref [N+1, 15]: positions and velocities along the path at t + k dt, upright
    with the reference yaw, leg on its stop, no rotation."""
    ts = t + dt * jnp.arange(horizon + 1, dtype=dtype)
    p, v = jax.vmap(lambda tk: reference_position(reference, tk))(ts)
    yaw = jnp.asarray(reference.yaw, dtype)
    qy = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
    return jax.vmap(lambda pk, vk: state.make_state(pk, qy, 0.0, vk, dtype=dtype))(p, v)


def rest_energy(params: DashParams, height, speed=0.0):
    """E [J] of the upright robot with its leg on the extension stop, its base at
    `height` [m] and moving at `speed` [m/s]: the energy target of hover and flight."""
    q, v = state.split(state.make_state((0.0, 0.0, height)))
    return _mechanical_energy(params, q, v) + 0.5 * params.total_mass * speed**2


# jitted once: scenarios build tasks on the host per trial, and the eager mass matrix took
# 34 ms of the Monte Carlo harness's 67 ms per trial (8192 trials: 9 minutes of Python)
_mechanical_energy = jax.jit(dynamics.mechanical_energy)


def hop_energy(params: DashParams, apex: float, ground: float = 0.0):
    """E [J] of a vertical hop whose base apex is `apex` [m] above the standing height
    (foot on the ground at `ground`, leg on its stop): the energy target of hopping."""
    return rest_energy(params, ground + dynamics.standing_height(params) + apex)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Obstacles:
    """Keep-out zones: center (K, 3) [m, world], radius (K,) [m] (alpha), half_size
    (K, 3) [m] of the box the zone rounds (zeros: a sphere), active (K,) 1.0 / 0.0.
    K is static."""

    center: jnp.ndarray
    radius: jnp.ndarray
    half_size: jnp.ndarray
    active: jnp.ndarray


def obstacles(zones=(), slots: int = 2) -> Obstacles:
    """Obstacles from [(center (3,), radius), ...] (spheres) or [(center, radius,
    half_size (3,)), ...] (rounded boxes) in `slots` static slots."""
    if len(zones) > slots:
        raise ValueError(f"{len(zones)} obstacles do not fit in {slots} slots")
    center = np.zeros((slots, 3))
    radius = np.ones(slots)
    half = np.zeros((slots, 3))
    active = np.zeros(slots)
    for i, zone in enumerate(zones):
        c, r = np.asarray(zone[0], float), zone[1]
        h = np.asarray(zone[2] if len(zone) > 2 else np.zeros(3), float)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"obstacle {i}: centre must be 3 finite numbers, got {c!r}")
        if not (np.isfinite(r) and r > 0):
            raise ValueError(f"obstacle {i}: radius must be positive, got {r!r}")
        if h.shape != (3,) or not np.all(np.isfinite(h) & (h >= 0)):
            raise ValueError(f"obstacle {i}: half_size must be 3 numbers >= 0, got {h!r}")
        center[i], radius[i], half[i], active[i] = c, float(r), h, 1.0
    return Obstacles(center, radius, half, active)


KEEP_OUT_FRAMES = ("body origin", "foot")


def keep_out(params: DashParams, obstacles: Obstacles, x):
    """g (2K,) <= 0 wanted: alpha_j - dist(p, box_j) for the body origin (first K) and
    the foot (last K) (-1 for inactive slots), dist the distance to the box
    [c_j - h_j, c_j + h_j] (to c_j for a sphere). Continuously differentiable; smooth at
    the centre."""
    q, _ = state.split(x)
    frames = jnp.stack([state.position(x), dynamics.foot_position(params, q)])  # (2, 3)
    d = frames[:, None, :] - obstacles.center[None]  # (2, K, 3)
    d = jnp.maximum(jnp.abs(d) - obstacles.half_size[None], 0.0)
    dist = jnp.sqrt(jnp.sum(d**2, axis=-1) + 1e-12)
    g = obstacles.radius[None] - dist
    return jnp.where(obstacles.active[None] > 0, g, -1.0).reshape(-1)


def _all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(jnp.asarray(a))) for a in jax.tree_util.tree_leaves(tree)]
    return jnp.all(jnp.stack(leaves))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Task:
    """Everything the MPC is given besides the state (traced): reference, obstacles,
    terrain the model sees, weights and physical parameters."""

    reference: Reference
    obstacles: Obstacles
    terrain: Terrain
    weights: Weights
    params: DashParams

    def validate(self) -> Task:
        """Check every field's shape and range outside jit; ValueError names the field.
        Returns self."""
        self.params.validate()
        ref = self.reference
        if np.ndim(ref.times) != 1 or np.shape(ref.positions) != (np.size(ref.times), 3):
            raise ValueError(f"Reference: times (W,) and positions (W, 3) expected, got "
                             f"{np.shape(ref.times)} and {np.shape(ref.positions)}")
        if not _finite_host(ref):
            raise ValueError("Reference: every entry must be finite")
        w = self.weights
        shapes = {"state": (state.NDX,), "energy": (), "control": (actuation.NU,),
                  "terminal": (state.NDX + 1,), "capture": (3,)}
        for name, shape in shapes.items():
            value = np.asarray(getattr(w, name))
            if value.shape != shape:
                raise ValueError(f"Weights.{name}: shape {shape} expected, got {value.shape}")
            if not np.all(np.isfinite(value)) or np.any(value < 0):
                raise ValueError(f"Weights.{name} must be finite and non-negative, got "
                                 f"{value.tolist()}")
        obs = self.obstacles
        k = np.shape(obs.radius)
        if len(k) != 1 or np.shape(obs.center) != (k[0], 3) or np.shape(
                obs.half_size) != (k[0], 3) or np.shape(obs.active) != k:
            raise ValueError(f"Obstacles: center (K, 3), radius (K,), half_size (K, 3), "
                             f"active (K,) expected, got {np.shape(obs.center)}, {k}, "
                             f"{np.shape(obs.half_size)}, {np.shape(obs.active)}")
        if not _finite_host(obs):
            raise ValueError(f"Obstacles: every entry must be finite, got centres "
                             f"{np.asarray(obs.center).tolist()} and radii "
                             f"{np.asarray(obs.radius).tolist()}")
        active = np.asarray(obs.active) > 0
        if np.any(np.asarray(obs.half_size) < 0):
            raise ValueError(f"Obstacles.half_size must be >= 0, got "
                             f"{np.asarray(obs.half_size).tolist()}")
        if np.any(np.asarray(obs.radius)[active] <= 0):
            raise ValueError(f"Obstacles.radius must be positive where active, got "
                             f"{np.asarray(obs.radius).tolist()}")
        if not _finite_host(self.terrain):
            raise ValueError("Terrain: every entry must be finite")
        return self


def _finite_host(tree) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, float))) for a in jax.tree_util.tree_leaves(tree))


def reference_finite(task: Task):
    """Traced: every entry of the reference is finite."""
    return _all_finite(task.reference)


def obstacles_finite(task: Task):
    """Traced: every entry of the obstacle data is finite."""
    return _all_finite(task.obstacles)


def model_finite(task: Task):
    """Traced: the weights, terrain and parameters are finite."""
    return _all_finite((task.weights, task.terrain, task.params))


__all__ = ["Weights", "terminal_factors", "Reference", "REFERENCE_WAYPOINTS", "position_hold",
           "velocity_command",
           "waypoints", "reference_position", "reference_states", "rest_energy",
           "hop_energy", "Obstacles", "obstacles", "KEEP_OUT_FRAMES", "keep_out", "Task",
           "reference_finite", "obstacles_finite", "model_finite"]
