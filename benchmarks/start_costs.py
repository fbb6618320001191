"""Which start wins each tick: one Monte Carlo trial replayed with extra starts logged.

    python benchmarks/start_costs.py --scenario hop --seed 113            # about 2 min
    python benchmarks/start_costs.py --scenario traverse --seed 8 --choose
    python benchmarks/start_costs.py --smoke

The trial (`montecarlo.draw`, default distributions) is replayed one tick at a time by
`sim.simulate`, the loop of `dash-jax montecarlo --replay` (its noise comes from the
seed as there, so it need not repeat the batched run's trajectory), with the harness's
controller (`montecarlo.harness_controller`), whose `MPCConfig.cold_starts` get the
--extra thrust-to-weight ratios appended (default none: the default starts, warm,
hover thrust and minimum thrust, are logged as they compete; before session 31 the
default was 0.0, the minimum-thrust start, which is now one of the default starts). Every
tick solves every start (`MPCConfig.cold_starts_per_tick` 0, where the default solves
one cold start per tick in turn) and logs each start's solution cost and keep-out
violation and the index kept (`mpc.Controller.best_start`). Without --choose the extra
starts are solved and logged but never kept, so the loop is that of the default starts
all solved on every tick (the extra solves change no decision); with --choose they
compete like the others.

Writes benchmarks/results/start_costs_<scenario><seed>[_choose]<tag>_<backend>.json:
the trial's factors and checks, the starts, per tick t [s], cost (one per start),
violation [m] (of the margined keep-out radius, `ilqr.ILQRSolution.max_violation`),
kept (the start's index), contact (the plant's foot touched the ground in the tick) and
plant_keep_out [m] (the plant's deepest entry into a true keep-out radius in the tick,
negative while clear; traverse), and the robot at the tick's start: distance [m] from
the reference (horizontal), speed [m/s] (horizontal), tilt [deg], yaw_rate [rad/s] and
thrust [N] (the rotors'),
and per start a summary: the ticks at which it was feasible and cheaper than the kept
plan by more than `MPCConfig.cold_start_margin`, the saving it would have made, and the
ticks in flight among them. This is how the hop hover after a push was told apart from
a cost that prefers hovering (`README.md`, robust controller).
"""

import argparse
import dataclasses
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import add_output_args, write  # noqa: E402
from montecarlo_baseline import config_overrides  # noqa: E402

from dash_jax import DashParams, metrics, montecarlo, mpc, scenarios, sim, state  # noqa: E402


class LoggingController(mpc.Controller):
    """A controller whose `best_start` records every start's cost and violation and the
    index kept, and, unless `choose`, keeps one of the first `compete` starts only."""

    def __init__(self, config: mpc.MPCConfig, compete: int, choose: bool):
        super().__init__(config)
        self.compete, self.choose, self.rows = compete, choose, []

    def best_start(self, sols):
        pool = sols if self.choose else jax.tree.map(lambda a: a[:self.compete], sols)
        kept = super().best_start(pool)
        feasible = self.start_feasibility(sols)[2]
        jax.debug.callback(self._record, sols.cost, sols.max_violation, feasible, kept)
        return kept

    def _record(self, cost, violation, feasible, kept):
        self.rows.append((np.asarray(cost, float), np.asarray(violation, float),
                          np.asarray(feasible, bool), int(kept)))


def summarise(cost, feasible, kept, contact, config: mpc.MPCConfig, t) -> list[dict]:
    """Per start: the ticks at which it was feasible (`mpc.Controller.start_feasibility`)
    and cheaper than the kept plan by more than the cold-start margin (it would have
    replaced a warm plan), with the saving, and how many of those ticks the robot spent
    in flight."""
    ticks = np.arange(len(kept))
    kept_cost = cost[ticks, kept]
    out = []
    for j in range(cost.shape[1]):
        saving = kept_cost - cost[:, j]
        wins = feasible[:, j] & (saving > config.cold_start_margin) & (kept != j)
        out.append({"start": j, "kept_ticks": int(np.sum(kept == j)),
                    "cheaper_by_margin_ticks": int(np.sum(wins)),
                    "cheaper_by_margin_in_flight": int(np.sum(wins & ~contact)),
                    "first_times_s": [round(float(x), 3) for x in t[wins][:20]],
                    "median_saving": float(np.median(saving[wins])) if wins.any() else None})
    return out


def main():
    parser = add_output_args(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    parser.add_argument("--scenario", default="hop", choices=sorted(scenarios.SCENARIOS))
    parser.add_argument("--seed", type=int, default=113)
    parser.add_argument("--extra", type=float, nargs="*", default=[],
                        help="thrust-to-weight ratios of the starts added to cold_starts")
    parser.add_argument("--choose", action="store_true",
                        help="let the extra starts be kept (default: logged only)")
    parser.add_argument("--mpc", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="MPCConfig overrides of the harness's controller")
    parser.add_argument("--tag", default="")
    args = parser.parse_args()

    dist = montecarlo.Distributions()
    duration = 0.6 if args.smoke else montecarlo.default_duration(args.scenario, dist)
    trial = montecarlo.draw(args.seed, args.scenario, duration, dist)
    sc, pl, cond, x0 = montecarlo.build(trial, args.scenario, duration, DashParams.default())
    base = montecarlo.harness_controller(dist, **config_overrides(args.mpc)).config
    # every start on every tick (not in turn), so each column of the record is one start
    config = dataclasses.replace(base, cold_starts=base.cold_starts + tuple(args.extra),
                                 cold_starts_per_tick=0)
    controller = LoggingController(config, 1 + len(base.cold_starts), args.choose)
    loop = montecarlo.loop_config()
    result = sim.simulate(controller, sc.task, pl, x0, duration, loop, seed=args.seed,
                          conditions=cond)
    cost, violation, feasible, kept = (np.array([r[i] for r in controller.rows])
                                       for i in range(4))
    t = np.arange(len(kept)) * config.dt
    contact = np.asarray(result.mode).reshape(len(kept), -1).any(axis=1)
    keep_out = np.asarray(result.keep_out).reshape(len(kept), -1)
    plant_keep_out = keep_out.max(axis=1) if keep_out.size else np.full(len(kept), -np.inf)
    first = np.arange(len(kept)) * (len(result.t) // len(kept))  # each tick's first step
    X = np.asarray(result.X)[first]
    robot = {"distance": np.linalg.norm(X[:, 0:2] - np.asarray(result.reference)[first, 0:2],
                                        axis=1),
             "speed": np.linalg.norm(state.velocity(X)[:, 0:2], axis=1),
             "tilt": np.degrees(metrics.tilt(X)), "yaw_rate": state.body_rate(X)[:, 2],
             "thrust": np.asarray(result.thrust)[first]}
    summary = scenarios.evaluate(args.scenario, result, sc)
    name = f"start_costs_{args.scenario}{args.seed}{'_choose' if args.choose else ''}{args.tag}"
    write(name, {
        "scenario": args.scenario, "seed": args.seed, "factors": trial.factors,
        "starts": ["warm"] + [f"thrust {f:g} x weight" for f in config.cold_starts],
        "competing": len(config.cold_starts) + 1 if args.choose else controller.compete,
        "mpc_options": dataclasses.asdict(config) | {"contact": str(config.contact)},
        "checks": {k: bool(v["passed"]) for k, v in summary["checks"].items()},
        "summary": summarise(cost, feasible, kept, contact, config, t),
        "t": t.round(3).tolist(), "cost": cost.round(2).tolist(),
        "violation": violation.round(4).tolist(), "kept": kept.tolist(),
        "contact": contact.tolist(), "plant_keep_out": plant_keep_out.round(4).tolist(),
        **{k: np.round(v, 3).tolist() for k, v in robot.items()}}, args)


if __name__ == "__main__":
    main()
