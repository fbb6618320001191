"""Closed-loop scenarios, shortened: behaviour (hops, tilt, tracking, effort), never time.

One controller and one compiled tick serve every scenario (same shapes), so the suite
compiles the closed loop once.
"""

import jax
import numpy as np
import pytest

from dash_jax import metrics, mpc, scenarios, sim, state


@pytest.fixture(scope="module")
def loop():
    controller = mpc.Controller(mpc.MPCConfig())
    config = sim.SimConfig()
    return controller, config, jax.jit(sim.make_tick(controller, config))


@pytest.fixture(scope="module")
def runs(params, loop):
    """Shortened scenarios, run once: {name: (scenario, result, summary)}."""
    controller, config, tick = loop
    out = {}
    for name, duration in (("hop", 4.0), ("hover", 4.0), ("fly", 8.0)):
        sc = scenarios.SCENARIOS[name](params, duration=duration)
        res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration, config,
                           tick_fn=tick)
        out[name] = (sc, res, metrics.summarize(res))
    return out


def test_hop_in_place(runs):
    """10 s must give >= 15 hops; 4 s, >= 6. Upright and on the spot."""
    _, res, s = runs["hop"]
    assert s["hops"] >= 6
    assert s["max_tilt_deg"] < 20.0
    assert s["horizontal_drift_m"] < 0.2
    assert 0.1 < s["stance_fraction"] < 0.6
    assert set(s["controller_status"]) == {"OK"}
    # lift-off comes from the optimisation: the thrust drops to T_min in flight
    assert np.mean(res.thrust[res.mode == 0] < res.thrust_min + 0.5) > 0.3


def test_hover_holds_position(runs):
    _, _, s = runs["hover"]
    assert s["steady_position_error_m"] < 0.02
    assert s["hops"] == 0 and s["max_tilt_deg"] < 5.0


def test_fly_tracks_velocity(runs):
    _, _, s = runs["fly"]
    assert s["steady_velocity_rms_mps"] < 0.05
    assert s["max_tilt_deg"] < 20.0


def test_hopping_costs_less_than_a_quarter_of_hovering(runs):
    """The paper: hopping injects 26.78 % of the hovering effort. Same duration, both
    from standing."""
    ratio = runs["hop"][2]["injected_effort_Ns"] / runs["hover"][2]["injected_effort_Ns"]
    assert ratio <= 0.2678


def test_push_noise_and_latency_are_survived(params, loop):
    """Hover with measurement noise, one plant step of latency and a 0.5 m/s push at
    1 s: back within 5 cm 4 s later, upright, with a finite command throughout."""
    controller, _, _ = loop
    config = sim.SimConfig(latency_steps=1, noise=(0.002, 0.002, 0.01, 0.01))
    tick = jax.jit(sim.make_tick(controller, config))
    sc = scenarios.hover(params, duration=5.0)
    z = scenarios.CRUISE_HEIGHT
    pl = sim.plant(params, sc.plant.terrain, [(1.0, (0.5, 0.0, 0.0))])
    res = sim.simulate(controller, sc.task, pl, state.make_state((0.0, 0.0, z)),
                       5.0, config, tick_fn=tick)
    s = metrics.summarize(res)
    pushed = res.t > 1.0
    assert np.max(state.velocity(res.X[pushed])[:, 0]) > 0.4  # the push happened
    assert np.linalg.norm(state.position(res.X[-1]) - [0.0, 0.0, z]) < 0.05
    assert s["max_tilt_deg"] < 20.0
    assert np.all(np.isfinite(res.thrust))


def test_result_files_round_trip(runs, tmp_path):
    _, res, s = runs["hop"]
    res.save(str(tmp_path / "hop.npz"), str(tmp_path / "hop.json"))
    back = sim.SimResult.load(str(tmp_path / "hop.npz"))
    np.testing.assert_array_equal(back.X, res.X)
    assert metrics.summarize(back)["hops"] == s["hops"]
    assert (tmp_path / "hop.json").read_text().count("injected_effort_Ns") == 1


def test_plant_failure_reaches_the_summary(params, loop):
    """A NaN pushed into the plant's state makes its steps fail (BAD_INPUT); the result
    keeps each step's status, the summary counts them, and the controller answers the
    NaN measurement with its fallback, never a NaN command."""
    controller, config, tick = loop
    sc = scenarios.hover(params, duration=0.6)
    pl = sim.plant(params, sc.plant.terrain, [(0.3, (np.nan, 0.0, 0.0))])
    res = sim.simulate(controller, sc.task, pl, sc.x0, sc.duration, config, tick_fn=tick)
    s = metrics.summarize(res)
    assert res.step_status.shape == res.mode.shape
    assert s["plant_failures"] > 0 and "BAD_INPUT" in s["plant_step_status"]
    assert np.all(res.step_status[res.t < 0.3] == 0)
    assert s["controller_status"].get("BAD_STATE", 0) > 0
    assert np.all(np.isfinite(res.thrust)) and np.all(np.isfinite(res.vanes))


def test_bad_plant_step_rejected():
    with pytest.raises(ValueError, match="plant_dt"):
        sim.SimConfig(plant_dt=0.007).substeps(0.03)


def test_traverse_hops_flies_over_and_hops_again(params, loop):
    """The README's first command, shortened to 11 s: hops up to the strip, flies over
    it without a foothold inside the keep-out, hops again after it."""
    controller, config, tick = loop
    sc = scenarios.traverse(params, duration=11.0)
    res = sim.simulate(controller, sc.task, sc.plant, sc.x0, sc.duration, config,
                       tick_fn=tick)
    s = metrics.summarize(res)
    s.update(scenarios.phases_around(res, sc))
    checks = scenarios.check("traverse", s)
    assert all(ok for _, ok in checks.values()), checks
    assert s["max_tilt_deg"] < 20.0


def test_strip_keep_out_covers_the_strip_and_stays_low(params):
    """Every foothold on the strip, and on the ground within 5 cm of it, lies inside a
    keep-out sphere; the spheres rise no more than 0.1 m above the ground, so the robot
    can pass at its hopping apex; the task has the shared number of slots."""
    sc = scenarios.traverse(params)
    obs = sc.task.obstacles
    c = np.asarray(obs.center)[np.asarray(obs.active) > 0]
    r = np.asarray(obs.radius)[np.asarray(obs.active) > 0]
    box_c = np.asarray(sc.task.terrain.box_center)[0]
    box_h = np.asarray(sc.task.terrain.box_half_size)[0]
    xs = np.linspace(-box_h[0] - 0.05, box_h[0] + 0.05, 13) + box_c[0]
    ys = np.linspace(-box_h[1] - 0.05, box_h[1] + 0.05, 61)
    for z, pad in ((2 * box_h[2], 0.0), (0.0, 0.05)):
        X, Y = np.meshgrid(xs, ys)
        on = (np.abs(X - box_c[0]) <= box_h[0] + pad) & (np.abs(Y) <= box_h[1] + pad)
        pts = np.stack([X[on], Y[on], np.full(on.sum(), z)], axis=1)
        inside = np.linalg.norm(pts[:, None] - c[None], axis=2) < r[None]
        assert inside.any(axis=1).all(), z
    assert np.max(c[:, 2] + r) <= 0.1 + 1e-9
    assert obs.radius.shape == (scenarios.OBSTACLE_SLOTS,)
    with pytest.raises(ValueError, match="slots"):
        scenarios.strip_spheres(2.0, 10.0)
