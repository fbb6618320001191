"""Accuracy tests run in float64; the library itself never touches JAX's config."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def params():
    from dash_jax import DashParams

    return DashParams.default().validate()
