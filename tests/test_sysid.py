import dataclasses

import numpy as np
import pytest

from dash_jax import sysid


def test_recovers_coefficients_from_noisy_stand_data(params, tmp_path):
    truth = dataclasses.replace(params, c1=9.1e-6, c2=6.4e-6, c3=1.5e-7, c4=48.0)
    logs = sysid.synthetic_stand_data(truth, seed=3, n=150, noise=0.03)
    paths = []
    for name, cols, data in zip(("thrust", "yaw", "vane"),
                                (sysid.THRUST_COLUMNS, sysid.YAW_COLUMNS, sysid.VANE_COLUMNS),
                                logs, strict=True):
        path = str(tmp_path / f"{name}.csv")
        sysid.save_log(path, cols, data)
        paths.append(path)
    # start from the default coefficients, not the truth
    estimated, fits = sysid.identify(params, *paths)
    for name in ("c1", "c2", "c3", "c4"):
        rel = abs(float(getattr(estimated, name)) / float(getattr(truth, name)) - 1)
        assert rel < 0.02, (name, rel)
    for fit in fits:
        assert fit.r_squared > 0.99 and fit.n_samples == 150
    # the residual is the injected noise level (3 % of the signal RMS), not the fit error
    rms_thrust = np.sqrt(np.mean(logs[0][:, 2] ** 2))
    assert 0.02 < fits[0].residual_rms / rms_thrust < 0.04


def test_equal_speed_runs_cannot_separate_c1_c2():
    w = np.linspace(500, 1800, 20)
    data = np.column_stack([w, w, 1.5e-5 * w**2])
    with pytest.raises(ValueError, match="unequal motor speeds"):
        sysid.fit_thrust(data)


def test_csv_errors(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("speed_upper,thrust\n1,2\n")
    with pytest.raises(ValueError, match="missing columns"):
        sysid.load_log(str(path), sysid.THRUST_COLUMNS)
    path.write_text("speed_upper,speed_lower,thrust\n1,nan,2\n")
    with pytest.raises(ValueError, match="non-finite"):
        sysid.load_log(str(path), sysid.THRUST_COLUMNS)


# ---- trajectory identification ------------------------------------------------------
def test_trajectory_fit_recovers_mass_and_spring(params):
    import jax
    import jax.numpy as jnp

    from dash_jax import contact, dynamics, state, terrain

    truth = sysid.apply_parameters(params, ("mass_scale", "spring_stiffness"),
                                   np.log([1.10, 0.80]))
    dt, n = 0.005, 300
    weight = float(params.total_mass * params.gravity)
    k = np.arange(n)
    thrust = np.where((k * dt // 0.15) % 2 == 0, 0.6, 1.1) * weight
    U = np.column_stack([thrust, np.zeros((n, 4))])
    ground = terrain.flat(0.0)
    x0 = state.make_state((0.0, 0.0, float(dynamics.standing_height(truth)) + 0.25))

    def body(x, u):
        x1 = contact.actuated_step(truth, x, u, dt, ground)[0]
        return x1, x1

    X = jax.jit(lambda x, us: jax.lax.scan(body, x, us)[1])(x0, jnp.asarray(U))
    X = np.concatenate([np.asarray(x0)[None], np.asarray(X)])
    leg = X[:, state.LEG]
    assert leg.max() > 0.02 and (leg == 0).mean() > 0.2  # stance and flight both logged
    rng = np.random.default_rng(0)
    noise = rng.normal(size=(X.shape[0], state.NDX)) * state.tangent(**sysid.LOG_NOISE)
    Xn = np.asarray(jax.vmap(state.retract)(jnp.asarray(X), jnp.asarray(noise)))
    log = sysid.TrajectoryLog(Xn, U, dt, ground)
    names = ("mass_scale", "spring_stiffness", "friction")
    fit = sysid.fit_trajectory(params, log, names, window_steps=20, iterations=15)
    assert fit.cost_history[-1] < fit.cost_history[0]
    mass, k_spring = float(truth.total_mass), float(truth.spring_stiffness)
    assert abs(fit.values["mass_scale"] / mass - 1) < 0.02
    assert abs(fit.values["spring_stiffness"] / k_spring - 1) < 0.05
    # the reported uncertainty covers the error (4 sigma: one log, one seed)
    assert abs(fit.values["mass_scale"] - mass) < 4 * fit.sigma["mass_scale"]
    assert abs(fit.values["spring_stiffness"] - k_spring) < 4 * fit.sigma["spring_stiffness"]
    # a vertical bounce has no tangential force: friction keeps its prior (unidentified)
    assert fit.sigma["friction"] > 0.3 * float(params.friction)
    # the fitted model predicts the log to its noise level
    assert fit.prediction_rms_after < 1.3 < fit.prediction_rms_before


def test_trajectory_fit_rejects_bad_input(params):
    from dash_jax import terrain

    log = sysid.TrajectoryLog(np.zeros((10, 15)), np.zeros((9, 5)), 0.005, terrain.flat())
    with pytest.raises(ValueError, match="trajectory parameters must be"):
        sysid.fit_trajectory(params, log, ("mass",))
    with pytest.raises(ValueError, match="shorter than one window"):
        sysid.fit_trajectory(params, log, ("mass_scale",), window_steps=20)
    bad = log._replace(U=np.zeros((9, 4)))
    with pytest.raises(ValueError, match=r"X \[T, 15\] and U \[T-1, 5\]"):
        sysid.fit_trajectory(params, bad, ("mass_scale",), window_steps=4)
