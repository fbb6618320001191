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
